"""The HTTP edge: what a stranger controls is bounded here.

- ``HostCheck``: a request whose ``Host`` is not one of the gateway's names is refused (a page
  on another site cannot reach a local gateway through DNS rebinding);
- ``OriginCheck``: a non-GET request from a page of another origin is refused unless the origin
  is allowed (``cors_origins``), which then gets CORS headers: no cross-site request forgery;
- ``BoundedHTTPServer``: at most ``max_connections`` open connections. When full, a new
  connection evicts the connection that has been idle longest (waiting between requests); with
  none idle, the newcomer is answered 503 and closed, so the accept loop never spins on
  ``EMFILE``. Idle clients, and those slow to send their headers, are closed after
  ``idle_connection_timeout_s``; a body still coming after ``body_timeout_s`` is cut off.
"""

from __future__ import annotations

import logging
import resource
import socket
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import tornado.httpserver
import tornado.httputil
import tornado.ioloop
import tornado.iostream

from brass.errors import Forbidden
from brass_server.middleware import Middleware

if TYPE_CHECKING:
    from brass_server.middleware import Exchange

__all__ = ["BoundedHTTPServer", "HostCheck", "OriginCheck", "raise_open_file_limit"]

log = logging.getLogger("brass.gateway")

#: File descriptors kept for everything that is not a client connection (Redis, files, logs).
FD_RESERVE = 256
_SAFE_METHODS = ("GET", "HEAD", "OPTIONS")
_BUSY_BODY = (
    b'{"error": {"type": "BrassError", "message": "the gateway has too many open connections"}}'
)
_BUSY = (
    b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
    b"Connection: close\r\nRetry-After: 1\r\nContent-Length: %d\r\n\r\n%s"
    % (len(_BUSY_BODY), _BUSY_BODY)
)


def _host_name(host: str) -> str:
    if host.startswith("["):  # [::1]:8888
        return host[1 : host.find("]")].lower()
    return host.rsplit(":", 1)[0].lower() if host.count(":") == 1 else host.lower()


class HostCheck(Middleware):
    def before_request(self, handler: Exchange) -> None:
        names = handler.gateway.host_names
        if names is None:
            return
        name = _host_name(handler.request.host or "")
        if name not in names:
            raise Forbidden(
                f"this gateway does not answer to the host {name!r}; allowed: "
                f"{', '.join(sorted(names))} (set BRASS_ALLOWED_HOSTS)",
                host=name,
            )


class OriginCheck(Middleware):
    def before_request(self, handler: Exchange) -> None:
        origin = handler.request.headers.get("Origin")
        if origin is None:
            return  # not sent by a browser page: nothing to forge with
        allowed = origin.rstrip("/") in handler.gateway.origins
        if allowed:
            handler.set_header("Access-Control-Allow-Origin", origin)
            handler.set_header("Vary", "Origin")
            if handler.request.method == "OPTIONS":
                handler.set_header(
                    "Access-Control-Allow-Methods", "GET, POST, PUT, DELETE, OPTIONS"
                )
                handler.set_header(
                    "Access-Control-Allow-Headers", "Authorization, Content-Type, Accept"
                )
        if handler.request.method in _SAFE_METHODS or allowed or _same_origin(origin, handler):
            return
        raise Forbidden(
            f"a page of {origin} may not send {handler.request.method} requests here "
            "(allow it in BRASS_CORS_ORIGINS)",
            origin=origin,
        )


def _same_origin(origin: str, handler: Exchange) -> bool:
    parts = urlsplit(origin)
    return bool(parts.netloc) and parts.netloc.lower() == (handler.request.host or "").lower()


