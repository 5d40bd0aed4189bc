"""Lean Valkey connections for the call path: ``Link`` (asyncio, the gateway) and
``SyncLink`` (blocking, the worker's service process).

Profiled under load, redis-py's asyncio client was half of the gateway's CPU per call (its
connection pool, retry wrapper and per-command parsing around each pipeline), more than
Tornado. The call path needs little of it: a few commands per call, in order, on one
connection. ``Link`` is that: one connection that every coroutine of the process shares.
Commands are packed by hiredis; the first batch of an event-loop tick is written at once, the
rest of that tick's in one ``write`` at its end; replies (RESP replies come back in the order
sent) are parsed by hiredis and resolve each batch's future in turn. A blocking command (the
reply reader's ``XREAD``) gets a ``Link`` of its own.

A batch that waits past ``timeout_s`` (beyond its own blocking time) drops the connection:
nothing waits on a silent server forever.

What it does not do is on purpose: no retries (a lost connection fails the commands in flight
with redis-py's ``ConnectionError``, which callers already answer as 503, and the next batch
connects again), no TLS, Sentinel or Cluster (``Link.supports`` says which URLs it serves;
for the others ``open_link`` gives ``PooledLink``, over ``brass.valkey``'s clients), no RESP3.
"""

from __future__ import annotations

import asyncio
import collections
import socket
import struct
from collections.abc import Callable, Sequence
from typing import Any

import hiredis
import redis
import redis.exceptions
from redis.connection import UnixDomainSocketConnection, parse_url
from redis.crc import key_slot

from brass import valkey

__all__ = [
    "VALKEY_AWAY",
    "Batch",
    "Link",
    "Packed",
    "PooledLink",
    "PooledSyncLink",
    "SyncLink",
    "handshake",
    "open_link",
    "open_sync_link",
]

Command = Sequence[Any]

#: The redis-py errors that mean Valkey is out of reach for now, and a command may be tried
#: again: a lost connection, or a reply that never came (``TimeoutError``, not a
#: ``ConnectionError``: a network partition drops packets rather than refusing them).
#: On a Cluster, a node down (until its replica takes over, or it is back) is the same:
#: ``CLUSTERDOWN``, ``TRYAGAIN``, a slot no node serves now, or (newer redis-py) no node
#: reached at all.
VALKEY_AWAY: tuple[type[Exception], ...] = (
    redis.exceptions.ConnectionError,
    redis.exceptions.TimeoutError,
    redis.exceptions.ClusterDownError,
    redis.exceptions.TryAgainError,
    redis.exceptions.SlotNotCoveredError,
    *filter(None, [getattr(redis.exceptions, "RedisClusterUnreachableError", None)]),
)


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


def handshake(options: dict[str, Any]) -> list[tuple[Any, ...]]:
    """The commands that open a connection: ``AUTH`` and ``SELECT`` as the URL says."""
    hello: list[tuple[Any, ...]] = []
    if options.get("password") is not None:
        user = options.get("username")
        password = options["password"]
        hello.append(("AUTH", user, password) if user else ("AUTH", password))
    if options.get("db"):
        hello.append(("SELECT", options["db"]))
    return hello


class Packed(tuple):
    """A command packed once, for one sent again and again as it is (a worker's read of its
    queue): ``Link`` and ``SyncLink`` send its ``resp`` bytes, redis-py's twins the command
    itself. hiredis formats each argument's length with ``sprintf``: packing a worker's three
    commands per call was nearly a quarter of its service process's instructions."""

    resp: bytes

    def __new__(cls, command: Command) -> Packed:
        packed = super().__new__(cls, command)
        packed.resp = hiredis.pack_command(tuple(command))
        return packed


def _pack(command: Command) -> bytes:
    if type(command) is Packed:
        return command.resp
    return hiredis.pack_command(tuple(command))


def _reader() -> Any:
    return hiredis.Reader(replyError=redis.exceptions.ResponseError)


