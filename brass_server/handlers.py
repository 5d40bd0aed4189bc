"""HTTP handlers of the gateway. Every error body is ``{"error": {...}}`` in the request's
format; the gateway never runs service code and never answers with HTML or a traceback."""

from __future__ import annotations

import asyncio
import functools
import hashlib
import json
import logging
import time
import traceback
from typing import Any

import tornado.web

from brass import codecs, core, ros
from brass import protocol as p
from brass.errors import (
    BrassError,
    CallNotFound,
    Conflict,
    DeadlineExceeded,
    Forbidden,
    GatewayStopping,
    InputError,
    MalformedBody,
    MethodNotAllowed,
    NotAcceptable,
    NotFound,
    PayloadTooLarge,
    ServiceUnavailable,
    StoreUnavailable,
    TooManyRequests,
    UnsupportedFormat,
)
from brass.keys import ANONYMOUS, Principal
from brass.link import VALKEY_AWAY
from brass.names import is_digits, parse_ref
from brass.spec import MethodSpec, ServiceSpec
from brass_server.gateway import Gateway
from brass_server.metrics import CONTENT_TYPE as METRICS_TYPE
from brass_server.metrics import UNKNOWN
from brass_server.middleware import Route
from brass_server.multipart import Parts, RosBody
from brass_server.openapi import openapi_document

#: The response header naming the dataset versions a call's writes became.
VERSIONS_HEADER = "Brass-Dataset-Versions"

log = logging.getLogger("brass.gateway")

#: How often a repeated request (``Idempotency-Key``) looks whether the first one finished.
_REPLAY_POLL_S = 0.05
#: Query parameters of a call that are not data-resource bindings.
CALL_OPTIONS = ("async", "timeout_s")


class Formats:
    """Formats by ``Content-Type``/``Accept``, for anything with a Tornado ``request`` and
    ``set_status``/``set_header``/``finish``: the handlers, and the call lane (``lane.py``)."""

    request: Any
    set_status: Any
    set_header: Any
    finish: Any

    def request_format(self) -> str:
        return codecs.format_for_content_type(self.request.headers.get("Content-Type"))

    _answer_format: str | None = None

    def answer_format(self) -> str:
        """The format the client asked for (``Accept``), else the request's (JSON for a form
        or an unknown one); ``NotAcceptable`` if ``Accept`` allows none. Parsed once."""
        if self._answer_format is None:
            try:
                default = self.request_format()
            except UnsupportedFormat:
                default = codecs.JSON
            if default in (codecs.FORM, codecs.MULTIPART, codecs.ROS_CDR):
                default = codecs.JSON
            self._answer_format = codecs.format_for_accept(
                self.request.headers.get("Accept"), default
            )
        return self._answer_format

    def response_format(self) -> str:
        """``answer_format``, or JSON where there is none (errors are answered anyway)."""
        try:
            return self.answer_format()
        except UnsupportedFormat:
            return codecs.JSON

    def decode_body(self, body: bytes, parts: bool = False) -> Any:
        """The body by its ``Content-Type``; with ``parts``, a multipart body as ``Parts``
        (the call route: what a part becomes depends on the method's inputs)."""
        fmt = self.request_format()
        if fmt in (codecs.MULTIPART, codecs.ROS_CDR):
            if not parts:
                raise UnsupportedFormat(
                    f"{fmt} is for calls; send JSON, msgpack or BSON here",
                    supported=list(codecs.FORMATS),
                )
            content_type = self.request.headers.get("Content-Type", "")
            if fmt == codecs.ROS_CDR:
                return RosBody.parse(body, content_type, self.request.headers.get("X-Brass-Inputs"))
            return Parts.parse(body, content_type)
        if not body.strip():
            return {}
        return codecs.decode(body, fmt)

    def send(self, obj: Any, status: int = 200, fmt: str | None = None) -> None:
        fmt = fmt or self.response_format()
        if fmt not in codecs.FORMATS:  # a ROS message answers calls' results only
            fmt = codecs.JSON
        self.set_status(status)
        self.set_header("Content-Type", fmt)
        self.finish(codecs.encode(obj, fmt))

    def send_encoded(self, body: bytes, fmt: str, status: int = 200) -> None:
        self.set_status(status)
        self.set_header("Content-Type", fmt)
        self.finish(body)


