"""The one exception tree of Brass.

Every error the gateway returns is one of these; its HTTP status lives on the class,
and the client raises the same type back from the structured body
``{"error": {"type": ..., "message": ..., ...}}``::

    BrassError                      500
    ├── RequestError                400   the request itself is wrong
    │   ├── InputError              400   a field is missing, unknown or of the wrong type
    │   ├── MalformedBody           400   the body cannot be decoded
    │   ├── MethodNotAllowed        405   an HTTP method the route does not have
    │   ├── PayloadTooLarge         413
    │   ├── UnsupportedFormat       415   unknown Content-Type
    │   └── TooManyRequests         429   over the key's call rate (``retry_after_s`` says when)
    ├── Unauthorized                401   the route needs an API key, or the key is not valid
    ├── Forbidden                   403   the key lacks the scope or does not own the namespace
    ├── NotFound                    404   something named in the request does not exist
    │   ├── ServiceNotFound, VersionNotFound, MethodNotFound
    │   ├── DatasetNotFound, FileNotFound, CallNotFound
    │   └── (each names what it looked for)
    ├── CallFailed                  500   the call was accepted but did not produce a result
    │   ├── ServiceError            500   the service's own code raised
    │   ├── DeadlineExceeded        504
    │   ├── CallCancelled           409
    │   ├── NoWorkerAvailable       503   no worker took the call within the bounded wait
    │   ├── ServiceUnavailable      502   the service cannot start (its ``@startup`` or import
    │   │                                 failed): names its error and where its log is
    │   └── WorkerLost              502   every worker that took the call died (dead-lettered)
    ├── Conflict                    409   e.g. a dataset version that already exists
    ├── StoreUnavailable            503   the gateway cannot reach Valkey (restarting?)
    ├── GatewayStopping             503   the gateway is stopping (``GET /calls/{id}`` elsewhere)
    └── TransportError              503   the client could not reach the server
"""

from __future__ import annotations

from typing import Any, ClassVar

__all__ = [
    "BrassError",
    "CallCancelled",
    "CallFailed",
    "CallNotFound",
    "Conflict",
    "DatasetNotFound",
    "DeadlineExceeded",
    "FileNotFound",
    "Forbidden",
    "GatewayStopping",
    "InputError",
    "MalformedBody",
    "MethodNotAllowed",
    "MethodNotFound",
    "NoWorkerAvailable",
    "NotAcceptable",
    "NotFound",
    "PayloadTooLarge",
    "RequestError",
    "ServiceError",
    "ServiceNotFound",
    "ServiceUnavailable",
    "StoreUnavailable",
    "TooManyRequests",
    "TransportError",
    "Unauthorized",
    "UnsupportedFormat",
    "VersionNotFound",
    "WorkerLost",
    "error_from_dict",
]


class BrassError(Exception):
    """Base of every Brass error. ``details`` are extra structured fields of the body."""

    status: ClassVar[int] = 500

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    def to_dict(self) -> dict[str, Any]:
        return {"type": type(self).__name__, "message": self.message, **self.details}

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild, (type(self).__name__, self.to_dict()))


class RequestError(BrassError):
    status = 400


class InputError(RequestError):
    """A named field is missing, unknown, or does not match its declared type."""

    def __init__(self, field: str, reason: str, **details: Any) -> None:
        super().__init__(f"{field}: {reason}" if field else reason, field=field, **details)
        self.field = field
        self.reason = reason


class MalformedBody(RequestError):
    pass


class MethodNotAllowed(RequestError):
    status = 405


class PayloadTooLarge(RequestError):
    status = 413


class UnsupportedFormat(RequestError):
    status = 415


class NotAcceptable(UnsupportedFormat):
    """No format the request's ``Accept`` allows can carry the answer."""

    status = 406


class TooManyRequests(RequestError):
    status = 429


class Unauthorized(BrassError):
    status = 401


class Forbidden(BrassError):
    status = 403


class NotFound(BrassError):
    status = 404


class ServiceNotFound(NotFound):
    pass


class VersionNotFound(NotFound):
    pass


class MethodNotFound(NotFound):
    pass


class DatasetNotFound(NotFound):
    pass


class FileNotFound(NotFound):
    pass


class CallNotFound(NotFound):
    pass


class CallFailed(BrassError):
    status = 500


class ServiceError(CallFailed):
    """The service's own code raised; ``exception`` is the type name it raised."""


class DeadlineExceeded(CallFailed):
    status = 504


class CallCancelled(CallFailed):
    status = 409


class NoWorkerAvailable(CallFailed):
    status = 503


class ServiceUnavailable(CallFailed):
    """The service's workers cannot start; ``reason`` and ``exception`` say why, ``log``
    where to read more. Calls fail at once until a start succeeds."""

    status = 502

    @classmethod
    def of(cls, described: dict[str, Any]) -> ServiceUnavailable:
        """From the orchestrator's description of the queue (``brass:unavailable``)."""
        message = (
            f"{described.get('service')} cannot start: {described.get('exception')}: "
            f"{described.get('reason')} (see `{described.get('log')}`)"
        )
        details = {k: described[k] for k in ("service", "exception", "reason", "log", "since_ms")
                   if k in described}  # fmt: skip
        return cls(message, **details)


class WorkerLost(CallFailed):
    status = 502


class Conflict(BrassError):
    status = 409


class StoreUnavailable(BrassError):
    """The gateway cannot reach Valkey; retry in a moment (``retry_after_s``)."""

    status = 503


class GatewayStopping(BrassError):
    """The gateway is stopping. ``withdrawn``: the call never started (send it again);
    otherwise it may still finish: its result is at ``GET /calls/{call}`` on any gateway."""

    status = 503


class TransportError(BrassError):
    status = 503


def _all_subclasses(cls: type[BrassError]) -> dict[str, type[BrassError]]:
    found = {cls.__name__: cls}
    for sub in cls.__subclasses__():
        found.update(_all_subclasses(sub))
    return found


def error_from_dict(body: dict[str, Any], status: int | None = None) -> BrassError:
    """Rebuild the exception a server described; unknown types fall back by status."""
    name = str(body.get("type", "BrassError"))
    message = str(body.get("message", ""))
    details = {k: v for k, v in body.items() if k not in ("type", "message")}
    cls = _all_subclasses(BrassError).get(name)
    if cls is None:
        by_status: dict[int, type[BrassError]] = {
            400: RequestError,
            401: Unauthorized,
            403: Forbidden,
            404: NotFound,
            409: Conflict,
            413: PayloadTooLarge,
            429: TooManyRequests,
        }
        cls = by_status.get(status or 500, BrassError)
    err = cls.__new__(cls)
    BrassError.__init__(err, message, **details)
    if isinstance(err, InputError):
        err.field = str(details.get("field", ""))
        err.reason = message
    return err


def _rebuild(name: str, body: dict[str, Any]) -> BrassError:
    return error_from_dict(body)
