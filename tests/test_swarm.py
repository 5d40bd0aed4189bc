"""The Swarm backend on a real one-node swarm: one service per queue, its replicas set by the
policy, hardened and cut off from every network, drained on scale-down, adopted after a
restart, and nothing left behind.

The swarm is made here (``docker swarm init --advertise-addr 127.0.0.1``) when the engine is in
none, and left (``docker swarm leave --force``) only then. Needs a Docker engine: skipped
without one, except under ``CI=true``, where a missing engine or swarm fails the run."""

from __future__ import annotations

import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import docker.errors
import numpy as np
import pytest

import brass
from brass import protocol as p
from orchestrator.control import Orchestrator
from orchestrator.swarm_backend import SwarmBackend
from tests.conftest import wait_for
from tests.test_docker import DockerCluster, built, engine  # noqa: F401  (fixtures)

pytestmark = [pytest.mark.docker, pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def swarm(engine: Any) -> Iterator[None]:  # noqa: F811
    """A swarm this engine manages: its own if it has one, else one made for these tests."""
    state = engine.info().get("Swarm", {}).get("LocalNodeState")
    had_bridge = bool(engine.networks.list(names=["docker_gwbridge"]))
    made = False
    if state != "active":
        done = subprocess.run(
            ["docker", "swarm", "init", "--advertise-addr", "127.0.0.1"],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            if os.environ.get("CI") == "true":
                pytest.fail(f"CI needs a swarm for the Swarm tests: {done.stderr.strip()}")
            pytest.skip(f"cannot make a swarm: {done.stderr.strip()}")
        made = True
    yield
    if made:
        subprocess.run(["docker", "swarm", "leave", "--force"], capture_output=True, check=True)
        if not had_bridge:  # the bridge `swarm init` makes outlives the swarm
            subprocess.run(["docker", "network", "rm", "docker_gwbridge"], capture_output=True)


@pytest.fixture
def swarm_cluster(swarm: None, built: dict[str, Any], tmp_path: Path) -> Iterator[DockerCluster]:  # noqa: F811
    # Swarm schedules a task before its container starts: a replica that fails at start
    # fails later than a container would (seen past 5 s in CI), and the calls waiting for
    # it must still be there to be failed with its reason.
    cluster = DockerCluster(tmp_path, backend="swarm", queue_wait_s=20)
    yield cluster
    cluster.close()
    _assert_nothing_left(cluster.backend)


def _assert_nothing_left(backend: SwarmBackend) -> None:
    mine = {"label": f"io.brass.instance={backend.instance}"}
    assert backend.client.api.services(filters=mine) == []
    wait_for(
        lambda: backend.client.networks.list(filters=mine) == [],
        timeout_s=30,
        what="the queue networks to be removed",
    )


def _ready(c: DockerCluster, queue: str) -> list[Any]:
    state = c.orchestrator.queues.get(queue)
    return [w for w in state.workers if w.ready] if state else []


def _task_container(c: DockerCluster, task_id: str) -> Any:
    task = c.backend.client.api.inspect_task(task_id)
    return c.backend.client.containers.get(task["Status"]["ContainerStatus"]["ContainerID"])


def test_a_bound_queue_runs_as_a_hardened_isolated_swarm_service_and_is_adopted(
    swarm_cluster: DockerCluster,
    built: dict[str, Any],  # noqa: F811
):
    c = swarm_cluster
    in_image, on_host = c.kinematics_pair(built["Kinematics"], "tests/SwarmHostKinematics")
    joints = np.array([0.3, -0.1, 0.2, -0.6, 0.5, -0.3, 0.1])
    url = c.cluster.url
    host = brass.connect(f"{url}/services/{on_host}", robot="robots/PR2", api_key=c.key)
    expected = host.forwardKinematics("rightarm", joints)

    box: dict[str, Any] = {}
    proxy = brass.connect(f"{url}/services/{in_image}", robot="robots/PR2", api_key=c.key)
    caller = threading.Thread(
        target=lambda: box.update(pose=proxy.forwardKinematics("rightarm", joints))
    )
    caller.start()  # registers the bound queue: the orchestrator makes its Swarm service
    queue = p.queue_name(
        "example/Kinematics", int(in_image.split("@")[1]), {"robot": "robots/PR2@1"}
    )
    c.step_until(lambda: _ready(c, queue), "a ready replica of the bound queue", timeout_s=120)
    caller.join(90)
    assert np.allclose(box["pose"], expected, atol=1e-12)

    # The service as Swarm holds it: one per queue, labelled, a grace of the call deadline.
    name = c.backend.service_name(queue)
    service = c.backend.client.services.get(name)
    spec = service.attrs["Spec"]
    assert spec["Labels"]["io.brass.queue"] == queue
    assert spec["Mode"]["Replicated"]["Replicas"] == 1
    grace_ns = spec["TaskTemplate"]["ContainerSpec"]["StopGracePeriod"]
    assert grace_ns >= c.settings.call_timeout_s * 1e9

    # Its replica: hardened like a Docker worker, datasets read-only, no way out.
    (worker,) = _ready(c, queue)
    assert worker.id == f"w-{worker.handle.ref}"  # the task's id is in the worker's
    container = _task_container(c, worker.handle.ref)
    host_config = container.attrs["HostConfig"]
    assert container.attrs["Config"]["User"] == "10001:10001"
    assert host_config["ReadonlyRootfs"] is True and host_config["Init"] is True
    assert host_config["CapDrop"] == ["ALL"]
    assert host_config["Memory"] > 0 and host_config["NanoCpus"] > 0
    assert host_config["PidsLimit"] > 0
    mounts = {m["Destination"]: m for m in container.attrs["Mounts"]}
    assert mounts["/datasets/robot"]["RW"] is False and mounts["/run/brass"]["RW"] is False
    assert set(container.attrs["NetworkSettings"]["Networks"]) == {name}
    assert c.backend.client.networks.get(name).attrs["Internal"] is True
    code, output = container.exec_run(
        ["python", "-c", "open('/datasets/robot/model.urdf', 'a').write('x')"]
    )
    assert code != 0 and b"Read-only file system" in output
    code, output = container.exec_run(
        ["python", "-c", "import socket; socket.create_connection(('172.17.0.1', 53), 2)"]
    )
    assert code != 0 and b"unreachable" in output.lower(), output

    # A restarted orchestrator adopts the replica: same worker, no second task.
    again = Orchestrator(c.settings, SwarmBackend(c.settings))
    for _ in range(10):
        again.step()
        time.sleep(0.1)
    assert [w.id for w in again.queues[queue].workers] == [worker.id]
    assert len([t for t in service.tasks() if t["Status"]["State"] == "running"]) == 1
    c.orchestrator.redis.close()
    c.orchestrator = again


def test_replicas_follow_the_load_and_a_replica_swarm_stops_drains_its_call(
    swarm: None,
    built: dict[str, Any],  # noqa: F811
    tmp_path: Path,
):
    c = DockerCluster(
        tmp_path,
        backend="swarm",
        min_workers=0,
        max_workers=2,
        downscale_delay_s=0.5,
        idle_to_zero_s=2.0,
    )
    try:
        stop = threading.Event()
        loop = threading.Thread(target=c.orchestrator.run, args=(stop,))
        try:
            service = c.load("tests/SwarmEcho", built["Echo"])
            loop.start()
            echo = brass.connect(f"{c.cluster.url}/services/{service}", api_key=c.key)
            time.sleep(1)
            assert c.backend.list() == []  # min 0: no replica before a call
            futures = [echo.sleep.submit(1.0) for _ in range(6)]
            peak = 0
            while not all(f.done() for f in futures):
                peak = max(peak, len([h for h in c.backend.list() if not h.draining]))
                time.sleep(0.1)
            assert all(f.result(1) >= 1.0 for f in futures)
            assert peak == 2
            wait_for(lambda: c.backend.list() == [], timeout_s=90, what="back to zero replicas")
        finally:
            stop.set()
            loop.join(120)

        # Stepped by hand now (the loop's shutdown removed the service; a call makes it again):
        # a replica with a call in flight, and Swarm told to stop it.
        future = echo.sleep.submit(3.0)
        c.step_until(
            lambda: any(w.beat.get("call") for w in _ready(c, service)),
            "the call to start on a replica",
            timeout_s=120,
        )
        (worker,) = _ready(c, service)
        c.backend.scale(service, 0, None)  # as Swarm picking this replica to stop
        c.step_until(
            lambda: worker in c.orchestrator.queues[service].draining,
            "the replica to drain",
            timeout_s=30,
        )
        assert future.result(60) >= 3.0
        records = [
            c.cluster.redis.hgetall(k)
            for k in c.cluster.redis.scan_iter("brass:call:*")
            if c.cluster.redis.hget(k, "method") == b"sleep"
        ]
        assert sorted(r[b"attempt"] for r in records) == [b"1"] * 7  # none redelivered
        wait_for(lambda: not c.backend.alive(worker.handle), timeout_s=60, what="the drained exit")
        assert c.backend.exit_code(worker.handle) == 0
    finally:
        c.close()  # a failure above must not leave its gateway and Valkey running
    _assert_nothing_left(c.backend)


def test_a_replica_that_cannot_start_fails_its_calls_clearly_with_its_log_kept(
    swarm_cluster: DockerCluster,
    built: dict[str, Any],  # noqa: F811
):
    c = swarm_cluster
    image = built["Echo"]
    body = {"spec": image.spec, "launch": {**image.launch, "class": "NoSuchService"}}
    answer = c.cluster.http.post(
        "/services/tests/SwarmBroken", json=body, headers={"Authorization": f"Bearer {c.key}"}
    )
    assert answer.status_code == 201, answer.text
    broken = f"tests/SwarmBroken@{answer.json()['version']}"
    stop = threading.Event()
    loop = threading.Thread(target=c.orchestrator.run, args=(stop,))
    loop.start()
    try:
        reply = c.cluster.post(broken, "echo", {"value": 1})
        assert reply.status_code == 502, reply.text
        error = reply.json()["error"]
        assert error["type"] == "ServiceUnavailable" and "NoSuchService" in error["message"]
        # Known now: refused before it is queued.
        again = c.cluster.post(broken, "echo", {"value": 2})
        assert again.status_code == 502

        # Swarm would restart the failed replica at once; the back-off holds it at zero.
        def replicas() -> int:
            # Read by name each time: a service scaled to zero whose task has ended is
            # removed (``_remove_idle``), and made again for the retry.
            try:
                service = c.backend.client.services.get(c.backend.service_name(broken))
            except docker.errors.NotFound:
                return 0
            return int(service.attrs["Spec"]["Mode"]["Replicated"]["Replicas"])

        wait_for(lambda: replicas() == 0, timeout_s=10, what="no replica while backing off")
        wait_for(lambda: replicas() == 1, timeout_s=30, what="a retry after the back-off")
        # The failed replica's log is kept where `brass logs` reads it.
        folder = c.settings.worker_log_dir("tests/SwarmBroken")
        logs = wait_for(lambda: list(folder.glob("*.log")), what="the failed replica's log")
        assert b"NoSuchService" in logs[0].read_bytes()
    finally:
        stop.set()
        loop.join(120)
