"""The call lane: plain calls answered on Tornado's HTTP/1 connection, without
``RequestHandler``.

On our VM a bare Tornado ``RequestHandler`` costs 0.17-0.23 ms of CPU per request more than an
``HTTPMessageDelegate`` answering the same bytes, more than a call's own work in the gateway.
The lane takes the requests most calls are: ``POST /services/{ns}/{name}/{method}`` with a
``Content-Length`` within the call route's limit, a path without escapes, a method name not
starting with ``_``, and no ``Origin`` (browsers' CORS), ``Expect`` or ``Transfer-Encoding``.
Every other request goes through the handlers as before.

Nothing about a call differs between the two ways: ``CallExchange`` has what the middleware
chain and ``CallLogic`` (the call handler's own code) read of a handler: ``request``,
``route``, ``principal``, ``set_header``, ``get_query_argument``, ``finish`` and so on.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import time
from collections.abc import Awaitable
from email.utils import formatdate
from typing import Any

import tornado.httputil
import tornado.iostream
import tornado.web

from brass.errors import BrassError, InputError
from brass.keys import ANONYMOUS, Principal
from brass.link import VALKEY_AWAY
from brass.names import is_digits
from brass_server.gateway import Gateway
from brass_server.handlers import CallLogic, error_for, send_error
from brass_server.middleware import Route, access_log

__all__ = ["CallExchange", "CallLane"]

log = logging.getLogger("brass.gateway")

#: The call route's path; a method starting with "_" is another route's (``_scaling``).
CALL_PATH = re.compile(r"/services/([^/%]+)/([^/%]+)/([^/%_][^/%]*)")
_MISSING = object()
#: What Tornado's ``get_argument`` replaces with spaces (control characters but tab/newline).
_CONTROL = re.compile(r"[\x00-\x08\x0e-\x1f]")
#: What ``RequestHandler.set_header`` allows in a header value (RFC 9110's field values).
_HEADER_VALUE = re.compile(r"[\x09\x20-\x7e\x80-\xff]*")
_date: tuple[int, str] = (0, "")


def _http_date() -> str:
    global _date
    now = int(time.time())
    if _date[0] != now:
        _date = (now, formatdate(now, usegmt=True))
    return _date[1]


class CallLane:
    """Decides, from a request's start line and headers, whether the lane takes it; if so,
    the delegate that answers it (``BoundedHTTPServer.lane``)."""

    def __init__(self, gateway: Gateway, route: Route, application: tornado.web.Application):
        self.gateway, self.route, self.application = gateway, route, application
        self.limit = route.max_body_bytes or gateway.settings.max_request_bytes

    def __call__(
        self,
        request_conn: Any,
        start_line: tornado.httputil.RequestStartLine,
        headers: tornado.httputil.HTTPHeaders,
    ) -> tornado.httputil.HTTPMessageDelegate | None:
        if start_line.method != "POST" or self.gateway.stopping:
            return None
        match = CALL_PATH.fullmatch(start_line.path.partition("?")[0])
        length = headers.get("Content-Length", "")
        if match is None or not is_digits(length) or int(length) > self.limit:
            return None
        if "Origin" in headers or "Expect" in headers or "Transfer-Encoding" in headers:
            return None
        self.gateway.metrics.lane.inc()
        exchange = CallExchange(
            self, request_conn, start_line, headers, match.groups(), int(length)
        )
        return _Delegate(exchange)


class _Delegate(tornado.httputil.HTTPMessageDelegate):
    """Tornado's side of an exchange. The call runs inside the ``data_received`` of the
    body's last chunk, which Tornado awaits. Its answer is written at once, but the request
    is finished (``HTTP1Connection.finish``) only in ``finish``, when Tornado has marked the
    whole request read (finished before that, it would close the connection). So a call
    takes no task of its own, no turn of the event loop to start one, Tornado does not watch
    the connection for a close meanwhile (which costs it a fresh poll handle per request on
    uvloop), and the answer does not wait for Tornado's coroutines to unwind."""

    def __init__(self, exchange: CallExchange) -> None:
        self.exchange = exchange

    def headers_received(self, start_line: Any, headers: Any) -> Any:
        return self.exchange.begin()  # the body is read once the middleware has run

    def data_received(self, chunk: bytes) -> Any:
        return self.exchange.data_received(chunk)

    def finish(self) -> None:
        self.exchange.release()

    def on_connection_close(self) -> None:
        self.exchange.closed = True


