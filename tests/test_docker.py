"""Docker workers on the real engine: images built offline, hardened containers with
read-only datasets and no network but Valkey's socket, drain, redelivery, adoption.

Needs a Docker engine: skipped without one, except under ``CI=true``, where a missing or
unusable engine fails the run."""

from __future__ import annotations

import asyncio
import contextlib
import os
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import redis

import brass
from brass import protocol as p
from brass.settings import Settings
from orchestrator.control import Orchestrator
from orchestrator.embedded import EmbeddedValkey
from tests.conftest import ECHO, KINEMATICS, LEARNING, ROBOT_RECIPE, ROOT, Cluster, wait_for

# The first test builds the images (on a fresh machine: debootstrap, base, Kinematics with
# Pinocchio: a few minutes, once per run); the others reuse them.
pytestmark = [pytest.mark.docker, pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Any:
    from brass_client import images

    try:
        client = images.docker_client()
    except OSError as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI needs a Docker engine for the docker tests: {exc}")
        pytest.skip(f"no Docker engine: {exc}")
    yield client
    client.close()


@pytest.fixture(scope="module")
def built(engine: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The Echo, Kinematics and GraspLearning images, built once (offline, on our base)."""
    from brass_client import images

    cache = tmp_path_factory.mktemp("image-cache")  # build contexts; the engine keeps images
    return {
        name: images.build_service(engine, f"example/{name}", folder, cache, progress=print)
        for name, folder in (
            ("Echo", ECHO.parent),
            ("Kinematics", KINEMATICS.parent),
            ("GraspLearning", LEARNING.parent),
        )
    }


class DockerCluster:
    """A Valkey with a password and a Unix socket, a gateway, and an orchestrator over the
    Docker backend (or the Swarm one) that the test steps by hand."""

    def __init__(
        self, root: Path, backend: str = "docker", queue_wait_s: float = 5, **settings: Any
    ) -> None:
        """``queue_wait_s``: the gateway's, how long a call waits for a worker to take it."""
        from orchestrator.docker_backend import DockerBackend
        from orchestrator.swarm_backend import SwarmBackend

        socket = root / "valkey" / "socket" / "valkey.sock"
        self.valkey = EmbeddedValkey(
            persist=False, password=secrets.token_hex(8), unix_socket=socket
        ).start()
        self.cluster = Cluster(self.valkey, root / "data", queue_wait_s=queue_wait_s)
        self.settings = Settings.from_env(
            {},
            redis_url=self.valkey.url,
            data_dir=root / "data",
            valkey_socket=str(socket),
            backend=backend,
            **{
                "lease_ms": 1500,
                "call_timeout_s": 60,
                "min_workers": 1,
                "max_workers": 2,
                **settings,
            },
        )
        self.backend: Any = (
            SwarmBackend(self.settings) if backend == "swarm" else DockerBackend(self.settings)
        )
        self.orchestrator = Orchestrator(self.settings, self.backend)
        self.key = self.cluster.admin_key

    def load(self, name: str, image: Any) -> str:
        body = {"spec": image.spec, "launch": image.launch}
        answer = self.cluster.http.post(
            f"/services/{name}", json=body, headers={"Authorization": f"Bearer {self.key}"}
        )
        assert answer.status_code == 201, answer.text
        return f"{name}@{answer.json()['version']}"

    def kinematics_pair(self, image: Any, host_name: str) -> tuple[str, str]:
        """The ``robots/PR2`` dataset, ``example/Kinematics`` loaded from ``image``, and the
        same service loaded from the host as ``host_name`` with a process worker bound to
        the PR2 (the answer to compare with): (image ref, host ref)."""
        subprocess.run(
            [sys.executable, str(ROBOT_RECIPE), "--url", self.cluster.url, "--robot", "PR2"],
            env=self.cluster.client_env,
            check=True,
            capture_output=True,
        )
        in_image = self.load("example/Kinematics", image)
        on_host = self.cluster.load(KINEMATICS, host_name)
        self.cluster.worker(on_host, "robot=robots/PR2@1")
        return in_image, on_host

    def step_until(self, predicate: Any, what: str, timeout_s: float = 60) -> Any:
        def stepped() -> Any:
            self.orchestrator.step()
            return predicate()

        return wait_for(stepped, timeout_s, what)

    def containers(self) -> list[Any]:
        # ignore_removed, as the backend's own listing: the SDK inspects each container it
        # lists, and the orchestrator may remove one in between.
        return self.backend.client.containers.list(
            filters={"label": [f"io.brass.instance={self.backend.instance}"]},
            ignore_removed=True,
        )

    def close(self) -> None:
        import docker.errors

        try:
            self.orchestrator.shutdown()
            for container in self.backend.client.containers.list(
                all=True,
                filters={"label": [f"io.brass.instance={self.backend.instance}"]},
                ignore_removed=True,
            ):
                # The backend's own stop threads may be removing it at the same moment.
                with contextlib.suppress(docker.errors.NotFound, docker.errors.APIError):
                    container.remove(force=True)
        finally:
            self.orchestrator.redis.close()
            self.backend.client.close()
            self.cluster.close()
            self.valkey.stop()


@pytest.fixture
def docker_cluster(built: dict[str, Any], tmp_path: Path) -> Iterator[DockerCluster]:
    cluster = DockerCluster(tmp_path)
    yield cluster
    cluster.close()


def _workers_of(cluster: DockerCluster, queue: str) -> list[Any]:
    state = cluster.orchestrator.queues.get(queue)
    return [w.handle for w in state.workers] if state else []


def test_kinematics_in_a_container_answers_as_the_process_worker(
    docker_cluster: DockerCluster, built: dict[str, Any]
):
    c = docker_cluster
    in_image, on_host = c.kinematics_pair(built["Kinematics"], "tests/HostKinematics")
    joints = np.array([0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3])
    url = c.cluster.url
    host_pose = brass.connect(f"{url}/services/{on_host}", robot="robots/PR2", api_key=c.key)
    expected = host_pose.forwardKinematics("rightarm", joints)

    box: dict[str, Any] = {}
    proxy = brass.connect(f"{url}/services/{in_image}", robot="robots/PR2", api_key=c.key)
    thread = threading.Thread(
        target=lambda: box.update(pose=proxy.forwardKinematics("rightarm", joints))
    )
    thread.start()  # the call registers its queue; the orchestrator starts a container for it
    queue = p.queue_name(
        "example/Kinematics", int(in_image.split("@")[1]), {"robot": "robots/PR2@1"}
    )
    c.step_until(lambda: _workers_of(c, queue), "a container for the bound queue")
    thread.join(90)
    assert np.allclose(box["pose"], expected, atol=1e-12)

    # The container as the engine sees it: hardened, datasets read-only, no network.
    (container,) = [x for x in c.containers() if x.labels["io.brass.queue"] == queue]
    host = container.attrs["HostConfig"]
    assert container.attrs["Config"]["User"] == "10001:10001"
    assert host["ReadonlyRootfs"] is True and host["Init"] is True
    assert host["CapDrop"] == ["ALL"] and "no-new-privileges" in host["SecurityOpt"]
    assert host["Memory"] > 0 and host["NanoCpus"] > 0 and host["PidsLimit"] > 0
    assert host["NetworkMode"] == "none"
    mounts = {m["Destination"]: m for m in container.attrs["Mounts"]}
    assert mounts["/datasets/robot"]["RW"] is False and mounts["/run/brass"]["RW"] is False
    assert container.attrs["Config"]["Env"].count("OMP_NUM_THREADS=1") == 1
    # An actual write to the dataset, from inside, fails.
    code, output = container.exec_run(
        ["python", "-c", "open('/datasets/robot/model.urdf', 'a').write('x')"]
    )
    assert code != 0 and b"Read-only file system" in output
    code, output = container.exec_run(["python", "-c", "open('/opt/service/x', 'w')"])
    assert code != 0


def test_containers_write_datasets_only_through_commits(
    docker_cluster: DockerCluster, built: dict[str, Any]
):
    """A writable binding in a container: the dataset's versions mounted read-only, the
    call's working copy in the container's /tmp, its changes committed by the gateway."""
    c = docker_cluster
    name = f"tests/w_{secrets.token_hex(4)}"
    dataset = brass.connect_to_dataset(name, url=c.cluster.url, create=True, api_key=c.key)
    service = c.load("example/GraspLearning", built["GraspLearning"])
    queue = p.queue_name(
        "example/GraspLearning", int(service.split("@")[1]), {"outcomes": f"{name}@rw"}
    )
    headers = {"Authorization": f"Bearer {c.key}"}
    reports = 6

    def report(i: int) -> httpx.Response:
        body = {"part": "p1", "angle": 30.0 * i, "success": i % 2 == 0}
        return c.cluster.http.post(
            f"/services/{service}/report", json=body, params={"outcomes": name}, headers=headers
        )

    answers: list[httpx.Response] = []

    def send_all() -> None:
        with ThreadPoolExecutor(reports) as pool:
            answers.extend(pool.map(report, range(reports)))

    thread = threading.Thread(target=send_all)
    thread.start()
    c.step_until(lambda: len(_workers_of(c, queue)) == 2 or not thread.is_alive(), "containers")
    thread.join(90)
    assert [a.status_code for a in answers] == [200] * reports, answers[0].text
    assert sorted(a.json()["reports"] for a in answers) == list(range(1, reports + 1))
    assert dataset.info()["latest"] == reports
    assert len(dataset.get("/parts/p1.jsonl").splitlines()) == reports
    (container, *_) = [x for x in c.containers() if x.labels["io.brass.queue"] == queue]
    mounts = {m["Destination"]: m for m in container.attrs["Mounts"]}
    assert mounts["/datasets/outcomes"]["RW"] is False
    code, output = container.exec_run(
        ["python", "-c", "open('/datasets/outcomes/1/parts/p1.jsonl', 'a').write('x')"]
    )
    assert code != 0 and (b"Read-only file system" in output or b"Permission denied" in output)


def test_a_killed_container_s_call_is_answered_once_and_sigterm_drains(
    docker_cluster: DockerCluster, built: dict[str, Any]
):
    c = docker_cluster
    service = c.load("example/Echo", built["Echo"])
    queue = service
    c.step_until(lambda: _workers_of(c, queue), "a warm container")
    echo = brass.connect(f"{c.cluster.url}/services/{service}", api_key=c.key)
    assert echo.echo([1, 2]) == [1, 2]

    # SIGKILL mid-call: the call is redelivered to another container and answered once.
    future = echo.sleep.submit(2.0)
    wait_for(
        lambda: any(
            b'"call": "' in (c.cluster.redis.get(p.worker_key(h.worker_id)) or b"")
            and b'"call": null' not in (c.cluster.redis.get(p.worker_key(h.worker_id)) or b"")
            for h in _workers_of(c, queue)
        ),
        what="the call to start",
    )
    (victim,) = _workers_of(c, queue)
    c.backend.client.containers.get(victim.ref).kill()
    c.step_until(
        lambda: any(h.worker_id != victim.worker_id for h in _workers_of(c, queue)),
        "a replacement container",
    )
    assert future.result(90) >= 2.0
    records = [
        c.cluster.redis.hgetall(k)
        for k in c.cluster.redis.scan_iter("brass:call:*")
        if c.cluster.redis.hget(k, "method") == b"sleep"
    ]
    assert len(records) == 1 and records[0][b"attempt"] == b"2"

    # SIGTERM during a call: the container finishes it before it exits.
    future = echo.sleep.submit(2.0)
    time.sleep(0.8)
    (worker,) = _workers_of(c, queue)
    c.backend.stop(worker, 30)
    assert future.result(60) >= 2.0
    wait_for(lambda: not c.backend.alive(worker), what="the drained container to exit")


def test_an_orchestrator_restart_adopts_running_containers(
    docker_cluster: DockerCluster, built: dict[str, Any]
):
    c = docker_cluster
    service = c.load("example/Echo", built["Echo"])
    c.step_until(lambda: _workers_of(c, service), "a warm container")
    (before,) = [x.name for x in c.containers()]
    # A container that exited while no orchestrator watched it is cleared away at start.
    stale = c.backend.client.containers.create(
        built["Echo"].tag, ["true"], labels={"io.brass.instance": c.backend.instance}
    )
    stale.start()
    stale.wait(timeout=30)
    again = Orchestrator(c.settings, c.backend)  # as after a restart
    assert stale.id not in [x.id for x in c.backend.client.containers.list(all=True)]
    for _ in range(8):
        again.step()
    assert [x.name for x in c.containers()] == [before]  # adopted, not duplicated
    assert [w.id for w in again.queues[service].workers] == [before]
    c.orchestrator.redis.close()
    c.orchestrator = again


def test_an_image_without_a_service_is_refused_clearly(engine: Any, built: dict[str, Any]):
    from brass_client import images

    with pytest.raises(images.ImageError, match="holds no loadable service"):
        images.describe_image(engine, built["Echo"].tag, "/opt/service/missing.py")


def test_the_worker_user_reaches_valkey_only_through_the_socket(
    docker_cluster: DockerCluster, built: dict[str, Any]
):
    c = docker_cluster
    service = c.load("example/Echo", built["Echo"])
    c.step_until(lambda: _workers_of(c, service), "a warm container")
    (container,) = c.containers()
    env = dict(e.split("=", 1) for e in container.attrs["Config"]["Env"])
    url = env["BRASS_REDIS_URL"]
    assert url.startswith("unix://brass-w-") and "/run/brass/valkey.sock" in url
    assert "BRASS_API_KEY" not in env and "BRASS_DATA_DIR" not in env
    code, output = container.exec_run(
        [
            "python",
            "-c",
            "import redis, os; r = redis.Redis.from_url(os.environ['BRASS_REDIS_URL']);"
            "r.hset('brass:service:{example/Echo}', '1', '{}')",
        ]
    )
    assert code != 0 and b"NoPermission" in output
    with redis.Redis.from_url(c.valkey.url) as operator:
        assert operator.hget(p.service_key("example/Echo"), "1") != b"{}"


def test_compose_serves_a_call_and_down_leaves_nothing(
    engine: Any, built: dict[str, Any], tmp_path
):
    from brass_client import images
    from orchestrator.docker_backend import instance_of
    from orchestrator.embedded import free_port

    home = tmp_path / "home"
    home.mkdir()
    port = free_port()
    project = f"brasstest{secrets.token_hex(3)}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    env.update(
        BRASS_HOME=str(home),
        BRASS_VALKEY_PASSWORD=secrets.token_hex(8),
        BRASS_PORT=str(port),
        BRASS_IMAGE=images.base_tag(),
    )
    compose = ["docker-compose", "-p", project, "-f", str(ROOT / "compose.yaml")]
    up = subprocess.run([*compose, "up", "-d"], env=env, capture_output=True, text=True)
    assert up.returncode == 0, up.stderr
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: _healthy(url), 60, "the composed gateway")
        key_file = home / "admin.key"
        wait_for(key_file.exists, 60, "the admin key")
        key = key_file.read_text().strip()
        echo = built["Echo"]
        loaded = httpx.post(
            f"{url}/services/example/Echo",
            json={"spec": echo.spec, "launch": echo.launch},
            headers={"Authorization": f"Bearer {key}"},
            timeout=30,
        )
        assert loaded.status_code == 201, loaded.text
        # The orchestrator keeps Echo warm: a container; the call goes through it.
        proxy = brass.connect(f"{url}/services/example/Echo", api_key=key, timeout_s=60)
        assert proxy.echo({"composed": True}) == {"composed": True}
        workers = engine.containers.list(
            filters={"label": [f"io.brass.instance={instance_of(Settings(data_dir=home))}"]}
        )
        assert len(workers) == 1 and workers[0].attrs["HostConfig"]["NetworkMode"] == "none"
    finally:
        down = subprocess.run(
            [*compose, "down", "-v", "--timeout", "60"], env=env, capture_output=True, text=True
        )
    assert down.returncode == 0, down.stderr
    label = f"com.docker.compose.project={project}"
    assert engine.containers.list(all=True, filters={"label": label}) == []
    instance = f"io.brass.instance={instance_of(Settings(data_dir=home))}"
    assert engine.containers.list(all=True, filters={"label": instance}) == []
    assert engine.networks.list(filters={"label": label}) == []
    assert engine.volumes.list(filters={"label": label}) == []


