"""The orchestrator's control loop: read the queues, ask the policy (``policy.decide``, a pure
function) how many workers each needs, and ask a backend (``backend.Backend``) to start or
stop them.

Each step (every ``STEP_INTERVAL_S``) reads the registry, the scaling limits and
``brass:queues`` (which queues calls were sent to), each queue's backlog and pending count,
and the heartbeats of its workers (a worker is *starting* until its first heartbeat, then
*ready*). Then per queue:

- dead workers are reaped, and the calls they held are queued again at once
  (``REQUEUE_SCRIPT``: redelivery within a step, not after the lease, which stays the fallback
  for workers no orchestrator watches). One that never became ready is a failed start (its
  reason is in its heartbeat key), and the queue backs off (1, 2, 4 ... 60 s); when no worker
  of it is ready, the queue is marked unavailable, its waiting calls fail with
  ``ServiceUnavailable`` and gateways refuse new ones at once, until a start succeeds. A ready
  worker that dies is replaced in the same step, without a back-off;
- workers are started or stopped to reach the policy's number. A stop never blocks the loop:
  the worker drains (it finishes its call and takes no other), it no longer counts as
  capacity, and the backend kills it only once what was left of its call's deadline has
  passed. Over a ``ReplicaBackend`` (Swarm) the number is handed to the engine instead, and
  its workers are read from the engine's listing each step (those it is stopping drain);
- consumers of workers that are gone leave the group once nothing is pending for them.

The step's view and decisions go to ``brass:orchestrator:status`` (``GET /status``,
``GET /metrics``, ``brass status``). A backend error backs off that queue and the loop goes on;
Redis away (restarting) skips steps until it is back, and a restarted Redis gets its ACL users
again. Queues nobody has registered for ``QUEUE_PRUNE_AFTER_S``, with nothing waiting and no
worker, are pruned from ``brass:queues``.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import redis

from brass import core, valkey
from brass import protocol as p
from brass.errors import BrassError, ServiceNotFound, ServiceUnavailable
from brass.link import VALKEY_AWAY
from brass.settings import Settings
from brass_worker.queue import CallRef, QueueOps
from orchestrator.acl import AclUsers
from orchestrator.backend import Backend, ReplicaBackend, WorkerHandle, WorkerSpec, mounts_for
from orchestrator.policy import Decision, Policy, QueueView, backoff_s, decide, need

__all__ = ["Orchestrator", "QueueState", "Worker"]

log = logging.getLogger("brass.orchestrator")

#: How often the control loop looks at the queues.
STEP_INTERVAL_S = 0.1
#: A draining worker is killed this long after its call's deadline (or at once when idle,
#: after this long for its ``@shutdown``).
STOP_MARGIN_S = 10.0
#: How often consumers of departed workers are looked for.
CONSUMER_SWEEP_S = 5.0
#: Calls of one departed worker queued again at once (a worker holds one; more is a bug).
REQUEUE_BATCH = 100


@dataclass
class Worker:
    handle: WorkerHandle
    started_at: float
    ready: bool = False
    #: What its last heartbeat said (its call, the call's deadline, counters).
    beat: dict[str, Any] = field(default_factory=dict)

    @property
    def id(self) -> str:
        return self.handle.worker_id


@dataclass
class QueueState:
    info: p.QueueInfo
    workers: list[Worker] = field(default_factory=list)
    draining: list[Worker] = field(default_factory=list)
    last_busy: float = field(default_factory=time.monotonic)
    #: (time, need) of recent steps: the policy's stabilisation window.
    needs: deque[tuple[float, int]] = field(default_factory=deque)
    failures: int = 0
    retry_at: float = 0.0
    #: Why the service cannot start (an error dict), while no worker of it is ready.
    unavailable: dict[str, Any] | None = None
    decision: Decision = field(default_factory=lambda: Decision(0, "new"))
    view: QueueView | None = None
    redeliveries: int = 0
    #: The replica count last handed to a ``ReplicaBackend`` (None: not yet, this run).
    replicas: int | None = None

    @property
    def ready(self) -> int:
        return sum(w.ready for w in self.workers)


class Orchestrator:
    def __init__(
        self,
        settings: Settings,
        backend: Backend | ReplicaBackend,
        interval_s: float = STEP_INTERVAL_S,
    ) -> None:
        self.settings = settings
        self.backend = backend
        self.policy = Policy.from_settings(settings)
        self.interval_s = interval_s
        # Typed Any: redis-py's reply types are unions of every possible shape.
        self.redis: Any = valkey.connect(settings.redis_url)
        self.users = AclUsers(self.redis, settings.redis_url)
        self._prune = self.redis.register_script(p.PRUNE_QUEUE_SCRIPT)
        self._requeue = self.redis.register_script(p.REQUEUE_SCRIPT)
        self.queues: dict[str, QueueState] = {}
        self._run_id = ""
        self._next_check = 0.0
        self._swept_at = 0.0
        #: A replica backend's workers by queue, as listed this step.
        self._listed: dict[str, list[WorkerHandle]] = {}
        self._adopt()
        self._recall_unavailable()

    def _adopt(self) -> None:
        """Take over the workers the backend still runs (from an earlier orchestrator)."""
        now = time.monotonic()
        for handle in self.backend.list():
            service, version, bindings = p.parse_queue_name(handle.queue)
            state = self.queues.setdefault(
                handle.queue, QueueState(p.QueueInfo(service, version, bindings))
            )
            state.workers.append(Worker(handle, now))
            log.info("adopted worker %s of %s", handle.worker_id, handle.queue)

    def _recall_unavailable(self) -> None:
        """Queues an earlier orchestrator found unable to start stay so until a start works."""
        for queue, raw in self.redis.hgetall(p.UNAVAILABLE_KEY).items():
            described = _json(raw)
            name = queue.decode()
            try:
                service, version, bindings = p.parse_queue_name(name)
            except ValueError:
                continue
            state = self.queues.setdefault(
                name, QueueState(p.QueueInfo(service, version, bindings))
            )
            state.unavailable, state.failures = described, 1

    # --- what exists ----------------------------------------------------------------------

    def _wanted_queues(self) -> Iterable[tuple[str, p.QueueInfo, bool]]:
        """Every queue to manage, and whether its minimum applies (the unbound queue of a
        service's latest version)."""
        seen = set()
        names = sorted(n.decode() for n in self.redis.smembers(p.SERVICES_KEY))
        pipe = self.redis.pipeline(transaction=False)
        for name in names:
            pipe.hgetall(p.service_key(name))
        for name, raw in zip(names, pipe.execute(), strict=True):
            try:
                entry = core.decode_service_hash(name, raw)
            except ServiceNotFound:  # every version removed
                continue
            latest = entry.version()
            if not entry.records[latest].data_resources:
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

    def _read_beats(self) -> None:
        """Every worker's heartbeat, in one round trip: who is ready, and with which call."""
        everyone = [w for s in self.queues.values() for w in (*s.workers, *s.draining)]
        if not everyone:
            return
        pipe = self.redis.pipeline(transaction=False)
        for worker in everyone:
            pipe.get(p.worker_key(worker.id))
        for worker, raw in zip(everyone, pipe.execute(), strict=True):
            beat = _json(raw)
            if beat and "startup_failed" not in beat:
                worker.ready = True
                worker.beat = beat

    def _check_server(self) -> None:
        """A restarted Valkey lost its ACL users (they live in memory), and a replica that
        became the primary, or a Cluster node back, may never have had them: make them again.
        Several servers are looked at once a second, not every step."""
        now = time.monotonic()
        if self.users.several and now < self._next_check:
            return
        self._next_check = now + 1.0
        identity = self.users.identity()
        if self._run_id and identity != self._run_id:
            log.warning("Valkey's servers changed (%s): restoring its users", identity)
            if not self.users.restore():
                return  # a server there was skipped: again at the next check
        self._run_id = identity

    # --- one step -------------------------------------------------------------------------

    def step(self) -> None:
        self._check_server()
        now = time.monotonic()
        cutoff_ms = core.now_ms() - p.QUEUE_PRUNE_AFTER_S * 1000
        scaling = self.redis.hgetall(p.SCALING_KEY)
        if isinstance(self.backend, ReplicaBackend):
            self._listed = {}
            for handle in self.backend.list():
                self._listed.setdefault(handle.queue, []).append(handle)
            for queue in self._listed:
                if queue not in self.queues:  # replicas of a queue this run has not seen
                    service, version, bindings = p.parse_queue_name(queue)
                    self.queues[queue] = QueueState(p.QueueInfo(service, version, bindings))
            for queue, state in self.queues.items():
                self._sync(state, self._listed.get(queue, []), now)
        self._read_beats()
        wanted = set()
        for queue, info, keeps_minimum in self._wanted_queues():
            wanted.add(queue)
            state = self.queues.setdefault(queue, QueueState(info))
            state.info = info
            try:
                self._step_queue(queue, state, now, scaling, keeps_minimum, cutoff_ms)
            except VALKEY_AWAY:
                raise
            except Exception as exc:  # a backend that failed: this queue backs off
                log.exception("orchestrating %s", queue)
                self._failed(queue, state, now, _backend_error(exc))
        for queue in [q for q in self.queues if q not in wanted]:
            # An older version nobody calls any more, or a removed one.
            state = self.queues[queue]
            self._reap(queue, state, now)
            if isinstance(self.backend, ReplicaBackend):
                if state.replicas != 0:
                    log.info("scaling %s to zero: not wanted", queue)
                self._set_replicas(queue, state, 0)
            elif state.workers:
                log.info("stopping %d workers of %s: not wanted", len(state.workers), queue)
                for worker in list(state.workers):
                    self._stop(state, worker)
            if state.unavailable is not None:
                self._set_available(queue, state, "not wanted any more")
            if not state.draining and not state.workers:
                self.queues.pop(queue)
        if now - self._swept_at >= CONSUMER_SWEEP_S:
            self._swept_at = now
            self._sweep_consumers()
        self._publish()

    def _step_queue(
        self,
        queue: str,
        state: QueueState,
        now: float,
        scaling: dict[bytes, bytes],
        keeps_minimum: bool,
        cutoff_ms: int,
    ) -> None:
        self._reap(queue, state, now)
        backlog, in_flight = self._load(queue)
        if backlog or in_flight:
            state.last_busy = now
        elif (
            not keeps_minimum
            and not state.workers
            and not state.draining
            and 0 < state.info.seen_ms < cutoff_ms
        ):
            self._prune_queue(queue, cutoff_ms)
            return
        if state.unavailable is not None and state.ready:
            self._set_available(queue, state)
        elif state.unavailable is not None and backlog:
            # Calls that reached it anyway (a gateway that missed the announcement, a
            # service calling another): answered now, not after the next failed start.
            error = ServiceUnavailable.of(state.unavailable)
            backlog -= self._fail_waiting(queue, error)
        limits, _ = core.limits_for(
            scaling, state.info.service, state.info.version, self.policy.limits
        )
        state.needs.append((now, need(backlog, in_flight, limits)))
        while state.needs and state.needs[0][0] < now - self.policy.downscale_delay_s:
            state.needs.popleft()
        ready = state.ready
        view = QueueView(
            backlog=backlog,
            in_flight=in_flight,
            ready=ready,
            starting=len(state.workers) - ready,
            limits=limits,
            recent_need=max(n for _, n in state.needs),
            idle_s=now - state.last_busy,
            keeps_minimum=keeps_minimum,
            backing_off=now < state.retry_at,
        )
        decision = decide(view, self.policy)
        if (
            state.unavailable is not None
            and not state.workers
            and view.idle_s > self.policy.idle_to_zero_s
            and decision.desired == 0
        ):
            # Nobody has called it for a while: no more retries, and no more refusals; the
            # next call starts a worker again (and fails fast if it still cannot start).
            self._set_available(queue, state, "dormant: no calls, no more retries")
        retrying = state.workers or now >= state.retry_at
        if state.unavailable is not None and retrying and decision.desired < 1:
            # Nothing reaches a queue that cannot start (gateways refuse its calls): one
            # worker tries again after each back-off, with or without work, and is kept
            # until it is ready (the queue is available again) or fails.
            decision = Decision(1, "retrying a service that could not start")
        if decision.desired != state.decision.desired:
            log.info(
                "%s: %d -> %d workers (%s)", queue, view.current, decision.desired, decision.reason
            )
        state.decision, state.view = decision, view
        if isinstance(self.backend, ReplicaBackend):
            desired = decision.desired
            if now < state.retry_at and not state.ready:
                # The engine replaces a failed replica at once: the back-off holds it off.
                desired = 0
            self._set_replicas(queue, state, desired)
            return
        change = decision.change(view.current)
        for _ in range(change):
            if not self._start(queue, state, now):
                break
        if change < 0:
            # Stop workers that are starting first, then idle ones, then busy ones (they drain).
            ranked = sorted(state.workers, key=lambda w: (w.ready, bool(w.beat.get("call"))))
            for worker in ranked[:-change]:
                self._stop(state, worker)

    def _prune_queue(self, queue: str, cutoff_ms: int) -> None:
        if self._prune(keys=[p.QUEUES_KEY], args=[queue, cutoff_ms]):
            log.info("pruned %s: unused for %d s", queue, p.QUEUE_PRUNE_AFTER_S)
            self.queues.pop(queue, None)

    # --- starting and stopping ------------------------------------------------------------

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
            redis_url=self.users.worker(queue),
        )

    def _start(self, queue: str, state: QueueState, now: float) -> bool:
        assert not isinstance(self.backend, ReplicaBackend)
        spec = self.worker_spec(queue, state.info)
        log.info("starting worker %s for %s", spec.worker_id, queue)
        state.workers.append(Worker(self.backend.start(spec), now))
        return True

    def _set_replicas(self, queue: str, state: QueueState, replicas: int) -> None:
        """Hand the policy's number to a replica backend (when it changes)."""
        assert isinstance(self.backend, ReplicaBackend)
        if state.replicas == replicas:
            return
        spec = self.worker_spec(queue, state.info) if replicas > 0 else None
        self.backend.scale(queue, replicas, spec)
        state.replicas = replicas

    def _sync(self, state: QueueState, listed: list[WorkerHandle], now: float) -> None:
        """A replica backend's workers of a queue, as it listed them: new replicas join as
        starting; those the engine is stopping drain. Those it no longer lists are reaped."""
        known = {w.handle.ref: w for w in (*state.workers, *state.draining)}
        for handle in listed:
            worker = known.get(handle.ref)
            if worker is None:
                worker = Worker(handle, now)
                (state.draining if handle.draining else state.workers).append(worker)
            elif handle.draining and worker in state.workers:
                state.workers.remove(worker)
                state.draining.append(worker)
                log.info("worker %s of %s drains: the engine stops it", worker.id, handle.queue)
            worker.handle = handle

    def _stop(self, state: QueueState, worker: Worker) -> None:
        """Drain ``worker``: it no longer counts as capacity; killed once its call's
        deadline (and ``STOP_MARGIN_S``) has passed."""
        assert not isinstance(self.backend, ReplicaBackend)
        deadline_ms = int(worker.beat.get("deadline_ms") or 0)
        grace_s = max(deadline_ms - core.now_ms(), 0) / 1000 + STOP_MARGIN_S
        state.workers.remove(worker)
        state.draining.append(worker)
        log.info("draining worker %s of %s (grace %.0f s)", worker.id, worker.handle.queue, grace_s)
        self.backend.stop(worker.handle, grace_s)

    # --- failures -------------------------------------------------------------------------

    def _reap(self, queue: str, state: QueueState, now: float) -> None:
        for worker in [w for w in state.draining if not self.backend.alive(w.handle)]:
            state.draining.remove(worker)
            self.backend.exit_code(worker.handle)  # lets the backend clean up
            self._retire(state, worker)
        for worker in [w for w in state.workers if not self.backend.alive(w.handle)]:
            state.workers.remove(worker)
            code = self.backend.exit_code(worker.handle)
            self._retire(state, worker)
            if worker.ready and code != p.STARTUP_FAILED_EXIT:
                log.warning("worker %s of %s exited (code %s)", worker.id, queue, code)
                state.failures = 0
                continue
            error = self._startup_error(worker, code)
            self._failed(queue, state, now, error)

    def _retire(self, state: QueueState, worker: Worker) -> None:
        """A worker that is gone: the calls it held are queued again at once (for an idle
        worker to take now, not once their lease lapses)."""
        state.redeliveries += int(worker.beat.get("reclaimed", 0))
        stream = p.queue_stream(worker.handle.queue)
        try:
            moved = int(self._requeue(keys=[stream], args=[p.GROUP, worker.id, REQUEUE_BATCH]))
        except redis.ResponseError:  # no stream or group: it never took anything
            return
        if moved:
            log.warning("queued %d calls of worker %s again: it is gone", moved, worker.id)
        if moved < REQUEUE_BATCH:  # nothing is pending for it any more
            self.redis.xgroup_delconsumer(stream, p.GROUP, worker.id)

    def _startup_error(self, worker: Worker, code: int | None) -> dict[str, Any]:
        """Why a worker exited before it was ready: its own words, else its exit code."""
        beat = _json(self.redis.get(p.worker_key(worker.id))) or {}
        error = beat.get("startup_failed")
        if isinstance(error, dict) and error.get("message"):
            kind = str(error.get("exception") or error.get("type") or "StartupFailed")
            message = str(error["message"]).removeprefix(f"{kind}: ")
            return {"type": kind, "message": message[:2000]}
        return {"type": "WorkerExited", "message": f"the worker exited with code {code}"}

    def _failed(self, queue: str, state: QueueState, now: float, error: dict[str, Any]) -> None:
        state.failures += 1
        delay = backoff_s(state.failures)
        state.retry_at = now + delay
        log.warning(
            "a worker of %s could not start (%s: %s); retrying in %.0f s",
            queue,
            error.get("type"),
            error.get("message"),
            delay,
        )
        if not state.ready:
            self._set_unavailable(queue, state, error)

    def _set_unavailable(self, queue: str, state: QueueState, error: dict[str, Any]) -> None:
        """Refuse calls to a queue whose service cannot start, and fail those waiting."""
        service = state.info.service
        described = {
            "service": f"{service}@{state.info.version}",
            "queue": queue,
            "exception": error.get("type"),
            "reason": error.get("message"),
            "since_ms": core.now_ms(),
            "log": f"brass logs {service}",
        }
        if state.unavailable is None:
            pipe = self.redis.pipeline(transaction=False)
            pipe.hset(p.UNAVAILABLE_KEY, queue, json.dumps(described))
            pipe.publish(p.REGISTRY_CHANNEL, p.announcement("unavailable", queue))
            pipe.execute()
        else:
            described["since_ms"] = state.unavailable.get("since_ms", described["since_ms"])
        state.unavailable = described
        failed = self._fail_waiting(queue, ServiceUnavailable.of(described))
        if failed:
            log.warning("failed %d waiting calls of %s: it cannot start", failed, queue)

    def _set_available(self, queue: str, state: QueueState, why: str = "available again") -> None:
        state.unavailable = None
        state.failures = 0
        pipe = self.redis.pipeline(transaction=False)
        pipe.hdel(p.UNAVAILABLE_KEY, queue)
        pipe.publish(p.REGISTRY_CHANNEL, p.announcement("unavailable", queue))
        pipe.execute()
        log.info("%s: %s", queue, why)

    def _fail_waiting(self, queue: str, error: ServiceUnavailable) -> int:
        """Answer every call no worker has taken with ``error``; returns how many.

        Entries are read as the orchestrator's own consumer: those an earlier run read and
        did not answer (Valkey went away meanwhile) first, then new ones. The consumer leaves
        the group only once nothing is pending for it; until then its entries stay (a
        worker reclaims them after the lease if the queue is served again)."""
        ops = QueueOps(self.redis, self.settings, queue, p.ORCHESTRATOR_CONSUMER)
        ops.ensure_group()
        stream = p.queue_stream(queue)
        failed = 0
        try:
            for cursor in ("0", ">"):
                while entries := ops.read(cursor, count=100):
                    for entry_id, fields in entries:
                        failed += self._fail_entry(ops, stream, entry_id, fields, error)
        finally:
            ops.close()
        self.redis.xgroup_delconsumer(stream, p.GROUP, p.ORCHESTRATOR_CONSUMER)
        return failed

    def _fail_entry(
        self, ops: QueueOps, stream: str, entry_id: Any, fields: Any, error: ServiceUnavailable
    ) -> int:
        try:
            envelope = p.CallEnvelope.unpack(fields[p.ENTRY_FIELD]) if fields else None
        except (BrassError, KeyError, ValueError, TypeError):
            log.warning("dropped a malformed entry %s of %s", entry_id, stream)
            envelope = None
        if envelope is None:  # deleted since it was read, or not a call: nothing to answer
            self.redis.xack(stream, p.GROUP, entry_id)
            self.redis.xdel(stream, entry_id)
            return 0
        ops.fail(CallRef.of(entry_id, envelope), error)
        return 1

    def _sweep_consumers(self) -> None:
        """Remove from each group the consumers of workers that are gone, once nothing is
        pending for them (other workers reclaimed their calls)."""
        for queue, state in self.queues.items():
            live = {w.id for w in (*state.workers, *state.draining)}
            try:
                consumers = self.redis.xinfo_consumers(p.queue_stream(queue), p.GROUP)
            except redis.ResponseError:  # no stream or group yet
                continue
            for consumer in consumers:
                name = consumer["name"]
                name = name.decode() if isinstance(name, bytes) else str(name)
                if name in live or consumer.get("pending"):
                    continue
                if consumer.get("idle", 0) < self.settings.lease_ms:
                    continue  # a worker of another orchestrator's, just started
                self.redis.xgroup_delconsumer(p.queue_stream(queue), p.GROUP, name)

    # --- what it did ----------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The latest view and decision of every queue, and every worker."""
        queues = {}
        workers = []
        dead = self.redis.pipeline(transaction=False)
        names = list(self.queues)
        for queue in names:
            dead.xlen(p.dead_letter_stream(queue))
        for queue, dead_letters in zip(names, dead.execute(), strict=True):
            state = self.queues[queue]
            view = state.view
            queues[queue] = {
                "service": state.info.service,
                "version": state.info.version,
                "bindings": state.info.bindings,
                "backlog": view.backlog if view else 0,
                "in_flight": view.in_flight if view else 0,
                "desired": state.decision.desired,
                "reason": state.decision.reason,
                "ready": state.ready,
                "starting": len(state.workers) - state.ready,
                "draining": len(state.draining),
                "limits": view.limits.to_dict() if view else None,
                "idle_s": round(view.idle_s, 1) if view else None,
                "failures": state.failures,
                "unavailable": state.unavailable,
                "dead_letters": int(dead_letters),
                "redeliveries": state.redeliveries
                + sum(int(w.beat.get("reclaimed", 0)) for w in state.workers + state.draining),
            }
            for worker in state.workers + state.draining:
                workers.append(
                    {
                        "id": worker.id,
                        "queue": queue,
                        "state": (
                            "draining"
                            if worker in state.draining
                            else "ready"
                            if worker.ready
                            else "starting"
                        ),
                        "call": worker.beat.get("call"),
                        "up_s": round(time.monotonic() - worker.started_at, 1),
                    }
                )
        return {
            "at_ms": core.now_ms(),
            "backend": self.settings.backend,
            "queues": queues,
            "workers": workers,
        }

    def _publish(self) -> None:
        self.redis.set(p.STATUS_KEY, json.dumps(self.status()), ex=p.STATUS_TTL_S)

    # --- running --------------------------------------------------------------------------

    def run(self, stop: Any) -> None:
        """Step until ``stop.is_set()``; then stop every worker (each drains its call)."""
        away = False
        try:
            while not stop.is_set():
                try:
                    self.step()
                    if away:
                        log.info("orchestrator: Valkey is back")
                    away = False
                except VALKEY_AWAY as exc:
                    if not away:
                        log.warning("orchestrator: Valkey is away (%s); waiting", exc)
                    away = True
                except Exception:  # a bug or a surprise: logged, and the loop goes on
                    log.exception("orchestrator step failed")
                    stop.wait(1.0)
                stop.wait(self.interval_s)
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Stop every worker at once (each drains its call) and wait for them."""
        workers = [w for s in self.queues.values() for w in (*s.workers, *s.draining)]
        if workers or isinstance(self.backend, ReplicaBackend):
            now_ms = core.now_ms()
            left = [max(int(w.beat.get("deadline_ms") or 0) - now_ms, 0) / 1000 for w in workers]
            grace = max(left, default=0.0)
            self.backend.stop_all([w.handle for w in workers], grace + STOP_MARGIN_S)
        for state in self.queues.values():
            state.workers.clear()
            state.draining.clear()
        self.users.close()


def _backend_error(exc: Exception) -> dict[str, Any]:
    """What callers of a queue are told when its backend could not start a worker. A
    ``ValueError`` is a backend's own refusal, written for them (a host-path service on a
    container backend, a network the operator has not allowed). Anything else (the engine's
    API, the file system) may name host paths: its text stays in the orchestrator's log."""
    if isinstance(exc, ValueError):
        return {"type": type(exc).__name__, "message": str(exc)}
    return {
        "type": type(exc).__name__,
        "message": "the orchestrator's backend could not start a worker (its log says why)",
    }


def _json(raw: bytes | None) -> dict[str, Any] | None:
    if not raw:
        return None
    try:
        value = json.loads(raw)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None
