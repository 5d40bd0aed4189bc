"""Nothing accepted is lost: worker death, draining, leases and dead letters, for real."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest

from brass import protocol as p
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster
from tests.conftest import ECHO, ROOT, Cluster, decode, wait_for

LIFECYCLE = ROOT / "tests" / "services" / "lifecycle" / "service.py"


def _call_in_thread(
    cluster: Cluster, service: str, method: str, body: dict
) -> tuple[threading.Thread, dict]:
    box: dict = {}

    def run() -> None:
        box["response"] = httpx.post(
            f"{cluster.url}/services/{service}/{method}", json=body, timeout=60
        )

    thread = threading.Thread(target=run)
    thread.start()
    return thread, box


def _running_call(cluster: Cluster, service: str) -> str:
    def find() -> str | None:
        for key in cluster.redis.scan_iter("brass:call:*"):
            record = cluster.redis.hgetall(key)
            if record.get(b"service") == service.encode() and record.get(b"status") == b"running":
                return key.decode().split("{")[1].rstrip("}")
        return None

    return wait_for(find, what="a running call")


def _events(folder: Path) -> list[str]:
    path = folder / "events"
    return [line.split()[0] for line in path.read_text().splitlines()] if path.exists() else []


@pytest.fixture
def lifecycle(cluster: Cluster, tmp_path: Path) -> str:
    """The lifecycle test service, loaded anew (no worker yet), recording its startups and
    runs in ``tmp_path / "events"``."""
    cluster.env["LIFECYCLE_MARKERS"] = str(tmp_path)
    return cluster.load(LIFECYCLE)


def test_a_killed_workers_call_completes_on_another_worker_once(
    cluster: Cluster, tmp_path, lifecycle: str
):
    service = lifecycle
    doomed = cluster.worker(service)
    thread, box = _call_in_thread(cluster, service, "sleep", {"seconds": 1.0})
    call_id = _running_call(cluster, service)
    doomed.send_signal(signal.SIGKILL)
    doomed.wait()
    survivor = cluster.worker(service)
    thread.join(30)
    response = box["response"]
    assert response.status_code == 200, response.text
    assert response.json() == {"slept": 1.0}
    record = cluster.redis.hgetall(p.call_key(call_id))
    assert record[b"attempt"] == b"2" and record[b"status"] == b"done"
    assert record[b"worker"].decode() == survivor.worker_id  # type: ignore[attr-defined]
    assert _events(tmp_path).count("run") == 2  # once on each worker; one result to the caller
    stream = p.queue_stream(p.queue_name(*_split(service), {}))
    assert cluster.redis.xlen(stream) == 0


def _split(service: str) -> tuple[str, int]:
    name, version = service.split("@")
    return name, int(version)


def test_a_long_call_is_not_run_twice(cluster: Cluster, tmp_path, lifecycle: str):
    service = lifecycle
    cluster.worker(service)
    cluster.worker(service)  # idle, and reclaiming every lapsed lease
    # Four times the 1.5 s lease: the running worker keeps extending its claim.
    response = httpx.post(
        f"{cluster.url}/services/{service}/sleep", json={"seconds": 6.0}, timeout=60
    )
    assert response.status_code == 200
    assert _events(tmp_path).count("run") == 1


def test_sigterm_drains_the_current_call_then_runs_shutdown(
    cluster: Cluster, tmp_path, lifecycle: str
):
    service = lifecycle
    worker = cluster.worker(service)
    thread, box = _call_in_thread(cluster, service, "sleep", {"seconds": 1.5})
    _running_call(cluster, service)
    worker.send_signal(signal.SIGTERM)
    thread.join(30)
    assert box["response"].status_code == 200 and box["response"].json() == {"slept": 1.5}
    assert worker.wait(15) == 0
    assert _events(tmp_path) == ["startup", "run", "shutdown"]
    assert not cluster.redis.exists(p.worker_key(worker.worker_id))  # type: ignore[attr-defined]


def test_a_call_read_while_its_worker_drains_runs_before_the_worker_exits(
    cluster: Cluster, tmp_path, lifecycle: str
):
    """Having answered a call, a worker's service process waits up to 500 ms in a read for
    the next; a call that read returns after SIGTERM runs, it is not left on the stream for
    another worker to reclaim once its lease runs out."""
    service = lifecycle
    worker = cluster.worker(service)
    url = f"{cluster.url}/services/{service}/sleep"
    assert httpx.post(url, json={"seconds": 0.0}, timeout=30).status_code == 200
    worker.send_signal(signal.SIGTERM)
    time.sleep(0.2)  # the supervisor has asked its service process to stop
    response = httpx.post(url, json={"seconds": 0.0}, params={"timeout_s": 5}, timeout=30)
    assert response.status_code == 200, response.text
    assert worker.wait(15) == 0
    assert _events(tmp_path) == ["startup", "run", "run", "shutdown"]


def test_a_call_that_kills_every_worker_is_dead_lettered(
    cluster: Cluster, tmp_path, lifecycle: str
):
    service = lifecycle
    thread, box = _call_in_thread(cluster, service, "sleep", {"seconds": 30})
    for deaths in range(2):  # max_deliveries=2: two workers die running it
        worker = cluster.worker(service, max_deliveries=2)
        wait_for(lambda n=deaths: _events(tmp_path).count("run") > n, what="the call to start")
        os.kill(worker.pid, signal.SIGKILL)
        worker.wait()
    cluster.worker(service, max_deliveries=2)
    thread.join(30)
    response = box["response"]
    assert response.status_code == 502, response.text
    error = decode(response)["error"]
    assert error["type"] == "WorkerLost" and "delivered 2 times" in error["message"]
    dead = cluster.redis.xrange(p.dead_letter_stream(p.queue_name(*_split(service), {})))
    assert len(dead) == 1 and b"every worker" in dead[0][1][b"reason"]
    assert _events(tmp_path).count("run") == 2


def test_an_entry_that_is_no_call_is_dead_lettered_and_the_queue_served(
    cluster: Cluster, tmp_path, lifecycle: str
):
    """Any worker may add to any queue (service-to-service calls), so an entry there may be
    no call at all: it is kept in the dead-letter stream with the reason and dropped, and the
    calls around it run, on the same service process."""
    service = lifecycle
    cluster.worker(service)
    queue = p.queue_name(*_split(service), {})
    stream = p.queue_stream(queue)
    assert cluster.post(service, "sleep", {"seconds": 0}).status_code == 200
    junk = [{p.ENTRY_FIELD: b"not msgpack \xc1"}, {p.ENTRY_FIELD: b"\x93\x01\x02\x03"}]
    junk += [{p.ENTRY_FIELD: b"\x81\xa2id\x01"}, {b"x": b"no entry at all"}]
    for fields in junk:
        cluster.redis.xadd(stream, fields)
    for _ in range(3):
        assert cluster.post(service, "sleep", {"seconds": 0}).status_code == 200
    dead = cluster.redis.xrange(p.dead_letter_stream(queue))
    assert len(dead) == 4 and all(b"not a call" in d[1][b"reason"] for d in dead)
    assert dead[0][1][p.ENTRY_FIELD] == b"not msgpack \xc1"
    assert cluster.redis.xpending(stream, p.GROUP)["pending"] == 0
    assert _events(tmp_path).count("startup") == 1  # one service process all along
    assert _events(tmp_path).count("run") == 4


def test_worker_heartbeat_names_its_queue_and_call(cluster: Cluster, tmp_path, lifecycle: str):
    service = lifecycle
    worker = cluster.worker(service)
    thread, _ = _call_in_thread(cluster, service, "sleep", {"seconds": 2.5})
    call_id = _running_call(cluster, service)
    key = p.worker_key(worker.worker_id)  # type: ignore[attr-defined]
    beat = wait_for(
        lambda: (raw := cluster.redis.get(key)) and call_id.encode() in raw and raw,
        what="a heartbeat naming the call",
    )
    assert service.encode() in beat
    assert 0 < cluster.redis.ttl(key) <= p.HEARTBEAT_TTL_S
    thread.join(30)


def test_a_service_process_that_crashes_fails_its_call_and_is_replaced(
    cluster: Cluster, tmp_path, lifecycle: str
):
    service = lifecycle
    cluster.worker(service)
    response = httpx.post(f"{cluster.url}/services/{service}/crash", json={}, timeout=60)
    assert response.status_code == 500, response.text
    error = response.json()["error"]
    assert error["exception"] == "ProcessDied" and "signal 11" in error["message"]
    again = httpx.post(f"{cluster.url}/services/{service}/sleep", json={"seconds": 0}, timeout=60)
    assert again.status_code == 200
    assert _events(tmp_path).count("startup") == 2  # a fresh service process took over


def _never_started(
    cluster: Cluster, call_id: str, service: str, status: bytes, markers: Path
) -> None:
    """A worker serving the queue now never starts the call that was declared over."""
    worker = cluster.worker(service)
    try:
        time.sleep(1.0)  # the worker reads the queue at once: time to take anything there
        record = cluster.redis.hgetall(p.call_key(call_id))
        assert record[b"status"] == status
        assert b"worker" not in record and b"started_ms" not in record, record
        assert cluster.redis.xlen(p.queue_stream(service)) == 0
        events = (markers / "events").read_text().split()
        assert "startup" in events and "run" not in events, events
    finally:
        worker.send_signal(signal.SIGTERM)
        worker.wait(30)


def test_a_call_cancelled_while_queued_never_starts(cluster: Cluster, tmp_path, lifecycle: str):
    service = lifecycle  # no worker yet
    answer = cluster.post(service, "sleep", {"seconds": 0.5}, params={"async": "1"})
    call_id = answer.json()["call_id"]
    cancelled = cluster.http.delete(f"/calls/{call_id}")
    assert cancelled.json()["status"] == "cancelled"
    _never_started(cluster, call_id, service, b"cancelled", tmp_path)


def test_a_withdrawn_sync_call_never_starts(tmp_path, valkey):
    short = Cluster(valkey, tmp_path / "data", queue_wait_s=0.5)
    short.env["LIFECYCLE_MARKERS"] = str(tmp_path)
    try:
        service = short.load(LIFECYCLE)
        answer = short.post(service, "sleep", {"seconds": 0.5})
        assert answer.status_code == 503 and answer.json()["error"]["type"] == "NoWorkerAvailable"
        _never_started(short, answer.headers["X-Brass-Call-Id"], service, b"failed", tmp_path)
    finally:
        short.close()


def test_a_sync_call_cancelled_through_another_gateway_never_starts(
    cluster: Cluster, tmp_path, lifecycle: str
):
    service = lifecycle  # no worker yet
    thread, box = _call_in_thread(cluster, service, "sleep", {"seconds": 0.5})
    call_id = wait_for(
        lambda: next(
            (
                k.decode().split("{")[1].rstrip("}")
                for k in cluster.redis.scan_iter("brass:call:*")
                if cluster.redis.hget(k, "service") == service.encode()
            ),
            None,
        ),
        what="the call queued",
    )
    # Cancelled through a second gateway on the same Valkey, which does not know the entry.
    other = LocalCluster(cluster.redis_url, tmp_path / "other")
    try:
        answer = httpx.delete(
            f"{other.url}/calls/{call_id}",
            headers={"Authorization": f"Bearer {other.admin_key}"},
            timeout=10,
        )
    finally:
        other.close()
    assert answer.json()["status"] == "cancelled", answer.text
    thread.join(30)
    assert box["response"].status_code == 409
    _never_started(cluster, call_id, service, b"cancelled", tmp_path)


def test_a_taken_call_is_cancelled_by_its_worker(cluster: Cluster):
    service = cluster.load(ECHO)
    worker = cluster.worker(service)
    try:
        answer = cluster.post(service, "sleep", {"seconds": 30}, params={"async": "1"})
        call_id = answer.json()["call_id"]
        wait_for(
            lambda: cluster.redis.hget(p.call_key(call_id), "status") == b"running",
            what="running",
        )
        cancelled = cluster.http.delete(f"/calls/{call_id}")
        assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelling"
        wait_for(
            lambda: cluster.redis.hget(p.call_key(call_id), "status") == b"cancelled",
            timeout_s=5,
            what="stopped by its worker",
        )
    finally:
        worker.send_signal(signal.SIGTERM)
        worker.wait(30)


def test_sigterm_of_the_gateway_answers_every_sync_call(tmp_path, valkey):
    gateway = Cluster(valkey, tmp_path / "data", shutdown_grace_s=2.0)
    gateway.env["LIFECYCLE_MARKERS"] = str(tmp_path)
    try:
        service = gateway.load(LIFECYCLE)
        worker = gateway.worker(service)
        first, first_box = _call_in_thread(gateway, service, "sleep", {"seconds": 1.0})
        wait_for(lambda: _running_call(gateway, service), what="the first call running")
        calls = [_call_in_thread(gateway, service, "sleep", {"seconds": 4.0}) for _ in range(2)]
        time.sleep(0.3)  # both queued behind the first
        gateway.gateway.send_signal(signal.SIGTERM)
        first.join(10)
        for thread, _ in calls:
            thread.join(10)
        # The call that finished within the grace period got its result.
        assert first_box["response"].status_code == 200
        answers = sorted(
            (box["response"].json()["error"] for _, box in calls), key=lambda e: e["withdrawn"]
        )
        # The one running at the end of the grace period: a 503 that says where its result
        # will be; the one no worker had taken: withdrawn, and it never runs.
        assert [e["type"] for e in answers] == ["GatewayStopping"] * 2
        assert [e["withdrawn"] for e in answers] == [False, True]
        running_id = answers[0]["call"]
        wait_for(
            lambda: gateway.redis.hget(p.call_key(running_id), "status") == b"done",
            timeout_s=10,
            what="the running call to finish in its worker",
        )
        time.sleep(0.5)
        assert (tmp_path / "events").read_text().split().count("run") == 2
        assert gateway.redis.hget(p.call_key(answers[1]["call"]), "status") == b"failed"
        worker.send_signal(signal.SIGTERM)
    finally:
        gateway.close()


def test_an_idempotency_key_runs_a_call_once(cluster: Cluster, tmp_path, lifecycle: str):
    service = lifecycle
    worker = cluster.worker(service)
    try:
        headers = {"Idempotency-Key": "order-17"}
        url = f"/services/{service}/sleep"
        first = cluster.http.post(url, json={"seconds": 0.2}, headers=headers)
        again = cluster.http.post(url, json={"seconds": 0.2}, headers=headers)
        assert first.status_code == again.status_code == 200
        assert first.headers["X-Brass-Call-Id"] == again.headers["X-Brass-Call-Id"]
        assert again.headers["Idempotent-Replayed"] == "true" and again.json() == first.json()
        # The same key for another request is a conflict naming the first call.
        other = cluster.http.post(url, json={"seconds": 0.3}, headers=headers)
        assert other.status_code == 409 and other.json()["error"]["field"] == "Idempotency-Key"
        # Asynchronous: the same call id, and still one run.
        async_headers = {"Idempotency-Key": "order-18"}
        a = cluster.http.post(f"{url}?async=1", json={"seconds": 0.2}, headers=async_headers)
        b = cluster.http.post(f"{url}?async=1", json={"seconds": 0.2}, headers=async_headers)
        assert a.json()["call_id"] == b.json()["call_id"]
        wait_for(
            lambda: cluster.redis.hget(p.call_key(a.json()["call_id"]), "status") == b"done",
            what="the async call",
        )
        assert (tmp_path / "events").read_text().split().count("run") == 2
        bad = cluster.http.post(url, json={"seconds": 0.2}, headers={"Idempotency-Key": ""})
        assert bad.status_code == 400
    finally:
        worker.send_signal(signal.SIGTERM)
        worker.wait(30)


def test_a_call_no_worker_takes_by_its_deadline_gets_a_504_on_time(
    cluster: Cluster, tmp_path, lifecycle: str
):
    service = lifecycle  # no worker yet
    began, sent = time.monotonic(), time.time()
    answer = cluster.post(service, "sleep", {"seconds": 0.1}, params={"timeout_s": "1"})
    late_s = time.monotonic() - began - 1.0
    assert answer.status_code == 504, answer.text
    assert answer.json()["error"]["type"] == "DeadlineExceeded"
    assert -0.05 < late_s < 0.5, late_s
    assert 0 <= answer.json()["error"]["deadline_ms"] / 1000 - (sent + 1.0) < 0.2
    _never_started(cluster, answer.headers["X-Brass-Call-Id"], service, b"failed", tmp_path)


def test_a_worker_stopped_while_valkey_is_gone_exits_without_spinning(tmp_path):
    valkey = EmbeddedValkey(persist=False).start()
    own = Cluster(valkey, tmp_path)
    try:
        service = own.load(ECHO)
        worker = own.worker(service)
        valkey.stop()  # gone for good, as when everything around the worker was killed
        time.sleep(1.0)
        # Waiting for Valkey costs (almost) no CPU...
        with open(f"/proc/{worker.pid}/stat") as f:
            before = sum(int(x) for x in f.read().split()[13:15])
        time.sleep(2.0)
        with open(f"/proc/{worker.pid}/stat") as f:
            after = sum(int(x) for x in f.read().split()[13:15])
        ticks = os.sysconf("SC_CLK_TCK")
        assert (after - before) / ticks < 0.5, (after - before) / ticks
        # ... and SIGTERM still ends it: its service process drains, it exits.
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(15) is not None
    finally:
        own.close()
