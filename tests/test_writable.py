"""Writable data resources: a call's changes become the dataset's next version, through a
real gateway, real workers and a real Valkey."""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest
import redis

import brass
from brass import protocol as p
from brass.core import now_ms
from orchestrator.acl import ensure_worker_user
from tests.conftest import ECHO, LEARNING, ROOT, Cluster

WRITER = ROOT / "tests" / "services" / "writer" / "service.py"


def _dataset(cluster: Cluster) -> tuple[str, Any]:
    name = f"tests/w_{uuid.uuid4().hex[:8]}"
    return name, brass.connect_to_dataset(name, url=cluster.url, create=True)


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _call(
    cluster: Cluster, service: str, method: str, body: dict[str, Any], key: str | None = None, **q
) -> httpx.Response:
    return cluster.http.post(
        f"/services/{service}/{method}",
        json=body,
        params=q,
        headers=_auth(key or cluster.admin_key),
    )


def _versions(response: httpx.Response) -> dict[str, str]:
    header = response.headers.get("Brass-Dataset-Versions", "")
    return dict(part.split("=", 1) for part in header.split(", ") if part)


@pytest.fixture(scope="module")
def writer(cluster: Cluster) -> str:
    return cluster.load(WRITER)


def test_concurrent_writes_lose_no_update(cluster: Cluster, writer: str):
    name, dataset = _dataset(cluster)
    dataset.put("/log.txt", b"start;")
    dataset.create_version()
    for _ in range(2):  # two workers of one queue, each taking calls
        cluster.worker(writer, f"store={name}@rw")
    calls = 12

    def append(i: int) -> httpx.Response:
        body = {"path": "/log.txt", "text": f"{i};", "pause_s": 0.05}
        return _call(cluster, writer, "append", body, store=name)

    with ThreadPoolExecutor(calls) as pool:
        answers = list(pool.map(append, range(calls)))
    assert [a.status_code for a in answers] == [200] * calls, answers[0].text
    made = sorted(int(_versions(a)["store"].rpartition("@")[2]) for a in answers)
    assert made == list(range(2, calls + 2))  # one new version per call, none shared
    text = dataset.get("/log.txt").decode()
    assert text.startswith("start;")
    assert sorted(text.removeprefix("start;").rstrip(";").split(";"), key=int) == [
        str(i) for i in range(calls)
    ]
    versions = dataset.info()["versions"]
    assert [v["version"] for v in versions] == list(range(1, calls + 2))
    for v in versions[1:]:  # each records the call that made it, on top of the one before
        assert v["base"] == v["version"] - 1
        assert v["method"] == "append" and v["service"] == writer and v["call"]
    assert len({v["call"] for v in versions[1:]}) == calls
    # Each call's answer is the file as its version holds it.
    for a in answers:
        version = int(_versions(a)["store"].rpartition("@")[2])
        assert dataset.get("/log.txt", version=version).decode() == a.json()["text"]


def test_failed_and_read_only_calls_make_no_version(cluster: Cluster, writer: str):
    name, dataset = _dataset(cluster)
    dataset.put("/a.txt", b"a")
    dataset.put("/b.txt", b"b")
    dataset.create_version()
    cluster.worker(writer, f"store={name}@rw")

    failed = _call(cluster, writer, "append_then_fail", {"path": "/a.txt", "text": "x"}, store=name)
    assert failed.status_code == 500 and "on purpose" in failed.json()["error"]["message"]
    looked = _call(cluster, writer, "read_only", {}, store=name)
    assert looked.status_code == 200 and looked.json()["files"] == ["/a.txt", "/b.txt"]
    assert _versions(looked) == {"store": f"{name}@1"}  # the version it saw
    assert dataset.info()["latest"] == 1

    removed = _call(cluster, writer, "remove", {"path": "/a.txt"}, store=name)
    assert removed.status_code == 200 and removed.json()["files"] == ["/b.txt"]
    assert _versions(removed) == {"store": f"{name}@2"}
    assert [f["path"] for f in dataset.list(version=2)] == ["/b.txt"]
    assert dataset.get("/a.txt", version=1) == b"a"  # versions never change

    linked = _call(cluster, writer, "link_out", {}, store=name)
    assert linked.status_code == 500
    assert "not a regular file" in linked.json()["error"]["message"]
    assert dataset.info()["latest"] == 2
    escaped = _call(cluster, writer, "append", {"path": "/../x", "text": "x"}, store=name)
    assert escaped.status_code == 500 and "store" in escaped.json()["error"]["message"]


