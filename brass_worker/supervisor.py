"""The worker: serves one queue with one service process, and supervises it.

One worker serves one queue (service, version, dataset bindings). Its service process
(``service_process.py``) reads and runs the calls itself; this supervisor reads the call the
process is running from shared memory every ``TICK_S`` and, off the fast path:

- marks a first delivery ``running`` once it has run ``MARK_AFTER_S`` (the start script);
- extends the call's lease (``XCLAIM ... JUSTID`` resets its idle time) every lease/3, so a
  long call is never reclaimed by another worker merely for being long;
- beats the worker's heartbeat (its queue and current call, with a TTL);
- kills the service process when the call passes its deadline or is cancelled (SIGKILL stops
  native code too), stores that outcome, and starts a fresh process;
- if the service process dies by itself, fails its call with the reason and restarts it.

SIGTERM or SIGINT: the service process finishes its current call, takes no more, runs
``@shutdown`` and exits; then the worker exits. A worker killed outright takes its service
process with it, and other workers reclaim the call when its lease lapses.

A service that cannot start (its import or ``@startup`` raised) is not retried here: the
worker writes the error into its heartbeat key (``startup_failed``) and exits with
``STARTUP_FAILED_EXIT``; the orchestrator backs off and tells callers. Valkey going away
(restarting) is waited out: the supervisor keeps its service process and retries.

Everything the supervisor knows of the call in the slot lives in one ``Watch`` record,
replaced when the slot shows another call.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from brass import core, valkey
from brass import protocol as p
from brass.datasets import split_binding, version_dir, versions_dir
from brass.errors import BrassError, CallCancelled, DeadlineExceeded, ServiceError
from brass.link import VALKEY_AWAY
from brass.settings import Settings
from brass_worker.queue import QueueOps, Verdict
from brass_worker.service_process import service_process_main
from brass_worker.slot import CallSlot, RunningCall

__all__ = ["StartupFailed", "Supervisor"]

log = logging.getLogger("brass.worker")

TICK_S = 0.1
#: A first delivery is marked running once it has run this long (shorter calls never are).
MARK_AFTER_S = 0.05
#: A service process that dies sooner than this after its start counts as a quick death...
QUICK_DEATH_S = 5.0
#: ... and is restarted after 2^n s (n quick deaths in a row), at most this long.
RESTART_BACKOFF_CAP_S = 30.0
STARTUP_TIMEOUT_S = 600.0
#: How long to wait for a service process to let go of a call that just stored its result.
_SLOT_CLEAR_S = 0.2


class StartupFailed(Exception):
    def __init__(self, message: str, detail: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.detail = detail or {"type": "StartupFailed", "message": message}


@dataclass
class Watch:
    """What the supervisor knows of the call in the slot."""

    call: RunningCall
    #: Marked running in its call record (a redelivery is: its service process started it).
    marked: bool
    #: ``time.monotonic()`` of the last lease extension (or of the call's start).
    extended_at: float

    @classmethod
    def of(cls, call: RunningCall) -> Watch:
        return cls(call, marked=call.attempt > 1, extended_at=call.started)

    def is_for(self, call: RunningCall) -> bool:
        return self.call.call_id == call.call_id and self.call.attempt == call.attempt


class Supervisor:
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
        self.burst = burst
        self.id = worker_id or f"{socket.gethostname()}-{os.getpid()}-{os.urandom(2).hex()}"
        # Typed Any: redis-py's reply types are unions of every possible shape.
        self.redis: Any = valkey.connect(settings.redis_url)
        self.ops = QueueOps(self.redis, settings, self.queue, self.id)
        self.mounts = self._mounts(mounts or {})
        self.stopping = False
        # Forked, not spawned: the service process starts with Brass already imported (a
        # worker is ready in ~0.35 s instead of ~0.55 s). The supervisor has no threads, and
        # redis-py never closes a connection from a process that did not open it.
        self._ctx = multiprocessing.get_context("fork")
        self.slot = CallSlot(self._ctx)
        self.process: Any = None
        self.launch: dict[str, Any] = {}
        self._last_beat = 0.0
        self._watch: Watch | None = None
        self._extend_every_s = settings.lease_ms / 1000 / p.LEASE_EXTENDS_PER_LEASE
        self._spawned_at = 0.0
        self._quick_deaths = 0
        #: Calls this worker took over from another (redeliveries), for the orchestrator.
        self._reclaimed = 0
        self._away_since = 0.0

    # --- setup ----------------------------------------------------------------------------

    def _mounts(self, given: Mapping[str, str]) -> dict[str, dict[str, str]]:
        """resource -> ``path`` (a version's folder; for a writable binding, the dataset's
        ``versions/``), ``mode`` and ``dataset`` (``name@version``, or the writable one's
        name)."""
        mounts = {}
        for resource, ref in self.bindings.items():
            name, version = split_binding(ref, resource)
            home = (
                versions_dir(self.settings.data_dir, name)
                if version is None
                else version_dir(self.settings.data_dir, name, version)
            )
            path = given.get(resource) or str(home)
            if version is None and resource not in given:
                home.mkdir(parents=True, exist_ok=True)  # a dataset with no version yet
            if not Path(path).is_dir():
                raise FileNotFoundError(f"dataset {ref} for {resource!r} is not at {path}")
            if version is None:
                mounts[resource] = {"path": path, "mode": "rw", "dataset": name}
            else:
                mounts[resource] = {"path": path, "mode": "r", "dataset": ref}
        return mounts

    def _launch(self) -> dict[str, Any]:
        raw = self.redis.hgetall(p.service_key(self.service))
        return core.decode_service_hash(self.service, raw).record(self.version).launch

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe(duplex=False)
        began = time.monotonic()
        self.process = self._ctx.Process(
            target=service_process_main,
            args=(
                self.settings,
                self.id,
                self.queue,
                self.launch,
                self.mounts,
                self.slot,
                child,
                self.burst,
            ),
            name="brass-service",
            daemon=True,
        )
        self.process.start()
        self._spawned_at = time.monotonic()
        child.close()
        try:
            if not parent.poll(STARTUP_TIMEOUT_S):
                self._kill()
                raise StartupFailed(f"the service did not start within {STARTUP_TIMEOUT_S:.0f} s")
            kind, detail = parent.recv()
        except EOFError:
            raise StartupFailed(
                f"the service process exited during startup (code {self.process.exitcode})"
            ) from None
        finally:
            parent.close()
        if kind != "ready":
            self._kill()
            raise StartupFailed(detail.get("message", "startup failed"), detail)
        log.info("service process %d ready in %.2f s", self.process.pid, time.monotonic() - began)

    def _kill(self) -> None:
        if self.process is not None and self.process.is_alive():
            os.kill(self.process.pid, signal.SIGKILL)
            self.process.join(10)

    # --- supervision ----------------------------------------------------------------------

    def run(self) -> int:
        """Serve until told to stop; the exit code (``STARTUP_FAILED_EXIT``: see the log)."""
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            try:
                self.launch = self._launch()
                self.ops.ensure_group()
                self._spawn()
            except StartupFailed as exc:
                return self._startup_failed(exc.detail)
            except BrassError as exc:  # its version was removed meanwhile
                return self._startup_failed({"type": type(exc).__name__, "message": exc.message})
            log.info("worker %s serving %s", self.id, self.queue)
            self._supervise()
            with contextlib.suppress(*VALKEY_AWAY):  # else its heartbeat expires
                self.ops.leave()
            return 0
        finally:
            self._kill()
            for s, handler in previous.items():
                signal.signal(s, handler)
            log.info("worker %s stopped", self.id)

    def _startup_failed(self, detail: dict[str, Any]) -> int:
        trace = detail.pop("traceback", "")
        log.error("%s could not start: %s\n%s", self.queue, detail.get("message"), trace)
        self.ops.record_startup_failure({"queue": self.queue, "startup_failed": detail})
        return p.STARTUP_FAILED_EXIT

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.stopping = True
        self.slot.request_stop()

    def _supervise(self) -> None:
        while True:
            self.process.join(TICK_S)
            running = self.slot.read()
            alive = self.process.is_alive()
            if not alive and self.process.exitcode == 0 and (self.stopping or self.burst):
                return  # drained (Valkey or not)
            try:
                self._beat(running)
                if not alive:
                    self._died(running)
                    if self.stopping:
                        return
                    continue
                if running is not None:
                    self._watch_call(running)
            except VALKEY_AWAY as exc:
                self._store_away(exc)
                if not alive:
                    time.sleep(TICK_S)  # join returns at once on a dead process: never spin
                continue
            if self._away_since and self._last_beat:  # a beat went through
                log.info("Valkey is back after %.1f s", time.monotonic() - self._away_since)
                self._away_since = 0.0

    def _store_away(self, exc: Exception) -> None:
        """Valkey is away (restarting): keep the service process, try again next tick. A
        call past its deadline meanwhile is still killed when its outcome can be stored."""
        if not self._away_since:
            self._away_since = time.monotonic()
            log.warning("Valkey is away (%s); waiting for it", exc)
        self._last_beat = 0.0  # beat at once when it is back

    def _watch_call(self, call: RunningCall) -> None:
        watch = self._watch
        if watch is None or not watch.is_for(call):
            watch = self._watch = Watch.of(call)
            if call.attempt > 1:
                self._reclaimed += 1
        now = time.monotonic()
        # Calls shorter than MARK_AFTER_S are never marked: no round trip, and no stale read
        # of a call that has just finished.
        if not watch.marked and now - call.started >= MARK_AFTER_S:
            watch.marked = True
            if not self._mark(call):
                return
        if now - watch.extended_at >= self._extend_every_s:
            self.ops.extend_lease(call.entry_id)
            watch.extended_at = now
        error: BrassError | None = None
        if core.now_ms() >= call.deadline_ms:
            error = DeadlineExceeded(
                f"{call.method} did not finish before its deadline",
                method=call.method,
                deadline_ms=call.deadline_ms,
            )
        elif now - call.started >= TICK_S and self.ops.cancel_requested(call.call_id):
            error = CallCancelled(f"{call.method} was cancelled", method=call.method)
        if error is not None:
            self._stop_call(call, error)

    def _mark(self, call: RunningCall) -> bool:
        """Mark a first delivery running (so it is no longer withdrawn or cancelled as a
        queued call). If it was withdrawn or cancelled meanwhile, stop it: False."""
        verdict = self.ops.start(call.call_id, 1)
        if verdict is Verdict.RUN:
            return True
        current = self.slot.read()
        if current is None or current.call_id != call.call_id:
            return False  # it finished meanwhile (its record says so): nothing to stop
        if verdict in (Verdict.DONE, Verdict.FAILED) and self._slot_clears(call.call_id):
            return False  # this very run just stored its result: let it hand the slot back
        self._kill()
        log.info("stopped %s of %s: it is %s", call.call_id, call.method, verdict.value)
        if verdict is Verdict.CANCELLED:
            self.ops.fail(
                call.ref, CallCancelled(f"{call.method} was cancelled", method=call.method)
            )
        else:
            self.ops.skip(call.ref)
        self._restart()
        return False

    def _slot_clears(self, call_id: str, within_s: float = _SLOT_CLEAR_S) -> bool:
        """Whether the service process lets go of ``call_id`` within ``within_s`` (it
        stores a result just before it clears the slot)."""
        deadline = time.monotonic() + within_s
        while time.monotonic() < deadline:
            current = self.slot.read()
            if current is None or current.call_id != call_id:
                return True
            time.sleep(0.002)
        return False

    def _stop_call(self, call: RunningCall, error: BrassError) -> None:
        """Kill the service process running ``call``, store ``error`` for it, start afresh."""
        self._kill()
        log.info("stopped %s of %s: %s", call.call_id, call.method, type(error).__name__)
        self.ops.fail(call.ref, error)
        self._restart()

    def _died(self, running: RunningCall | None) -> None:
        code = self.process.exitcode
        reason = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        log.error("the service process died (%s)", reason)
        if running is not None:
            self.ops.fail(
                running.ref,
                ServiceError(
                    f"the service process died ({reason}) while running {running.method}",
                    exception="ProcessDied",
                ),
            )
        # A process that keeps dying soon after it started (Redis gone, a broken service)
        # is restarted with a growing pause, not in a tight loop.
        quick = time.monotonic() - self._spawned_at < QUICK_DEATH_S
        self._quick_deaths = self._quick_deaths + 1 if quick else 0
        if self._quick_deaths:
            time.sleep(min(2.0**self._quick_deaths, RESTART_BACKOFF_CAP_S))
        self._restart()

    def _restart(self) -> None:
        self.slot.end()
        if not self.stopping:
            self._spawn()

    def _beat(self, running: RunningCall | None) -> None:
        now = time.monotonic()
        if now - self._last_beat < p.HEARTBEAT_INTERVAL_S:
            return
        self._last_beat = now
        state = {
            "queue": self.queue,
            "call": running.call_id if running else None,
            "deadline_ms": running.deadline_ms if running else None,
            "pid": os.getpid(),
            "stopping": self.stopping,
            "reclaimed": self._reclaimed,
        }
        self.ops.beat(state)
