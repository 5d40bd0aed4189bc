"""A worker's operations on its queue, shared by the service process and its supervisor.

``QueueOps`` holds the call-state scripts (loaded once) and every write a worker makes: start a
call (a typed ``Verdict``), finish it with an ``Outcome``, skip one that is final already,
dead-letter one that keeps killing workers, extend a lease, beat the heartbeat.

Finishing stores the result and acks the entry at once (one ``MULTI``/``EXEC`` on one server,
one script through redis-py), then replies: a worker dying before leaves the call pending, and
a redelivery after finds the stored result instead of running it again. (A reply can be sent
twice only in a kill race; callers keep the first, and the first result stored stays.)
"""

from __future__ import annotations

import dataclasses
import enum
import json
from dataclasses import dataclass
from typing import Any

import redis
from redis.exceptions import NoScriptError, ResponseError

from brass import core, valkey
from brass import protocol as p
from brass.errors import BrassError, CallCancelled
from brass.link import Link, Packed, PooledSyncLink, SyncLink, open_sync_link
from brass.settings import Settings

__all__ = ["CallRef", "Entries", "Outcome", "QueueOps", "Verdict"]

#: Stream entries as read: ``(entry id, fields)``; fields None for an entry deleted since.
Entries = list[tuple[bytes, "dict[bytes, bytes] | None"]]


def _entries(reply: Any) -> Entries:
    """The entries of a raw ``XREADGROUP`` reply (nil, or ``[[stream, [[id, flat]]]]``)."""
    if not reply:
        return []
    return [(entry_id, p.entry_fields(flat) if flat else None) for entry_id, flat in reply[0][1]]


class Verdict(enum.Enum):
    """What the start script says of a call a worker is about to run."""

    RUN = "run"  # this worker may run it
    RUNNING = "running"  # another worker runs it (an older delivery still holds it)
    QUEUED = "queued"
    DONE = p.DONE
    FAILED = p.FAILED
    CANCELLED = p.CANCELLED

    @classmethod
    def of(cls, reply: Any) -> Verdict:
        return cls(reply.decode() if isinstance(reply, bytes) else str(reply))


@dataclass(slots=True)
class Outcome:
    """How a call ended: msgpack-encoded outputs, or an error body and its HTTP status.
    ``final`` is the status its call record takes."""

    ok: bool
    outputs: bytes | None = None
    error: dict[str, Any] | None = None
    status: int = 200
    final: str = p.DONE
    #: Carried to the result's ``meta`` (the versions a call's writes became).
    meta: dict[str, Any] | None = None

    @classmethod
    def success(cls, outputs: bytes) -> Outcome:
        return cls(True, outputs=outputs)

    def with_meta(self, meta: dict[str, Any]) -> Outcome:
        return dataclasses.replace(self, meta={**(self.meta or {}), **meta})

    @classmethod
    def failure(cls, error: BrassError) -> Outcome:
        # Only a cancellation makes a call "cancelled"; any other error (a service's own
        # Conflict, 409, included) makes it "failed".
        final = p.CANCELLED if isinstance(error, CallCancelled) else p.FAILED
        return cls(False, error=error.to_dict(), status=error.status, final=final)


@dataclass(slots=True)
class CallRef:
    """The parts of a delivered call that finishing it needs."""

    entry_id: str
    call_id: str
    method: str
    reply: str
    attempt: int
    is_async: bool

    @classmethod
    def of(cls, entry_id: bytes | str, envelope: p.CallEnvelope) -> CallRef:
        entry = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
        return cls(
            entry,
            envelope.id,
            envelope.method,
            envelope.reply,
            envelope.attempt,
            envelope.is_async,
        )


