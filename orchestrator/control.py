"""The orchestrator's control loop: read the queues, ask the policy (``policy.decide``, a pure
function) how many workers each needs, and ask a backend (``backend.Backend``) to start or
stop them.

Each step reads the registry (which queues are warm) and ``brass:queues`` (which queues calls
were sent to), then each queue's backlog and pending count. Queues nobody has registered for
``QUEUE_PRUNE_AFTER_S``, with nothing waiting and no worker, are pruned from ``brass:queues``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import redis

from brass import core
from brass import protocol as p
from brass.errors import BrassError
from brass.settings import Settings
from orchestrator.acl import ensure_worker_user
from orchestrator.backend import Backend, WorkerHandle, WorkerSpec, mounts_for
from orchestrator.policy import Policy, QueueView, backoff_s, decide

__all__ = ["Orchestrator", "QueueState"]

log = logging.getLogger("brass.orchestrator")

#: How often the control loop looks at the queues.
STEP_INTERVAL_S = 0.25


@dataclass
class QueueState:
    info: p.QueueInfo
    workers: list[WorkerHandle] = field(default_factory=list)
    last_busy: float = field(default_factory=time.monotonic)
    failures: int = 0
    retry_at: float = 0.0
    started_at: float = 0.0


class Orchestrator:
    def __init__(
        self, settings: Settings, backend: Backend, interval_s: float = STEP_INTERVAL_S
    ) -> None:
        self.settings = settings
        self.backend = backend
        self.policy = Policy.from_settings(settings)
        self.interval_s = interval_s
        # Typed Any: redis-py's reply types are unions of every possible shape.
        self.redis: Any = redis.Redis.from_url(settings.redis_url)
        self._prune = self.redis.register_script(p.PRUNE_QUEUE_SCRIPT)
        self.queues: dict[str, QueueState] = {}
        self._adopt()

    def _adopt(self) -> None:
        """Take over the workers the backend still runs (from an earlier orchestrator)."""
        for handle in self.backend.list():
            service, version, bindings = p.parse_queue_name(handle.queue)
            state = self.queues.setdefault(
                handle.queue, QueueState(p.QueueInfo(service, version, bindings))
            )
            state.workers.append(handle)
            log.info("adopted worker %s of %s", handle.worker_id, handle.queue)

    # --- what exists ----------------------------------------------------------------------

    def _wanted_queues(self) -> Iterable[tuple[str, p.QueueInfo, bool]]:
        """Every queue to manage, and whether it should be kept warm."""
        seen = set()
        for name in sorted(n.decode() for n in self.redis.smembers(p.SERVICES_KEY)):
            raw = self.redis.hget(p.service_key(name), "latest")
            if raw is None:
                continue
            latest = int(raw)
            record = self.redis.hget(p.service_key(name), str(latest))
            if record and not core.ServiceRecord.from_json(record).data_resources:
                queue = p.queue_name(name, latest, {})
                seen.add(queue)
                yield queue, p.QueueInfo(name, latest), True
        registered = [
            (queue.decode(), p.QueueInfo.from_json(raw))
            for queue, raw in self.redis.hgetall(p.QUEUES_KEY).items()
            if queue.decode() not in seen
        ]
        pipe = self.redis.pipeline(transaction=False)
        for _, info in registered:
            pipe.hexists(p.service_key(info.service), str(info.version))
        for (queue, info), exists in zip(registered, pipe.execute(), strict=True):
            if exists:
                yield queue, info, False
            else:  # the version was removed: its queue goes, and its workers with it
                self.redis.hdel(p.QUEUES_KEY, queue)

    def _load(self, queue: str) -> tuple[int, int]:
        """(calls waiting for a worker, calls being run) on a queue."""
        stream = p.queue_stream(queue)
        pipe = self.redis.pipeline(transaction=False)
        pipe.xlen(stream)
        pipe.xpending(stream, p.GROUP)
        try:
            length, pending = pipe.execute()
        except redis.ResponseError:  # no group yet: nobody has served it
            return int(self.redis.xlen(stream)), 0
        running = int(pending.get("pending", 0)) if pending else 0
        return max(int(length) - running, 0), running

    # --- one step -------------------------------------------------------------------------

    def step(self) -> None:
        now = time.monotonic()
        cutoff_ms = core.now_ms() - p.QUEUE_PRUNE_AFTER_S * 1000
        wanted = set()
        for queue, info, warm in self._wanted_queues():
            wanted.add(queue)
            state = self.queues.setdefault(queue, QueueState(info))
            self._reap(queue, state, now)
            waiting, running = self._load(queue)
            if waiting or running:
                state.last_busy = now
            elif not warm and not state.workers and 0 < info.seen_ms < cutoff_ms:
                self._prune_queue(queue, cutoff_ms)
                continue
            view = QueueView(
                workers=len(state.workers),
                waiting=waiting,
                running=running,
                warm=warm,
                idle_s=now - state.last_busy,
                since_start_s=now - state.started_at,
                backing_off=now < state.retry_at,
            )
            change = decide(view, self.policy)
            if change > 0:
                self._start(queue, state, now)
            elif change < 0:
                log.info("stopping an idle worker of %s", queue)
                self.backend.stop(state.workers.pop())
                state.last_busy = now
        for queue in [q for q in self.queues if q not in wanted]:
            # An older version nobody calls any more, or a removed one.
            state = self.queues.pop(queue)
            if state.workers:
                log.info("stopping %d workers of %s: not wanted", len(state.workers), queue)
                self.backend.stop_all(state.workers)

    def _prune_queue(self, queue: str, cutoff_ms: int) -> None:
        if self._prune(keys=[p.QUEUES_KEY], args=[queue, cutoff_ms]):
            log.info("pruned %s: unused for %d s", queue, p.QUEUE_PRUNE_AFTER_S)
            self.queues.pop(queue, None)

    def worker_spec(self, queue: str, info: p.QueueInfo) -> WorkerSpec:
        """What the backend needs to start a worker of ``queue``."""
        raw = self.redis.hgetall(p.service_key(info.service))
        record = core.decode_service_hash(info.service, raw).record(info.version)
        return WorkerSpec(
            worker_id=f"w-{os.urandom(4).hex()}",
            queue=queue,
            info=info,
            launch=record.launch,
            mounts=mounts_for(self.settings.data_dir, info.bindings),
            redis_url=ensure_worker_user(self.redis, self.settings.redis_url, queue),
        )

    def _start(self, queue: str, state: QueueState, now: float) -> None:
        state.started_at = now
        try:
            spec = self.worker_spec(queue, state.info)
            log.info("starting worker %s for %s", spec.worker_id, queue)
            state.workers.append(self.backend.start(spec))
        except (BrassError, ValueError) as exc:
            # The version was removed, a bad binding, a launch this backend cannot run.
            self._failed(queue, state, now, str(exc))

    def _failed(self, queue: str, state: QueueState, now: float, reason: str) -> None:
        state.failures += 1
        delay = backoff_s(state.failures)
        state.retry_at = now + delay
        log.warning("a worker of %s failed (%s); retrying in %.0f s", queue, reason, delay)

    def _reap(self, queue: str, state: QueueState, now: float) -> None:
        for handle in list(state.workers):
            if self.backend.alive(handle):
                continue
            state.workers.remove(handle)
            code = self.backend.exit_code(handle)
            if code:
                self._failed(queue, state, now, f"exit code {code}")
            else:
                state.failures = 0

    def run(self, stop: Any) -> None:
        """Step until ``stop.is_set()``; then stop every worker (each drains its call)."""
        try:
            while not stop.is_set():
                try:
                    self.step()
                except redis.ConnectionError as exc:
                    log.warning("orchestrator: %s", exc)
                stop.wait(self.interval_s)
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Stop every worker at once (each drains its call)."""
        handles = [h for s in self.queues.values() for h in s.workers]
        self.backend.stop_all(handles)
        for state in self.queues.values():
            state.workers.clear()