class StreamedBody:
    """A request body read as it streams in, under ``body_limit_bytes`` (over it, the body is
    dropped and ``body`` raises 413); chunks after a refusal are dropped too."""

    body_limit_bytes: int
    body_too_large: bool = False
    #: A middleware's refusal, answered once the body is read.
    refused: BrassError | None = None
    _size = 0

    def data_received(self, chunk: bytes) -> None:
        if self.refused is not None:
            return
        self._size += len(chunk)
        if self._size > self.body_limit_bytes:
            self.body_too_large = True
            self._chunks = []
        elif not self.body_too_large:
            self._chunks.append(chunk)

    def check_body_size(self) -> None:
        """413 if the body was over the route's limit (it was read and dropped)."""
        if self.body_too_large:
            limit = self.body_limit_bytes
            raise PayloadTooLarge(f"the body is over the limit of {limit} bytes", limit_bytes=limit)

    @property
    def body(self) -> bytes:
        """The request body, read under the route's limit."""
        self.check_body_size()
        return b"".join(self._chunks)


@tornado.web.stream_request_body
class BaseHandler(StreamedBody, Formats, tornado.web.RequestHandler):
    """Every route's base: the middleware chain around each request, the body streamed in
    under the route's limit (``body``), formats by ``Content-Type``/``Accept``, and errors as
    structured bodies."""

    gateway: Gateway
    route: Route
    #: Who sent the request (set by the ``Authenticate`` middleware).
    principal: Principal = ANONYMOUS
    #: The route's body limit (its own, else ``max_request_bytes``), and whether this
    #: request's body went over it (set while it streams in, or by ``BodyLimit``).
    body_limit_bytes: int
    body_too_large: bool

    def initialize(self, gateway: Gateway, route: Route) -> None:
        self.gateway = gateway
        self.route = route
        self.body_limit_bytes = route.max_body_bytes or gateway.settings.max_request_bytes
        self.body_too_large = False
        self._chunks: list[bytes] = []
        self._size = 0

    def set_default_headers(self) -> None:
        # No ``Server``: it tells a scanner what runs here, and each header line is work for
        # every client (http.client parses one in ~3 us).
        self.clear_header("Server")
        self.set_header("X-Content-Type-Options", "nosniff")

    async def options(self, *args: Any, **kwargs: Any) -> None:
        """CORS preflight: the origin check (middleware) has set what is allowed."""
        if self.refused is not None:
            raise self.refused
        self.set_status(204)
        self.finish()

    #: Whether the request's body has been read (the method runs only after it has).
    body_read = False

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        for name in _HTTP_METHODS:
            method = cls.__dict__.get(name)
            if method is not None and not getattr(method, "_checks_refusal", False):
                setattr(cls, name, _answer_refusal_first(method))

    #: Whether this route answers in the negotiated formats (JSON, msgpack, BSON): then an
    #: ``Accept`` that allows none of them is a 406. Pages, files and metrics answer in their own.
    negotiated = True

    async def prepare(self) -> None:
        if self.gateway.stopping:
            self.set_header("Connection", "close")
            raise GatewayStopping("the gateway is stopping: send the request again")
        try:
            if self.negotiated:
                self.answer_format()  # a 406 now, before any work
            pending = self.gateway.middleware.before(self)
            if pending is not None:
                await pending
        except BrassError as exc:
            if not self._body_affordable():
                raise
            # Answering now would close a socket that still holds the body, and the client
            # would see a reset instead of this answer: read the body, drop it, then answer.
            # (A chunked body past the route's limit ends the connection instead.)
            self.refused = exc
            connection: Any = self.request.connection
            if connection is not None and hasattr(connection, "set_max_body_size"):
                connection.set_max_body_size(self.body_limit_bytes)

    def _body_affordable(self) -> bool:
        length = self.request.headers.get("Content-Length", "")
        chunked = "chunked" in self.request.headers.get("Transfer-Encoding", "").lower()
        if not is_digits(length) and not chunked:
            return False
        return chunked or 0 < int(length) <= self.body_limit_bytes

    def on_finish(self) -> None:
        self.gateway.middleware.after(self)

    def write_error(self, status_code: int, **kwargs: Any) -> None:
        exc = kwargs.get("exc_info", (None, None, None))[1]
        if isinstance(exc, tornado.web.HTTPError):
            error = _http_error(exc.status_code, exc.log_message or self._reason)
        else:
            error = error_for(exc, self.gateway.settings.debug)
        if not self.body_read:
            # Answered from ``prepare``, before the body was read (every route streams its
            # body): Tornado then closes the connection, so the client must not send its next
            # request on it (it would meet a reset).
            self.set_header("Connection", "close")
        send_error(self, error)

    def log_exception(self, typ: Any, value: Any, tb: Any) -> None:
        if isinstance(value, BrassError):
            return  # a client's mistake, answered in the body; not a server fault
        if isinstance(value, VALKEY_AWAY):
            log.warning("%s %s: Valkey is away: %s", self.request.method, self.request.path, value)
            return
        super().log_exception(typ, value, tb)


