"""Submitting calls to queues and waiting for their results.

Each gateway process owns one reply stream. A single background task reads it, so thousands
of calls in flight share one Redis connection for their replies; each result goes to its
waiting call (by call id) in the turn of the event loop it is read in (``Link``'s
``on_replies``), and that call answers in the next.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from typing import Any

import redis.asyncio as aioredis

from brass import core
from brass import protocol as p
from brass.errors import (
    BrassError,
    CallCancelled,
    CallNotFound,
    DeadlineExceeded,
    GatewayStopping,
    NoWorkerAvailable,
)
from brass.link import Batch, Link, open_link
from brass.settings import Settings

__all__ = ["CallBroker"]

log = logging.getLogger("brass.gateway")

#: Entries read off the reply stream at once.
_REPLY_BATCH = 1000
_REPLY_BLOCK_MS = 1000
#: Replies read are trimmed off the stream once this many bytes or entries of them are, or
#: when a read finds none: not in every round trip (an ``XTRIM`` each is ~1% of a call).
_TRIM_AFTER_BYTES = 256 << 10
_TRIM_AFTER_ENTRIES = 64
#: Calls of one queue withdrawn in one round trip, at most.
_WITHDRAW_BATCH = 500
#: How long a submission waits for replicas to hold it (``Settings.replica_acks``).
_REPLICA_WAIT_MS = 1000
#: How long a cancellation waits for the gateway of a synchronous call to withdraw it.
_WITHDRAW_POLLS = 10
_WITHDRAW_POLL_S = 0.02


class _Wait:
    """A synchronous call's wait for its result. The reply reader ``give``s it; the call's
    task awaits ``wake`` itself, so a reply wakes it in one turn of the event loop (``wait_for``
    around a ``shield`` takes three turns, and two futures more)."""

    __slots__ = ("result", "wake")

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.result: p.CallResult | None = None
        self.wake: asyncio.Future[None] = loop.create_future()

    def give(self, result: p.CallResult) -> None:
        """The call's result; the first one given stays."""
        if self.result is None:
            self.result = result
            _set(self.wake)

    async def until(self, timeout_s: float) -> p.CallResult | None:
        """The result, or None if none came within ``timeout_s`` (the wait can go on)."""
        if self.result is None:
            loop = self.wake.get_loop()  # not ``get_running_loop``: a system call on 3.11
            if self.wake.done():
                self.wake = loop.create_future()
            timer = loop.call_later(max(timeout_s, 0.001), _set, self.wake)
            try:
                await self.wake
            finally:
                timer.cancel()
        return self.result


