"""The HTTP edge: what a stranger controls is bounded here.

- ``HostCheck``: a request whose ``Host`` is not one of the gateway's names is refused (a page
  on another site cannot reach a local gateway through DNS rebinding);
- ``OriginCheck``: a non-GET request from a page of another origin is refused unless the origin
  is allowed (``cors_origins``), which then gets CORS headers: no cross-site request forgery;
- ``BoundedHTTPServer``: at most ``max_connections`` open connections. When full, a new
  connection evicts the connection that has been idle longest (waiting between requests); with
  none idle, the newcomer is answered 503 and closed, so the accept loop never spins on
  ``EMFILE``. Slow or idle clients are closed after ``idle_connection_timeout_s``.
"""

from __future__ import annotations

import logging
import resource
from collections import OrderedDict
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import tornado.httpserver
import tornado.httputil
import tornado.iostream

from brass.errors import Forbidden
from brass_server.middleware import Middleware

if TYPE_CHECKING:
    from brass_server.handlers import BaseHandler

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
    async def before_request(self, handler: BaseHandler) -> None:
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
    async def before_request(self, handler: BaseHandler) -> None:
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


def _same_origin(origin: str, handler: BaseHandler) -> bool:
    parts = urlsplit(origin)
    return bool(parts.netloc) and parts.netloc.lower() == (handler.request.host or "").lower()


class BoundedHTTPServer(tornado.httpserver.HTTPServer):
    """An ``HTTPServer`` with a cap on open connections (see the module docstring)."""

    max_connections: int = 10_000
    evicted: int = 0
    refused: int = 0

    def handle_stream(self, stream: tornado.iostream.IOStream, address: tuple[Any, ...]) -> None:
        if not hasattr(self, "_idle"):
            self._idle: OrderedDict[Any, None] = OrderedDict()
        if len(self._connections) >= self.max_connections:
            if self._idle:
                oldest, _ = self._idle.popitem(last=False)
                oldest.stream.close()
                self.evicted += 1
            else:
                self.refused += 1
                stream.write(_BUSY).add_done_callback(lambda _: stream.close())
                return
        super().handle_stream(stream, address)

    def start_request(
        self, server_conn: object, request_conn: tornado.httputil.HTTPConnection
    ) -> tornado.httputil.HTTPMessageDelegate:
        # Called when a connection begins to wait for its next request: idle until headers.
        self._idle[server_conn] = None
        return _Busy(super().start_request(server_conn, request_conn), self._idle, server_conn)

    def on_close(self, server_conn: object) -> None:
        self._idle.pop(server_conn, None)
        super().on_close(server_conn)


class _Busy(tornado.httputil.HTTPMessageDelegate):
    """Marks its connection busy once request headers arrive."""

    def __init__(
        self, inner: tornado.httputil.HTTPMessageDelegate, idle: OrderedDict[Any, None], conn: Any
    ) -> None:
        self.inner, self.idle, self.conn = inner, idle, conn

    def headers_received(self, start_line: Any, headers: Any) -> Any:
        self.idle.pop(self.conn, None)
        return self.inner.headers_received(start_line, headers)

    def data_received(self, chunk: bytes) -> Any:
        return self.inner.data_received(chunk)

    def finish(self) -> None:
        self.inner.finish()

    def on_connection_close(self) -> None:
        self.inner.on_connection_close()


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
