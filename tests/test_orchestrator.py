"""The orchestrator with the process backend, against a real gateway and Valkey (scaling from
zero to the maximum and back, drains that lose nothing, replaced workers, restarts of the
orchestrator and of Valkey, services that cannot start), and over a fake backend (adoption,
what a worker is started with, pruning). Each test gets a Valkey of its own (it manages every
queue), with a password, so workers and the gateway run as their own ACL users."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis

from brass import codecs, core
from brass import protocol as p
from brass.link import SyncLink
from brass.settings import Settings
from brass.valkey import with_user
from orchestrator.backend import WorkerHandle, WorkerSpec
from orchestrator.control import Orchestrator
from orchestrator.embedded import EmbeddedValkey, fits_unix_socket
from orchestrator.system import LocalSystem
from orchestrator.up import valkey_socket, watch_children
from tests.conftest import ECHO, ROOT, Cluster, wait_for

READER = ROOT / "tests" / "services" / "reader" / "service.py"
BROKEN = ROOT / "tests" / "services" / "broken" / "service.py"


class Orchestrated(LocalSystem):
    """``LocalSystem`` with the test ``Cluster`` (its ``http`` client) and test timings."""

    def __init__(self, root: Path, persist: bool = False, **settings: Any) -> None:
        super().__init__(
            root,
            persist=persist,
            fsync="always",
            cluster=lambda valkey, data_dir: Cluster(valkey, data_dir, queue_wait_s=30),
            **{"lease_ms": 1500, "downscale_delay_s": 1.0, "idle_to_zero_s": 2.0, **settings},
        )
        self.cluster: Cluster

    def call(self, service: str, method: str, **inputs: Any) -> httpx.Response:
        return self.cluster.http.post(
            f"/services/{service}/{method}", json=inputs, headers=self.headers
        )

    def answers(self, service: str, n: int, seconds: float) -> list[httpx.Response]:
        return [answer for answer, _ in self.burst(service, n, seconds)]

    def records(self, method: str) -> list[dict[bytes, bytes]]:
        r = self.cluster.redis
        found = [r.hgetall(k) for k in r.scan_iter("brass:call:*", count=1000)]
        return [f for f in found if f.get(b"method") == method.encode()]


def _answered_once(responses: list[httpx.Response], records: list[dict[bytes, bytes]]) -> None:
    """Every call answered, by its first run: no call ran twice or was lost."""
    assert [r.status_code for r in responses] == [200] * len(responses), {
        r.status_code: r.text for r in responses if r.status_code != 200
    }
    assert len(records) == len(responses)
    assert {rec[b"status"] for rec in records} == {b"done"}
    assert {rec.get(b"attempt", b"1") for rec in records} == {b"1"}


def test_a_burst_scales_from_zero_to_the_maximum_and_back(tmp_path):
    o = Orchestrated(tmp_path, max_workers=6)
    try:
        echo = o.cluster.load(ECHO)
        queue = echo  # the latest version, no bindings
        time.sleep(0.5)
        assert o.workers(queue) == []  # min 0: no worker before a call
        peak = 0
        sampling = threading.Event()

        def sample() -> None:
            nonlocal peak
            while not sampling.is_set():
                peak = max(peak, len(o.backend.list()))
                time.sleep(0.02)

        sampler = threading.Thread(target=sample)
        sampler.start()
        began = time.monotonic()
        responses = o.answers(echo, 200, 0.2)
        took = time.monotonic() - began
        sampling.set()
        sampler.join()
        _answered_once(responses, o.records("sleep"))
        assert peak == 6, peak  # the maximum at once, never more
        # Far better than one worker (40 s) or one at a time; not a speed figure (that is
        # bench/autoscaling.py): on a slow VM the workers' start-up takes half of it.
        assert took < 200 * 0.2 / 2, took
        wait_for(lambda: not o.backend.list(), timeout_s=30, what="back to zero workers")
    finally:
        o.close()


def test_scaling_down_during_long_calls_loses_nothing_and_runs_nothing_twice(tmp_path):
    o = Orchestrated(tmp_path, max_workers=4, downscale_delay_s=0.3)
    try:
        echo = o.cluster.load(ECHO)
        # Four long calls: four workers. As short ones finish the need drops, and the
        # orchestrator drains workers that still hold long calls (they finish them first).
        async_ids = []
        for seconds in (4.0, 4.0, 0.3, 0.3):
            answer = o.cluster.http.post(
                f"/services/{echo}/sleep?async=1", json={"seconds": seconds}, headers=o.headers
            )
            async_ids.append(answer.json()["call_id"])
        wait_for(lambda: len(o.workers(echo)) == 4, what="four workers")
        wait_for(lambda: o.orchestrator.queues[echo].draining, timeout_s=10, what="a drain")
        assert len(o.backend.list()) <= 4

        # The loop does not wait on a drain: it keeps stepping (publishing its status) while a
        # worker finishes its 4 s call.
        def published_at() -> int:
            return int(codecs.decode(o.cluster.redis.get(p.STATUS_KEY), codecs.JSON)["at_ms"])

        before = published_at()
        time.sleep(0.5)
        assert o.orchestrator.queues[echo].draining and published_at() - before >= 300

        def done() -> bool:
            return all(o.cluster.redis.hget(p.call_key(c), "status") == b"done" for c in async_ids)

        wait_for(done, timeout_s=30, what="every call done")
        _answered_once([httpx.Response(200)] * 4, o.records("sleep"))
    finally:
        o.close()


def test_a_killed_worker_is_replaced_and_its_call_redelivered_at_once(tmp_path):
    # A long lease: only the orchestrator's requeue can redeliver the call in time.
    o = Orchestrated(tmp_path, min_workers=1, max_workers=1, lease_ms=60_000)
    try:
        echo = o.cluster.load(ECHO)
        wait_for(lambda: any(w.ready for w in o.workers(echo)), what="a warm worker")
        answer = o.cluster.http.post(
            f"/services/{echo}/sleep?async=1", json={"seconds": 1.0}, headers=o.headers
        )
        call_id = answer.json()["call_id"]
        wait_for(
            lambda: o.cluster.redis.hget(p.call_key(call_id), "status") == b"running",
            what="the call running",
        )
        (victim,) = o.workers(echo)
        os.kill(victim.handle.ref.pid, signal.SIGKILL)
        killed = time.monotonic()
        wait_for(
            lambda: any(w.id != victim.id for w in o.workers(echo)),
            timeout_s=5,
            what="a replacement",
        )
        replaced_s = time.monotonic() - killed
        # Seen by the orchestrator's own watch, not by a heartbeat that stopped (that takes
        # HEARTBEAT_TTL_S); half of it leaves room for a slow CI machine.
        assert replaced_s < p.HEARTBEAT_TTL_S / 2, replaced_s
        wait_for(
            lambda: o.cluster.redis.hget(p.call_key(call_id), "status") == b"done",
            timeout_s=10,
            what="the redelivered call",
        )
        # Queued again at once, run by the replacement: the 1 s call, ~0.3 s of cold start.
        assert time.monotonic() - killed < 5.0
        assert o.cluster.redis.hget(p.call_key(call_id), "attempt") == b"2"
        # The dead consumer has left the group.
        stream = p.queue_stream(echo)
        consumers = o.cluster.redis.xinfo_consumers(stream, p.GROUP)
        assert victim.id not in {c["name"].decode() for c in consumers}
    finally:
        o.close()


def test_an_orchestrator_restart_mid_burst_neither_duplicates_nor_orphans(tmp_path):
    o = Orchestrated(tmp_path, max_workers=3)
    try:
        echo = o.cluster.load(ECHO)
        results: list[list[httpx.Response]] = []
        caller = threading.Thread(target=lambda: results.append(o.answers(echo, 30, 0.5)))
        caller.start()
        wait_for(lambda: len(o.workers(echo)) == 3, what="three workers")
        # The loop stops without draining (as if its process were replaced), and a new
        # orchestrator over the same backend takes over.
        first = o.orchestrator
        first.shutdown = lambda: None  # type: ignore[method-assign]
        o.stop.set()
        o.runner.join(10)
        before = {w.id for w in first.queues[echo].workers}
        again = o.start_loop()
        assert {w.id for w in again.queues[echo].workers} == before
        peak = 0
        while caller.is_alive():
            peak = max(peak, len(o.backend.list()))
            time.sleep(0.02)
        caller.join()
        assert peak <= 3, peak
        _answered_once(results[0], o.records("sleep"))
        first.redis.close()
    finally:
        o.close()


def test_a_service_that_cannot_start_fails_its_calls_at_once(tmp_path):
    o = Orchestrated(tmp_path, idle_to_zero_s=30)
    try:
        broken = o.cluster.load(BROKEN)
        began = time.monotonic()
        first = o.call(broken, "echo", value=1)
        first_s = time.monotonic() - began
        assert first.status_code == 502, first.text
        error = first.json()["error"]
        assert error["type"] == "ServiceUnavailable"
        assert "calibration file /etc/arm.yaml is missing" in error["message"]
        assert error["exception"] == "RuntimeError" and error["log"].startswith("brass logs")
        # A cold start that fails, not a 30 s wait (0.4 s on a quiet machine: bench/autoscaling.py;
        # the margin is for a loaded or slow CI machine, where 1.5 s was once just missed).
        assert first_s < 5.0, first_s

        # Known now: refused before it is queued (nothing added to its queue), and not after
        # another cold start or the queue wait.
        def added() -> int:
            return int(o.cluster.redis.xinfo_stream(p.queue_stream(broken))["entries-added"])

        before, began = added(), time.monotonic()
        again = o.call(broken, "echo", value=2)
        assert again.status_code == 502 and again.json()["error"]["type"] == "ServiceUnavailable"
        assert added() == before and time.monotonic() - began < first_s, first_s
        # A call that reaches the queue anyway (asynchronous, queued before the gateway heard)
        # is answered by the orchestrator at once too.
        call = p.CallEnvelope(p.new_call_id(), broken.split("@")[0], 1, "echo", b"", {}, "", 0)
        o.cluster.redis.hset(p.call_key(call.id), "status", p.QUEUED)
        o.cluster.redis.xadd(p.queue_stream(broken), {p.ENTRY_FIELD: call.pack()})
        wait_for(
            lambda: o.cluster.redis.hget(p.call_key(call.id), "status") == b"failed",
            timeout_s=2,
            what="the queued call failed",
        )
        # Retried with a back-off, not in a loop, also once the queue has been idle past
        # idle_to_zero_s (2 s here): each retry runs to its failure, none is stopped.
        time.sleep(4)
        state = o.orchestrator.queues[broken]
        assert 2 <= state.failures <= 4 and not state.draining, state.failures
        assert len(list(o.settings.worker_log_dir(broken.split("@")[0]).glob("*.log"))) <= 4
        status = o.cluster.http.get("/status").json()
        assert status["queues"][broken]["unavailable"]["exception"] == "RuntimeError"
        metrics = o.cluster.http.get("/metrics").text
        assert f'brass_queue_unavailable{{queue="{broken}"' in metrics
        assert 'type="ServiceUnavailable"' in metrics
        # Its log says why, and `brass logs` shows it.
        logs = subprocess.run(
            [sys.executable, "-m", "brass_client.cli", "logs", broken.split("@")[0]],
            env={**o.cluster.client_env, "BRASS_DATA_DIR": str(o.settings.data_dir)},
            capture_output=True,
            text=True,
        )
        assert logs.returncode == 0, logs.stderr
        assert "calibration file /etc/arm.yaml is missing" in logs.stdout
        assert "Traceback" in logs.stdout and "in calibrate" in logs.stdout
        # A fixed version is a new queue: it serves.
        fixed = o.cluster.load(ECHO, name=broken.split("@")[0])
        answer = o.call(fixed, "echo", value=3)
        assert answer.status_code == 200 and answer.json() == {"value": 3}
    finally:
        o.close()


def test_valkey_killed_under_load_loses_nothing_accepted(tmp_path):
    o = Orchestrated(tmp_path, persist=True, min_workers=2, max_workers=2)
    watcher_stop, hold = threading.Event(), threading.Event()

    def watch() -> None:
        watch_children(watcher_stop, o.cluster.gateway, o.valkey)
        # A restarted Valkey dies with the thread that started it (as it would with `brass
        # up`'s main thread): this one lives until the test is over.
        hold.wait(120)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        echo = o.cluster.load(ECHO)
        wait_for(lambda: sum(w.ready for w in o.workers(echo)) == 2, what="two workers")
        accepted = []
        for _ in range(40):
            answer = o.cluster.http.post(
                f"/services/{echo}/sleep?async=1", json={"seconds": 0.1}, headers=o.headers
            )
            assert answer.status_code == 202
            accepted.append(answer.json()["call_id"])
        o.valkey.process.kill()  # SIGKILL: no chance to flush anything
        killed = time.monotonic()
        # While it is away the gateway answers 503 with a structured error, not 500.
        during = o.call(echo, "echo", value=1)
        if during.status_code != 200:
            assert during.status_code == 503, during.text
            assert during.json()["error"]["type"] in ("StoreUnavailable", "NoWorkerAvailable")

        def answered() -> bool:
            try:
                return o.call(echo, "echo", value=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(answered, timeout_s=30, what="calls answered again")
        back_s = time.monotonic() - killed
        assert back_s < 10, back_s
        # Every call accepted before the kill is done (redelivered if it was running).
        r = redis.Redis.from_url(o.valkey.url)

        def all_done() -> bool:
            return all(r.hget(p.call_key(c), "status") == b"done" for c in accepted)

        wait_for(all_done, timeout_s=60, what="every accepted call done")
        # The workers survived: no new worker was needed.
        assert all(o.backend.alive(w.handle) for w in o.workers(echo))
        r.close()
    finally:
        watcher_stop.set()
        o.close()
        hold.set()
        watcher.join(5)


def test_scaling_limits_by_route_and_cli(tmp_path):
    o = Orchestrated(tmp_path)
    try:
        echo = o.cluster.load(ECHO)
        name = echo.split("@")[0]
        url = f"/services/{name}/_scaling"
        assert o.cluster.http.get(url).json()["source"] == "default"
        # Writing needs a key that owns the namespace; bad limits name the field.
        assert o.cluster.http.put(url, json={"min": 1}).status_code == 401
        made = o.cluster.http.post(
            "/keys",
            json={"name": "other", "scopes": ["services:load"], "namespaces": ["other"]},
            headers=o.headers,
        )
        stranger = {"Authorization": f"Bearer {made.json()['key']}"}
        assert o.cluster.http.put(url, json={"min": 1}, headers=stranger).status_code == 403
        assert o.cluster.http.delete(url, headers=stranger).status_code == 403
        bad = o.cluster.http.put(url, json={"min": 3, "max": 2}, headers=o.headers)
        assert bad.status_code == 400 and bad.json()["error"]["field"] == "min"
        bad = o.cluster.http.put(url, json={"workers": 3}, headers=o.headers)
        assert bad.status_code == 400 and bad.json()["error"]["field"] == "workers"
        ok = o.cluster.http.put(url, json={"min": 1, "max": 3}, headers=o.headers)
        assert ok.status_code == 200, ok.text
        wait_for(lambda: len(o.workers(echo)) == 1, what="the new minimum")
        # The command line, through the same route.
        shown = subprocess.run(
            [sys.executable, "-m", "brass_client.cli", "scale", name, "--max", "5"],
            env={**o.cluster.client_env, "BRASS_URL": o.cluster.url},
            capture_output=True,
            text=True,
        )
        assert shown.returncode == 0, shown.stderr
        assert "min 1, max 5" in shown.stdout and "service limits" in shown.stdout
        status = subprocess.run(
            [sys.executable, "-m", "brass_client.cli", "status", "--once"],
            env={**o.cluster.client_env, "BRASS_URL": o.cluster.url},
            capture_output=True,
            text=True,
        )
        assert status.returncode == 0 and name in status.stdout, status.stderr
        # A method name never shadows the route, and the call route still works.
        assert o.call(echo, "echo", value=4).json() == {"value": 4}
        metrics = o.cluster.http.get("/metrics")
        assert metrics.headers["Content-Type"].startswith("text/plain")
        assert f'brass_call_seconds_count{{method="echo",service="{name}"}} 1.0' in metrics.text
        assert f'brass_queue_workers{{queue="{echo}"' in metrics.text
    finally:
        o.close()


def test_a_bound_queue_gets_workers_only_with_calls(tmp_path):
    o = Orchestrated(tmp_path, min_workers=1)
    try:
        key = o.cluster.admin_key
        import brass

        dataset = brass.connect_to_dataset(
            "tests/orch", url=o.cluster.url, create=True, api_key=key
        )
        dataset.put("/greeting", b"hi")
        dataset.create_version()
        reader = o.cluster.load(READER)
        bound = p.queue_name(reader.split("@")[0], 1, {"data": "tests/orch@1"})
        time.sleep(0.5)
        assert o.workers(bound) == []
        read = brass.connect(f"{o.cluster.url}/services/{reader}", data="tests/orch", api_key=key)
        assert read.read("/greeting") == "hi"
        assert len(o.workers(bound)) == 1
        wait_for(lambda: not o.workers(bound), timeout_s=30, what="idle to zero")
    finally:
        o.close()


class FakeBackend:
    """Starts nothing: records what the orchestrator asked for (the ``Backend`` seam)."""

    def __init__(self, running: list[WorkerHandle] | None = None) -> None:
        self.specs: list[WorkerSpec] = []
        self.dead: dict[str, int] = {}
        self.stopped: dict[str, float] = {}
        self.fail_starts = False
        self._running = running or []

    def start(self, spec: WorkerSpec) -> WorkerHandle:
        if self.fail_starts:
            raise RuntimeError("the engine is down")
        self.specs.append(spec)
        return WorkerHandle(spec.worker_id, spec.queue, None)

    def stop(self, handle: WorkerHandle, grace_s: float) -> None:
        self.stopped[handle.worker_id] = grace_s

    def stop_all(self, handles: list[WorkerHandle], grace_s: float) -> None:
        for handle in handles:
            self.stop(handle, grace_s)
            self.dead[handle.worker_id] = 0

    def alive(self, handle: WorkerHandle) -> bool:
        return handle.worker_id not in self.dead

    def exit_code(self, handle: WorkerHandle) -> int | None:
        return self.dead.get(handle.worker_id)

    def list(self) -> list[WorkerHandle]:
        return list(self._running)


def _register(r: redis.Redis, name: str, launch: dict, resources: list[str]) -> int:
    spec = {
        "class": "X",
        "doc": "",
        "methods": {},
        "data_resources": [{"name": n} for n in resources],
    }
    record = core.ServiceRecord(spec, launch, "digest", 0)
    version = int(r.eval(p.REGISTER_SCRIPT, 1, p.service_key(name), record.to_json()))
    r.sadd(p.SERVICES_KEY, name)
    return version


def test_the_control_loop_over_a_fake_backend(tmp_path):
    valkey = EmbeddedValkey(persist=False).start()
    try:
        r = redis.Redis.from_url(valkey.url)
        settings = Settings.from_env(
            {}, redis_url=valkey.url, data_dir=tmp_path, min_workers=1, max_workers=2
        )
        launch = {"kind": "module", "path": "/x", "module": "service", "class": "X"}
        warm = p.queue_name("t/Warm", _register(r, "t/Warm", launch, []), {})
        adopted = WorkerHandle("w-old", warm, None)
        backend = FakeBackend(running=[adopted])
        orchestrator = Orchestrator(settings, backend)
        # A worker an earlier orchestrator started is adopted, not duplicated.
        orchestrator.step()
        assert [w.handle for w in orchestrator.queues[warm].workers] == [adopted]
        assert backend.specs == []

        # A bound queue that calls were sent to: its worker is started with what a container
        # backend needs, the launch description and the dataset version's folder.
        version = _register(r, "t/Bound", launch, ["robot"])
        bound = p.queue_name("t/Bound", version, {"robot": "robots/PR2@3"})
        info = p.QueueInfo("t/Bound", version, {"robot": "robots/PR2@3"}, core.now_ms())
        r.hset(p.QUEUES_KEY, bound, info.to_json())
        call = p.CallEnvelope("c1", "t/Bound", version, "m", b"", info.bindings, "", 0)
        r.xadd(p.queue_stream(bound), {p.ENTRY_FIELD: call.pack()})
        orchestrator.step()
        (spec,) = backend.specs
        assert spec.queue == bound and spec.launch == launch
        assert spec.service_ref == f"t/Bound@{version}"
        (mount,) = spec.mounts
        assert mount.resource == "robot" and mount.dataset == "robots/PR2@3"
        assert mount.source == tmp_path / "datasets" / "robots" / "PR2" / "versions" / "3"

        # A worker that exits before it was ready is a failed start: the queue backs off,
        # is marked unavailable, and its waiting call fails with the reason.
        r.hset(p.call_key("c1"), "status", p.QUEUED)
        failure = {"startup_failed": {"exception": "OSError", "message": "no robot here"}}
        r.set(p.worker_key(spec.worker_id), codecs.encode(failure, codecs.JSON))
        backend.dead[spec.worker_id] = p.STARTUP_FAILED_EXIT
        orchestrator.step()
        state = orchestrator.queues[bound]
        assert state.workers == [] and len(backend.specs) == 1 and state.retry_at > 0
        assert r.hexists(p.UNAVAILABLE_KEY, bound)
        result = p.CallResult.unpack(r.get(p.result_key("c1")))
        assert result.status == 502 and result.error["reason"] == "no robot here"
        assert r.xlen(p.queue_stream(bound)) == 0

        # A backend that raises backs the queue off; the loop goes on.
        state.retry_at = 0
        backend.fail_starts = True
        orchestrator.step()
        assert state.failures == 2 and state.retry_at > time.monotonic()
        # Callers hear the failure's type; the engine's own text (it may name host paths)
        # stays in the orchestrator's log.
        assert state.unavailable is not None and state.unavailable["exception"] == "RuntimeError"
        assert "engine is down" not in state.unavailable["reason"]
        backend.fail_starts = False

        # After the back-off one worker retries, with or without calls, and is kept while it
        # starts even once the queue has been idle for idle_to_zero_s.
        state.retry_at = 0
        orchestrator.step()
        assert len(state.workers) == 1
        retry = state.workers[0]
        state.last_busy -= 10 * settings.idle_to_zero_s
        orchestrator.step()
        assert state.workers == [retry] and retry.id not in backend.stopped
        # It fails, and nobody has called for that long: the queue goes dormant, with no
        # more retries or refusals (the next call tries again).
        backend.dead[retry.id] = p.STARTUP_FAILED_EXIT
        orchestrator.step()
        assert state.unavailable is None and not r.hexists(p.UNAVAILABLE_KEY, bound)
        state.retry_at = 0
        orchestrator.step()
        assert state.workers == [] and len(backend.specs) == 2

        # A registration nobody stamped for the prune age, with nothing queued, is pruned;
        # a fresh one is kept.
        stale = p.queue_name("t/Bound", version, {"robot": "robots/PR2@1"})
        old_ms = core.now_ms() - (p.QUEUE_PRUNE_AFTER_S + 60) * 1000
        r.hset(p.QUEUES_KEY, stale, p.QueueInfo("t/Bound", version, {}, old_ms).to_json())
        orchestrator.step()
        assert r.hexists(p.QUEUES_KEY, stale) is False and stale not in orchestrator.queues
        assert r.hexists(p.QUEUES_KEY, bound)

        # A version removed from the registry loses its queue and its workers.
        call = p.CallEnvelope("c2", "t/Bound", version, "m", b"", info.bindings, "", 0)
        r.xadd(p.queue_stream(bound), {p.ENTRY_FIELD: call.pack()})
        orchestrator.step()
        started = orchestrator.queues[bound].workers[0].id
        r.eval(p.REMOVE_SCRIPT, 1, p.service_key("t/Bound"), str(version))
        orchestrator.step()
        assert started in backend.stopped
        backend.dead[started] = 0
        orchestrator.step()
        assert bound not in orchestrator.queues and not r.hexists(p.QUEUES_KEY, bound)
        assert not r.hexists(p.UNAVAILABLE_KEY, bound)

        # The step's view is published for the gateway.
        published = codecs.decode(r.get(p.STATUS_KEY), codecs.JSON)
        assert warm in published["queues"] and published["queues"][warm]["ready"] == 0

        orchestrator.shutdown()
        assert "w-old" in backend.stopped
        orchestrator.redis.close()
        r.close()
    finally:
        valkey.stop()


def test_failing_the_waiting_calls_of_an_unavailable_queue_loses_none_it_read(tmp_path):
    """Calls the orchestrator read to fail and did not answer (Valkey went away meanwhile)
    are answered the next time, and a malformed entry does not stop the rest."""
    from brass.errors import ServiceUnavailable

    valkey = EmbeddedValkey(persist=False).start()
    try:
        r = redis.Redis.from_url(valkey.url)
        settings = Settings.from_env({}, redis_url=valkey.url, data_dir=tmp_path)
        orchestrator = Orchestrator(settings, FakeBackend())
        queue = p.queue_name("t/Broken", 1, {})
        stream = p.queue_stream(queue)
        r.xgroup_create(stream, p.GROUP, id="0", mkstream=True)

        def waiting(call_id: str) -> None:
            call = p.CallEnvelope(call_id, "t/Broken", 1, "m", b"", {}, "", 0)
            r.hset(p.call_key(call_id), mapping={"status": p.QUEUED})
            r.xadd(stream, {p.ENTRY_FIELD: call.pack()})

        waiting("read-before")
        # An earlier attempt read this one and went no further.
        r.xreadgroup(p.GROUP, p.ORCHESTRATOR_CONSUMER, {stream: ">"}, count=1)
        waiting("one")
        r.xadd(stream, {p.ENTRY_FIELD: b"not a call"})
        waiting("two")
        error = ServiceUnavailable.of({"service": "t/Broken@1", "exception": "OSError"})
        assert orchestrator._fail_waiting(queue, error) == 3
        for call_id in ("read-before", "one", "two"):
            assert r.hget(p.call_key(call_id), "status") == p.FAILED.encode()
            assert r.exists(p.result_key(call_id))
        assert r.xlen(stream) == 0
        assert r.xinfo_consumers(stream, p.GROUP) == []
    finally:
        valkey.stop()


def test_brass_up_puts_valkey_on_a_unix_socket_that_every_client_reaches(tmp_path):
    """``brass up``'s Valkey listens on a socket in its folder; the URL over it carries the
    password, and a user's credentials put in it, through redis-py and our own link alike.
    A folder too deep for a socket leaves process workers on TCP, and refuses containers."""
    folder = tmp_path / "valkey"
    socket = valkey_socket(Settings(data_dir=tmp_path), folder)
    assert socket == (folder / "socket" / "valkey.sock").absolute()
    valkey = EmbeddedValkey(folder, persist=False, password="p@ss/w:rd", unix_socket=socket)
    valkey.start()
    try:
        admin = valkey.socket_url
        assert admin.startswith("unix://") and "p%40ss%2Fw%3Ard" in admin
        client = redis.Redis.from_url(admin)
        client.acl_setuser("someone", enabled=True, passwords=["+pw"], commands=["+@all"])
        for url in (admin, with_user(admin, "someone", "pw")):
            client_of_url = redis.Redis.from_url(url)
            assert client_of_url.ping()
            (me,) = [c for c in client_of_url.client_list() if c["cmd"] == "client|list"]
            assert "valkey.sock" in me["addr"]  # not loopback TCP
            client_of_url.close()
            link = SyncLink(url)
            assert link.execute([("ACL", "WHOAMI")]) == [b"default" if url == admin else b"someone"]
            link.close()
        client.close()
    finally:
        valkey.stop()
    deep = tmp_path.joinpath(*["a-folder-deep-down"] * 6)
    assert not fits_unix_socket(deep / "valkey" / "socket" / "valkey.sock")
    assert valkey_socket(Settings(data_dir=deep), deep / "valkey") is None
    with pytest.raises(RuntimeError, match="shorter --data-dir"):
        valkey_socket(Settings(data_dir=deep, backend="docker"), deep / "valkey")
