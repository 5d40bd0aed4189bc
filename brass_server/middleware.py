"""The gateway's middleware chain and the routes' declared needs.

Every request passes the chain: ``before_request`` hooks run in order from
``BaseHandler.prepare`` (or the call lane's ``CallExchange.begin``), before the body is read:
every route streams its body; ``after_request`` hooks run in reverse once the answer is sent,
for errors as for successes. A hook that raises a ``BrassError`` answers the request with that
error. A hook sees an ``Exchange``: a handler, or a call in the lane. Cross-cutting features
(authentication, ``Host``/``Origin`` checks, rate limits, request metrics) are middleware, not
edits to the handlers; what a route needs of them (its scope per HTTP method, its body limit)
is declared once, on its ``Route``, in ``make_app``::

    request -> [BodyLimit] -> [RequestStats] -> ... -> handler
    response <- [RequestStats] <- [BodyLimit] <- ... <-

Only hooks a middleware overrides are called, so an empty hook costs nothing per request. A
``before_request`` that never waits is a plain function (it returns None); one that may wait
returns an awaitable (an ``async def``, or a plain function returning a coroutine only when it
has to wait, as ``Authenticate`` does for a key it has to look up). A request whose hooks all
return None passes the chain without a coroutine (``Chain.before`` returns None).
"""

from __future__ import annotations

import logging
from collections import Counter, defaultdict
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from brass.errors import PayloadTooLarge
from brass.keys import SCOPES
from brass.names import is_digits

if TYPE_CHECKING:  # the gateway imports this module
    from brass_server.gateway import Gateway

__all__ = [
    "BodyLimit",
    "Chain",
    "Exchange",
    "Middleware",
    "RequestStats",
    "Route",
    "access_log",
    "namespace_in_name",
    "namespace_is_first",
]

log = logging.getLogger("brass.gateway")

NamespaceOf = Callable[[Sequence[str], Mapping[str, str]], "str | None"]


def namespace_is_first(args: Sequence[str], kwargs: Mapping[str, str]) -> str | None:
    """Routes like ``/services/{ns}/{name}``: the namespace is the first path argument."""
    return args[0] if args else None


def namespace_in_name(args: Sequence[str], kwargs: Mapping[str, str]) -> str | None:
    """Routes like ``/datasets/{ns/name}``: the namespace heads the ``name`` argument."""
    name = kwargs.get("name")
    return name.split("/", 1)[0] if name else None


@dataclass(frozen=True)
class Route:
    """What one route is and needs.

    ``scopes`` maps an HTTP method to the key scope it requires (a method not listed needs
    none: anyone may read). ``namespace`` finds the namespace a request writes into, which
    its key must own. ``max_body_bytes`` bounds the body; ``None`` means the gateway's
    ``max_request_bytes`` setting. ``page``: an HTML page (errors are pages too).
    """

    name: str
    scopes: Mapping[str, str] = field(default_factory=dict)
    namespace: NamespaceOf | None = None
    max_body_bytes: int | None = None
    page: bool = False

    def __post_init__(self) -> None:
        unknown = set(self.scopes.values()) - set(SCOPES)
        if unknown:
            raise ValueError(f"route {self.name}: unknown scopes {sorted(unknown)}")

    def scope(self, method: str) -> str | None:
        return self.scopes.get(method.upper())

    def namespace_of(self, args: Sequence[str], kwargs: Mapping[str, str]) -> str | None:
        return None if self.namespace is None else self.namespace(args, kwargs)


class Exchange(Protocol):
    """What middleware reads and sets of a request being answered: a handler
    (``handlers.Exchange``), or a call in the call lane (``lane.CallExchange``)."""

    gateway: Gateway
    route: Route
    request: Any  # tornado.httputil.HTTPServerRequest
    principal: Any  # brass.keys.Principal
    body_limit_bytes: int
    body_too_large: bool
    path_args: Any
    path_kwargs: Any
    SUPPORTED_METHODS: Any

    def set_header(self, name: str, value: Any) -> None: ...

    def get_status(self) -> int: ...


class Middleware:
    """No-op hooks; a middleware overrides the ones its feature needs."""

    def before_request(self, handler: Exchange) -> Awaitable[None] | None:
        """Called before the body is read; raise a ``BrassError`` to answer with it. Returns
        None, or an awaitable that does the rest (see the module)."""
        return None

    def after_request(self, handler: Exchange) -> None:
        """Called once the response is finished (also after errors)."""


