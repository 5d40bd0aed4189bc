"""The proxy client against a real gateway: signatures, outputs, errors, formats, async."""

from __future__ import annotations

import asyncio
import inspect
import time

import numpy as np
import pytest

import brass
from brass import protocol as p
from brass.errors import (
    CallCancelled,
    Conflict,
    DeadlineExceeded,
    InputError,
    MethodNotFound,
    ServiceError,
    ServiceNotFound,
    TransportError,
)
from tests.conftest import ROOT, Cluster, wait_for

CALLER = ROOT / "tests" / "services" / "caller" / "service.py"
SPLIT = ROOT / "tests" / "services" / "split" / "service.py"


def test_methods_have_real_signatures_and_docs(cluster: Cluster, echo: str):
    service = brass.connect(f"{cluster.url}/services/{echo}")
    assert str(inspect.signature(service.sleep)) == "(seconds, *, _timeout_s=None)"
    assert "Sleep in Python" in service.sleep.__doc__
    assert "seconds: a number" in service.sleep.__doc__
    split = brass.connect(f"{cluster.url}/services/{cluster.load(SPLIT)}")
    assert "double: a number -- twice the input" in split.split.__doc__  # outputs' docs too
    assert {"echo", "sleep", "block", "fail"} <= set(dir(service))
    assert repr(service).startswith(f"<brass service {echo}")


@pytest.mark.parametrize("fmt", ["msgpack", "json", "bson"])
def test_positional_and_keyword_arguments_in_each_format(cluster: Cluster, echo: str, fmt: str):
    service = brass.connect(f"{cluster.url}/services/{echo}", format=fmt)
    assert service.echo([1, 2]) == [1, 2]
    assert service.echo(value={"a": 1}) == {"a": 1}
    array = np.arange(12.0).reshape(3, 4)
    returned = service.echo(array)
    if fmt == "json":
        assert returned == array.tolist()  # Value has no declared dtype: JSON gives lists
    else:
        assert np.array_equal(returned, array)
    with pytest.raises(InputError, match="given both"):
        service.echo(1, value=2)


def test_several_outputs_come_back_as_a_named_tuple(cluster: Cluster):
    service_name = cluster.load(SPLIT)
    cluster.worker(service_name)
    split = brass.connect(f"{cluster.url}/services/{service_name}")
    result = split.split(3.0)
    assert result == (6.0, 1.5) and result.double == 6.0 and result.half == 1.5
    pose = split.identity()
    assert isinstance(pose, np.ndarray) and pose.shape == (4, 4)


def test_a_services_own_conflict_fails_the_call_not_cancels_it(cluster: Cluster):
    service_name = cluster.load(SPLIT)
    cluster.worker(service_name)
    split = brass.connect(f"{cluster.url}/services/{service_name}")
    with pytest.raises(Conflict, match="bolt is taken"):
        split.claim("bolt")
    started = cluster.http.post(
        f"/services/{service_name}/claim", json={"name": "nut"}, params={"async": "1"}
    )
    call_id = started.json()["call_id"]
    final = wait_for(
        lambda: (
            (s := cluster.http.get(f"/calls/{call_id}").json())["status"] in p.FINAL_STATUSES and s
        ),
        what="the call to finish",
    )
    assert final["status"] == "failed", final  # "cancelled" is for cancellations only
    assert final["error"]["type"] == "Conflict" and final["error"]["name"] == "nut"


def test_remote_errors_raise_the_matching_types(cluster: Cluster, echo: str):
    service = brass.connect(f"{cluster.url}/services/{echo}")
    with pytest.raises(ServiceError, match="RuntimeError: kaput") as info:
        service.fail("kaput")
    assert info.value.details["exception"] == "RuntimeError"
    with pytest.raises(InputError) as bad:
        service.sleep("long")  # checked locally before it is sent
    assert bad.value.field == "seconds"
    with pytest.raises(DeadlineExceeded):
        service.sleep(10, _timeout_s=0.5)
    with pytest.raises(ServiceNotFound):
        brass.connect(f"{cluster.url}/services/tests/Missing")
    with pytest.raises(TransportError):
        brass.connect("http://127.0.0.1:9/services/a/B")
    with pytest.raises(MethodNotFound):
        service.spec.method("nope")
    # A misspelt option would be taken for a dataset binding: refused at connect, named.
    with pytest.raises(InputError, match="options of connect") as typo:
        brass.connect(f"{cluster.url}/services/{echo}", timeout=5)
    assert typo.value.field == "timeout"