def _healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def test_a_service_joins_a_network_only_if_the_operator_allows_it(
    engine: Any, built: dict[str, Any], tmp_path
):
    from orchestrator.backend import WorkerSpec
    from orchestrator.docker_backend import DockerBackend

    name = f"brass-test-{secrets.token_hex(3)}"
    network = engine.networks.create(name, internal=True)
    launch = {**built["Echo"].launch, "network": name}
    spec = WorkerSpec(
        f"w-{secrets.token_hex(4)}", "example/Echo@1", p.QueueInfo("example/Echo", 1), launch
    )
    socket = str(tmp_path / "socket" / "valkey.sock")
    closed = DockerBackend(Settings(data_dir=tmp_path, valkey_socket=socket))
    opened = DockerBackend(Settings(data_dir=tmp_path, valkey_socket=socket, worker_networks=name))
    try:
        with pytest.raises(ValueError, match="BRASS_WORKER_NETWORKS"):
            closed.start(spec)
        handle = opened.start(spec)
        container = engine.containers.get(handle.ref)
        assert container.attrs["HostConfig"]["NetworkMode"] == name
        container.remove(force=True)
    finally:
        network.remove()
        closed.client.close()
        opened.client.close()


def test_a_burst_scales_containers_from_zero_to_the_maximum_and_back(
    built: dict[str, Any], tmp_path: Path
):
    # A call may wait for a container to start: on a loaded VM the first starts took over 5 s.
    c = DockerCluster(
        tmp_path,
        queue_wait_s=30,
        min_workers=0,
        max_workers=3,
        downscale_delay_s=0.5,
        idle_to_zero_s=1.0,
    )
    stop = threading.Event()
    loop = threading.Thread(target=c.orchestrator.run, args=(stop,))
    try:
        service = c.load("tests/DockerEcho", built["Echo"])
        loop.start()
        time.sleep(1)
        assert c.containers() == []  # min 0: nothing before a call
        peak = 0

        async def burst() -> list[Any]:
            headers = {"Authorization": f"Bearer {c.key}"}
            async with httpx.AsyncClient(
                base_url=c.cluster.url, timeout=120, headers=headers
            ) as client:
                return await asyncio.gather(
                    *(
                        client.post(f"/services/{service}/sleep", json={"seconds": 0.5})
                        for _ in range(12)
                    )
                )

        box: dict[str, Any] = {}
        caller = threading.Thread(target=lambda: box.update(answers=asyncio.run(burst())))
        caller.start()
        while caller.is_alive():
            peak = max(peak, len(c.containers()))
            time.sleep(0.1)
        assert [a.status_code for a in box["answers"]] == [200] * 12
        assert peak == 3
        wait_for(lambda: not c.containers(), timeout_s=60, what="back to zero containers")
    finally:
        stop.set()
        if loop.is_alive():
            loop.join(120)
        c.close()