def _complete(batch: _Waiting) -> None:
    """A batch's replies are all in: its ``on_replies`` first, then its future."""
    if batch.on_replies is not None:
        try:
            batch.on_replies(batch.replies)
        except Exception as exc:  # raised by execute, not into the protocol's data_received
            batch.future.set_exception(exc)
            return
    batch.future.set_result(batch.replies)


def _first_error(replies: list[Any]) -> None:
    for reply in replies:
        if isinstance(reply, Exception):
            raise reply


#: Called with a batch's replies as soon as they are all in (``Link.execute``'s ``on_replies``).
OnReplies = Callable[[list[Any]], None]


class _Waiting:
    __slots__ = ("count", "deadline", "future", "on_replies", "replies")

    def __init__(
        self,
        future: asyncio.Future[list[Any]],
        count: int,
        deadline: float,
        on_replies: OnReplies | None,
    ) -> None:
        self.future, self.count, self.deadline = future, count, deadline
        self.on_replies = on_replies
        self.replies: list[Any] = []


class Link(asyncio.Protocol):
    """One shared connection to Valkey (see the module docstring)."""

    @staticmethod
    def supports(url: str) -> bool:
        return url.startswith(("redis://", "unix://"))

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        self.options: dict[str, Any] = parse_url(url)
        #: How long a batch may wait for its replies beyond its own blocking time; past it the
        #: connection is dropped (its commands fail) and the next batch connects again.
        self.timeout_s = timeout_s
        self._watchdog: asyncio.TimerHandle | None = None
        #: The event loop of the connection (``get_running_loop`` makes a system call on
        #: CPython 3.11: ``getpid``, twice per call on the gateway's call path).
        self._loop: asyncio.AbstractEventLoop | None = None
        #: Set while a dropped connection is going: resolved when it is gone.
        self._closing: asyncio.Future[None] | None = None
        self._transport: asyncio.Transport | None = None
        #: Whether the handshake (AUTH, SELECT) is done: until then only it is sent.
        self._ready = False
        self._connecting: asyncio.Future[None] | None = None
        self._reader = _reader()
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
                        _complete(head)
        except (hiredis.ProtocolError, IndexError) as exc:  # garbage, or a reply nobody sent for
            self._drop(redis.exceptions.ConnectionError(f"Valkey sent a reply out of turn: {exc}"))

    def connection_lost(self, exc: Exception | None) -> None:
        self._transport = None
        self._ready = False
        self._fail(redis.exceptions.ConnectionError(f"the connection to Valkey was lost: {exc}"))
        if self._closing is not None and not self._closing.done():
            self._closing.set_result(None)

    def _drop(self, error: Exception) -> None:
        """Fail what waits and abort the connection; the next batch connects again once the
        old connection is gone (so its loss cannot fail the new one's batches)."""
        self._fail(error)
        self._ready = False
        if self._transport is not None:
            self._closing = asyncio.get_running_loop().create_future()
            self._transport.abort()

    def _fail(self, error: Exception) -> None:
        self._reader = _reader()
        self._out.clear()
        while self._waiting:
            head = self._waiting.popleft()
            if not head.future.done():
                head.future.set_exception(error)

    # --- commands ---------------------------------------------------------------------------

    async def execute(
        self,
        commands: Sequence[Command],
        raise_on_error: bool = True,
        block_s: float = 0.0,
        on_replies: OnReplies | None = None,
        before: bytes = b"",
        before_replies: int = 0,
    ) -> list[Any]:
        """Send ``commands`` in one round trip; their replies, in order. An error reply is
        raised (the first) with ``raise_on_error``, else returned in its place. ``block_s``:
        how long a blocking command among them may wait on the server. ``on_replies`` is
        called with the replies (error replies in their places) as soon as they are read, in
        that turn of the event loop, and what it wakes runs before this coroutine resumes (the
        gateway's reply reader: woken calls answer before its next read). What it raises,
        ``execute`` raises. ``before``: commands packed already (RESP), sent first, and the
        number of replies they get (the first of the replies returned)."""
        if not self._ready:
            await self._connect()
        replies = await self._send(commands, block_s, on_replies, before, before_replies)
        if raise_on_error:
            _first_error(replies)
        return replies

    def _send(
        self,
        commands: Sequence[Command],
        block_s: float = 0.0,
        on_replies: OnReplies | None = None,
        before: bytes = b"",
        before_replies: int = 0,
    ) -> asyncio.Future[list[Any]]:
        loop = self._loop or asyncio.get_running_loop()
        future: asyncio.Future[list[Any]] = loop.create_future()
        count = before_replies + len(commands)
        if not count:
            future.set_result([])
            return future
        packed = [before, *[_pack(command) for command in commands]]
        deadline = loop.time() + self.timeout_s + block_s
        self._waiting.append(_Waiting(future, count, deadline, on_replies))
        if self._watchdog is None:
            self._watchdog = loop.call_later(1.0, self._watch)
        if self._flush_soon:
            self._out.extend(packed)
        else:
            # The first batch of a tick goes out at once; the batches after it in the same
            # tick (a burst of calls) wait for one write at its end.
            self._flush_soon = True
            if self._transport is not None:
                self._transport.write(b"".join(packed))
            loop.call_soon(self._flush)
        return future

    def _watch(self) -> None:
        """Once a second while batches wait: replies come in order, so if the oldest batch is
        past its deadline, Valkey is not answering (stopped, or the link is dead)."""
        self._watchdog = None
        if not self._waiting:
            return
        loop = asyncio.get_running_loop()
        if self._waiting[0].deadline < loop.time():
            self._drop(
                redis.exceptions.ConnectionError(
                    f"Valkey did not answer within {self.timeout_s:g} s"
                )
            )
        else:
            self._watchdog = loop.call_later(1.0, self._watch)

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
        if self._closing is not None:
            await self._closing
            self._closing = None
        loop = self._loop = asyncio.get_running_loop()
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
        replies = await self._send(handshake(o))
        refused = [reply for reply in replies if isinstance(reply, Exception)]
        if refused:
            self.close_transport()
            raise redis.exceptions.AuthenticationError(f"Valkey refused the link: {refused[0]}")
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
    """``Link``'s interface over redis-py, for the URLs it does not serve (TLS, Sentinel,
    Cluster: ``brass.valkey``): raw RESP2 replies, as ``Link`` gives (no response
    callbacks). On a Cluster a batch is sent in runs of consecutive commands for one node,
    one run after another: its commands still apply in order, as on one server."""

    def __init__(self, url: str, max_connections: int) -> None:
        self.redis: Any = valkey.connect_async(url, max_connections=max_connections, protocol=2)
        self.redis.response_callbacks = {}  # its own: raw replies
        self.cluster = valkey.kind(url) == valkey.CLUSTER

    async def execute(
        self,
        commands: Sequence[Command],
        raise_on_error: bool = True,
        block_s: float = 0.0,
        on_replies: OnReplies | None = None,
    ) -> list[Any]:
        replies: list[Any] = []
        for run in _runs(self.redis, commands) if self.cluster else [commands]:
            pipe = self.redis.pipeline(transaction=False)
            for command in run:
                pipe.execute_command(*command)
            replies += await pipe.execute(raise_on_error=raise_on_error)
        if self.cluster:
            replies = _raw(commands, replies)
        if on_replies is not None:
            on_replies(replies)
            await asyncio.sleep(0)  # as on ``Link``: what it woke runs before the caller
        return replies

    async def aclose(self) -> None:
        await self.redis.aclose()


