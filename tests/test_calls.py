"""Calls through a real gateway to real workers: every format, every error, async calls,
cancellation and deadlines."""

from __future__ import annotations

import contextlib
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from brass import codecs
from brass import protocol as p
from orchestrator.embedded import EmbeddedValkey
from tests.conftest import ECHO, Cluster, decode, wait_for

FORMATS = [codecs.JSON, codecs.BSON, codecs.MSGPACK]


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("accept", [None, *FORMATS])
def test_echo_in_every_format(cluster: Cluster, echo: str, fmt: str, accept: str | None):
    value = {"name": "arm", "joints": [0.5, -1.0], "n": 3, "ok": True}
    response = cluster.post(echo, "echo", {"value": value}, fmt=fmt, accept=accept or fmt)
    assert response.status_code == 200, response.text
    assert response.headers["Content-Type"] == (accept or fmt)
    assert decode(response) == {"value": value}
    assert response.headers["X-Brass-Call-Id"]


@pytest.mark.parametrize("fmt", [codecs.BSON, codecs.MSGPACK])
def test_binary_formats_return_arrays(cluster: Cluster, echo: str, fmt: str):
    array = np.random.default_rng(1).normal(size=(100, 9))
    body = decode(cluster.post(echo, "echo", {"value": array}, fmt=fmt))
    assert isinstance(body["value"], np.ndarray)
    assert np.array_equal(body["value"], array)


def test_json_arrays_are_nested_lists(cluster: Cluster, echo: str):
    array = np.arange(6.0).reshape(2, 3)
    response = cluster.post(echo, "echo", {"value": array}, fmt=codecs.MSGPACK, accept=codecs.JSON)
    assert response.json() == {"value": [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]}


def test_curl_default_content_type_is_read_as_json(cluster: Cluster, echo: str):
    response = cluster.http.post(
        f"/services/{echo}/echo",
        content=b'{"value": 7}',
        headers={"Content-Type": "application/x-www-form-urlencoded"},
    )
    assert response.status_code == 200 and response.json() == {"value": 7}


def _error(response) -> dict:
    body = decode(response)
    assert set(body) == {"error"}, body
    return body["error"]


@pytest.mark.parametrize(
    ("path", "body", "status", "kind", "words"),
    [
        ("tests/Nope/echo", {}, 404, "ServiceNotFound", "tests/Nope"),
        ("{echo_name}@99/echo", {}, 404, "VersionNotFound", "no version 99"),
        ("{echo}/nope", {}, 404, "MethodNotFound", "echo, sleep, block, fail"),
        ("{echo}/echo", {}, 400, "InputError", "value: missing"),
        ("{echo}/echo", {"value": 1, "extra": 2}, 400, "InputError", "extra: unknown input"),
        ("{echo}/sleep", {"seconds": "long"}, 400, "InputError", "seconds: expected a number"),
        ("{echo}/fail", {"message": "boom"}, 500, "ServiceError", "RuntimeError: boom"),
        ("{echo}/echo?timeout_s=-1", {"value": 1}, 400, "InputError", "timeout_s"),
        ("{echo}/echo?robot=robots/PR2", {"value": 1}, 400, "InputError", "robot: unknown"),
        ("bad name/x/echo", {}, 400, "InputError", "not a valid name"),
    ],
)
def test_errors_are_structured_and_name_what_is_wrong(
    cluster, echo, path, body, status, kind, words
):
    path = path.format(echo=echo, echo_name=echo.split("@")[0])
    for fmt in FORMATS:
        response = cluster.http.post(
            f"/services/{path}", content=codecs.encode(body, fmt), headers={"Content-Type": fmt}
        )
        assert response.status_code == status, response.text
        assert response.headers["Content-Type"] == fmt  # the error in the request's format
        error = _error(response)
        assert error["type"] == kind and words in error["message"], error


def test_service_error_carries_the_exception_type(cluster: Cluster, echo: str):
    error = _error(cluster.post(echo, "fail", {"message": "no"}))
    assert error["exception"] == "RuntimeError"
    assert "traceback" not in error  # only in debug mode


