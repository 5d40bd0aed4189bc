"""Brass across hosts, with real partitions: containers on a private Docker network stand for
machines (Valkey; two gateways; two worker hosts), and ``docker network disconnect`` cuts one
off mid-call.

- A worker host cut off while it runs a call: the call is redelivered once its lease lapses,
  run by the other host and answered exactly once; the cut-off host's own result, written when
  it is back, is discarded, and it serves calls again.
- A gateway host cut off after it accepted an asynchronous call: the call completes, and
  another gateway answers for it.

No orchestrator runs: workers are started on their hosts as an engine (Swarm, KEDA) would.
Needs a Docker engine: skipped without one, except under ``CI=true``."""

from __future__ import annotations

import secrets
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import redis

from brass import protocol as p
from orchestrator.admin import ensure_admin_key
from tests.conftest import wait_for
from tests.test_docker import built, engine  # noqa: F401  (fixtures)

pytestmark = [pytest.mark.docker, pytest.mark.slow, pytest.mark.timeout(600)]

LEASE_MS = 2000


class Hosts:
    """The machines of one test, each a container on the test's own network."""

    def __init__(self, client: Any, echo: Any, tmp: Any) -> None:
        from brass_client import images

        self.client = client
        self.tag = secrets.token_hex(4)
        self.network = client.networks.create(f"brass-mh-{self.tag}", driver="bridge")
        self.password = secrets.token_hex(12)
        self.url = f"redis://:{self.password}@valkey:6379/0"
        self.containers: dict[str, Any] = {}
        base = images.base_tag()
        self.run("valkey", base, ["python", "-m", "orchestrator", "valkey"], ports=(6379,))
        port = self.port("valkey", 6379)
        self.redis = redis.Redis(port=port, password=self.password)
        wait_for(self._pong, timeout_s=60, what="Valkey on its host")
        key = ensure_admin_key(self.redis, tmp / "admin.key")
        self.gateways = {}
        for name in ("gw1", "gw2"):
            self.run(name, base, ["python", "-m", "brass_server"], ports=(8888,))
            self.gateways[name] = httpx.Client(
                base_url=f"http://127.0.0.1:{self.port(name, 8888)}",
                timeout=60,
                headers={"Authorization": f"Bearer {key}"},
            )
        for name in self.gateways:
            wait_for(lambda n=name: self._healthy(n), timeout_s=60, what=f"{name} healthy")
        answer = self.gateways["gw1"].post(
            "/services/tests/Far", json={"spec": echo.spec, "launch": echo.launch}
        )
        assert answer.status_code == 201, answer.text
        self.service = f"tests/Far@{answer.json()['version']}"
        for name in ("w1", "w2"):
            command = ["python", "-m", "brass_worker", self.service, "--id", name]
            self.run(name, echo.tag, command)
        wait_for(
            lambda: all(self.redis.get(p.worker_key(w)) for w in ("w1", "w2")),
            timeout_s=60,
            what="both workers to serve",
        )

    def run(self, name: str, image: str, command: list[str], ports: tuple[int, ...] = ()) -> None:
        """Start host ``name``: on the network from its first instant, under that name."""
        alias = self.client.api.create_endpoint_config(aliases=[name])
        self.containers[name] = self.client.containers.run(
            image,
            command,
            name=f"brass-mh-{self.tag}-{name}",
            detach=True,
            init=True,
            network=self.network.name,
            networking_config={self.network.name: alias},
            environment={
                "BRASS_REDIS_URL": self.url,
                "BRASS_DATA_DIR": "/tmp/brass",
                "BRASS_HOST": "0.0.0.0",
                "BRASS_PUBLIC_CALLS": "yes",
                "BRASS_ALLOWED_HOSTS": "127.0.0.1,localhost",
                "BRASS_LEASE_MS": str(LEASE_MS),
            },
            ports={f"{port}/tcp": ("127.0.0.1", None) for port in ports},
            labels={"io.brass.test": self.tag},
        )

    def port(self, name: str, inside: int) -> int:
        container = self.containers[name]
        container.reload()
        return int(container.ports[f"{inside}/tcp"][0]["HostPort"])

    def _pong(self) -> bool:
        try:
            return bool(self.redis.ping())
        except redis.ConnectionError:
            return False

    def _healthy(self, name: str) -> bool:
        try:
            return self.gateways[name].get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    def cut(self, name: str) -> None:
        self.network.disconnect(self.containers[name], force=True)

    def mend(self, name: str) -> None:
        self.network.connect(self.containers[name], aliases=[name])

    def holder(self, call_id: str) -> str | None:
        """The worker host running a call, by its heartbeat."""
        for name in ("w1", "w2"):
            beat = self.redis.get(p.worker_key(name)) or b""
            if call_id.encode() in beat:
                return name
        return None

    def close(self) -> None:
        for gateway in self.gateways.values():
            gateway.close()
        self.redis.close()
        for container in self.containers.values():
            container.remove(force=True)
        self.network.remove()