_HTTP_METHODS = ("get", "head", "post", "put", "delete", "patch", "options")


def error_for(exc: BaseException | None, debug: bool) -> BrassError:
    """What a request that raised ``exc`` answers: its own error if it is a ``BrassError``."""
    if isinstance(exc, BrassError):
        return exc
    if isinstance(exc, VALKEY_AWAY):
        return StoreUnavailable(
            "the gateway cannot reach Valkey (restarting?); try again in a moment",
            retry_after_s=1,
        )
    # The exception's text may name server paths or internals: it goes to the log, and to
    # the client only in debug mode.
    error = BrassError("internal error in the gateway (see its log)")
    if debug and exc is not None:
        error = BrassError(f"internal error in the gateway: {exc}")
        error.details["traceback"] = "".join(traceback.format_exception(exc))
    return error


def send_error(answer: Formats, error: BrassError) -> None:
    """Answer with ``error``'s structured body (and ``Retry-After`` where it has one)."""
    if isinstance(error, TooManyRequests | StoreUnavailable):
        answer.set_header("Retry-After", str(error.details.get("retry_after_s", 1)))
    answer.send({"error": error.to_dict()}, error.status, answer.response_format())


def _answer_refusal_first(method: Any) -> Any:
    """Wrap a handler method so a refusal a middleware made is answered instead of running it."""

    @functools.wraps(method)
    async def checked(self: BaseHandler, *args: Any, **kwargs: Any) -> Any:
        self.body_read = True  # Tornado calls the method once the whole body is in
        if self.refused is not None:
            raise self.refused
        return await method(self, *args, **kwargs)

    checked._checks_refusal = True  # type: ignore[attr-defined]
    return checked


def _http_error(status: int, message: str) -> BrassError:
    if status == 404:
        return NotFound(message or "no such resource")
    if status == 405:
        return MethodNotAllowed(message or "method not allowed")
    if status < 500:
        return MalformedBody(message or "bad request")
    return BrassError(message or "internal error")


class NotFoundHandler(BaseHandler):
    async def prepare(self) -> None:
        await super().prepare()
        raise NotFound(f"no route for {self.request.method} {self.request.path}")


class HealthHandler(BaseHandler):
    async def get(self) -> None:
        await self.gateway.redis.ping()
        self.send({"status": "ok", "in_flight": self.gateway.broker.in_flight})


class ServicesHandler(BaseHandler):
    async def get(self) -> None:
        self.send({"services": await self.gateway.registry.describe_all()})


def _service_ref(ns: str, name: str) -> tuple[str, int | None]:
    return parse_ref(f"{ns}/{name}", "service")


