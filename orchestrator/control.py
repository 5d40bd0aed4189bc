"""The orchestrator's control loop: read the queues, decide how many workers each needs, and
ask a backend to start or stop them.

Policy (per queue): at least ``min_workers`` for the latest version of a service that has no
data resources, or for a queue that has been used; one more worker whenever calls wait with
no free worker (up to ``max_workers``); one fewer after ``idle_timeout_s`` without calls.
A worker that keeps failing to start is retried with a growing back-off.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import redis

from brass import protocol as p
from brass.settings import Settings

__all__ = ["Backend", "Orchestrator", "QueueState"]

log = logging.getLogger("brass.orchestrator")


class Backend(Protocol):
    def start(self, queue: p.QueueInfo) -> Any: ...

    def stop(self, handle: Any) -> None: ...

    def alive(self, handle: Any) -> bool: ...

    def exit_code(self, handle: Any) -> int | None: ...


@dataclass
class QueueState:
    info: p.QueueInfo
    workers: list[Any] = field(default_factory=list)
    last_busy: float = field(default_factory=time.monotonic)
    failures: int = 0
    retry_at: float = 0.0
    started_at: float = 0.0


class Orchestrator:
    def __init__(self, settings: Settings, backend: Backend, interval_s: float = 0.25) -> None:
        self.settings = settings
        self.backend = backend
        self.interval_s = interval_s
        # Typed Any: redis-py's reply types are unions of every possible shape.
        self.redis: Any = redis.Redis.from_url(settings.redis_url)
        self.queues: dict[str, QueueState] = {}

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
            if record and not json.loads(record)["spec"].get("data_resources"):
                queue = p.queue_name(name, latest, {})
                seen.add(queue)
                yield queue, p.QueueInfo(name, latest), True
        for queue, raw in self.redis.hgetall(p.QUEUES_KEY).items():
            name = queue.decode()
            if name not in seen:
                info = p.QueueInfo(**json.loads(raw))
                yield name, info, False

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
        for queue, info, warm in self._wanted_queues():
            state = self.queues.setdefault(queue, QueueState(info))
            self._reap(queue, state, now)
            waiting, running = self._load(queue)
            if waiting or running:
                state.last_busy = now
            count = len(state.workers)
            floor = self.settings.min_workers if (warm or waiting or running) else 0
            # A worker just started takes a moment to reach the queue: give it that moment.
            settling = now - state.started_at < 2.0
            if count < floor or (waiting and not settling and count < self.settings.max_workers):
                self._start(queue, state, now)
            elif (
                count > floor
                and not waiting
                and not running
                and now - state.last_busy > self.settings.idle_timeout_s
            ):
                log.info("stopping an idle worker of %s", queue)
                self.backend.stop(state.workers.pop())
                state.last_busy = now

    def _start(self, queue: str, state: QueueState, now: float) -> None:
        if now < state.retry_at:
            return
        log.info("starting a worker for %s", queue)
        state.workers.append(self.backend.start(state.info))
        state.started_at = now

    def _reap(self, queue: str, state: QueueState, now: float) -> None:
        for handle in list(state.workers):
            if self.backend.alive(handle):
                continue
            state.workers.remove(handle)
            code = self.backend.exit_code(handle)
            if code:
                state.failures += 1
                delay = min(2.0**state.failures, 60.0)
                state.retry_at = now + delay
                log.warning(
                    "a worker of %s exited with code %s; retrying in %.0f s", queue, code, delay
                )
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
        handles = [h for s in self.queues.values() for h in s.workers]
        stop_all = getattr(self.backend, "stop_all", None)
        if stop_all is not None:
            stop_all(handles)  # all drain at once
        else:
            for handle in handles:
                self.backend.stop(handle)
        for state in self.queues.values():
            state.workers.clear()