class CallExchange(CallLogic):
    """One call through the lane: a request, its middleware, ``CallLogic``, the answer."""

    SUPPORTED_METHODS = ("POST",)
    path_kwargs: dict[str, str] = {}

    def __init__(
        self,
        lane: CallLane,
        request_conn: Any,
        start_line: tornado.httputil.RequestStartLine,
        headers: tornado.httputil.HTTPHeaders,
        path_args: tuple[str, ...],
        length: int,
    ) -> None:
        self.gateway, self.route, self.application = lane.gateway, lane.route, lane.application
        self.request = tornado.httputil.HTTPServerRequest(
            connection=request_conn, start_line=start_line, headers=headers
        )
        self.path_args = list(path_args)
        self.body_limit_bytes = lane.limit
        self._chunks: list[bytes] = []
        self.principal: Principal = ANONYMOUS
        self._status = 200
        self._headers: dict[str, str] = {"X-Content-Type-Options": "nosniff"}  # as BaseHandler
        self._finished = False
        self.closed = False
        #: The body's declared length, and how much of it has come.
        self._length, self._received = length, 0
        #: While Tornado is still reading the request, an answer's ``HTTP1Connection.finish``
        #: waits for ``release``.
        self._held = True
        self._finish_owed = False
        self._running: asyncio.Future[None] | None = None

    # --- what a handler offers ------------------------------------------------------------

    def set_status(self, status: int) -> None:
        self._status = status

    def get_status(self) -> int:
        return self._status

    def set_header(self, name: str, value: Any) -> None:
        text = str(value)
        if _HEADER_VALUE.fullmatch(text) is None:  # as ``RequestHandler``: no header injection
            raise ValueError(f"unsafe header value {text!r}")
        self._headers[name] = text

    def get_query_argument(self, name: str, default: Any = _MISSING) -> Any:
        values = self.request.query_arguments.get(name)
        if not values:
            if default is _MISSING:
                raise InputError(name, "missing")
            return default
        try:
            text = values[-1].decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(name, "must be UTF-8 text") from None
        return _CONTROL.sub(" ", text).strip()

    def finish(self, chunk: bytes = b"") -> None:
        if self._finished:
            raise RuntimeError("the call was answered already")
        self._finished = True
        self._write(chunk)

    def _write(self, chunk: bytes) -> None:
        if not self.closed:
            connection = self.request.connection
            try:
                # The header block encoded here, not by ``write_headers`` (Tornado allows a
                # pre-encoded block through ``write``): the same bytes, without building an
                # ``HTTPHeaders`` and checking it line by line (8% of the gateway's
                # instructions per echo call; values are checked in ``set_header``).
                written = connection.write(self._head(connection, len(chunk)) + chunk)
                written.add_done_callback(_quiet)
                if self._held:
                    self._finish_owed = True
                else:
                    connection.finish()
            except tornado.iostream.StreamClosedError:
                pass
        self.gateway.middleware.after(self)
        access_log(self)

    def _head(self, connection: Any, length: int) -> bytes:
        """The answer's status line and headers, as ``write_headers`` writes them: the
        headers set, then ``Content-Length`` and ``Date``, and ``Connection`` as the request
        asked (``close`` to an HTTP/1.1 client whose connection ends after this answer,
        ``Keep-Alive`` to an HTTP/1.0 client that asked to keep it)."""
        headers = self._headers
        asked = self.request.headers.get("Connection", "").lower()
        if self.request.version == "HTTP/1.1":
            # Tornado's own verdict where it has one (it closes after this answer then).
            if getattr(connection, "_disconnect_on_finish", asked == "close"):
                headers["Connection"] = "close"
        elif asked == "keep-alive":
            headers["Connection"] = "Keep-Alive"
        status = self._status
        lines = [f"HTTP/1.1 {status} {_reason(status)}"]
        lines += [f"{name}: {value}" for name, value in headers.items()]
        lines.append(f"Content-Length: {length}\r\nDate: {_http_date()}\r\n\r\n")
        return "\r\n".join(lines).encode("latin1")

    # --- its life -------------------------------------------------------------------------

    def begin(self) -> Awaitable[None] | None:
        """The middleware chain, before the body is read (a refusal is answered after): for
        Tornado to await if a hook has to wait, else done already."""
        try:
            self.answer_format()  # a 406 now, before any work
            pending = self.gateway.middleware.before(self)
        except Exception as exc:  # answered once the body is in, which is within the limit
            self._refuse(exc)
            return None
        return None if pending is None else self._begin_rest(pending)

    async def _begin_rest(self, pending: Awaitable[None]) -> None:
        try:
            await pending
        except Exception as exc:
            self._refuse(exc)

    def _refuse(self, exc: Exception) -> None:
        self.refused = exc if isinstance(exc, BrassError) else error_for(exc, False)

    def data_received(self, chunk: bytes) -> Any:
        """Keep a chunk of the body; with the last, the call (for Tornado to await)."""
        super().data_received(chunk)
        self._received += len(chunk)
        return self.run() if self._received >= self._length else None

    def release(self) -> None:
        """Tornado has read the whole request: an answer written already finishes it now. A
        request without a body had no last chunk to run its call in: it runs now, on its own."""
        self._held = False
        if self._finish_owed:
            with contextlib.suppress(tornado.iostream.StreamClosedError):
                self.request.connection.finish()
        elif not self._finished:
            self._running = asyncio.ensure_future(self.run())

    async def run(self) -> None:
        try:
            if self.refused is not None:
                raise self.refused
            await self.post(*self.path_args)
        except Exception as exc:
            _log_failure(self, exc)
            if not self._finished:
                send_error(self, error_for(exc, self.gateway.settings.debug))


def _reason(status: int) -> str:
    return tornado.httputil.responses.get(status, "Unknown")


def _quiet(future: Any) -> None:
    if not future.cancelled():
        future.exception()  # retrieved: a client gone before its answer is not an error


def _log_failure(exchange: CallExchange, exc: BaseException) -> None:
    """As ``BaseHandler.log_exception``: a client's mistake is not logged, Valkey away is a
    warning, anything else an error with its traceback."""
    if isinstance(exc, BrassError):
        return
    request = exchange.request
    if isinstance(exc, VALKEY_AWAY):
        log.warning("%s %s: Valkey is away: %s", request.method, request.path, exc)
        return
    log.error("uncaught exception %s %s", request.method, request.uri, exc_info=exc)