def _name(command: Command) -> str:
    head = command[0]
    return (head if isinstance(head, str) else bytes(head).decode()).upper()


def _key_of(command: Command) -> Any:
    """The key a command of the call path routes by on a Cluster (None: any node)."""
    name = _name(command)
    if name in ("EVAL", "EVALSHA"):
        return command[3] if int(command[2]) > 0 else None
    if name in ("XREAD", "XREADGROUP"):
        words = [c.upper() if isinstance(c, str) else c for c in command]
        return command[words.index("STREAMS") + 1]
    if name in ("PING", "PUBLISH", "WAIT"):
        return None
    return command[1] if len(command) > 1 else None


def _raw(commands: Sequence[Command], replies: list[Any]) -> list[Any]:
    """Replies as RESP2 sends them. redis-py's Cluster client parses stream reads (through
    each node's own client, whose response callbacks stay), and the call path reads no
    other reply that parsing changes."""
    out = []
    for command, reply in zip(commands, replies, strict=True):
        if _name(command) in ("XREAD", "XREADGROUP") and isinstance(reply, list):
            reply = [
                [stream, [[i, _flat(fields)] for i, fields in entries]] for stream, entries in reply
            ]
        out.append(reply)
    return out


def _flat(fields: Any) -> Any:
    if isinstance(fields, dict):
        return [item for pair in fields.items() for item in pair]
    return fields