def test_a_first_call_makes_the_first_version(cluster: Cluster, writer: str):
    name, dataset = _dataset(cluster)
    cluster.worker(writer, f"store={name}@rw")
    made = _call(cluster, writer, "append", {"path": "/new/file.txt", "text": "hi"}, store=name)
    assert made.status_code == 200, made.text
    assert _versions(made) == {"store": f"{name}@1"}
    assert dataset.get("/new/file.txt") == b"hi"
    assert dataset.info()["versions"][0]["base"] == 0
    proxy = brass.connect(f"{cluster.url}/services/{writer}", store=name, api_key=cluster.admin_key)
    handle = proxy.append.submit("/new/file.txt", "!")
    assert handle.result(timeout=30) == "hi!"
    assert handle.status()["versions"] == {"store": f"{name}@2"}


def test_pipeline_steps_write_one_after_another(cluster: Cluster, writer: str):
    name, dataset = _dataset(cluster)
    cluster.worker(writer, f"store={name}@rw")
    step = {"service": writer, "method": "append", "bindings": {"store": name}}
    body = {
        "steps": [
            {**step, "name": "one", "inputs": {"path": "/log", "text": "1;"}},
            {**step, "name": "two", "inputs": {"path": "/log", "text": "2;"}},
        ],
        "outputs": ["two.text"],
    }
    answer = cluster.http.post("/pipelines", json=body, headers=_auth(cluster.admin_key))
    assert answer.status_code == 200, answer.text
    assert answer.json()["outputs"]["two.text"] == "1;2;"
    assert dataset.info()["latest"] == 2
    anonymous = cluster.http.post("/pipelines", json=body)  # calls are public here; writes not
    assert anonymous.status_code == 403, anonymous.text
    assert anonymous.json()["error"]["field"] == "steps.one.bindings.store"


def test_writing_needs_write_rights_and_no_pinned_version(cluster: Cluster, writer: str):
    name, dataset = _dataset(cluster)
    dataset.put("/a.txt", b"a")
    dataset.create_version()
    made = cluster.http.post(
        "/keys",
        json={"name": "caller", "scopes": ["call"], "namespaces": ["tests"]},
        headers=_auth(cluster.admin_key),
    )
    caller = made.json()["key"]
    body = {"path": "/a.txt", "text": "x"}
    refused = _call(cluster, writer, "append", body, key=caller, store=name)
    assert refused.status_code == 403
    error = refused.json()["error"]
    assert error["field"] == "store" and "datasets:write" in error["message"]
    other = cluster.http.post(
        "/keys",
        json={"name": "other", "scopes": ["call", "datasets:write"], "namespaces": ["elsewhere"]},
        headers=_auth(cluster.admin_key),
    ).json()["key"]
    assert _call(cluster, writer, "append", body, key=other, store=name).status_code == 403
    pinned = _call(cluster, writer, "append", body, store=f"{name}@1")
    assert pinned.status_code == 400
    assert pinned.json()["error"]["field"] == "store" and "without @1" in pinned.text
    assert dataset.info()["latest"] == 1


def _request(name: str, call_id: str, path: str, data: bytes) -> p.CommitRequest:
    """A commit as a worker sends it: one file put on top of no version."""
    return p.CommitRequest(
        call_id=call_id,
        resource="store",
        dataset=name,
        base=0,
        put={path: data},
        delete=[],
        deadline_ms=now_ms() + 30_000,
    )


def test_a_commit_no_gateway_granted_is_refused(cluster: Cluster):
    """A service cannot commit for a call of its own making: the grant is the gateway's."""
    name, dataset = _dataset(cluster)
    r = redis.Redis.from_url(cluster.redis_url)
    call_id = p.new_call_id()
    forged = _request(name, call_id, "evil.txt", b"x")
    r.set(p.writer_lock_key(name), call_id, px=10_000)  # even holding the lock
    r.xadd(p.COMMITS_STREAM, {p.ENTRY_FIELD: forged.pack()})
    popped = r.blpop([p.commit_reply_key(call_id)], timeout=10)
    assert popped is not None
    outcome = p.CommitOutcome.unpack(popped[1])
    assert not outcome.ok and outcome.error["type"] == "Forbidden"
    assert dataset.info()["latest"] is None
    r.delete(p.writer_lock_key(name))


