"""The service process: holds the ``Service`` instance and serves the queue itself.

It reads calls (``XREADGROUP``), starts them (the start script), runs them and stores their
results, so a call costs no hop through another process. Its supervisor (``supervisor.py``)
watches the shared ``CallSlot``: it extends leases, beats the heartbeat, and kills this
process when a call passes its deadline or is cancelled.

When Valkey goes away (a restart), reading waits with a jittered back-off, and a finished
call's result is kept and stored once Valkey is back (its entry stays pending meanwhile, so
it is not lost if this process dies first).
"""

from __future__ import annotations

import logging
import random
import signal
import time
import traceback
from collections.abc import Mapping
from typing import Any
from urllib.parse import unquote, urlsplit

from brass import codecs, core, valkey
from brass import protocol as p
from brass.context import ClusterContext, CurrentCall, set_cluster, set_current_call
from brass.errors import (
    BrassError,
    CallCancelled,
    DeadlineExceeded,
    InputError,
    ServiceError,
    WorkerLost,
)
from brass.lifecycle import collect_less, die_with_parent, reuse_freed_memory
from brass.link import VALKEY_AWAY
from brass.loading import load_class
from brass.service import DataResource, Service, shutdown_hooks, spec_of, startup_hooks
from brass.settings import Settings
from brass.spec import ServiceSpec
from brass_worker.queue import CallRef, Outcome, QueueOps, Verdict
from brass_worker.slot import CallSlot
from brass_worker.writes import LockKeeper, Writes

__all__ = ["ServiceHost", "ServiceProcess", "service_process_main"]

log = logging.getLogger("brass.worker")

#: How long an idle service process blocks in XREADGROUP before it looks around again.
_IDLE_BLOCK_MS = 500
#: Entries this consumer left pending in a previous life, taken up at start.
_OWN_PENDING_BATCH = 100
#: Back-off while Valkey is away: from the first to the last, doubling, with jitter.
_RECONNECT_FIRST_S = 0.05
_RECONNECT_LAST_S = 1.0
#: A finished call's result is kept this long for Valkey to come back (then the call is left
#: to be redelivered: its entry is still pending).
_STORE_PATIENCE_S = 120.0


def retrying(action: Any, patience_s: float | None = None, until: Any = None) -> Any:
    """``action()``, retried with a jittered back-off while Valkey is away; after
    ``patience_s`` (None: forever) the ``ConnectionError`` is raised; once ``until()`` is
    true, None is returned instead (a read a draining process no longer needs)."""
    pause = _RECONNECT_FIRST_S
    began = time.monotonic()
    warned = False
    while True:
        try:
            return action()
        except VALKEY_AWAY as exc:
            if patience_s is not None and time.monotonic() - began > patience_s:
                raise
            if until is not None and until():
                return None
            if not warned:
                log.warning("Valkey is away (%s); retrying", exc)
                warned = True
            time.sleep(pause * (0.5 + random.random()))
            pause = min(pause * 2, _RECONNECT_LAST_S)


def service_error(exc: BaseException, debug: bool) -> ServiceError:
    details: dict[str, Any] = {"exception": type(exc).__name__}
    if debug:
        details["traceback"] = traceback.format_exc()
    return ServiceError(f"{type(exc).__name__}: {exc}", **details)


