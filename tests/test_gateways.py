"""Several gateways on one Valkey (issue 17, item 5): what one accepted, another reads and
cancels, and a gateway that goes away takes no asynchronous call with it."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest

from tests.conftest import ECHO, Cluster, wait_for


@pytest.fixture(scope="module")
def service(cluster: Cluster) -> str:
    name = cluster.load(ECHO)
    cluster.worker(name)
    cluster.worker(name)
    return name


@pytest.fixture
def other(cluster: Cluster, valkey: Any) -> Iterator[Cluster]:
    """A second gateway process on the same Valkey and dataset store."""
    second = Cluster(valkey, cluster.data_dir)
    yield second
    second.close()


def _status(gateway: Cluster, call_id: str, wait_s: float = 0) -> dict[str, Any]:
    answer = gateway.http.get(f"/calls/{call_id}", params={"wait_s": wait_s})
    assert answer.status_code == 200, answer.text
    return dict(answer.json())


def test_a_call_made_through_one_gateway_is_read_and_cancelled_through_another(
    cluster: Cluster, other: Cluster, service: str
):
    made = cluster.post(service, "echo", {"value": [1, 2]}, params={"async": "1"})
    assert made.status_code == 202
    done = _status(other, made.json()["call_id"], wait_s=10)
    assert done["status"] == "done" and done["outputs"] == {"value": [1, 2]}

    slow = other.post(service, "sleep", {"seconds": 20}, params={"async": "1"}).json()["call_id"]
    wait_for(lambda: _status(cluster, slow)["status"] == "running", what="running")
    began = time.monotonic()
    cancelled = cluster.http.delete(f"/calls/{slow}")
    assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelling"
    assert _status(other, slow, wait_s=10)["status"] == "cancelled"
    assert time.monotonic() - began < 5


def test_a_pipeline_run_by_one_gateway_is_read_and_cancelled_through_another(
    cluster: Cluster, other: Cluster, service: str
):
    steps = [{"name": "one", "service": service, "method": "echo", "inputs": {"value": 3}}]
    started = cluster.http.post("/pipelines", json={"steps": steps}, params={"async": "1"})
    pipeline = started.json()["pipeline_id"]
    wait_for(lambda: other.http.get(f"/pipelines/{pipeline}").json()["status"] == "done")
    assert other.http.get(f"/pipelines/{pipeline}").json()["outputs"] == {"one.value": 3}

    slow = [{"name": "slow", "service": service, "method": "sleep", "inputs": {"seconds": 20}}]
    pipeline = cluster.http.post("/pipelines", json={"steps": slow}, params={"async": "1"}).json()[
        "pipeline_id"
    ]
    wait_for(lambda: other.http.get(f"/pipelines/{pipeline}").json()["status"] == "running")
    assert other.http.delete(f"/pipelines/{pipeline}").json()["status"] == "cancelling"
    wait_for(
        lambda: cluster.http.get(f"/pipelines/{pipeline}").json()["status"] == "cancelled",
        timeout_s=10,
        what="cancelled by the gateway running it",
    )


def test_an_async_call_outlives_the_gateway_that_took_it(
    cluster: Cluster, valkey: Any, service: str
):
    going = Cluster(valkey, cluster.data_dir)
    try:
        call_id = going.post(service, "sleep", {"seconds": 1}, params={"async": "1"}).json()[
            "call_id"
        ]
    finally:
        going.close()  # the gateway goes away while its call runs
    done = _status(cluster, call_id, wait_s=20)
    assert done["status"] == "done" and done["outputs"]["slept"] >= 1
