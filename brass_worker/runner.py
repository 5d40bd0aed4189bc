"""The service process: holds the ``Service`` instance and serves the queue itself.

It reads calls (``XREADGROUP``), starts them (the start script), runs them and stores their
results, so a call costs no hop through another process. Its supervisor (``worker.py``)
watches the shared ``CallSlot``: it extends leases, beats the heartbeat, and kills this
process when a call passes its deadline or is cancelled.
"""

from __future__ import annotations

import logging
import signal
import time
import traceback
from collections.abc import Mapping
from typing import Any

import redis

from brass import codecs
from brass import protocol as p
from brass.context import ClusterContext, set_cluster
from brass.errors import (
    BrassError,
    CallCancelled,
    DeadlineExceeded,
    InputError,
    ServiceError,
    WorkerLost,
)
from brass.lifecycle import die_with_parent
from brass.loading import load_class
from brass.service import DataResource, Service, shutdown_hooks, spec_of, startup_hooks
from brass.settings import Settings
from brass.spec import ServiceSpec
from brass_worker.queue import Outcome, finish_call, now_ms, skip_call
from brass_worker.slot import CallSlot

__all__ = ["Runner", "runner_main"]

log = logging.getLogger("brass.worker")
_IDLE_BLOCK_MS = 500


def _error_outcome(error: BrassError) -> Outcome:
    return False, error.to_dict(), error.status


def service_error(exc: BaseException, debug: bool) -> ServiceError:
    details: dict[str, Any] = {"exception": type(exc).__name__}
    if debug:
        details["traceback"] = traceback.format_exc()
    return ServiceError(f"{type(exc).__name__}: {exc}", **details)


class ServiceHost:
    """The service instance and how to run one of its methods on encoded inputs."""

    def __init__(self, start: Mapping[str, Any], mounts: Mapping[str, Any], debug: bool) -> None:
        self.debug = debug
        self.cls = load_class(start)
        self.spec = ServiceSpec.parse(spec_of(self.cls))
        resources = {
            name: DataResource(name, m["path"], m.get("mode", "r"), m.get("dataset", ""))
            for name, m in mounts.items()
        }
        self.instance: Service = self.cls(resources)

    def run_hooks(self, hooks: list[str]) -> None:
        for name in hooks:
            getattr(self.instance, name)()

    def call(self, method_name: str, raw_inputs: bytes) -> Outcome:
        try:
            method = self.spec.method(method_name)
            inputs = method.validate_inputs(codecs.decode(raw_inputs, codecs.MSGPACK))
        except BrassError as exc:
            return _error_outcome(exc)
        try:
            returned = getattr(self.instance, method_name)(**inputs)
        except BrassError as exc:  # a service may raise Brass errors on purpose (400, 404)
            return _error_outcome(exc)
        except Exception as exc:
            return _error_outcome(service_error(exc, self.debug))
        try:
            outputs = method.outputs_from_return(returned)
            return True, codecs.encode(outputs, codecs.MSGPACK), 200
        except InputError as exc:
            return _error_outcome(ServiceError(f"the service returned a bad {exc.message}"))
        except Exception as exc:
            return _error_outcome(service_error(exc, self.debug))