class ServiceHost:
    """The service instance and how to run one of its methods on encoded inputs."""

    def __init__(self, launch: Mapping[str, Any], mounts: Mapping[str, Any], debug: bool) -> None:
        self.debug = debug
        self.cls = load_class(launch)
        self.spec = ServiceSpec.parse(spec_of(self.cls))
        self.mounts = mounts
        declared = {r["name"]: r.get("mode", "r") for r in self.spec.data_resources}
        resources = {}
        for name, m in mounts.items():
            mode = m.get("mode", "r")
            if m.get("local"):  # an in-process run's own folder (run_local): used in place
                mode = declared.get(name, "r")
            elif mode == "rw":
                continue  # a working copy per call (call_writing)
            resources[name] = DataResource(name, m["path"], mode, m.get("dataset", ""))
        self.instance: Service = self.cls(resources)
        #: Resources the spec declares writable that this queue binds to a fixed version
        #: (a call a service made straight through Valkey): their calls are refused.
        self.pinned_writable = sorted(
            name
            for name, mode in declared.items()
            if mode == "rw"
            and mounts.get(name, {}).get("mode", "r") == "r"
            and name in mounts
            and not mounts[name].get("local")
        )

    def call_writing(
        self, method_name: str, raw_inputs: bytes, writes: Writes, deadline_ms: int
    ) -> Outcome:
        """``call`` with this call's working copies in place of the writable resources,
        committed if it succeeds."""
        try:
            copies = writes.begin(deadline_ms)
        except BrassError as exc:
            writes.end()
            return Outcome.failure(exc)
        except Exception as exc:  # Valkey away, a version's files unreadable
            writes.end()
            log.exception("opening the writable resources of %s", method_name)
            # Not the exception's text: it names the worker's paths (the log has it).
            return Outcome.failure(
                ServiceError(
                    f"the writable resources could not be opened ({type(exc).__name__})",
                    exception=type(exc).__name__,
                )
            )
        shared = self.instance.data_resources
        self.instance.data_resources = {**shared, **copies}
        try:
            outcome = self.call(method_name, raw_inputs)
            if outcome.ok:
                try:
                    outcome = outcome.with_meta({"versions": writes.commit()})
                except BrassError as exc:
                    outcome = Outcome.failure(exc)
                except Exception as exc:
                    outcome = Outcome.failure(service_error(exc, self.debug))
            return outcome
        finally:
            self.instance.data_resources = shared
            writes.end()

    def run_hooks(self, hooks: list[str]) -> None:
        for name in hooks:
            getattr(self.instance, name)()

    def call(self, method_name: str, raw_inputs: bytes) -> Outcome:
        if self.pinned_writable:
            resource = self.pinned_writable[0]
            return Outcome.failure(
                InputError(
                    resource,
                    "is writable, and bound here to a fixed dataset version: a call that "
                    "writes must come through a gateway, which checks the caller may write",
                )
            )
        try:
            method = self.spec.method(method_name)
            inputs = method.validate_inputs(codecs.decode(raw_inputs, codecs.MSGPACK))
        except BrassError as exc:
            return Outcome.failure(exc)
        try:
            returned = getattr(self.instance, method_name)(**inputs)
        except BrassError as exc:  # a service may raise Brass errors on purpose (400, 404)
            return Outcome.failure(exc)
        except Exception as exc:
            return Outcome.failure(service_error(exc, self.debug))
        try:
            outputs = method.outputs_from_return(returned)
            return Outcome.success(codecs.encode(outputs, codecs.MSGPACK))
        except InputError as exc:
            return Outcome.failure(ServiceError(f"the service returned a bad {exc.message}"))
        except Exception as exc:
            return Outcome.failure(service_error(exc, self.debug))