def test_malformed_bodies(cluster: Cluster, echo: str):
    for fmt, body in [(codecs.JSON, b"{"), (codecs.MSGPACK, b"\xc1"), (codecs.BSON, b"\x01")]:
        response = cluster.http.post(
            f"/services/{echo}/echo", content=body, headers={"Content-Type": fmt}
        )
        assert response.status_code == 400
        assert _error(response)["type"] == "MalformedBody"
    response = cluster.http.post(f"/services/{echo}/echo", content=b"[1]")
    assert response.status_code == 400 and "object of inputs" in _error(response)["message"]
    response = cluster.http.post(
        f"/services/{echo}/echo", content=b"x", headers={"Content-Type": "text/plain"}
    )
    assert response.status_code == 415
    # An Accept no format of ours meets is a 406 (in JSON, naming what we can answer in).
    response = cluster.http.post(
        f"/services/{echo}/echo", json={"value": 1}, headers={"Accept": "text/csv"}
    )
    assert response.status_code == 406 and _error(response)["type"] == "NotAcceptable"
    assert codecs.MSGPACK in _error(response)["supported"]
    # Files, metrics and pages answer in their own formats, whatever the Accept.
    assert cluster.http.get("/metrics", headers={"Accept": "text/plain"}).status_code == 200


def test_unknown_routes_and_methods_are_structured(cluster: Cluster):
    response = cluster.http.get("/no/such/thing")
    assert response.status_code == 404 and _error(response)["type"] == "NotFound"
    response = cluster.http.put("/healthz")
    assert response.status_code == 405 and "error" in response.json()


def test_service_description(cluster: Cluster, echo: str):
    name = echo.split("@")[0]
    described = cluster.http.get(f"/services/{name}").json()
    assert described["name"] == name and described["version"] == int(echo.split("@")[1])
    assert list(described["methods"]) == ["echo", "sleep", "block", "fail"]
    listed = {s["name"]: s for s in cluster.http.get("/services").json()["services"]}
    assert listed[name]["methods"] == ["echo", "sleep", "block", "fail"]


def test_openapi_is_valid_3_1(cluster: Cluster, echo: str):
    from openapi_spec_validator import validate

    document = cluster.http.get("/openapi.json").json()
    assert document["openapi"].startswith("3.1")
    validate(document)
    assert f"/services/{echo.split('@')[0]}/echo" in document["paths"]


def test_async_call_reports_progress_and_result(cluster: Cluster, echo: str):
    response = cluster.post(echo, "sleep", {"seconds": 1.0}, params={"async": "1"})
    assert response.status_code == 202
    call_id = response.json()["call_id"]
    assert response.headers["Location"] == f"/calls/{call_id}"
    seen = wait_for(
        lambda: (s := cluster.http.get(f"/calls/{call_id}").json())["progress"] > 0 and s,
        what="progress",
    )
    assert seen["status"] == "running" and 0 < seen["progress"] <= 1
    done = wait_for(
        lambda: (s := cluster.http.get(f"/calls/{call_id}").json())["status"] == "done" and s,
        what="the result",
    )
    assert done["outputs"]["slept"] >= 1.0 and done["progress"] == 1.0
    assert cluster.http.get("/calls/0123456789abcdef").status_code == 404


def test_cancel_a_running_call(cluster: Cluster, echo: str):
    call_id = cluster.post(echo, "sleep", {"seconds": 30}, params={"async": "1"}).json()["call_id"]
    wait_for(
        lambda: cluster.http.get(f"/calls/{call_id}").json()["status"] == "running", what="running"
    )
    began = time.monotonic()
    assert cluster.http.delete(f"/calls/{call_id}").json()["status"] == "cancelling"
    final = wait_for(
        lambda: (s := cluster.http.get(f"/calls/{call_id}").json())["status"] == "cancelled" and s,
        what="cancelled",
    )
    assert final["error"]["type"] == "CallCancelled"
    assert time.monotonic() - began < 5
    # The worker restarted its service process and serves the next call.
    assert cluster.post(echo, "echo", {"value": 1}).json() == {"value": 1}


def test_cancel_a_waiting_synchronous_call(cluster: Cluster, echo: str):
    results = {}

    def call() -> None:
        results["response"] = cluster.post(echo, "sleep", {"seconds": 30})

    thread = threading.Thread(target=call)
    thread.start()
    record = wait_for(
        lambda: [
            k
            for k in cluster.redis.scan_iter("brass:call:*")
            if cluster.redis.hget(k, "method") == b"sleep"
            and cluster.redis.hget(k, "status") == b"running"
        ],
        what="the running call",
    )
    call_id = record[0].decode().split("{")[1].rstrip("}")
    cluster.http.delete(f"/calls/{call_id}")
    thread.join(10)
    assert results["response"].status_code == 409
    assert _error(results["response"])["type"] == "CallCancelled"