def test_futures_for_many_calls_in_flight(cluster: Cluster, echo: str):
    service = brass.connect(f"{cluster.url}/services/{echo}")
    futures = [service.echo.submit(i) for i in range(50)]
    assert [f.result(30) for f in futures] == list(range(50))


def test_a_submitted_call_is_a_handle_with_id_status_progress_and_remote_cancel(
    cluster: Cluster, echo: str
):
    service = brass.connect(f"{cluster.url}/services/{echo}")
    call = service.sleep.submit(0.6)
    assert len(call.call_id) > 8 and call.status()["status"] in ("queued", "running")
    wait_for(lambda: 0 < call.progress < 1, what="progress reported by the service")
    assert call.result(30) == pytest.approx(0.6, abs=0.3)
    assert call.status()["status"] == "done" and call.progress == 1.0
    assert not call.cancel()  # over already
    # Cancelling the handle cancels the remote call: its worker stops it.
    long = service.sleep.submit(30)
    wait_for(lambda: long.status()["status"] == "running", what="the long call to start")
    began = time.monotonic()
    assert long.cancel()
    with pytest.raises(CallCancelled):
        long.result(30)
    assert time.monotonic() - began < 5
    assert long.status()["status"] == "cancelled"
    failing = service.fail.submit("kaput")
    with pytest.raises(ServiceError, match="kaput"):
        failing.result(30)


def test_a_status_long_poll_answers_when_the_call_ends(cluster: Cluster, echo: str):
    started = cluster.post(echo, "sleep", {"seconds": 0.5}, params={"async": "1"})
    call_id = started.json()["call_id"]
    began = time.monotonic()
    body = cluster.http.get(f"/calls/{call_id}", params={"wait_s": "20"}).json()
    assert body["status"] == "done" and time.monotonic() - began < 3, body
    quick = cluster.http.get(f"/calls/{call_id}", params={"wait_s": "0"})
    assert quick.json()["outputs"] == {"slept": body["outputs"]["slept"]}
    for bad in ("-1", "61", "nan", "soon"):
        answer = cluster.http.get(f"/calls/{call_id}", params={"wait_s": bad})
        assert answer.status_code == 400 and answer.json()["error"]["field"] == "wait_s"


def test_asyncio_call_handles(cluster: Cluster, echo: str):
    async def run() -> None:
        service = await brass.connect_async(f"{cluster.url}/services/{echo}")
        try:
            call = await service.echo.submit({"a": [1, 2]})
            assert call.call_id and await call.result(30) == {"a": [1, 2]}
            long = await service.sleep.submit(30)
            while (await long.status())["status"] != "running":
                await asyncio.sleep(0.05)
            assert await long.cancel()
            with pytest.raises(CallCancelled):
                await long.result(30)
            slow = await service.sleep.submit(5)
            with pytest.raises(asyncio.TimeoutError):
                await slow.result(timeout=0.2)
            assert await slow.cancel()
        finally:
            await service.aclose()

    asyncio.run(run())


def test_asyncio_variant(cluster: Cluster, echo: str):
    async def run() -> list[int]:
        service = await brass.connect_async(f"{cluster.url}/services/{echo}")
        try:
            return list(await asyncio.gather(*(service.echo(i) for i in range(100))))
        finally:
            await service.aclose()

    assert asyncio.run(run()) == list(range(100))


def test_services_call_services_through_the_cluster(cluster: Cluster, echo: str):
    caller_name = cluster.load(CALLER)
    cluster.worker(caller_name)
    caller = brass.connect(f"{cluster.url}/services/{caller_name}")
    assert caller.relay(echo, {"x": [1, 2]}) == {"x": [1, 2]}
    assert caller.fanout(echo, 40) == list(range(40))
    # The inner calls went straight to the Echo queue: this gateway never saw them.
    with pytest.raises(ServiceNotFound):
        caller.relay("tests/NoSuchService", 1)