def test_a_worker_may_lock_and_commit_only_what_its_queue_writes(cluster: Cluster):
    name = f"tests/w_{uuid.uuid4().hex[:8]}"
    queue = p.queue_name("tests/Writer", 1, {"store": f"{name}@rw"})
    worker = redis.Redis.from_url(ensure_worker_user(cluster.redis, cluster.redis_url, queue))
    call_id = p.new_call_id()
    assert worker.set(p.writer_lock_key(name), call_id, px=1000)
    worker.xadd(p.COMMITS_STREAM, {"probe": b""}, maxlen=p.COMMITS_MAXLEN)  # applied as nothing
    with pytest.raises(redis.exceptions.NoPermissionError):
        worker.set(p.writer_lock_key("tests/other"), call_id)
    with pytest.raises(redis.exceptions.NoPermissionError):
        worker.hset(p.grant_key(call_id), "store", name)  # a service cannot grant itself
    with pytest.raises(redis.exceptions.NoPermissionError):
        worker.hset(p.dataset_key(name), "latest", 9)
    reader = p.queue_name("tests/Reader", 1, {"data": f"{name}@1"})
    plain = redis.Redis.from_url(ensure_worker_user(cluster.redis, cluster.redis_url, reader))
    with pytest.raises(redis.exceptions.NoPermissionError):
        plain.set(p.writer_lock_key(name), call_id)
    with pytest.raises(redis.exceptions.NoPermissionError):
        plain.xadd(p.COMMITS_STREAM, {"probe": b""})


def _commit(r: Any, request: p.CommitRequest) -> p.CommitOutcome:
    r.xadd(p.COMMITS_STREAM, {p.ENTRY_FIELD: request.pack()})
    popped = r.blpop([p.commit_reply_key(request.call_id)], timeout=10)
    assert popped is not None, "no gateway answered the commit"
    return p.CommitOutcome.unpack(popped[1])


def test_a_call_commits_once_and_never_over_a_version_it_did_not_see(cluster: Cluster):
    """What a redelivered call (its first worker died after committing) and a version
    published by hand meanwhile do to commits, sent as a worker sends them."""
    name, dataset = _dataset(cluster)
    r = redis.Redis.from_url(cluster.redis_url)  # the operator's connection: it may grant
    call_id = p.new_call_id()
    r.hset(p.grant_key(call_id), "store", name)
    request = _request(name, call_id, "a.txt", b"one")
    r.set(p.writer_lock_key(name), call_id, px=10_000)
    first = _commit(r, request)
    assert first.ok and first.version == 1
    assert r.get(p.writer_lock_key(name)) is None  # the commit released the lock
    r.set(p.writer_lock_key(name), call_id, px=10_000)  # its redelivery takes it again
    again = _commit(r, request)
    assert again.ok and again.version == 1 and dataset.info()["latest"] == 1

    dataset.put("/b.txt", b"by hand")
    dataset.create_version()  # version 2, made by no call
    late = p.new_call_id()
    r.hset(p.grant_key(late), "store", name)
    r.set(p.writer_lock_key(name), late, px=10_000)
    moved = _commit(r, dataclasses.replace(request, call_id=late, base=1))
    assert not moved.ok and moved.error["type"] == "Conflict"
    assert "moved from version 1 to 2" in moved.error["message"]
    r.delete(p.writer_lock_key(name))
    unlocked = _commit(r, dataclasses.replace(request, call_id=late, base=2))
    assert not unlocked.ok and "lost its hold" in unlocked.error["message"]
    assert dataset.info()["latest"] == 2