class ServiceHandler(BaseHandler):
    async def get(self, ns: str, name: str) -> None:
        service_name, version = _service_ref(ns, name)
        found = await self.gateway.registry.get(service_name, version)
        latest = await self.gateway.registry.get(service_name)
        self.send(
            {
                "name": service_name,
                "version": found.version,
                "latest": latest.version,
                **found.record.spec,
            }
        )

    async def post(self, ns: str, name: str) -> None:
        """Load a service: ``{"spec": ..., "launch": ..., "if_changed": bool}`` (``start``
        is the old name of ``launch``, still accepted)."""
        body = self.decode_body(self.body)
        launch = body.get("launch", body.get("start")) if isinstance(body, dict) else None
        if not isinstance(body, dict) or "spec" not in body or launch is None:
            raise MalformedBody("the body must be an object with 'spec' and 'launch'")
        if isinstance(launch, dict) and launch.get("kind") == "module" and not self.principal.admin:
            # Code from a path on this host runs with the server's rights: an admin's own
            # development convenience. Everyone else ships an image.
            raise Forbidden(
                "loading code from a host path (launch kind 'module') needs an admin key; "
                "load an image instead",
                field="launch",
            )
        limits = None
        if body.get("scaling") is not None:
            limits = core.Limits.parse(body["scaling"])  # checked before anything is written
        version, created = await self.gateway.registry.register(
            f"{ns}/{name}", body["spec"], launch, if_changed=bool(body.get("if_changed"))
        )
        if limits is not None:
            # keep_limits: a manifest's limits, which never undo an operator's `brass scale`
            write = (
                self.gateway.redis.hsetnx if body.get("keep_limits") else self.gateway.redis.hset
            )
            await write(p.SCALING_KEY, f"{ns}/{name}", json.dumps(limits.to_dict()))
        self.send(
            {"name": f"{ns}/{name}", "version": version, "created": created},
            201 if created else 200,
        )

    async def delete(self, ns: str, name: str) -> None:
        """Remove one version (``{name}@{v}``) or the whole service; its workers stop."""
        service_name, version = _service_ref(ns, name)
        removed = await self.gateway.registry.remove(service_name, version)
        self.send({"name": service_name, "removed_versions": removed})


def seconds_argument(
    handler: Any, name: str, default: float, most: float, zero_ok: bool = False
) -> float:
    """The query argument ``name``: seconds in (0, ``most``] (``[0, most]`` with
    ``zero_ok``), else a 400 naming it; ``default`` when absent."""
    text = handler.get_query_argument(name, None)
    if text is None:
        return default
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (0 <= value <= most and (zero_ok or value > 0)):  # NaN fails this too
        low = "[0" if zero_ok else "(0"
        raise InputError(name, f"must be a number of seconds in {low}, {most:g}], not {text!r}")
    return value


def ros_answer(method: MethodSpec) -> tuple[str, str]:
    """The output a call answered as a ROS message sends, and its message type; else 406."""
    if len(method.outputs) == 1:
        output = method.outputs[0]
        kind = getattr(output.type, "kind", "")
        type_name = ros.output_type(kind, getattr(output.type, "shape", None))
        if type_name is not None:
            return output.name, type_name
    raise NotAcceptable(
        f"{method.name} cannot answer as a ROS message: that needs one output that is a Pose, "
        "a PointCloud or a 1-D or 2-D array",
        supported=list(codecs.FORMATS),
    )