def test_deadline_stops_a_python_call(cluster: Cluster, echo: str):
    began = time.monotonic()
    sent_ms = time.time() * 1000
    response = cluster.post(echo, "sleep", {"seconds": 20}, params={"timeout_s": "1"})
    assert response.status_code == 504 and _error(response)["type"] == "DeadlineExceeded"
    assert time.monotonic() - began < 5
    # The error says which deadline it kept: the request's arrival plus its timeout.
    assert 0 <= _error(response)["deadline_ms"] - sent_ms <= 1000 + 200


def test_deadline_stops_a_call_stuck_in_native_code(cluster: Cluster, echo: str):
    began = time.monotonic()
    response = cluster.post(echo, "block", {"seconds": 30}, params={"timeout_s": "1"})
    assert response.status_code == 504
    assert time.monotonic() - began < 5
    assert cluster.post(echo, "echo", {"value": "after"}).json() == {"value": "after"}


def test_payload_too_large(valkey, tmp_path):
    small = Cluster(valkey, tmp_path, max_body_bytes=1000)
    try:
        service = small.load(ECHO)
        response = small.post(service, "echo", {"value": "x" * 5000})
        assert response.status_code == 413 and _error(response)["type"] == "PayloadTooLarge"
        assert small.post(service, "echo", {"value": "x"}, params={}).status_code != 413
    finally:
        small.close()


def test_no_worker_answers_503_and_the_call_is_withdrawn(valkey, tmp_path):
    quick = Cluster(valkey, tmp_path, queue_wait_s=0.5)
    try:
        service = quick.load(ECHO)
        began = time.monotonic()
        response = quick.post(service, "echo", {"value": 1})
        assert response.status_code == 503 and _error(response)["type"] == "NoWorkerAvailable"
        assert time.monotonic() - began < 3
        # A worker that comes later must not run the withdrawn call.
        quick.worker(service)
        assert quick.post(service, "echo", {"value": 2}).json() == {"value": 2}
        statuses = {
            quick.redis.hget(k, "status")
            for k in quick.redis.scan_iter("brass:call:*")
            if quick.redis.hget(k, "service") == service.encode()
        }
        assert statuses == {b"failed", b"done"}
    finally:
        quick.close()


def test_cancel_a_queued_call(valkey, tmp_path):
    idle = Cluster(valkey, tmp_path)
    try:
        service = idle.load(ECHO)
        call_id = idle.post(service, "echo", {"value": 1}, params={"async": "1"}).json()["call_id"]
        assert idle.http.delete(f"/calls/{call_id}").json()["status"] == "cancelled"
        status = idle.http.get(f"/calls/{call_id}").json()
        assert status["status"] == "cancelled" and status["error"]["type"] == "CallCancelled"
    finally:
        idle.close()


def test_many_concurrent_calls_share_one_reply_reader(cluster: Cluster, echo: str):
    import httpx

    async def burst() -> list[int]:
        async with httpx.AsyncClient(base_url=cluster.url, timeout=60) as client:
            calls = [client.post(f"/services/{echo}/echo", json={"value": i}) for i in range(300)]
            responses = await asyncio.gather(*calls)
            return [r.json()["value"] for r in responses]

    import asyncio

    assert asyncio.run(burst()) == list(range(300))
    clients = cluster.redis.client_list()
    assert len(clients) < 60  # not one connection per waiting call


def test_loading_again_makes_a_new_version_and_calls_can_pin_one(cluster: Cluster):
    first = cluster.load(ECHO)
    name = first.split("@")[0]
    second = cluster.load(ECHO, name=name)
    assert first.endswith("@1") and second == f"{name}@2"
    cluster.worker(first)
    cluster.worker(second)
    described = cluster.http.get(f"/services/{name}").json()
    assert described["version"] == 2 and described["latest"] == 2
    assert cluster.http.get(f"/services/{first}").json()["version"] == 1
    for ref, version in ((name, 2), (first, 1), (second, 2)):
        response = cluster.post(ref, "echo", {"value": version})
        assert response.status_code == 200
        record = cluster.redis.hgetall(p.call_key(response.headers["X-Brass-Call-Id"]))
        assert record[b"service"] == f"{name}@{version}".encode()


class _OwnStack:
    """A gateway on a Valkey of its own (its command counts and streams are the test's
    alone) and an Echo service with one worker."""

    def __init__(self, tmp_path: Path) -> None:
        self.server = EmbeddedValkey(persist=False).start()
        try:
            self.cluster = Cluster(self.server, tmp_path)
        except BaseException:
            self.server.stop()
            raise
        try:
            self.service = self.cluster.load(ECHO)
            self.cluster.worker(self.service)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self.cluster.close()
        self.server.stop()