class Runner:
    def __init__(
        self,
        settings: Settings,
        worker_id: str,
        queue: str,
        host: ServiceHost,
        slot: CallSlot,
        burst: bool,
    ) -> None:
        self.settings = settings
        self.id = worker_id
        self.queue = queue
        self.stream = p.queue_stream(queue)
        self.host = host
        self.slot = slot
        self.burst = burst
        self.redis: Any = redis.Redis.from_url(settings.redis_url)
        self._start = self.redis.register_script(p.START_SCRIPT)
        self._finish = self.redis.register_script(p.FINISH_SCRIPT)
        self._finish.sha = self.redis.script_load(p.FINISH_SCRIPT)
        self._last_reclaim = 0.0
        self._progress_call: str | None = None
        self._progress_attempt = 1
        self._marked: set[str] = set()
        host.instance._progress = self._report_progress

    def _report_progress(self, fraction: float, message: str | None) -> None:
        call = self._progress_call
        if call is None:
            return
        if call not in self._marked:
            # A call that reports progress is visibly running: mark it now, not at the
            # supervisor's next tick (starting twice is harmless).
            self._start(keys=[p.call_key(call)], args=[self.id, self._progress_attempt, now_ms()])
            self._marked = {call}
        self.redis.hset(p.call_key(call), mapping={"progress": fraction, "message": message or ""})

    # --- the loop -----------------------------------------------------------------------

    def serve(self) -> None:
        # Calls this consumer took but did not finish (its previous process was killed while
        # running them, e.g. just after finishing a call that then passed its deadline).
        own = self.redis.xreadgroup(p.GROUP, self.id, {self.stream: "0"}, count=100)
        for entry_id, fields in own[0][1] if own else []:
            if fields:
                self._take(entry_id, fields, self._deliveries(entry_id), read_next=False)
        pending: Any = None
        while not self.slot.stopping:
            if not pending or not pending[0][1]:
                if self._reclaim():
                    continue
                pending = self.redis.xreadgroup(
                    p.GROUP, self.id, {self.stream: ">"}, count=1, block=_IDLE_BLOCK_MS
                )
                if not pending:
                    if self.burst and not self._has_pending():
                        return
                    continue
            entry_id, fields = pending[0][1][0]
            pending = self._take(entry_id, fields, 1)

    def _deliveries(self, entry_id: bytes) -> int:
        info = self.redis.xpending_range(self.stream, p.GROUP, entry_id, entry_id, 1)
        return int(info[0]["times_delivered"]) if info else 2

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
            if fields:
                attempt = self._deliveries(entry_id)
                log.warning("reclaimed %s (delivery %d)", entry_id, attempt)
                self._take(entry_id, fields, attempt, read_next=False)
                return True
        return False

    # --- one call -------------------------------------------------------------------------

    def _take(
        self, entry_id: bytes, fields: Mapping[bytes, bytes], attempt: int, read_next: bool = True
    ) -> Any:
        """Run one entry; returns the next entry if the finishing round trip fetched one."""
        envelope = p.CallEnvelope.unpack(fields[p.ENTRY_FIELD])
        envelope.attempt = attempt
        next_reader = self.id if read_next and not self.slot.stopping else None
        if attempt > self.settings.max_deliveries:
            return self._dead_letter(entry_id, envelope, fields, next_reader)
        if attempt > 1:
            # A redelivery: its call may have finished, or be cancelled, already. (A first
            # delivery is marked running by the supervisor once it has run for a tick.)
            verdict = self._start(keys=[p.call_key(envelope.id)], args=[self.id, attempt, now_ms()])
            verdict = verdict.decode() if isinstance(verdict, bytes) else str(verdict)
            if verdict != "run":
                return self._skip(entry_id, envelope, verdict, next_reader)
        if now_ms() >= envelope.deadline_ms:
            err = DeadlineExceeded(f"{envelope.method} reached its deadline before it started")
            return self._finish_call(entry_id, envelope, _error_outcome(err), 0.0, next_reader)
        self.slot.begin(
            envelope.id,
            entry_id.decode(),
            envelope.method,
            envelope.reply,
            attempt,
            envelope.tracked,
            envelope.deadline_ms,
        )
        self._progress_call = envelope.id if envelope.tracked else None
        self._progress_attempt = attempt
        began = time.perf_counter()
        outcome = self.host.call(envelope.method, envelope.inputs)
        elapsed_ms = (time.perf_counter() - began) * 1000
        if self.slot.stopping:  # draining: take no next call with this one's result
            next_reader = None
        self._progress_call = None
        following = self._finish_call(entry_id, envelope, outcome, elapsed_ms, next_reader)
        self.slot.end()
        return following

    def _finish_call(
        self,
        entry_id: bytes,
        envelope: p.CallEnvelope,
        outcome: Outcome,
        elapsed_ms: float,
        read_next: str | None,
    ) -> Any:
        return finish_call(
            self.redis,
            self._finish,
            self.settings,
            self.stream,
            entry_id,
            envelope.id,
            envelope.reply,
            envelope.tracked,
            envelope.attempt,
            outcome,
            self.id,
            elapsed_ms,
            read_next,
        )

    def _skip(
        self, entry_id: bytes, envelope: p.CallEnvelope, verdict: str, read_next: str | None
    ) -> Any:
        """A call this worker must not run: finished already, cancelled, or withdrawn."""
        if verdict == p.CANCELLED:  # cancel asked while a worker that since died ran it
            err = CallCancelled(f"{envelope.method} was cancelled")
            return self._finish_call(entry_id, envelope, _error_outcome(err), 0.0, read_next)
        return skip_call(self.redis, self.stream, entry_id, envelope.id, envelope.reply, read_next)

    def _dead_letter(
        self,
        entry_id: bytes,
        envelope: p.CallEnvelope,
        fields: Mapping[bytes, bytes],
        read_next: str | None,
    ) -> Any:
        deliveries = envelope.attempt - 1
        reason = (
            f"every worker that took this call died: delivered {deliveries} times "
            f"(the limit is {self.settings.max_deliveries})"
        )
        log.error("dead-lettering %s: %s", envelope.id, reason)
        self.redis.xadd(
            p.dead_letter_stream(self.queue),
            {p.ENTRY_FIELD: fields[p.ENTRY_FIELD], b"reason": reason, b"worker": self.id},
        )
        err = WorkerLost(reason, deliveries=deliveries)
        return self._finish_call(entry_id, envelope, _error_outcome(err), 0.0, read_next)


def runner_main(
    settings: Settings,
    worker_id: str,
    queue: str,
    start: Mapping[str, Any],
    mounts: Mapping[str, Any],
    slot: CallSlot,
    ready: Any,
    burst: bool,
) -> None:
    """Entry point of the service process (spawned by the supervisor)."""
    # The supervisor handles SIGINT/SIGTERM (drain) and tells this process through the slot.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent(signal.SIGKILL)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        host = ServiceHost(start, mounts, settings.debug)
        name, version, _ = p.parse_queue_name(queue)
        host.instance.service_ref = f"{name}@{version}"
        host.run_hooks(startup_hooks(host.cls))
    except Exception as exc:
        ready.send(("startup_failed", service_error(exc, True).to_dict()))
        return
    set_cluster(
        ClusterContext(settings.redis_url, settings.call_timeout_s, settings.sync_result_ttl_s)
    )
    runner = Runner(settings, worker_id, queue, host, slot, burst)
    ready.send(("ready", None))
    try:
        runner.serve()
    finally:
        host.run_hooks(shutdown_hooks(host.cls))
