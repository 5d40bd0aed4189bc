"""The orchestrator with the process backend (warm workers, on-demand workers, scaling up
under backlog and down when idle) and over a fake backend (adoption, what a worker is started
with, back-off, pruning). Each test gets a Valkey of its own (it manages every queue)."""

from __future__ import annotations

import threading

import redis

import brass
from brass import core
from brass import protocol as p
from brass.settings import Settings
from orchestrator.backend import WorkerHandle, WorkerSpec
from orchestrator.control import Orchestrator
from orchestrator.embedded import EmbeddedValkey
from orchestrator.process import ProcessBackend
from tests.conftest import ECHO, ROOT, Cluster, wait_for

READER = ROOT / "tests" / "services" / "reader" / "service.py"


def test_scaling_with_the_process_backend(tmp_path):
    valkey = EmbeddedValkey(persist=False).start()
    cluster = Cluster(valkey, tmp_path, queue_wait_s=30)
    settings = Settings.from_env(
        {},
        redis_url=valkey.url,
        data_dir=tmp_path,
        min_workers=1,
        max_workers=2,
        idle_timeout_s=1.5,
        lease_ms=1500,
    )
    orchestrator = Orchestrator(settings, ProcessBackend(settings, drain_timeout_s=10))
    stop = threading.Event()
    runner = threading.Thread(target=orchestrator.run, args=(stop,))
    runner.start()
    try:
        echo = cluster.load(ECHO)
        # A service without data resources is kept warm: one worker, before any call.
        wait_for(lambda: len(orchestrator.queues.get(echo, _empty).workers) == 1, what="warm")
        key = cluster.admin_key  # this Valkey's, not the session's
        assert brass.connect(f"{cluster.url}/services/{echo}", api_key=key).echo(3) == 3

        # A queue with bindings gets a worker when its first call arrives.
        dataset = brass.connect_to_dataset("tests/orch", url=cluster.url, create=True, api_key=key)
        dataset.put("/greeting", b"hi")
        dataset.create_version()
        reader = cluster.load(READER)
        read = brass.connect(f"{cluster.url}/services/{reader}", data="tests/orch", api_key=key)
        assert read.read("/greeting") == "hi"
        bound = p.queue_name(reader.split("@")[0], 1, {"data": "tests/orch@1"})
        assert len(orchestrator.queues[bound].workers) == 1

        # A backlog brings a second worker (the maximum), then idleness takes both away
        # from the bound queue, while the warm queue keeps its one.
        sleeper = brass.connect(f"{cluster.url}/services/{echo}", api_key=key)
        futures = [sleeper.sleep.submit(1.5) for _ in range(6)]
        wait_for(lambda: len(orchestrator.queues[echo].workers) == 2, what="a second worker")
        assert all(f.result(60) >= 1.5 for f in futures)
        wait_for(lambda: not orchestrator.queues[bound].workers, timeout_s=30, what="idle stop")
        wait_for(
            lambda: len(orchestrator.queues[echo].workers) == 1,
            timeout_s=30,
            what="back to the warm minimum",
        )
    finally:
        stop.set()
        runner.join(60)
        cluster.close()
        valkey.stop()
    assert not any(state.workers for state in orchestrator.queues.values())


class _Empty:
    workers: list = []


_empty = _Empty()


class FakeBackend:
    """Starts nothing: records what the orchestrator asked for (the ``Backend`` seam)."""

    def __init__(self, running: list[WorkerHandle] | None = None) -> None:
        self.specs: list[WorkerSpec] = []
        self.dead: dict[str, int] = {}
        self.stopped: list[str] = []
        self._running = running or []

    def start(self, spec: WorkerSpec) -> WorkerHandle:
        self.specs.append(spec)
        return WorkerHandle(spec.worker_id, spec.queue, None)

    def stop(self, handle: WorkerHandle) -> None:
        self.stopped.append(handle.worker_id)

    def stop_all(self, handles: list[WorkerHandle]) -> None:
        for handle in handles:
            self.stop(handle)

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
        assert orchestrator.queues[warm].workers == [adopted] and backend.specs == []

        # A bound queue that calls were sent to: its worker is started with what a container
        # backend needs, the launch description and the dataset version's folder.
        version = _register(r, "t/Bound", launch, ["robot"])
        bound = p.queue_name("t/Bound", version, {"robot": "robots/PR2@3"})
        info = p.QueueInfo("t/Bound", version, {"robot": "robots/PR2@3"}, core.now_ms())
        r.hset(p.QUEUES_KEY, bound, info.to_json())
        r.xadd(p.queue_stream(bound), {p.ENTRY_FIELD: b"x"})
        orchestrator.step()
        (spec,) = backend.specs
        assert spec.queue == bound and spec.launch == launch
        assert spec.service_ref == f"t/Bound@{version}"
        (mount,) = spec.mounts
        assert mount.resource == "robot" and mount.dataset == "robots/PR2@3"
        assert mount.source == tmp_path / "datasets" / "robots" / "PR2" / "versions" / "3"

        # A worker that exits with an error is not restarted at once (back-off).
        backend.dead[spec.worker_id] = 1
        orchestrator.step()
        assert orchestrator.queues[bound].workers == [] and len(backend.specs) == 1
        assert orchestrator.queues[bound].retry_at > 0

        # A registration nobody stamped for the prune age, with nothing queued, is pruned;
        # a fresh one is kept.
        stale = p.queue_name("t/Bound", version, {"robot": "robots/PR2@1"})
        old_ms = core.now_ms() - (p.QUEUE_PRUNE_AFTER_S + 60) * 1000
        r.hset(p.QUEUES_KEY, stale, p.QueueInfo("t/Bound", version, {}, old_ms).to_json())
        orchestrator.step()
        assert r.hexists(p.QUEUES_KEY, stale) is False and stale not in orchestrator.queues
        assert r.hexists(p.QUEUES_KEY, bound)

        # A version removed from the registry loses its queue and its workers.
        backend.dead.clear()
        r.xadd(p.queue_stream(bound), {p.ENTRY_FIELD: b"y"})
        orchestrator.queues[bound].retry_at = 0
        orchestrator.step()
        started = orchestrator.queues[bound].workers[0].worker_id
        r.eval(p.REMOVE_SCRIPT, 1, p.service_key("t/Bound"), str(version))
        orchestrator.step()
        assert started in backend.stopped and bound not in orchestrator.queues
        assert not r.hexists(p.QUEUES_KEY, bound)

        orchestrator.shutdown()
        assert set(backend.stopped) == {"w-old", started}
        orchestrator.redis.close()
        r.close()
    finally:
        valkey.stop()