@pytest.fixture
def own(tmp_path: Path) -> Iterator[tuple[Cluster, str]]:
    with contextlib.closing(_OwnStack(tmp_path)) as stack:
        yield stack.cluster, stack.service


def test_a_busy_worker_asks_valkey_once_per_call(own):
    """A call's result, its ack and the read that waits for the next call go to Valkey in
    one round trip (not a read that finds nothing, then one that waits)."""
    busy, service = own
    for i in range(20):
        assert busy.post(service, "echo", {"value": i}).json() == {"value": i}

    def reads() -> int:
        return int(busy.redis.info("commandstats")["cmdstat_xreadgroup"]["calls"])

    before, calls = reads(), 200
    for i in range(calls):
        assert busy.post(service, "echo", {"value": i}).json() == {"value": i}
    assert (reads() - before) / calls < 1.2


def test_replies_read_leave_the_reply_stream_soon_but_not_one_trim_per_call(own):
    busy, service = own
    (stream,) = busy.redis.keys("brass:replies:*")

    def trims() -> int:
        return int(busy.redis.info("commandstats").get("cmdstat_xtrim", {}).get("calls", 0))

    before, calls = trims(), 200
    for i in range(calls):
        assert busy.post(service, "echo", {"value": i}).json() == {"value": i}
        assert busy.redis.xlen(stream) <= 64 + 2  # a batch of replies, and "hello"
    assert 2 <= trims() - before <= calls / 32
    # Idle: what was read goes in the round trip after the read that waited in vain.
    wait_for(lambda: busy.redis.xlen(stream) <= 1, timeout_s=5)
    big = np.zeros((200, 200))  # 320 KB: past the bytes that wait for a trim
    for _ in range(3):
        assert busy.post(service, "echo", {"value": big.tolist()}).status_code == 200
    assert busy.redis.xlen(stream) <= 2


def test_an_entry_on_the_reply_stream_that_is_no_result_holds_up_no_call(tmp_path, capfd):
    """The reply reader gives each result to its call as it reads it; an entry it cannot
    read (not a result, or a truncated one) is skipped and logged, and the calls read with
    it and after it are answered. (Its own stack, started once ``capfd`` holds stderr.)"""
    with contextlib.closing(_OwnStack(tmp_path)) as stack:
        busy, service = stack.cluster, stack.service
        (stream,) = busy.redis.keys("brass:replies:*")
        assert busy.post(service, "echo", {"value": 0}).json() == {"value": 0}
        for junk in (b"not msgpack \xc1", b"\x93\x01"):
            busy.redis.xadd(stream, {p.REPLY_FIELD: junk})
        for i in range(1, 6):
            assert busy.post(service, "echo", {"value": i}).json() == {"value": i}
        err = capfd.readouterr().err
        assert err.count("reply reader: skipped entry") == 2, err


def test_calls_to_services_or_methods_that_do_not_exist_share_one_metric_series(
    cluster: Cluster, echo: str
):
    service = echo.partition("@")[0]

    def count(labels: str) -> float:
        text = cluster.http.get("/metrics").text
        found = re.search(rf"^brass_call_seconds_count{{{re.escape(labels)}}} (\S+)$", text, re.M)
        return float(found.group(1)) if found else 0.0

    unknown, known = 'method="-",service="-"', f'method="echo",service="{service}"'
    before = count(unknown), count(known)
    for i in range(20):
        assert cluster.post(f"tests/Nothing{i}", "echo", {}).status_code == 404
        assert cluster.post(echo, f"nothing{i}", {}).status_code == 404
    assert cluster.post(echo, "echo", {"value": 1}).status_code == 200
    text = cluster.http.get("/metrics").text
    assert "Nothing" not in text and 'method="nothing' not in text  # no series per made-up name
    assert (count(unknown) - before[0], count(known) - before[1]) == (40, 1)


def test_answers_do_not_say_what_serves_them(cluster: Cluster, echo: str):
    for response in (
        cluster.post(echo, "echo", {"value": 1}),  # the call lane
        cluster.http.get("/healthz"),  # a handler
        cluster.http.get(f"/services/{echo}"),
        cluster.http.get("/web/style.css"),  # a file
    ):
        assert response.status_code == 200, response.url
        assert "server" not in response.headers
        assert response.headers["X-Content-Type-Options"] == "nosniff"