class Chain:
    """Runs ``before_request`` forward and ``after_request`` in reverse."""

    def __init__(self, middlewares: Iterable[Middleware]) -> None:
        self.middlewares = tuple(middlewares)
        self._before: tuple[Callable[[Exchange], Awaitable[None] | None], ...] = tuple(
            m.before_request for m in self.middlewares if _overrides(m, "before_request")
        )
        self._after: tuple[Callable[[Exchange], None], ...] = tuple(
            m.after_request for m in reversed(self.middlewares) if _overrides(m, "after_request")
        )

    def before(self, handler: Exchange) -> Awaitable[None] | None:
        """Run the ``before_request`` hooks in order: None if none had to wait, else an
        awaitable that waits for the one that does and runs those after it."""
        hooks = self._before
        for i, hook in enumerate(hooks):
            pending = hook(handler)
            if pending is not None:
                return self._rest(handler, pending, i + 1)
        return None

    async def _rest(self, handler: Exchange, pending: Awaitable[None], start: int) -> None:
        await pending
        for hook in self._before[start:]:
            pending_next = hook(handler)
            if pending_next is not None:
                await pending_next

    def after(self, handler: Exchange) -> None:
        for hook in self._after:
            try:
                hook(handler)
            except Exception:  # the response is gone: a broken hook must not hide others
                log.exception("middleware %s failed after a request", hook)


def _overrides(middleware: Middleware, hook: str) -> bool:
    return getattr(type(middleware), hook) is not getattr(Middleware, hook)


class BodyLimit(Middleware):
    """Refuses a body over its route's limit (``handler.body_limit_bytes``) before reading it.

    A declared ``Content-Length`` over the limit is answered 413 at once when the client waits
    for ``100-continue`` or the length is past any route's limit; otherwise the body is read
    and dropped first (closing on a client that is still sending resets the connection, and it
    would never see the answer). Bodies without a length are counted as they stream in."""

    def before_request(self, handler: Exchange) -> None:
        limit = handler.body_limit_bytes
        length = handler.request.headers.get("Content-Length", "")
        declared = int(length) if is_digits(length) else 0
        if declared > limit:
            waiting = handler.request.headers.get("Expect", "").lower() == "100-continue"
            absurd = max(handler.gateway.settings.max_upload_bytes, limit)
            if waiting or declared > absurd:
                raise PayloadTooLarge(
                    f"the body is {declared} bytes; the limit is {limit}", limit_bytes=limit
                )
            handler.body_too_large = True
        connection: Any = handler.request.connection
        if connection is not None and hasattr(connection, "set_max_body_size"):
            connection.set_max_body_size(max(declared, limit + 1))


class RequestStats(Middleware):
    """Counts requests and their time by route, method and status (for ``/metrics``)."""

    def __init__(self) -> None:
        self.count: Counter[tuple[str, str, int]] = Counter()
        self.seconds: defaultdict[tuple[str, str, int], float] = defaultdict(float)

    def after_request(self, handler: Exchange) -> None:
        method = handler.request.method or ""
        if method not in handler.SUPPORTED_METHODS:
            method = "OTHER"  # a client chooses the method: keep the key space bounded
        key = (handler.route.name, method, handler.get_status())
        self.count[key] += 1
        self.seconds[key] += handler.request.request_time()


#: A request other than a call (whose time is the service's) slower than this is logged.
_SLOW_REQUEST_S = 1.0


def access_log(handler: Any) -> None:
    """Tornado's ``log_function``: server errors always, slow requests as warnings, and
    every request in debug mode. One line per request at thousands a second is too much."""
    status = handler.get_status()
    seconds = handler.request.request_time()
    route = getattr(getattr(handler, "route", None), "name", "-")
    line = "%d %s %s (%s) %.1f ms"
    args = (status, handler.request.method, handler.request.uri, route, seconds * 1000)
    if status >= 500:
        log.error(line, *args)
    elif seconds > _SLOW_REQUEST_S and route != "call":
        log.warning("slow: " + line, *args)
    elif handler.application.settings.get("brass_debug"):
        log.info(line, *args)