def _set(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


class CallBroker:
    def __init__(self, redis: aioredis.Redis, settings: Settings) -> None:
        self.redis: Any = redis  # redis-py's reply types are unions of every shape
        self.settings = settings
        self.owner = f"gw-{os.getpid()}-{os.urandom(4).hex()}"
        self.reply_stream = p.reply_stream(self.owner)
        self._waiters: dict[str, _Wait] = {}
        self._reader: asyncio.Task[None] | None = None
        #: The event loop it runs on (``get_running_loop`` makes a system call on 3.11).
        self._loop: asyncio.AbstractEventLoop | None = None
        self._registrations = core.QueueRegistrations()
        #: Synchronous calls withdrawn because no worker took them in time (``/metrics``).
        self.withdrawn = 0
        self._dequeue = redis.register_script(p.DEQUEUE_SCRIPT)
        #: Calls whose wait ran out in this moment, by queue, withdrawn together.
        self._expiring: dict[str, list[Any]] = {}
        self._flusher: asyncio.Task[None] | None = None
        self._cancel = redis.register_script(p.CANCEL_SCRIPT)
        #: Replicas each submission waits for (``Settings.replica_acks``).
        self.replica_acks = settings.wanted_replica_acks()
        #: Submissions that fewer replicas than that held within ``_REPLICA_WAIT_MS``.
        self.replica_wait_short = 0
        #: The synchronous calls this process waits on: their envelopes and queue entry ids
        #: (a cancellation sent to another gateway reaches them through ``withdraw_here``).
        self._entries: dict[str, tuple[p.CallEnvelope, str]] = {}

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        # The call path's own connections (``link``): one shared by every submit, and one
        # for the reader, which blocks in XREAD most of the time.
        self._link = open_link(self.settings.redis_url)
        self._reader_link = open_link(self.settings.redis_url, max_connections=1)
        self._reader = asyncio.create_task(self._read_replies())

    async def stop(self) -> None:
        if self._reader is not None:
            # Cancelled again until it ends: a cancellation that lands while it connects
            # may turn into a ConnectionError, which the reader survives on purpose.
            while not self._reader.done():
                self._reader.cancel()
                await asyncio.wait([self._reader], timeout=0.1)
            with contextlib.suppress(asyncio.CancelledError, Exception):
                self._reader.result()
            await self._reader_link.aclose()
            await self._link.aclose()

    @property
    def in_flight(self) -> int:
        return len(self._waiters)

    async def _read_replies(self) -> None:
        stream = self.reply_stream
        last_id = b"0-0"  # the stream is this process's own: read it all
        untrimmed_entries = untrimmed_bytes = 0  # read, still on the stream
        idle = False
        last_expire = float("-inf")  # monotonic time starts near 0 on a fresh host
        while True:
            commands: list[tuple[Any, ...]] = []
            keep_alive = time.monotonic() - last_expire > p.REPLY_STREAM_TTL_S / 4
            if keep_alive:
                # Refreshed while this gateway lives; the stream vanishes after it dies.
                commands += [
                    ("XADD", stream, "*", "hello", "1"),
                    ("EXPIRE", stream, p.REPLY_STREAM_TTL_S),
                ]
            trim = untrimmed_entries > 0 and (
                idle
                or untrimmed_bytes >= _TRIM_AFTER_BYTES
                or untrimmed_entries >= _TRIM_AFTER_ENTRIES
            )
            if trim:
                # Entries read are dropped soon (results can be large), in the same round
                # trip as a read.
                commands.append(("XTRIM", stream, "MINID", core.trim_minid(last_id)))
            commands.append(
                (
                    "XREAD",
                    "COUNT",
                    _REPLY_BATCH,
                    "BLOCK",
                    _REPLY_BLOCK_MS,
                    "STREAMS",
                    stream,
                    last_id,
                )
            )
            try:
                replies = await self._reader_link.execute(
                    commands, block_s=_REPLY_BLOCK_MS / 1000, on_replies=self._give
                )
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # Redis restarting: keep the waiting calls, retry
                log.warning("reply reader: %s; retrying", exc)
                # Workers reply only to a stream that exists (NOMKSTREAM): make it again at
                # once, in case the server came back without it.
                last_expire = float("-inf")
                await asyncio.sleep(0.5)
                continue
            if keep_alive:
                last_expire = time.monotonic()
            if trim:
                untrimmed_entries = untrimmed_bytes = 0
            got = replies[-1]  # nil, or [[stream, [[id, [field, value, ...]], ...]]]
            idle = not got
            if idle:
                continue
            entries = got[0][1]  # given to their calls already (``_give``)
            last_id = entries[-1][0]
            untrimmed_entries += len(entries)
            untrimmed_bytes += sum(len(value) for _, flat in entries for value in flat[1::2])
            # The calls ``_give`` woke have answered by now: the next read goes after them.

    def _give(self, replies: list[Any]) -> None:
        """The reply reader's ``on_replies``: each result read goes to the call waiting for
        it, in the turn it is read, so that call answers in the next. A reply for no call
        waiting here is dropped (its call timed out or its client went); one that cannot be
        read is logged and skipped (the calls after it must not wait on it)."""
        got = replies[-1]  # nil, or [[stream, [[id, [field, value, ...]], ...]]]
        if not got or isinstance(got, Exception):
            return
        unreadable: list[tuple[Any, str]] = []
        waiters = self._waiters
        for result in core.results_from_entries(
            ((entry_id, p.entry_fields(flat)) for entry_id, flat in got[0][1]),
            unreadable,
        ):
            waiter = waiters.get(result.id)
            if waiter is not None:
                waiter.give(result)
        for entry_id, why in unreadable:
            log.warning("reply reader: skipped entry %s, not a call result: %s", entry_id, why)

    async def submit(self, envelope: p.CallEnvelope) -> str:
        """Queue a call; returns its queue entry's id. An asynchronous call's record keeps
        it too (a cancellation from anywhere needs it), at the cost of one more round trip."""
        now = core.now_ms()
        s = self.settings
        batch = Batch()
        ttl = core.record_ttl_s(envelope, s.result_ttl_s, s.sync_result_ttl_s, now)
        register = self._registrations.due(envelope.queue, now / 1000)
        p.stage_grant(batch, envelope, ttl)  # before the entry: a worker may take it at once
        packed, packed_replies = b"", 0
        if not batch.commands and isinstance(self._link, Link):
            # Most calls: record, TTL and entry packed in one step (``p.pack_submit``).
            packed, packed_replies = p.pack_submit(envelope, ttl, now), p.SUBMIT_REPLIES
            position = p.SUBMIT_ENTRY_REPLY
            if register:
                p.stage_registration(batch, envelope, now)
        else:
            position = p.stage_submit(batch, envelope, ttl, now, register)
        if self.replica_acks:  # on the same connection: it waits for the writes above
            batch.commands.append(("WAIT", self.replica_acks, _REPLICA_WAIT_MS))
        link = self._link
        try:
            if packed:
                assert isinstance(link, Link)
                replies = await link.execute(
                    batch.commands, before=packed, before_replies=packed_replies
                )
            else:
                replies = await link.execute(batch.commands)
        except BaseException:
            self._registrations.forget(envelope.queue)
            raise
        if self.replica_acks and int(replies[-1]) < self.replica_acks:
            self.replica_wait_short += 1
            if self.replica_wait_short in (1, 10, 100) or self.replica_wait_short % 1000 == 0:
                log.warning(
                    "%d replica(s) held call %s within %d ms, not %d (%d times so far): a "
                    "failover now may lose it",
                    int(replies[-1]), envelope.id, _REPLICA_WAIT_MS, self.replica_acks,
                    self.replica_wait_short,
                )  # fmt: skip
        entry_id = bytes(replies[position]).decode()
        if envelope.is_async:
            await self._link.execute([("HSET", p.call_key(envelope.id), "entry", entry_id)])
        else:
            self._entries[envelope.id] = (envelope, entry_id)
        return entry_id

    async def call(self, envelope: p.CallEnvelope) -> p.CallResult:
        """Submit a call and wait for its result. If no worker has taken it by its deadline
        (504) or within ``queue_wait_s`` (503), it is withdrawn, and never runs; once taken,
        its worker answers, by the deadline (it kills a call that runs past it)."""
        waiter = self._waiters[envelope.id] = _Wait(self._loop or asyncio.get_running_loop())
        try:
            await self.submit(envelope)
            remaining_s = envelope.deadline_ms / 1000 - time.time()
            result = await waiter.until(min(self.settings.queue_wait_s, remaining_s))
            if result is not None:
                return result
            unserved: BrassError
            if remaining_s <= self.settings.queue_wait_s:
                unserved = DeadlineExceeded(
                    f"{envelope.method} reached its deadline before a worker took it (the "
                    f"queue {envelope.queue} is busy)",
                    queue=envelope.queue,
                    deadline_ms=envelope.deadline_ms,
                )
            else:
                unserved = NoWorkerAvailable(
                    f"no worker took the call within {self.settings.queue_wait_s:g} s; the "
                    f"queue {envelope.queue} has no free worker",
                    queue=envelope.queue,
                )
            withdrawn = await self._withdraw_together(envelope, unserved)
            if withdrawn is not None:
                self.withdrawn += 1
                return withdrawn
            remaining_s = envelope.deadline_ms / 1000 - time.time() + core.DEADLINE_GRACE_S
            result = await waiter.until(remaining_s)
            if result is not None:
                return result
            return p.CallResult.failure(
                envelope.id,
                DeadlineExceeded(
                    f"{envelope.method} did not finish before its deadline",
                    deadline_ms=envelope.deadline_ms,
                ),
            )
        finally:
            self._waiters.pop(envelope.id, None)
            self._entries.pop(envelope.id, None)

    async def _withdraw_together(
        self, envelope: p.CallEnvelope, error: BrassError
    ) -> p.CallResult | None:
        """``_withdraw_with`` for a call whose wait just ran out, batched with the others
        whose wait ran out in the same moment (a burst of calls expires together): two round
        trips per queue and batch instead of two per call, so a deadline holds under load."""
        loop = asyncio.get_running_loop()
        done: asyncio.Future[p.CallResult | None] = loop.create_future()
        self._expiring.setdefault(envelope.queue, []).append((envelope, error, done))
        if self._flusher is None or self._flusher.done():
            self._flusher = asyncio.create_task(self._flush_expiring())
        return await done

    async def _flush_expiring(self) -> None:
        await asyncio.sleep(0)  # the timers firing in this loop iteration join the batch
        while self._expiring:
            batches, self._expiring = self._expiring, {}
            for queue, items in batches.items():
                for start in range(0, len(items), _WITHDRAW_BATCH):
                    chunk = items[start : start + _WITHDRAW_BATCH]
                    try:
                        withdrawn = await self._withdraw_many(
                            queue, [(envelope, error) for envelope, error, _ in chunk]
                        )
                    except Exception as exc:  # Valkey away: each caller hears of it
                        for *_, done in chunk:
                            if not done.done():
                                done.set_exception(exc)
                        continue
                    for (*_, done), result in zip(chunk, withdrawn, strict=True):
                        if not done.done():
                            done.set_result(result)

    async def _withdraw_many(
        self,
        queue: str,
        calls: list[tuple[p.CallEnvelope, BrassError]],
        entries: list[str] | None = None,
    ) -> list[p.CallResult | None]:
        """Give calls of ``queue`` no worker has taken their ``error`` as final result, in two
        round trips: their queue entries go first (``DEQUEUE_SCRIPT``), so no worker starts
        them after, then their records. None for each that was too late (a worker holds it, or
        it finished). ``entries``: their entry ids, where this process does not hold them."""
        ids = entries or [self._entries.get(e.id, (e, ""))[1] for e, _ in calls]
        known = [entry for entry in ids if entry]
        removed = iter(
            await self._dequeue(keys=[p.queue_stream(queue)], args=[p.GROUP, *known])
            if known and queue
            else []
        )
        pipe = self.redis.pipeline(transaction=False)
        results: list[p.CallResult | None] = []
        for (envelope, error), entry in zip(calls, ids, strict=True):
            if entry and queue and not next(removed):
                results.append(None)  # a worker has it: its caller waits for the outcome
                continue
            result = p.CallResult.failure(envelope.id, error)
            status = p.CANCELLED if isinstance(error, CallCancelled) else p.FAILED
            pipe.eval(  # the text, not its sha: a restarted server has no script cache
                p.WITHDRAW_SCRIPT,
                2,
                p.call_key(envelope.id),
                p.result_key(envelope.id),
                status,
                result.pack(),
                self.settings.result_ttl_s,
                core.now_ms(),
            )
            results.append(result)
        written = iter(await pipe.execute())
        return [r if r is not None and next(written) else None for r in results]

    async def _withdraw_with(
        self,
        envelope: p.CallEnvelope,
        error: BrassError,
        notify: bool = True,
        queue: str = "",
        entry: str = "",
    ) -> p.CallResult | None:
        """Withdraw one call (``_withdraw_many``) and tell whoever waits on its reply stream.
        None if too late."""
        queue = queue or (envelope.queue if envelope.service else "")
        given = [entry] if entry else None
        (result,) = await self._withdraw_many(queue, [(envelope, error)], given)
        if result is not None and notify and envelope.reply:
            await self.redis.xadd(envelope.reply, {p.REPLY_FIELD: result.pack()})
        return result

    async def status(self, call_id: str) -> tuple[dict[str, str], p.CallResult | None]:
        """A call's record and, once it is final, its stored result."""
        raw = await self.redis.hgetall(p.call_key(call_id))
        if not raw:
            raise CallNotFound(
                f"no call {call_id!r} (unknown, or its result expired)", call=call_id
            )
        record = {k.decode(): v.decode() for k, v in raw.items()}
        result = None
        if record.get("status") in p.FINAL_STATUSES:
            stored = await self.redis.get(p.result_key(call_id))
            if stored:
                result = p.CallResult.unpack(stored)
                record["status"] = p.final_status(result)  # the first result stays
        return record, result

    async def cancel(self, call_id: str, record: dict[str, str]) -> str:
        """Cancel a call (its ``record`` from ``status``): at once if still queued, else ask
        its worker. Returns the status."""
        envelope = p.CallEnvelope(
            call_id, "", 0, record.get("method", ""), b"", {}, record.get("reply", ""), 0
        )
        cancelled = CallCancelled("the call was cancelled")
        entry = record.get("entry", "")
        if not entry and call_id in self._entries:
            envelope, entry = self._entries[call_id]
        if entry:
            withdrawn = await self._withdraw_with(
                envelope, cancelled, queue=record.get("queue", ""), entry=entry
            )
            if withdrawn:
                return p.CANCELLED
        elif record.get("status") == p.QUEUED and record.get("reply"):
            # A synchronous call another gateway waits on: it knows the entry, and withdraws
            # it if no worker has taken it.
            await self.redis.publish(p.REGISTRY_CHANNEL, p.announcement("withdraw", call_id))
            for _ in range(_WITHDRAW_POLLS):
                await asyncio.sleep(_WITHDRAW_POLL_S)
                if await self.redis.hget(p.call_key(call_id), "status") == p.CANCELLED.encode():
                    return p.CANCELLED
        status = await self._cancel(keys=[p.call_key(call_id)])
        return str(status.decode() if isinstance(status, bytes) else status)

    async def drain(self, grace_s: float) -> None:
        """At shutdown: wait up to ``grace_s`` for the results of the synchronous calls in
        flight, then answer each one left: withdrawn if no worker has taken it (it never
        starts), else told where its result will be."""
        deadline = time.monotonic() + grace_s
        while self._waiters and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        for call_id, waiter in list(self._waiters.items()):
            if waiter.result is not None:
                continue
            envelope, _ = self._entries.get(call_id, (None, ""))
            stopping = GatewayStopping(
                f"the gateway stopped before {call_id} finished; it still runs: its result "
                f"will be at GET /calls/{call_id}",
                call=call_id,
                withdrawn=False,
            )
            if envelope is not None:
                withdrawn = GatewayStopping(
                    f"the gateway stopped before any worker took {call_id}: it was withdrawn "
                    "and will not run; send it again",
                    call=call_id,
                    withdrawn=True,
                )
                with contextlib.suppress(Exception):
                    if await self._withdraw_with(envelope, withdrawn, notify=False):
                        stopping = withdrawn
            waiter.give(p.CallResult.failure(call_id, stopping))
        log.info("drained: every synchronous call answered")

    async def withdraw_here(self, call_id: str) -> None:
        """Cancel a synchronous call of this process that no worker has taken (asked by
        another gateway); its caller gets ``CallCancelled``."""
        held = self._entries.get(call_id)
        if held is not None:
            envelope, entry = held
            cancelled = CallCancelled("the call was cancelled")
            await self._withdraw_with(envelope, cancelled, entry=entry)
