"""The worker: takes calls from one queue and runs them in its service process.

One worker serves one queue (service, version, dataset bindings). It reads with
``XREADGROUP``; while a call runs it extends its lease (``XCLAIM ... JUSTID`` resets the idle
time), polls for cancellation and beats its heartbeat; when idle it reclaims calls whose
lease lapsed (``XAUTOCLAIM``) because their worker died. A call delivered more than
``max_deliveries`` times goes to the dead-letter stream and its caller gets ``WorkerLost``.

SIGTERM or SIGINT: stop taking calls, finish the current one, run ``@shutdown``, exit.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import time
from collections.abc import Mapping
from pathlib import Path
from types import FrameType
from typing import Any

import redis

from brass import protocol as p
from brass.datasets import version_dir
from brass.errors import (
    CallCancelled,
    DeadlineExceeded,
    ServiceNotFound,
    VersionNotFound,
    WorkerLost,
)
from brass.names import parse_ref
from brass.settings import Settings
from brass_worker.executor import Executor, Outcome

__all__ = ["Worker"]

log = logging.getLogger("brass.worker")


def _now_ms() -> int:
    return int(time.time() * 1000)


class Worker:
    def __init__(
        self,
        settings: Settings,
        service: str,
        version: int,
        bindings: Mapping[str, str],
        mounts: Mapping[str, str] | None = None,
        *,
        burst: bool = False,
        worker_id: str | None = None,
    ) -> None:
        self.settings = settings
        self.service = service
        self.version = version
        self.bindings = dict(bindings)
        self.queue = p.queue_name(service, version, self.bindings)
        self.stream = p.queue_stream(self.queue)
        self.burst = burst
        self.id = worker_id or f"{socket.gethostname()}-{os.getpid()}-{os.urandom(2).hex()}"
        # Typed Any: redis-py's reply types are unions of every possible shape.
        self.redis: Any = redis.Redis.from_url(settings.redis_url)
        self.mounts = self._mounts(mounts or {})
        self.stopping = False
        self.current: str | None = None
        self._last_beat = 0.0
        self._last_reclaim = 0.0
        self._start = self.redis.register_script(p.START_SCRIPT)
        self._finish = self.redis.register_script(p.FINISH_SCRIPT)

    # --- setup ----------------------------------------------------------------------------

    def _mounts(self, given: Mapping[str, str]) -> dict[str, dict[str, str]]:
        mounts = {}
        for resource, ref in self.bindings.items():
            name, version = parse_ref(ref, resource)
            if version is None:
                raise ValueError(f"binding {resource}={ref} must name a dataset version")
            path = given.get(resource) or str(version_dir(self.settings.data_dir, name, version))
            if not Path(path).is_dir():
                raise FileNotFoundError(f"dataset {ref} for {resource!r} is not at {path}")
            mounts[resource] = {"path": path, "mode": "r", "dataset": ref}
        return mounts

    def _record(self) -> dict[str, Any]:
        raw = self.redis.hget(p.service_key(self.service), str(self.version))
        if raw is None:
            if not self.redis.exists(p.service_key(self.service)):
                raise ServiceNotFound(f"no service {self.service!r} is loaded")
            raise VersionNotFound(f"{self.service} has no version {self.version}")
        record: dict[str, Any] = json.loads(raw)
        return record

    def _ensure_group(self) -> None:
        try:
            self.redis.xgroup_create(self.stream, p.GROUP, id="0", mkstream=True)
        except redis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise

    # --- main loop ------------------------------------------------------------------------

    def run(self) -> None:
        record = self._record()
        self._ensure_group()
        context = {
            "redis_url": self.settings.redis_url,
            "call_timeout_s": self.settings.call_timeout_s,
            "result_ttl_s": self.settings.sync_result_ttl_s,
        }
        self.executor = Executor(
            record["start"], self.mounts, debug=self.settings.debug, context=context
        )
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            self.executor.start()
            log.info("worker %s serving %s", self.id, self.queue)
            self._beat(force=True)
            self._loop()
        finally:
            self.executor.shutdown()
            self.redis.delete(p.worker_key(self.id))
            for s, handler in previous.items():
                signal.signal(s, handler)
            log.info("worker %s stopped", self.id)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.stopping = True

    def _loop(self) -> None:
        block_ms = 200 if self.burst else 1000
        while not self.stopping:
            self._beat()
            if self._reclaim():
                continue
            reply = self.redis.xreadgroup(
                p.GROUP, self.id, {self.stream: ">"}, count=1, block=block_ms
            )
            if not reply:
                if self.burst and not self._has_pending():
                    return
                continue
            for entry_id, fields in reply[0][1]:
                self._handle(entry_id, fields, attempt=1)

    def _has_pending(self) -> bool:
        info = self.redis.xpending(self.stream, p.GROUP)
        return bool(info and info.get("pending"))

    def _reclaim(self) -> bool:
        """Take over one call whose worker stopped extending its lease; True if one ran."""
        now = time.monotonic()
        if now - self._last_reclaim < self.settings.lease_ms / 2000:
            return False
        self._last_reclaim = now
        _, claimed, *_ = self.redis.xautoclaim(
            self.stream, p.GROUP, self.id, min_idle_time=self.settings.lease_ms, count=1
        )
        for entry_id, fields in claimed:
            if not fields:
                continue
            pending = self.redis.xpending_range(self.stream, p.GROUP, entry_id, entry_id, 1)
            attempt = int(pending[0]["times_delivered"]) if pending else 2
            log.warning("reclaimed %s (delivery %d)", entry_id, attempt)
            self._handle(entry_id, fields, attempt=attempt)
            return True
        return False

    # --- one call -------------------------------------------------------------------------

    def _handle(self, entry_id: bytes, fields: Mapping[bytes, bytes], attempt: int) -> None:
        envelope = p.CallEnvelope.unpack(fields[p.ENTRY_FIELD])
        envelope.attempt = attempt
        call = p.call_key(envelope.id)
        if attempt > self.settings.max_deliveries:
            self._dead_letter(entry_id, envelope, fields)
            return
        verdict = self._start(keys=[call], args=[self.id, attempt, _now_ms()])
        verdict = verdict.decode() if isinstance(verdict, bytes) else str(verdict)
        if verdict != "run":
            self._skip(entry_id, envelope, verdict)
            return
        if _now_ms() >= envelope.deadline_ms:
            err = DeadlineExceeded(f"{envelope.method} reached its deadline before it started")
            self._finish_call(entry_id, envelope, (False, err.to_dict(), err.status))
            return
        self.current = envelope.id
        started = time.monotonic()
        lease = _Lease(self, entry_id, call)
        outcome = self.executor.run(
            envelope.id,
            envelope.method,
            envelope.inputs,
            envelope.deadline_ms,
            tick=lease.tick,
            on_progress=lease.progress,
        )
        self.current = None
        self._finish_call(entry_id, envelope, outcome, (time.monotonic() - started) * 1000)

    def _finish_call(
        self, entry_id: bytes, envelope: p.CallEnvelope, outcome: Outcome, elapsed_ms: float = 0.0
    ) -> None:
        ok, payload, status = outcome
        result = p.CallResult(
            envelope.id,
            ok,
            outputs=payload if ok else None,
            error=None if ok else payload,
            status=status,
            worker=self.id,
            attempt=envelope.attempt,
            elapsed_ms=elapsed_ms,
        ).pack()
        ttl = self.settings.result_ttl_s if envelope.tracked else self.settings.sync_result_ttl_s
        final = p.DONE if ok else (p.CANCELLED if status == 409 else p.FAILED)
        pipe = self.redis.pipeline(transaction=False)
        # Result first, reply second, ack last: a worker dying in between leaves the call
        # pending, and its redelivery finds the stored result instead of running it again.
        self._finish(
            keys=[p.call_key(envelope.id), p.result_key(envelope.id)],
            args=[final, result, ttl, _now_ms()],
            client=pipe,
        )
        if envelope.reply:
            pipe.xadd(
                envelope.reply,
                {p.REPLY_FIELD: result},
                maxlen=p.REPLY_STREAM_MAXLEN,
                approximate=True,
            )
        pipe.xack(self.stream, p.GROUP, entry_id)
        pipe.xdel(self.stream, entry_id)
        pipe.execute()

    def _skip(self, entry_id: bytes, envelope: p.CallEnvelope, verdict: str) -> None:
        """A call this worker must not run: finished already, cancelled, or withdrawn."""
        if verdict == p.CANCELLED:  # cancel asked while a worker that since died ran it
            err = CallCancelled(f"{envelope.method} was cancelled")
            self._finish_call(entry_id, envelope, (False, err.to_dict(), err.status))
            return
        stored = self.redis.get(p.result_key(envelope.id))
        pipe = self.redis.pipeline(transaction=False)
        if stored is not None and envelope.reply:  # its worker died before replying
            pipe.xadd(
                envelope.reply,
                {p.REPLY_FIELD: stored},
                maxlen=p.REPLY_STREAM_MAXLEN,
                approximate=True,
            )
        pipe.xack(self.stream, p.GROUP, entry_id)
        pipe.xdel(self.stream, entry_id)
        pipe.execute()

    def _dead_letter(
        self, entry_id: bytes, envelope: p.CallEnvelope, fields: Mapping[bytes, bytes]
    ) -> None:
        reason = (
            f"every worker that took this call died: delivered {envelope.attempt - 1} "
            f"times (the limit is {self.settings.max_deliveries})"
        )
        log.error("dead-lettering %s: %s", envelope.id, reason)
        self.redis.xadd(
            p.dead_letter_stream(self.queue),
            {p.ENTRY_FIELD: fields[p.ENTRY_FIELD], b"reason": reason, b"worker": self.id},
        )
        err = WorkerLost(reason, deliveries=envelope.attempt - 1)
        self._finish_call(entry_id, envelope, (False, err.to_dict(), err.status))

    # --- liveness -------------------------------------------------------------------------

    def _beat(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_beat < p.HEARTBEAT_INTERVAL_S:
            return
        self._last_beat = now
        state = {
            "queue": self.queue,
            "call": self.current,
            "pid": os.getpid(),
            "stopping": self.stopping,
        }
        self.redis.set(p.worker_key(self.id), json.dumps(state), ex=p.HEARTBEAT_TTL_S)


class _Lease:
    """Polled while a call runs: extends the lease, beats, and watches for cancellation."""

    def __init__(self, worker: Worker, entry_id: bytes, call: str) -> None:
        self.worker = worker
        self.entry_id = entry_id
        self.call = call
        self.last_extend = time.monotonic()
        self.extend_every_s = worker.settings.lease_ms / 3000

    def tick(self) -> str | None:
        w = self.worker
        now = time.monotonic()
        if now - self.last_extend >= self.extend_every_s:
            w.redis.xclaim(w.stream, p.GROUP, w.id, 0, [self.entry_id], justid=True)
            self.last_extend = now
        w._beat()
        return "cancel" if w.redis.hget(self.call, "cancel") else None

    def progress(self, fraction: float, message: str | None) -> None:
        self.worker.redis.hset(self.call, mapping={"progress": fraction, "message": message or ""})