def _runs(cluster: Any, commands: Sequence[Command]) -> list[list[Command]]:
    """``commands`` cut where the node they go to changes."""
    runs: list[list[Command]] = []
    last: Any = None
    for command in commands:
        key = _key_of(command)
        place: Any = None
        if key is not None:
            slot = key_slot(key.encode() if isinstance(key, str) else key)
            try:  # the node, where the client knows the slot map already; else the slot
                place = cluster.nodes_manager.get_node_from_slot(slot).name
            except Exception:
                place = slot
        if runs and place is not None and place == last:
            runs[-1].append(command)
        else:
            runs.append([command])
        last = place
    return runs


def open_link(url: str, max_connections: int = 64) -> Link | PooledLink:
    """A ``Link`` where it serves ``url``, else the pooled redis-py twin."""
    return Link(url) if Link.supports(url) else PooledLink(url, max_connections)


_READ_BYTES = 1 << 20


class SyncLink:
    """A blocking connection for one thread: ``execute`` sends its commands in one write and
    reads their replies. A socket error or silence closes it (raised as redis-py's
    ``ConnectionError``); the next ``execute`` connects again. ``timeout_s`` bounds each
    read beyond a command's own blocking time (``execute(..., block_s=)``)."""

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        if not Link.supports(url):
            raise ValueError(f"SyncLink serves redis:// and unix:// URLs, not {url.split(':')[0]}")
        self.options: dict[str, Any] = parse_url(url)
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._reader = _reader()
        self._kernel_timeout_s = 0.0
        #: Read into, reused: a large reply comes in few reads and no new buffers.
        self._buffer = bytearray(_READ_BYTES)
        #: Replies of commands ``send`` sent that ``receive`` has not read yet.
        self._owed = 0

    def _open(self) -> socket.socket:
        o = self.options
        try:
            if o.get("connection_class") is UnixDomainSocketConnection:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(self.timeout_s)
                sock.connect(o["path"])
            else:
                address = (o.get("host", "localhost"), o.get("port", 6379))
                sock = socket.create_connection(address, self.timeout_s)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as exc:
            raise redis.exceptions.ConnectionError(
                f"cannot connect to Valkey at {o.get('path') or o.get('host')}: {exc}"
            ) from exc
        # Blocking, with the kernel's timeouts (SO_RCVTIMEO, SO_SNDTIMEO) instead of Python's:
        # a socket with a Python timeout polls before every send and receive.
        sock.settimeout(None)
        self._sock, self._reader, self._kernel_timeout_s = sock, _reader(), 0.0
        hello = handshake(o)
        refused = [r for r in self._roundtrip(hello, 0.0, len(hello)) if isinstance(r, Exception)]
        if refused:
            self.close()
            raise redis.exceptions.AuthenticationError(f"Valkey refused the link: {refused[0]}")
        return sock

    def execute(
        self, commands: Sequence[Command], raise_on_error: bool = True, block_s: float = 0.0
    ) -> list[Any]:
        """Send ``commands`` in one round trip; their replies, in order (see ``Link``).
        ``block_s``: how long a blocking command among them may wait on the server."""
        if self._sock is None:
            self._open()
        if self._owed:
            raise RuntimeError(f"{self._owed} replies to commands sent are not received yet")
        replies = self._roundtrip(commands, block_s, len(commands))
        if raise_on_error:
            _first_error(replies)
        return replies

    def send(
        self,
        commands: Sequence[Command],
        block_s: float = 0.0,
        before: bytes = b"",
        before_replies: int = 0,
    ) -> None:
        """Send ``commands`` and return: ``receive`` reads their replies, in order, before
        anything else is sent. (A blocking read sent with the writes before it, whose
        replies the caller acts on first.) ``before``: commands packed already, sent first,
        and the number of replies they get."""
        if self._sock is None:
            self._open()
        self._roundtrip(commands, block_s, 0, before)
        self._owed += before_replies + len(commands)

    def receive(self, count: int) -> list[Any]:
        """The next ``count`` replies of what ``send`` sent (error replies in their place)."""
        if count > self._owed:
            raise RuntimeError(f"{count} replies wanted, {self._owed} owed")
        replies = self._roundtrip((), 0.0, count)
        self._owed -= count
        return replies

    def _roundtrip(
        self, commands: Sequence[Command], block_s: float, count: int, before: bytes = b""
    ) -> list[Any]:
        """Send ``before`` and ``commands`` (if any), then read ``count`` replies."""
        sock = self._sock
        assert sock is not None
        replies: list[Any] = []
        try:
            if commands or before:
                wanted = self.timeout_s + block_s
                if wanted > self._kernel_timeout_s:  # only ever raised: no call per round trip
                    whole, fraction = divmod(wanted, 1.0)
                    timeval = struct.pack("ll", int(whole), int(fraction * 1e6))
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, timeval)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, timeval)
                    self._kernel_timeout_s = wanted
                sock.sendall(b"".join([before, *[_pack(command) for command in commands]]))
            if not count:
                return replies
            reader = self._reader
            while True:
                while (reply := reader.gets()) is not False:
                    replies.append(reply)
                    if len(replies) == count:
                        return replies
                got = sock.recv_into(self._buffer)
                if not got:
                    raise ConnectionResetError("Valkey closed the connection")
                reader.feed(self._buffer, 0, got)
        except (TimeoutError, BlockingIOError) as exc:  # a ConnectionError: callers retry those
            self.close()
            raise redis.exceptions.ConnectionError(f"Valkey did not answer: {exc}") from exc
        except (OSError, hiredis.ProtocolError) as exc:
            self.close()
            raise redis.exceptions.ConnectionError(
                f"the connection to Valkey failed: {exc}"
            ) from exc

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._owed = 0  # a new connection owes nothing


class PooledSyncLink:
    """``SyncLink``'s interface over redis-py's blocking client (raw RESP2 replies; on a
    Cluster, in runs as ``PooledLink``)."""

    def __init__(self, url: str) -> None:
        self.redis: Any = valkey.connect(url, protocol=2)
        self.redis.response_callbacks = {}  # its own: raw replies
        self.cluster = valkey.kind(url) == valkey.CLUSTER

    def execute(
        self, commands: Sequence[Command], raise_on_error: bool = True, block_s: float = 0.0
    ) -> list[Any]:
        replies: list[Any] = []
        for run in _runs(self.redis, commands) if self.cluster else [commands]:
            pipe = self.redis.pipeline(transaction=False)
            for command in run:
                pipe.execute_command(*command)
            replies += pipe.execute(raise_on_error=raise_on_error)
        return _raw(commands, replies) if self.cluster else replies

    def close(self) -> None:
        self.redis.close()


def open_sync_link(url: str) -> SyncLink | PooledSyncLink:
    """A ``SyncLink`` where it serves ``url``, else the redis-py twin."""
    return SyncLink(url) if Link.supports(url) else PooledSyncLink(url)