def test_a_commit_a_dead_gateway_took_is_applied_by_another(cluster: Cluster):
    """A gateway that read a commit and died before applying it: another claims it once it
    has waited ``COMMIT_CLAIM_IDLE_MS`` and applies it; the worker's wait covers that."""
    name, dataset = _dataset(cluster)
    r = redis.Redis.from_url(cluster.redis_url, socket_timeout=60)
    call_id = p.new_call_id()
    r.hset(p.grant_key(call_id), "store", name)
    r.set(p.writer_lock_key(name), call_id, px=30_000)
    request = _request(name, call_id, "a.txt", b"claimed")
    # Park the entry with a consumer that will never answer, as a gateway killed mid-commit:
    # added and read in one transaction, so the live gateway's blocked read cannot take it.
    parking = r.pipeline(transaction=True)
    parking.xadd(p.COMMITS_STREAM, {p.ENTRY_FIELD: request.pack()})
    parking.xreadgroup(p.COMMITTERS, "gw-dead", {p.COMMITS_STREAM: ">"}, count=1000)
    parked, taken = parking.execute()
    assert parked in [entry_id for _, entries in taken for entry_id, _ in entries]
    began = time.monotonic()
    popped = r.blpop([p.commit_reply_key(call_id)], timeout=30)
    waited = time.monotonic() - began
    assert popped is not None and p.CommitOutcome.unpack(popped[1]).ok
    assert p.COMMIT_CLAIM_IDLE_MS / 1000 - 0.5 < waited < p.COMMIT_CLAIM_IDLE_MS / 1000 + 5
    assert dataset.get("/a.txt") == b"claimed"


def test_grasp_learning_learns_the_best_angle_from_many_robots(cluster: Cluster):
    """Collective learning in the small: robots report outcomes drawn from a success curve
    they do not know; the prior learnt from all their reports finds its best angle."""
    name, dataset = _dataset(cluster)
    service = cluster.load(LEARNING)
    cluster.worker(service, f"outcomes={name}@rw")
    rng = random.Random(7)

    def true_success(angle: float) -> float:  # best at 135 degrees
        return 0.05 + 0.9 * math.exp(-(((angle - 135.0 + 180) % 360 - 180) ** 2) / 800.0)

    reports = [
        {"part": "bracket-07", "angle": a, "success": rng.random() < true_success(a)}
        for a in (rng.uniform(0, 360) for _ in range(96))
    ]

    def report(i: int) -> httpx.Response:
        body = {**reports[i], "robot": f"robot-{i % 4}"}
        return _call(cluster, service, "report", body, outcomes=name)

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(report, range(len(reports))))
    assert all(a.status_code == 200 for a in answers), answers[0].text
    assert sorted(a.json()["reports"] for a in answers) == list(range(1, len(reports) + 1))
    assert dataset.info()["latest"] == len(reports)
    logged = dataset.get("/parts/bracket-07.jsonl").decode().splitlines()
    assert sorted(json.loads(line)["angle"] for line in logged) == sorted(
        r["angle"] for r in reports
    )

    prior = _call(cluster, service, "prior", {"part": "bracket-07", "bins": 12}, outcomes=name)
    assert prior.status_code == 200, prior.text
    learnt = prior.json()
    assert learnt["reports"] == len(reports) and sum(learnt["trials"]) == len(reports)
    assert learnt["best_angle"] in (105.0, 135.0, 165.0)  # the bins around the true best
    worst = min(learnt["success"])
    assert max(learnt["success"]) > 0.6 and worst < 0.3
    unknown = _call(cluster, service, "prior", {"part": "never-seen"}, outcomes=name)
    assert unknown.json()["success"] == [0.5] * 12  # no reports: the Beta(1, 1) prior
    assert (
        _call(
            cluster,
            service,
            "report",
            {"part": "../x", "angle": 1.0, "success": True},
            outcomes=name,
        ).json()["error"]["field"]
        == "part"
    )


def test_in_process_a_writable_resource_is_the_local_folder(tmp_path):
    """``brass run`` / ``run_local``: no versions, no commit; the folder is written in place."""
    from brass.testing import run_local

    folder = str(LEARNING.parent)
    # Another service's service.py imported first in this process must not stand in for it.
    assert run_local(str(ECHO.parent), "echo", {"value": 1}) == {"value": 1}
    for angle, held in ((100.0, True), (110.0, False)):
        run_local(
            folder, "report", {"part": "p", "angle": angle, "success": held}, {"outcomes": tmp_path}
        )
    assert len((tmp_path / "parts" / "p.jsonl").read_text().splitlines()) == 2
    prior = run_local(folder, "prior", {"part": "p", "bins": 4}, {"outcomes": tmp_path})
    assert prior["trials"].tolist() == [0, 2, 0, 0] and prior["reports"] == 2
