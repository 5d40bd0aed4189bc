"""A worker's operations on its queue, shared by the service process and its supervisor.

``QueueOps`` holds the call-state scripts (loaded once) and every write a worker makes: start a
call (a typed ``Verdict``), finish it with an ``Outcome``, skip one that is final already,
dead-letter one that keeps killing workers, extend a lease, beat the heartbeat.

Finishing is result first, reply second, ack last: a worker dying in between leaves the call
pending, and its redelivery finds the stored result instead of running it again. (A reply can
be sent twice only in a kill race; callers keep the first.)
"""

from __future__ import annotations

import enum
import json
from dataclasses import dataclass
from typing import Any

import redis
from redis.exceptions import NoScriptError

from brass import core
from brass import protocol as p
from brass.errors import BrassError, CallCancelled
from brass.settings import Settings

__all__ = ["CallRef", "Outcome", "QueueOps", "Verdict"]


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


@dataclass(frozen=True)
class Outcome:
    """How a call ended: msgpack-encoded outputs, or an error body and its HTTP status.
    ``final`` is the status its call record takes."""

    ok: bool
    outputs: bytes | None = None
    error: dict[str, Any] | None = None
    status: int = 200
    final: str = p.DONE

    @classmethod
    def success(cls, outputs: bytes) -> Outcome:
        return cls(True, outputs=outputs)

    @classmethod
    def failure(cls, error: BrassError) -> Outcome:
        # Only a cancellation makes a call "cancelled"; any other error (a service's own
        # Conflict, 409, included) makes it "failed".
        final = p.CANCELLED if isinstance(error, CallCancelled) else p.FAILED
        return cls(False, error=error.to_dict(), status=error.status, final=final)


@dataclass(frozen=True)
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
        self._start = redis.register_script(p.START_SCRIPT)
        self._finish = redis.register_script(p.FINISH_SCRIPT)
        # Loaded now: finishing sends EVALSHA by hand inside a pipeline (a Script object in a
        # pipeline costs a SCRIPT EXISTS round trip per run).
        self._finish.sha = redis.script_load(p.FINISH_SCRIPT)

    # --- reading ------------------------------------------------------------------------

    def ensure_group(self) -> None:
        try:
            self.redis.xgroup_create(self.stream, p.GROUP, id="0", mkstream=True)
        except redis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise

    def read(self, cursor: str, count: int = 1, block_ms: int | None = None) -> Any:
        """``XREADGROUP`` for this worker: ``">"`` new entries, ``"0"`` its own pending."""
        return self.redis.xreadgroup(
            p.GROUP, self.worker_id, {self.stream: cursor}, count=count, block=block_ms
        )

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
    ) -> Any:
        """Store a call's result, send it to its caller, ack and drop its entry: one round
        trip, which with ``read_next`` also takes the next waiting call (returned)."""
        result = p.CallResult(
            call.call_id,
            outcome.ok,
            outputs=outcome.outputs,
            error=outcome.error,
            status=outcome.status,
            worker=self.worker_id,
            attempt=call.attempt,
            elapsed_ms=elapsed_ms,
        ).pack()
        s = self.settings
        ttl = core.result_ttl_s(call.is_async, s.result_ttl_s, s.sync_result_ttl_s)
        keys = [p.call_key(call.call_id), p.result_key(call.call_id)]
        args = [outcome.final, result, ttl, core.now_ms()]
        pipe = self.redis.pipeline(transaction=False)
        pipe.evalsha(self._finish.sha, len(keys), *keys, *args)
        if call.reply:
            pipe.xadd(
                call.reply,
                {p.REPLY_FIELD: result},
                maxlen=p.REPLY_STREAM_MAXLEN,
                approximate=True,
                nomkstream=True,
            )
        self._stage_ack(pipe, call.entry_id, read_next)
        replies = pipe.execute(raise_on_error=False)
        if isinstance(replies[0], Exception):
            # The server lost its scripts (restarted, flushed): store the result again,
            # loading the script (it is idempotent), and surface any other error.
            if not isinstance(replies[0], NoScriptError):
                raise replies[0]
            self._finish(keys=keys, args=args)
        for reply in replies[1:]:
            if isinstance(reply, Exception):
                raise reply
        return replies[-1] if read_next else None

    def fail(self, call: CallRef, error: BrassError, read_next: bool = False) -> Any:
        return self.finish(call, Outcome.failure(error), read_next=read_next)

    def skip(self, call: CallRef, read_next: bool = False) -> Any:
        """Drop an entry whose call already has its final result, re-sending that result to
        the caller (its worker may have died before replying; callers keep the first reply)."""
        stored = self.redis.get(p.result_key(call.call_id))
        pipe = self.redis.pipeline(transaction=False)
        if stored is not None and call.reply:
            pipe.xadd(
                call.reply,
                {p.REPLY_FIELD: stored},
                maxlen=p.REPLY_STREAM_MAXLEN,
                approximate=True,
                nomkstream=True,
            )
        self._stage_ack(pipe, call.entry_id, read_next)
        replies = pipe.execute()
        return replies[-1] if read_next else None

    def dead_letter(self, entry: bytes, reason: str) -> None:
        """Keep an entry that every worker died on (the stream is capped)."""
        self.redis.xadd(
            p.dead_letter_stream(self.queue),
            {p.ENTRY_FIELD: entry, b"reason": reason, b"worker": self.worker_id},
            maxlen=p.DEAD_LETTER_MAXLEN,
            approximate=True,
        )

    def _stage_ack(self, pipe: Any, entry_id: str, read_next: bool) -> None:
        pipe.xack(self.stream, p.GROUP, entry_id)
        pipe.xdel(self.stream, entry_id)
        if read_next:
            pipe.xreadgroup(p.GROUP, self.worker_id, {self.stream: ">"}, count=1)

    # --- presence -----------------------------------------------------------------------

    def beat(self, state: dict[str, Any]) -> None:
        self.redis.set(p.worker_key(self.worker_id), json.dumps(state), ex=p.HEARTBEAT_TTL_S)

    def record_startup_failure(self, state: dict[str, Any]) -> None:
        """Why this worker's service could not start, for the orchestrator to read."""
        self.redis.set(p.worker_key(self.worker_id), json.dumps(state), ex=p.STARTUP_FAILURE_TTL_S)

    def leave(self) -> None:
        self.redis.delete(p.worker_key(self.worker_id))