class CallLogic(StreamedBody, Formats):
    """What ``POST /services/{ns}/{name}[@{version}]/{method}`` does: one call. Shared by
    ``CallHandler`` and the call lane (``lane.py``), which give it the same few attributes
    and methods of a Tornado handler."""

    gateway: Gateway
    principal: Principal
    get_query_argument: Any
    request: Any
    #: The called method's spec, once known.
    method_spec: MethodSpec

    async def post(self, ns: str, name: str, method: str) -> None:
        began = time.perf_counter()
        try:
            result = await self._call(ns, name, method)
        except BrassError as exc:
            self._observe(ns, name, method, began, type(exc).__name__)
            raise
        if result is not None:
            error = None if result.ok else str((result.error or {}).get("type", "BrassError"))
            self._observe(ns, name, method, began, error)

    def _observe(self, ns: str, name: str, method: str, began: float, error: str | None) -> None:
        if getattr(self, "method_spec", None) is None:  # refused before the method was known
            service = method = UNKNOWN
        else:
            service = f"{ns}/{name}".partition("@")[0]
        self.gateway.metrics.observe(service, method, time.perf_counter() - began, error)

    async def _call(self, ns: str, name: str, method: str) -> p.CallResult | None:
        """Run one call; its result (None for an asynchronous call, answered 202)."""
        fmt_out = self.response_format()
        body = self.decode_body(self.body, parts=True)
        if not isinstance(body, dict | Parts | RosBody):
            raise MalformedBody("the body must be an object of inputs by name")
        service_name, version = _service_ref(ns, name)
        found = await self.gateway.registry.get(service_name, version)
        spec = found.spec
        method_spec = self.method_spec = spec.method(method)
        if isinstance(body, Parts | RosBody):
            body = body.inputs(method_spec)
        if fmt_out == codecs.ROS_CDR:
            ros_answer(method_spec)  # a 406 now, before the call runs
        bindings = await self._bindings(spec, body.pop("_datasets", None))
        inputs = method_spec.validate_inputs(body)
        is_async = self.get_query_argument("async", "0") not in ("0", "false", "")
        envelope = core.new_envelope(
            service=service_name,
            version=found.version,
            method=method,
            inputs=inputs,
            bindings=bindings,
            reply="" if is_async else self.gateway.broker.reply_stream,
            timeout_s=self._timeout_s(),
            # From when the request arrived, so time it spent waiting in this gateway counts.
            now_s=time.time() - self.request.request_time(),
            is_async=is_async,
            meta={"principal": self.principal.key_id} if self.principal.key_id else None,
        )
        if self.gateway.unavailable:
            described = self.gateway.unavailable.get(envelope.queue)
            if described is not None:  # its service cannot start: say so now, not in 30 s
                raise ServiceUnavailable.of(described)
        idempotency = self.request.headers.get("Idempotency-Key")
        if idempotency is not None:
            earlier = await self._first_with_key(idempotency, envelope, ns, name, method)
            if earlier is not None:
                return await self._answer_again(earlier, envelope, fmt_out)
        self.set_header("X-Brass-Call-Id", envelope.id)
        if is_async:
            await self.gateway.broker.submit(envelope)
            self.set_header("Location", f"/calls/{envelope.id}")
            self.send({"call_id": envelope.id, "status": p.QUEUED}, 202, fmt_out)
            return None
        result = await self.gateway.broker.call(envelope)
        self.send_result(result, fmt_out)
        return result

    async def _first_with_key(
        self, key: str, envelope: p.CallEnvelope, ns: str, name: str, method: str
    ) -> str | None:
        """Claim ``Idempotency-Key: key`` for this call; the id of the call that claimed it
        first, if one did (the same request again: not run again)."""
        if not 0 < len(key) <= 255 or not key.isascii() or not key.isprintable():
            raise InputError("Idempotency-Key", "must be 1-255 printable ASCII characters")
        owner = self.principal.key_id or f"ip-{self.request.remote_ip}"
        digest = hashlib.sha256(
            f"{ns}/{name}/{method}?{self.request.query}".encode() + envelope.inputs
        ).hexdigest()[:32]
        s = self.gateway.settings
        ttl = core.result_ttl_s(envelope.is_async, s.result_ttl_s, s.sync_result_ttl_s)
        stored_key = p.idempotency_key(owner, key)
        claimed = await self.gateway.redis.set(
            stored_key, f"{envelope.id} {digest}", nx=True, ex=ttl
        )
        if claimed:
            return None
        stored: Any = await self.gateway.redis.get(stored_key)
        if stored is None:  # expired this instant: this call is the first now
            await self.gateway.redis.set(stored_key, f"{envelope.id} {digest}", ex=ttl)
            return None
        earlier, _, earlier_digest = stored.decode().partition(" ")
        if earlier_digest != digest:
            raise Conflict(
                f"Idempotency-Key {key!r} was used for another request (call {earlier})",
                field="Idempotency-Key",
                call=earlier,
            )
        return earlier

    async def _answer_again(
        self, call_id: str, envelope: p.CallEnvelope, fmt: str
    ) -> p.CallResult | None:
        """Answer a repeated request as the first: its call's status, or its result (waited
        for, up to the deadline, if it is still running)."""
        self.set_header("X-Brass-Call-Id", call_id)
        self.set_header("Idempotent-Replayed", "true")
        deadline = envelope.deadline_ms / 1000 + core.DEADLINE_GRACE_S
        while True:
            try:
                record, result = await self.gateway.broker.status(call_id)
            except CallNotFound:
                record, result = {"status": p.QUEUED}, None  # its record is being written
            if envelope.is_async:
                self.set_header("Location", f"/calls/{call_id}")
                self.send({"call_id": call_id, "status": record.get("status")}, 202, fmt)
                return None
            if result is not None:
                self.send_result(result, fmt)
                return result
            if time.time() > deadline:
                raise DeadlineExceeded(f"call {call_id} did not finish before its deadline")
            await asyncio.sleep(_REPLAY_POLL_S)

    def send_result(self, result: p.CallResult, fmt: str) -> None:
        versions = result.meta.get("versions")
        if versions:  # what its writes became: resource=name@version, ...
            self.set_header(
                VERSIONS_HEADER, ", ".join(f"{r}={ref}" for r, ref in sorted(versions.items()))
            )
        if not result.ok:
            self.send({"error": result.error}, result.status, fmt)
        elif fmt == codecs.ROS_CDR:
            name, type_name = ros_answer(self.method_spec)
            body = ros.encode(core.decode_outputs(result)[name], type_name)
            self.send_encoded(body, f"{codecs.ROS_CDR}; type={type_name}")
        elif fmt == codecs.MSGPACK:
            self.send_encoded(result.outputs or codecs.encode({}, fmt), fmt)
        else:
            self.send(core.decode_outputs(result), 200, fmt)

    def _timeout_s(self) -> float:
        return seconds_argument(
            self, "timeout_s", self.gateway.settings.call_timeout_s, p.MAX_CALL_TIMEOUT_S
        )

    async def _bindings(self, spec: ServiceSpec, in_body: Any) -> dict[str, str]:
        """The call's bindings (query and ``_datasets``), each resource's default where it
        has one and the call binds none, resolved to dataset versions."""
        if (
            not spec.data_resources
            and in_body is None
            and all(key in CALL_OPTIONS for key in self.request.query_arguments)
        ):
            return {}  # most calls: nothing to bind
        resources = spec.resource_names
        given: dict[str, str] = {}
        for key in self.request.query_arguments:
            if key not in CALL_OPTIONS:
                given[key] = self.get_query_argument(key)
        if in_body is not None:
            if not isinstance(in_body, dict) or not all(
                isinstance(v, str) for v in in_body.values()
            ):
                raise InputError("_datasets", "must be an object of data resource -> dataset name")
            given.update(in_body)
        for key in given:
            if key not in resources:
                known = ", ".join(resources) or "no data resources"
                raise InputError(key, f"unknown data resource or option; the service has {known}")
        given = {**spec.binding_defaults, **given}
        missing = [r for r in resources if r not in given]
        if missing:
            raise InputError(
                missing[0],
                f"data resource not bound: add ?{missing[0]}=namespace/dataset to the URL "
                "or a '_datasets' object to the body",
            )
        return await self.gateway.datasets.resolve_bindings(spec, given, self.principal)