class ServiceProcess:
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
        self.host = host
        self.slot = slot
        self.burst = burst
        self.redis: Any = valkey.connect(settings.redis_url)
        self.ops = QueueOps(self.redis, settings, queue, worker_id)
        self._last_reclaim = 0.0
        self._reclaim_every_s = settings.lease_ms / 1000 / p.RECLAIM_CHECKS_PER_LEASE
        self.writes_any = any(m.get("mode") == "rw" for m in host.mounts.values())
        self.keeper = LockKeeper(self.redis)

    # --- the loop -----------------------------------------------------------------------

    def serve(self) -> None:
        # Calls this consumer took but did not finish (its previous process was killed while
        # running them, e.g. just after finishing a call that then passed its deadline).
        own = retrying(lambda: self.ops.read("0", count=_OWN_PENDING_BATCH))
        for entry_id, fields in own or []:
            if fields:
                attempt = retrying(lambda e=entry_id: self.ops.deliveries(e))
                self._take(entry_id, fields, attempt, read_next=False)
        pending: Any = None

        def draining() -> bool:
            return self.slot.stopping

        # An entry already read runs even when a stop came meanwhile (the read that waits for
        # the next call can return one after it): delivered to this consumer, it would wait
        # out the lease before another worker reclaimed it.
        while pending or not self.slot.stopping:
            if not pending:
                if retrying(self._reclaim, until=draining):
                    continue
                pending = retrying(
                    lambda: self.ops.read(">", block_ms=_IDLE_BLOCK_MS), until=draining
                )
                if not pending:
                    if self.burst and not retrying(self.ops.has_pending, until=draining):
                        return
                    continue
            entry_id, fields = pending[0]
            pending = self._take(entry_id, fields, 1) if fields else None

    def _reclaim(self) -> bool:
        """Take over one call whose worker stopped extending its lease; True if one ran."""
        if not self._reclaim_due():
            return False
        self._last_reclaim = time.monotonic()
        for entry_id, fields in self.ops.reclaim(count=1):
            attempt = self.ops.deliveries(entry_id)
            log.warning("reclaimed %s (delivery %d)", entry_id, attempt)
            self._take(entry_id, fields, attempt, read_next=False)
            return True
        return False

    # --- one call -------------------------------------------------------------------------

    def _take(
        self, entry_id: bytes, fields: Mapping[bytes, bytes], attempt: int, read_next: bool = True
    ) -> Any:
        """Run one entry; returns the next entry if the finishing round trip fetched one."""
        try:
            envelope = p.CallEnvelope.unpack(fields[p.ENTRY_FIELD])
        except Exception as exc:  # no gateway queues such an entry, but any worker may add one
            return self._unreadable(entry_id, fields, exc, read_next and not self.slot.stopping)
        prior = fields.get(p.PRIOR_FIELD)
        if prior:  # re-added for a worker that died: its earlier deliveries count
            attempt += int(prior)
        envelope.attempt = attempt
        call = CallRef.of(entry_id, envelope)
        next_too = read_next and not self.slot.stopping
        if attempt > self.settings.max_deliveries:
            return self._dead_letter(call, fields[p.ENTRY_FIELD], next_too)
        if attempt > 1:
            # A redelivery: its call may have finished, or be cancelled, already. (A first
            # delivery is marked running by the supervisor once it has run for a tick.)
            verdict = retrying(lambda: self.ops.start(call.call_id, attempt))
            if verdict is not Verdict.RUN:
                return self._skip(call, verdict, next_too)
        if core.now_ms() >= envelope.deadline_ms:
            err = DeadlineExceeded(
                f"{envelope.method} reached its deadline before it started",
                deadline_ms=envelope.deadline_ms,
            )
            return retrying(lambda: self.ops.fail(call, err, read_next=next_too))
        self.slot.begin(call, envelope.deadline_ms)
        set_current_call(CurrentCall(call.call_id, call.method, attempt, self._reporter(call)))
        began = time.perf_counter()
        try:
            if self.writes_any:
                writes = Writes(
                    self.keeper,
                    self.id,
                    call.call_id,
                    self.host.mounts,
                    self._commit_meta(envelope),
                )
                outcome = self.host.call_writing(
                    envelope.method, envelope.inputs, writes, envelope.deadline_ms
                )
            else:
                outcome = self.host.call(envelope.method, envelope.inputs)
        finally:
            set_current_call(None)
        elapsed_ms = (time.perf_counter() - began) * 1000
        if self.slot.stopping:  # draining: take no next call with this one's result
            next_too = False
        wait_ms = self._wait_next_ms() if next_too else None
        following = retrying(
            lambda: self.ops.finish(
                call, outcome, elapsed_ms, read_next=next_too, wait_next_ms=wait_ms
            ),
            _STORE_PATIENCE_S,
        )
        self.slot.end()
        if wait_ms is not None:
            following = retrying(self.ops.next_entries, until=lambda: self.slot.stopping)
        return following

    def _wait_next_ms(self) -> int | None:
        """How long the read sent with a call's result may wait for the next call: as the
        idle read does, unless this worker stops when its queue is empty (``burst``) or is
        due to look for calls to reclaim first."""
        return None if self.burst or self._reclaim_due() else _IDLE_BLOCK_MS

    def _reclaim_due(self) -> bool:
        return time.monotonic() - self._last_reclaim >= self._reclaim_every_s

    @staticmethod
    def _commit_meta(envelope: p.CallEnvelope) -> dict[str, Any]:
        """What a version a call makes records of it, besides its id."""
        meta = {"service": f"{envelope.service}@{envelope.version}", "method": envelope.method}
        if envelope.meta.get("principal"):
            meta["principal"] = envelope.meta["principal"]
        return meta

    def _reporter(self, call: CallRef) -> Any:
        """Progress reporting for an asynchronous call (None for a synchronous one)."""
        if not call.is_async:
            return None
        marked = False

        def report(fraction: float, message: str | None) -> None:
            nonlocal marked
            try:
                if not marked:
                    # A call that reports progress is visibly running: mark it now, not at
                    # the supervisor's next tick (starting twice is harmless).
                    self.ops.start(call.call_id, call.attempt)
                    marked = True
                self.ops.report_progress(call.call_id, fraction, message)
            except VALKEY_AWAY:
                pass  # progress is a courtesy: Valkey away (restarting) must not fail the call

        return report

    def _skip(self, call: CallRef, verdict: Verdict, read_next: bool) -> Any:
        """A call this worker must not run: finished already, cancelled, or withdrawn."""
        if verdict is Verdict.CANCELLED:  # cancel asked while a worker that since died ran it
            err = CallCancelled(f"{call.method} was cancelled")
            return retrying(lambda: self.ops.fail(call, err, read_next=read_next))
        return retrying(lambda: self.ops.skip(call, read_next=read_next))

    def _unreadable(
        self, entry_id: bytes, fields: Mapping[bytes, bytes], exc: Exception, read_next: bool
    ) -> Any:
        """An entry that is no call: kept in the dead-letter stream, then dropped, so the
        calls after it are served (it has no caller to answer). Running it again would fail
        again: before, it ended the service process, and its restarts, on every delivery."""
        reason = f"not a call: {type(exc).__name__}: {exc}"[:500]
        shown = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
        log.warning("dead-lettering entry %s of %s, %s", shown, self.queue, reason)
        raw = fields.get(p.ENTRY_FIELD) or repr(dict(fields)).encode()[:4096]
        retrying(lambda: self.ops.dead_letter(raw, reason))
        return retrying(lambda: self.ops.discard(entry_id, read_next=read_next))

    def _dead_letter(self, call: CallRef, entry: bytes, read_next: bool) -> Any:
        deliveries = call.attempt - 1
        reason = (
            f"every worker that took this call died: delivered {deliveries} times "
            f"(the limit is {self.settings.max_deliveries})"
        )
        log.error("dead-lettering %s: %s", call.call_id, reason)
        lost = WorkerLost(reason, deliveries=deliveries)
        retrying(lambda: self.ops.dead_letter(entry, reason))
        return retrying(lambda: self.ops.fail(call, lost, read_next=read_next))


def service_process_main(
    settings: Settings,
    worker_id: str,
    queue: str,
    launch: Mapping[str, Any],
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
    reuse_freed_memory()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        host = ServiceHost(launch, mounts, settings.debug)
        name, version, _ = p.parse_queue_name(queue)
        host.instance.service_ref = f"{name}@{version}"
        host.run_hooks(startup_hooks(host.cls))
    except Exception as exc:
        ready.send(("startup_failed", service_error(exc, True).to_dict()))
        return
    set_cluster(
        ClusterContext(
            settings.redis_url,
            settings.call_timeout_s,
            settings.sync_result_ttl_s,
            reply_prefix=unquote(urlsplit(settings.redis_url).username or "") or "svc",
        )
    )
    process = ServiceProcess(settings, worker_id, queue, host, slot, burst)
    collect_less()  # the service's models and the process's modules, loaded by now
    ready.send(("ready", None))
    try:
        process.serve()
    finally:
        host.run_hooks(shutdown_hooks(host.cls))
