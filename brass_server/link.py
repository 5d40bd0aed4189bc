"""A lean Valkey connection for the gateway's call path.

Profiled under load, redis-py's asyncio client was half of the gateway's CPU per call (its
connection pool, retry wrapper and per-command parsing around each pipeline), more than
Tornado. The call path needs little of it: a few commands per call, in order, on one
connection. ``Link`` is that: one connection that every coroutine of the process shares.
Commands are packed by hiredis and written at once; many calls in one event-loop tick share
one ``write``; replies (RESP replies come back in the order sent) are parsed by hiredis and
resolve each batch's future in turn. A blocking command (the reply reader's ``XREAD``) gets a
``Link`` of its own.

What it does not do is on purpose: no retries (a lost connection fails the commands in flight
with redis-py's ``ConnectionError``, which callers already answer as 503, and the next batch
connects again), no TLS, Sentinel or Cluster (``Link.supports`` says which URLs it serves; the
gateway keeps redis-py for the others), no RESP3.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Sequence
from typing import Any

import hiredis
import redis.asyncio as aioredis
import redis.exceptions
from redis.connection import UnixDomainSocketConnection, parse_url

__all__ = ["Batch", "Link", "PooledLink", "open_link"]

Command = Sequence[Any]


class Batch:
    """Commands collected for one round trip; the few pipeline methods ``protocol.stage_*``
    helpers call, with redis-py's signatures."""

    def __init__(self) -> None:
        self.commands: list[tuple[Any, ...]] = []

    def __len__(self) -> int:
        return len(self.commands)

    def hset(
        self,
        name: Any,
        key: Any = None,
        value: Any = None,
        mapping: dict[Any, Any] | None = None,
    ) -> None:
        pairs: list[Any] = [] if key is None else [key, value]
        for field, item in (mapping or {}).items():
            pairs += (field, item)
        self.commands.append(("HSET", name, *pairs))

    def expire(self, name: Any, seconds: int) -> None:
        self.commands.append(("EXPIRE", name, seconds))

    def xadd(self, name: Any, fields: dict[Any, Any]) -> None:
        pairs: list[Any] = []
        for field, item in fields.items():
            pairs += (field, item)
        self.commands.append(("XADD", name, "*", *pairs))


class _Waiting:
    __slots__ = ("count", "future", "replies")

    def __init__(self, future: asyncio.Future[list[Any]], count: int) -> None:
        self.future, self.count = future, count
        self.replies: list[Any] = []


