"""The orchestrator with the process backend: warm workers, on-demand workers, scaling up
under backlog and down when idle. It gets a Valkey of its own (it manages every queue)."""

from __future__ import annotations

import threading

import brass
from brass import protocol as p
from brass.settings import Settings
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
        assert brass.connect(f"{cluster.url}/services/{echo}").echo(3) == 3

        # A queue with bindings gets a worker when its first call arrives.
        dataset = brass.connect_to_dataset("tests/orch", url=cluster.url, create=True)
        dataset.put("/greeting", b"hi")
        dataset.create_version()
        reader = cluster.load(READER)
        read = brass.connect(f"{cluster.url}/services/{reader}", data="tests/orch")
        assert read.read("/greeting") == "hi"
        bound = p.queue_name(reader.split("@")[0], 1, {"data": "tests/orch@1"})
        assert len(orchestrator.queues[bound].workers) == 1

        # A backlog brings a second worker (the maximum), then idleness takes both away
        # from the bound queue, while the warm queue keeps its one.
        sleeper = brass.connect(f"{cluster.url}/services/{echo}")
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