class CallHandler(CallLogic, BaseHandler):
    """``POST /services/{ns}/{name}[@{version}]/{method}`` through Tornado's handlers: the
    requests the call lane leaves to them (see ``lane.py``)."""

    post = CallLogic.post  # here, so the refusal check wraps it


#: The longest ``GET /calls/{id}?wait_s=`` waits for a call to finish, and how often it looks.
MAX_STATUS_WAIT_S = 60.0
_STATUS_POLL_FIRST_S = 0.005
_STATUS_POLL_LAST_S = 0.1


class CallStatusHandler(BaseHandler):
    """``GET /calls/{id}``: status, progress and, when finished, the result; with
    ``?wait_s=N``, once the call is final or after N seconds, whichever is first (a long
    poll: the client's call handles wait on it)."""

    async def get(self, call_id: str) -> None:
        wait_s = self._wait_s()
        record, result = await self.gateway.broker.status(call_id)
        self._check_owner(call_id, record)
        until = time.monotonic() + wait_s
        pause = _STATUS_POLL_FIRST_S
        while record.get("status") not in p.FINAL_STATUSES and not self.gateway.stopping:
            left = until - time.monotonic()
            if left <= 0 or self.request.connection is None:
                break
            await asyncio.sleep(min(pause, left))
            pause = min(pause * 2, _STATUS_POLL_LAST_S)
            record, result = await self.gateway.broker.status(call_id)
        self.send(core.describe_call(call_id, record, result))

    def _wait_s(self) -> float:
        return seconds_argument(self, "wait_s", 0.0, MAX_STATUS_WAIT_S, zero_ok=True)

    async def delete(self, call_id: str) -> None:
        record, _ = await self.gateway.broker.status(call_id)
        self._check_owner(call_id, record)
        status = await self.gateway.broker.cancel(call_id, record)
        if status in (p.RUNNING, p.QUEUED):  # a worker holds it: it stops the call
            self.send({"call_id": call_id, "status": "cancelling"}, 202)
        else:
            self.send({"call_id": call_id, "status": status})

    def _check_owner(self, call_id: str, record: dict[str, str]) -> None:
        """A call made with a key is the key's: others may not read or cancel it. An
        anonymous call belongs to whoever holds its (unguessable) id."""
        owner = record.get("principal", "")
        if owner and owner != self.principal.key_id and not self.principal.admin:
            raise Forbidden(f"the call {call_id} was made with another key", call=call_id)