class Link(asyncio.Protocol):
    """One shared connection to Valkey (see the module docstring)."""

    @staticmethod
    def supports(url: str) -> bool:
        return url.startswith(("redis://", "unix://"))

    def __init__(self, url: str) -> None:
        self.options: dict[str, Any] = parse_url(url)
        self._transport: asyncio.Transport | None = None
        #: Whether the handshake (AUTH, SELECT) is done: until then only it is sent.
        self._ready = False
        self._connecting: asyncio.Future[None] | None = None
        self._reader = hiredis.Reader(replyError=redis.exceptions.ResponseError)
        self._waiting: collections.deque[_Waiting] = collections.deque()
        self._out: list[bytes] = []
        self._flush_soon = False
        self._closed = False

    # --- asyncio.Protocol -------------------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:
        reader = self._reader
        reader.feed(data)
        waiting = self._waiting
        try:
            while (reply := reader.gets()) is not False:
                head = waiting[0]
                head.replies.append(reply)
                if len(head.replies) == head.count:
                    waiting.popleft()
                    if not head.future.done():  # its caller may have given up
                        head.future.set_result(head.replies)
        except (hiredis.ProtocolError, IndexError) as exc:  # garbage, or a reply nobody sent for
            self._fail(redis.exceptions.ConnectionError(f"Valkey sent a reply out of turn: {exc}"))
            if self._transport is not None:
                self._transport.abort()

    def connection_lost(self, exc: Exception | None) -> None:
        self._transport = None
        self._ready = False
        self._fail(redis.exceptions.ConnectionError(f"the connection to Valkey was lost: {exc}"))

    def _fail(self, error: Exception) -> None:
        self._reader = hiredis.Reader(replyError=redis.exceptions.ResponseError)
        self._out.clear()
        while self._waiting:
            head = self._waiting.popleft()
            if not head.future.done():
                head.future.set_exception(error)

    # --- commands ---------------------------------------------------------------------------

    async def execute(self, commands: Sequence[Command], raise_on_error: bool = True) -> list[Any]:
        """Send ``commands`` in one round trip; their replies, in order. An error reply is
        raised (the first) with ``raise_on_error``, else returned in its place."""
        if not self._ready:
            await self._connect()
        replies = await self._send(commands)
        if raise_on_error:
            for reply in replies:
                if isinstance(reply, Exception):
                    raise reply
        return replies

    def _send(self, commands: Sequence[Command]) -> asyncio.Future[list[Any]]:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[list[Any]] = loop.create_future()
        if not commands:
            future.set_result([])
            return future
        self._out.extend(hiredis.pack_command(tuple(command)) for command in commands)
        self._waiting.append(_Waiting(future, len(commands)))
        if not self._flush_soon:
            # Everything sent in this tick of the event loop goes out in one write.
            self._flush_soon = True
            loop.call_soon(self._flush)
        return future

    def _flush(self) -> None:
        self._flush_soon = False
        if self._out and self._transport is not None:
            self._transport.write(b"".join(self._out))
        self._out.clear()

    async def _connect(self) -> None:
        if self._closed:
            raise redis.exceptions.ConnectionError("the gateway's Valkey link is closed")
        if self._connecting is None:
            self._connecting = asyncio.ensure_future(self._open())
        connecting = self._connecting
        try:
            await asyncio.shield(connecting)
        finally:
            if connecting.done() and self._connecting is connecting:
                self._connecting = None

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        o = self.options
        try:
            if o.get("connection_class") is UnixDomainSocketConnection:
                await loop.create_unix_connection(lambda: self, o["path"])
            else:
                await loop.create_connection(
                    lambda: self, o.get("host", "localhost"), o.get("port", 6379)
                )
        except OSError as exc:
            raise redis.exceptions.ConnectionError(
                f"cannot connect to Valkey at {o.get('path') or o.get('host')}: {exc}"
            ) from exc
        hello: list[tuple[Any, ...]] = []
        if o.get("password") is not None:
            user = o.get("username")
            hello.append(("AUTH", user, o["password"]) if user else ("AUTH", o["password"]))
        if o.get("db"):
            hello.append(("SELECT", o["db"]))
        refused = [reply for reply in await self._send(hello) if isinstance(reply, Exception)]
        if refused:
            self.close_transport()
            raise redis.exceptions.AuthenticationError(f"Valkey refused the gateway: {refused[0]}")
        self._ready = True

    def close_transport(self) -> None:
        self._ready = False
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def aclose(self) -> None:
        """Close for good: commands in flight fail with ``ConnectionError``."""
        self._closed = True
        self.close_transport()
        self._fail(redis.exceptions.ConnectionError("the gateway's Valkey link is closed"))


class PooledLink:
    """``Link``'s interface over redis-py, for the URLs ``Link`` does not serve (TLS): raw
    RESP2 replies, as ``Link`` gives (no response callbacks)."""

    def __init__(self, url: str, max_connections: int) -> None:
        self.redis: Any = aioredis.Redis.from_url(url, max_connections=max_connections, protocol=2)
        self.redis.response_callbacks = {}

    async def execute(self, commands: Sequence[Command], raise_on_error: bool = True) -> list[Any]:
        pipe = self.redis.pipeline(transaction=False)
        for command in commands:
            pipe.execute_command(*command)
        replies: list[Any] = await pipe.execute(raise_on_error=raise_on_error)
        return replies

    async def aclose(self) -> None:
        await self.redis.aclose()


def open_link(url: str, max_connections: int = 64) -> Link | PooledLink:
    """A ``Link`` where it serves ``url``, else the pooled redis-py twin."""
    return Link(url) if Link.supports(url) else PooledLink(url, max_connections)