class QueueOps:
    def __init__(self, redis: Any, settings: Settings, queue: str, worker_id: str) -> None:
        self.redis = redis
        self.settings = settings
        self.queue = queue
        self.stream = p.queue_stream(queue)
        self.worker_id = worker_id
        self._link: SyncLink | PooledSyncLink | None = None
        #: Whether ``finish`` sent a read whose reply ``next_entries`` has to read.
        self._read_owed = False
        #: ``_read_command``'s packed reads by (cursor, count, block_ms): a handful.
        self._reads: dict[tuple[str, int, int | None], Packed] = {}
        self._start = redis.register_script(p.START_SCRIPT)
        #: On one server (our own lean link) a call's result and its entry's ack go in one
        #: transaction (``p.finish_transaction``); through redis-py (Sentinel) in one script.
        #: Either way an entry never goes without its result. A Cluster has them on different
        #: slots: there the ack follows the script.
        self._transaction = Link.supports(settings.redis_url)
        self._acks_apart = valkey.kind(settings.redis_url) == valkey.CLUSTER
        self._finish = redis.register_script(
            p.FINISH_SCRIPT if self._acks_apart else p.FINISH_ACK_SCRIPT
        )
        if not self._transaction:
            # Loaded now: finishing sends EVALSHA by hand inside a pipeline (a Script object
            # in a pipeline costs a SCRIPT EXISTS round trip per run).
            self._finish.sha = redis.script_load(self._finish.script)

    # --- reading ------------------------------------------------------------------------

    def ensure_group(self) -> None:
        try:
            self.redis.xgroup_create(self.stream, p.GROUP, id="0", mkstream=True)
        except redis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise

    @property
    def link(self) -> SyncLink | PooledSyncLink:
        """The call path's connection (read, finish): a lean one of its own, raw replies."""
        if self._link is None:
            self._link = open_sync_link(self.settings.redis_url)
        return self._link

    def close(self) -> None:
        if self._link is not None:
            self._link.close()

    def read(self, cursor: str, count: int = 1, block_ms: int | None = None) -> Entries:
        """``XREADGROUP`` for this worker: ``">"`` new entries, ``"0"`` its own pending (an
        entry deleted since has no fields)."""
        block_s = (block_ms or 0) / 1000
        return _entries(
            self.link.execute([self._read_command(cursor, count, block_ms)], block_s=block_s)[0]
        )

    def _read_command(self, cursor: str, count: int, block_ms: int | None) -> tuple[Any, ...]:
        """This worker's ``XREADGROUP``, packed once for each of the few forms it takes."""
        form = (cursor, count, block_ms)
        command = self._reads.get(form)
        if command is None:
            block = () if block_ms is None else ("BLOCK", block_ms)
            command = self._reads[form] = Packed(
                (
                    "XREADGROUP",
                    "GROUP",
                    p.GROUP,
                    self.worker_id,
                    "COUNT",
                    count,
                    *block,
                    "STREAMS",
                    self.stream,
                    cursor,
                )
            )
        return command

    def deliveries(self, entry_id: bytes | str) -> int:
        info = self.redis.xpending_range(self.stream, p.GROUP, entry_id, entry_id, 1)
        return int(info[0]["times_delivered"]) if info else 2

    def has_pending(self) -> bool:
        info = self.redis.xpending(self.stream, p.GROUP)
        return bool(info and info.get("pending"))

    def reclaim(self, count: int = 1) -> list[Any]:
        """Entries whose worker stopped extending their lease, now this worker's."""
        _, claimed, *_ = self.redis.xautoclaim(
            self.stream,
            p.GROUP,
            self.worker_id,
            min_idle_time=self.settings.lease_ms,
            count=count,
        )
        return [(entry_id, fields) for entry_id, fields in claimed if fields]

    # --- call state ---------------------------------------------------------------------

    def start(self, call_id: str, attempt: int) -> Verdict:
        """Mark a call running by this worker, unless it must not run (see ``Verdict``)."""
        reply = self._start(
            keys=[p.call_key(call_id)], args=[self.worker_id, attempt, core.now_ms()]
        )
        return Verdict.of(reply)

    def cancel_requested(self, call_id: str) -> bool:
        return bool(self.redis.hget(p.call_key(call_id), "cancel"))

    def report_progress(self, call_id: str, fraction: float, message: str | None) -> None:
        self.redis.hset(
            p.call_key(call_id), mapping={"progress": fraction, "message": message or ""}
        )

    def extend_lease(self, entry_id: str) -> None:
        """Reset the entry's idle time (``XCLAIM ... JUSTID``), so no one reclaims it."""
        self.redis.xclaim(self.stream, p.GROUP, self.worker_id, 0, [entry_id], justid=True)

    def finish(
        self,
        call: CallRef,
        outcome: Outcome,
        elapsed_ms: float = 0.0,
        read_next: bool = False,
        wait_next_ms: int | None = None,
    ) -> Entries:
        """Store a call's result, send it to its caller, ack and drop its entry: one round
        trip, which with ``read_next`` also takes the next waiting call (returned).
        ``wait_next_ms``: that read waits up to so long for a call to come, and its reply is
        not read here but by ``next_entries`` (the link to Valkey stays busy until then), so
        a worker that finishes a call with none waiting blocks for the next at once instead
        of asking twice. (On redis-py's clients, Sentinel and Cluster, it does not wait.)"""
        result = p.CallResult(
            call.call_id,
            outcome.ok,
            outputs=outcome.outputs,
            error=outcome.error,
            status=outcome.status,
            worker=self.worker_id,
            attempt=call.attempt,
            elapsed_ms=elapsed_ms,
            meta=outcome.meta or {},
        ).pack()
        s = self.settings
        ttl = core.result_ttl_s(call.is_async, s.result_ttl_s, s.sync_result_ttl_s)
        keys: list[Any] = []
        args: list[Any] = []
        commands: list[tuple[Any, ...]] = []
        packed, packed_replies = b"", 0  # commands packed already, and their replies
        if self._transaction:  # ``p.finish_transaction`` and the reply, packed in one step
            packed = p.pack_finish_transaction(
                call.call_id, outcome.final, result, ttl, core.now_ms(), self.stream, call.entry_id
            )
            packed_replies = p.FINISH_TRANSACTION_REPLIES
            if call.reply:
                packed += p.pack_reply(call.reply, result)
                packed_replies += 1
        else:
            keys = [p.call_key(call.call_id), p.result_key(call.call_id)]
            args = [outcome.final, result, ttl, core.now_ms()]
            if not self._acks_apart:
                keys.append(self.stream)
                args += [p.GROUP, call.entry_id]
            commands = [("EVALSHA", self._finish.sha, len(keys), *keys, *args)]
            if call.reply:
                commands.append(p.reply_command(call.reply, result))
        if self._acks_apart:
            commands += self._ack_commands(call.entry_id)
        link = self.link
        # The transaction goes on our own link (``_transaction``), which may wait for the next
        # call; redis-py's (the script's) does not.
        later = read_next and wait_next_ms is not None and bool(packed)
        if packed:
            assert isinstance(link, SyncLink)
            wanted = packed_replies + len(commands)  # replies read here
            if read_next:
                commands.append(self._read_command(">", 1, wait_next_ms if later else None))
            block_s = (wait_next_ms or 0) / 1000 if later else 0.0
            link.send(commands, block_s, packed, packed_replies)
            replies = link.receive(wanted if later else wanted + int(read_next))
        else:
            if read_next:
                commands.append(self._read_command(">", 1, None))
            replies = link.execute(commands, raise_on_error=False)
        try:
            if self._transaction:
                self._check_transaction(replies, p.FINISH_TRANSACTION_REPLIES)
            else:
                self._check_finish(replies, keys, args)
        except BaseException:
            if later:  # the read's reply is owed still: nobody will collect it
                link.close()
            raise
        self._read_owed = later
        return _entries(replies[-1]) if read_next and not later else []

    def next_entries(self) -> Entries:
        """The entries of the read ``finish`` sent with ``wait_next_ms`` (none if it sent
        none)."""
        if not self._read_owed:
            return []
        self._read_owed = False
        link = self.link
        assert isinstance(link, SyncLink)
        (reply,) = link.receive(1)
        if isinstance(reply, Exception):
            raise reply
        return _entries(reply)

    @staticmethod
    def _check_transaction(replies: list[Any], stored: int) -> None:
        """Raise the first error among a finish's replies: a command refused when queued (the
        transaction was aborted, nothing of it ran), one that failed inside it, or one after
        it (the reply, the ack on a Cluster)."""
        executed = replies[stored - 1]
        refused = [r for r in replies[:stored] if isinstance(r, Exception)]
        if refused:
            # ``EXECABORT`` says only that one was refused: the refused command says why.
            raise next((r for r in refused if r is not executed), refused[0])
        for reply in [*executed, *replies[stored:]]:
            if isinstance(reply, Exception):
                raise reply

    def _check_finish(self, replies: list[Any], keys: list[Any], args: list[Any]) -> None:
        if isinstance(replies[0], Exception):
            # The server lost its scripts (restarted, flushed, or a replica promoted): store
            # the result again, loading the script (it is idempotent), and surface any other
            # error. (redis-py's clients, for Sentinel and Cluster URLs, say NoScriptError.)
            if not isinstance(replies[0], NoScriptError) and not (
                isinstance(replies[0], ResponseError) and str(replies[0]).startswith("NOSCRIPT")
            ):
                raise replies[0]
            self._finish(keys=keys, args=args)
        for reply in replies[1:]:
            if isinstance(reply, Exception):
                raise reply

    def fail(self, call: CallRef, error: BrassError, read_next: bool = False) -> Entries:
        return self.finish(call, Outcome.failure(error), read_next=read_next)

    def skip(self, call: CallRef, read_next: bool = False) -> Entries:
        """Drop an entry whose call already has its final result, re-sending that result to
        the caller (its worker may have died before replying; callers keep the first reply)."""
        stored = self.redis.get(p.result_key(call.call_id))
        resend = [p.reply_command(call.reply, stored)] if stored is not None and call.reply else []
        return self.discard(call.entry_id, read_next, before=resend)

    def discard(
        self, entry_id: bytes | str, read_next: bool = False, before: list[Any] | None = None
    ) -> Entries:
        """Ack and drop an entry (after the commands ``before``, in the same round trip): one
        that is no call (``dead_letter`` keeps it first), or one already over (``skip``)."""
        commands = [*(before or []), *self._ack_commands(entry_id)]
        if read_next:
            commands.append(self._read_command(">", 1, None))
        replies = self.link.execute(commands)
        return _entries(replies[-1]) if read_next else []

    def dead_letter(self, entry: bytes, reason: str) -> None:
        """Keep an entry that every worker died on, or that is no call (the stream is
        capped)."""
        self.redis.xadd(
            p.dead_letter_stream(self.queue),
            {p.ENTRY_FIELD: entry, b"reason": reason, b"worker": self.worker_id},
            maxlen=p.DEAD_LETTER_MAXLEN,
            approximate=True,
        )

    def _ack_commands(self, entry_id: bytes | str) -> list[tuple[Any, ...]]:
        """Ack and drop an entry."""
        return [("XACK", self.stream, p.GROUP, entry_id), ("XDEL", self.stream, entry_id)]

    # --- presence -----------------------------------------------------------------------

    def beat(self, state: dict[str, Any]) -> None:
        self.redis.set(p.worker_key(self.worker_id), json.dumps(state), ex=p.HEARTBEAT_TTL_S)

    def record_startup_failure(self, state: dict[str, Any]) -> None:
        """Why this worker's service could not start, for the orchestrator to read."""
        self.redis.set(p.worker_key(self.worker_id), json.dumps(state), ex=p.STARTUP_FAILURE_TTL_S)

    def leave(self) -> None:
        self.redis.delete(p.worker_key(self.worker_id))