class BoundedHTTPServer(tornado.httpserver.HTTPServer):
    """An ``HTTPServer`` with a cap on open connections and its own timeouts (see the module
    docstring). ``idle_timeout_s``: a connection waiting for (the rest of) a request's headers;
    ``body_timeout_s``: from a request's headers to the end of its body. Tornado's own
    timeouts put two timers around every request; one sweep a moment does the same here."""

    max_connections: int = 10_000
    evicted: int = 0
    refused: int = 0

    def initialize(
        self,
        *args: Any,
        idle_timeout_s: float = 3600.0,
        body_timeout_s: float = 3600.0,
        **kw: Any,
    ) -> None:
        super().initialize(*args, **kw)
        self.conn_params.header_timeout = None  # the sweep below keeps it
        self.conn_params.body_timeout = None
        self.idle_timeout_s, self.body_timeout_s = idle_timeout_s, body_timeout_s
        #: Connections waiting for a request's headers, and those reading its body: since when.
        self._idle: OrderedDict[Any, float] = OrderedDict()
        self._reading: OrderedDict[Any, float] = OrderedDict()
        every_s = min(1.0, idle_timeout_s / 4, body_timeout_s / 4)
        self._sweeper = tornado.ioloop.PeriodicCallback(self._sweep, every_s * 1000)
        self._sweeper.start()

    def _sweep(self) -> None:
        now = time.monotonic()
        for waiting, limit in (
            (self._idle, self.idle_timeout_s),
            (self._reading, self.body_timeout_s),
        ):
            while waiting:
                conn, since = next(iter(waiting.items()))
                if now - since <= limit:
                    break  # in order of arrival: the rest came later
                del waiting[conn]
                conn.stream.close()

    def stop(self) -> None:
        self._sweeper.stop()
        super().stop()

    def handle_stream(self, stream: tornado.iostream.IOStream, address: tuple[Any, ...]) -> None:
        if len(self._connections) >= self.max_connections:
            if self._idle:
                oldest, _ = self._idle.popitem(last=False)
                oldest.stream.close()
                self.evicted += 1
            else:
                self.refused += 1
                stream.write(_BUSY).add_done_callback(lambda _: stream.close())
                return
        _nodelay_always(stream)
        super().handle_stream(stream, address)

    #: Set by ``serve``: given a request's connection, start line and headers, the delegate
    #: that answers it without Tornado's application (``lane.CallLane``), or None.
    lane: Callable[[Any, Any, Any], tornado.httputil.HTTPMessageDelegate | None] | None = None

    def start_request(
        self, server_conn: object, request_conn: tornado.httputil.HTTPConnection
    ) -> tornado.httputil.HTTPMessageDelegate:
        # Called when a connection begins to wait for its next request: idle until headers.
        self._idle[server_conn] = time.monotonic()
        return _Busy(self, server_conn, request_conn)

    def on_close(self, server_conn: object) -> None:
        self._idle.pop(server_conn, None)
        self._reading.pop(server_conn, None)
        super().on_close(server_conn)


class _Busy(tornado.httputil.HTTPMessageDelegate):
    """Moves its connection from idle to reading its body, and out once the body is in; hands
    the request to the server's lane if that takes it, else to Tornado's application."""

    inner: tornado.httputil.HTTPMessageDelegate | None = None

    def __init__(self, server: BoundedHTTPServer, conn: Any, request_conn: Any) -> None:
        self.server, self.conn, self.request_conn = server, conn, request_conn

    def headers_received(self, start_line: Any, headers: Any) -> Any:
        server = self.server
        server._idle.pop(self.conn, None)
        server._reading[self.conn] = time.monotonic()
        if server.lane is not None:
            self.inner = server.lane(self.request_conn, start_line, headers)
        if self.inner is None:
            self.inner = tornado.httpserver.HTTPServer.start_request(
                server, self.conn, self.request_conn
            )
        return self.inner.headers_received(start_line, headers)

    def data_received(self, chunk: bytes) -> Any:
        assert self.inner is not None  # Tornado sends a body only after its headers
        work = self.inner.data_received(chunk)
        if work is not None:  # the body is in, and the request's work runs (the call lane)
            self.server._reading.pop(self.conn, None)
        return work

    def finish(self) -> None:
        self.server._reading.pop(self.conn, None)
        assert self.inner is not None
        self.inner.finish()

    def on_connection_close(self) -> None:
        self.server._reading.pop(self.conn, None)
        if self.inner is not None:
            self.inner.on_connection_close()


def _nodelay_always(stream: tornado.iostream.IOStream) -> None:
    """Nagle's algorithm off for the connection's whole life. Tornado turns it off before the
    last write of each answer and on again after it: two ``setsockopt`` calls per request,
    each behind a Python enum conversion of the socket's family (~1% of a call's CPU). A plain
    answer goes out as before; a streamed answer's chunks go out as they are written instead
    of waiting to be coalesced (what a client reading them as they come wants)."""
    if stream.socket.family in (socket.AF_INET, socket.AF_INET6):
        stream.set_nodelay(True)
        stream.set_nodelay = _nodelay_kept  # type: ignore[method-assign]


def _nodelay_kept(value: bool) -> None:
    """A stream's ``set_nodelay`` once ``_nodelay_always`` has set it for good."""


def raise_open_file_limit(wanted_connections: int) -> int:
    """Raise the soft open-file limit as far as allowed; return the connections it permits."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = hard if hard != resource.RLIM_INFINITY else max(soft, wanted_connections + FD_RESERVE)
    if target > soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    allowed = max(soft - FD_RESERVE, 1)
    if allowed < wanted_connections:
        log.warning(
            "the open-file limit (%d) allows %d connections, not %d: raise `ulimit -n`",
            soft,
            allowed,
            wanted_connections,
        )
    return min(wanted_connections, allowed)