@pytest.fixture
def hosts(built: dict[str, Any], engine: Any, tmp_path: Any) -> Iterator[Hosts]:  # noqa: F811
    made = Hosts(engine, built["Echo"], tmp_path)
    yield made
    made.close()


def _submit(gateway: httpx.Client, service: str, seconds: float) -> str:
    answer = gateway.post(f"/services/{service}/sleep?async=1", json={"seconds": seconds})
    assert answer.status_code == 202, answer.text
    return str(answer.json()["call_id"])


def test_a_worker_host_cut_off_mid_call_has_its_call_answered_once_by_another(hosts: Hosts):
    h = hosts
    call_id = _submit(h.gateways["gw1"], h.service, 4.0)
    first = wait_for(lambda: h.holder(call_id), timeout_s=30, what="a worker to take the call")
    other = "w2" if first == "w1" else "w1"
    h.cut(first)
    # Its lease lapses (2 s); the other host reclaims the call and runs it (4 s).
    record = wait_for(
        lambda: (r := h.redis.hgetall(p.call_key(call_id))).get(b"status") == b"done" and r,
        timeout_s=40,
        what="the call to be answered after the cut",
    )
    assert record[b"worker"] == other.encode() and record[b"attempt"] == b"2"
    body = h.gateways["gw2"].get(f"/calls/{call_id}").json()
    assert body["status"] == "done" and body["outputs"]["slept"] >= 4.0
    result = h.redis.get(p.result_key(call_id))

    # Back: the first host's result (it finished its sleep while cut off) is discarded.
    h.mend(first)
    h.containers[other].stop(timeout=30)  # only the first host can serve now
    probe = _submit(h.gateways["gw1"], h.service, 0.1)
    wait_for(
        lambda: h.redis.hget(p.call_key(probe), "status") == b"done",
        timeout_s=90,
        what="the reconnected host to serve again",
    )
    assert h.redis.hget(p.call_key(probe), "worker") == first.encode()
    again = h.redis.hgetall(p.call_key(call_id))
    assert again[b"worker"] == other.encode() and again[b"attempt"] == b"2"
    assert h.redis.get(p.result_key(call_id)) == result
    stream = p.queue_stream(h.service)
    assert h.redis.xlen(stream) == 0  # nothing left to run again
    assert h.redis.xlen(p.dead_letter_stream(h.service)) == 0


def test_a_gateway_host_cut_off_after_accepting_a_call_is_answered_for_by_another(
    hosts: Hosts,
):
    h = hosts
    call_id = _submit(h.gateways["gw1"], h.service, 1.5)
    h.cut("gw1")
    began = time.monotonic()
    body = wait_for(
        lambda: (b := h.gateways["gw2"].get(f"/calls/{call_id}").json())["status"] == "done" and b,
        timeout_s=30,
        what="the call to complete, read through the other gateway",
    )
    assert body["outputs"]["slept"] >= 1.5 and time.monotonic() - began < 30
    # Back on the network, the first gateway answers for it too (its port is published
    # anew on the reconnect, maybe on another host port).
    h.mend("gw1")

    def read_through_gw1() -> bool:
        url = f"http://127.0.0.1:{h.port('gw1', 8888)}/calls/{call_id}"
        try:
            answer = httpx.get(url, headers=h.gateways["gw1"].headers, timeout=10)
        except httpx.HTTPError:
            return False
        return answer.status_code == 200 and answer.json().get("status") == "done"

    wait_for(read_through_gw1, timeout_s=60, what="the first gateway to answer again once back")