class OpenAPIHandler(BaseHandler):
    negotiated = False

    async def get(self) -> None:
        services = []
        for name in await self.gateway.registry.names():
            services.append(await self.gateway.registry.get(name))
        self.send(openapi_document(services), fmt=codecs.JSON)


class ScalingHandler(BaseHandler):
    """``/services/{ns}/{name}[@{version}]/_scaling``: the queue limits the orchestrator keeps
    (``_`` never starts a method name). ``GET`` shows them and where they come from; ``PUT``
    ``{"min": .., "max": .., "target": ..}`` (any of them) sets them for the service, or for
    one version when the name carries it; ``DELETE`` goes back to the defaults."""

    async def get(self, ns: str, name: str) -> None:
        service_name, version = _service_ref(ns, name)
        found = await self.gateway.registry.get(service_name, version)
        raw: Any = await self.gateway.redis.hgetall(p.SCALING_KEY)
        default = core.Limits(
            self.gateway.settings.min_workers,
            self.gateway.settings.max_workers,
            self.gateway.settings.target_per_worker,
        )
        limits, source = core.limits_for(raw, service_name, found.version, default)
        self.send(
            {"name": service_name, "version": found.version, "source": source,
             **limits.to_dict()}
        )  # fmt: skip

    async def put(self, ns: str, name: str) -> None:
        service_name, version = _service_ref(ns, name)
        found = await self.gateway.registry.get(service_name, version)
        field = service_name if version is None else f"{service_name}@{found.version}"
        stored = await self.gateway.redis.hget(p.SCALING_KEY, field)
        base = core.Limits.parse(json.loads(stored)) if stored else None
        limits = core.Limits.parse(self.decode_body(self.body), base)
        await self.gateway.redis.hset(p.SCALING_KEY, field, json.dumps(limits.to_dict()))
        log.info("scaling of %s set to %s", field, limits.to_dict())
        self.send({"name": field, **limits.to_dict()})

    async def delete(self, ns: str, name: str) -> None:
        service_name, version = _service_ref(ns, name)
        found = await self.gateway.registry.get(service_name, version)
        field = service_name if version is None else f"{service_name}@{found.version}"
        await self.gateway.redis.hdel(p.SCALING_KEY, field)
        self.send({"name": field, "source": "default"})


async def _orchestrator_status(gateway: Gateway) -> dict[str, Any] | None:
    raw = await gateway.redis.get(p.STATUS_KEY)
    try:
        status = json.loads(raw) if raw else None
    except ValueError:
        return None
    return status if isinstance(status, dict) else None


class StatusHandler(BaseHandler):
    """``GET /status``: the orchestrator's latest view of every queue and worker (what
    ``brass status`` shows); ``orchestrator: false`` when it has not reported lately."""

    async def get(self) -> None:
        status = await _orchestrator_status(self.gateway)
        self.send(
            {
                "orchestrator": status is not None,
                "gateway": {"in_flight": self.gateway.broker.in_flight},
                **(status or {"queues": {}, "workers": []}),
            }
        )


class MetricsHandler(BaseHandler):
    """``GET /metrics``: Prometheus text (``brass_server.metrics``)."""

    negotiated = False

    async def get(self) -> None:
        status = await _orchestrator_status(self.gateway)
        broker = self.gateway.broker
        self.set_header("Content-Type", METRICS_TYPE)
        self.finish(
            self.gateway.metrics.render(
                status, broker.withdrawn, broker.in_flight, broker.replica_wait_short
            )
        )
