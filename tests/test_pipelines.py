"""Pipelines: checked up front against every step's spec, run server-side through real
workers, step outputs never back through the client."""

from __future__ import annotations

import time

import pytest

import brass
from brass import pipelines
from brass.errors import InputError
from brass.types import Array, Float, Int, List, Optional, Pose, Value
from tests.conftest import ECHO, ROOT, Cluster

SPLIT = ROOT / "tests" / "services" / "split" / "service.py"


def test_parse_names_the_field_of_each_mistake():
    good = {"steps": [{"name": "a", "service": "ns/S", "method": "m"}]}
    assert pipelines.parse(good).steps[0].name == "a"
    cases = [
        ({}, "steps"),
        ({"steps": [{"name": "inputs", "service": "ns/S", "method": "m"}]}, "steps[0].name"),
        ({"steps": [{"name": "a", "service": "nope", "method": "m"}]}, "steps.a.service"),
        (
            {"steps": [{"name": "a", "service": "ns/S", "method": "m", "from": {"x": "b.y"}}]},
            "steps.a.from.x",
        ),
        (
            {"steps": [{"name": "a", "service": "ns/S", "method": "m", "from": {"x": "inputs.q"}}]},
            "steps.a.from.x",
        ),
        (
            {"steps": [{"name": "a", "service": "ns/S", "method": "m", "from": {"x": "each"}}]},
            "steps.a.from.x",
        ),
        ({**good, "outputs": ["z.q"]}, "outputs"),
        ({**good, "extra": 1}, "extra"),
    ]
    for body, field in cases:
        with pytest.raises(InputError) as caught:
            pipelines.parse(body)
        assert caught.value.field == field, (body, caught.value)


def test_what_fits_what():
    assert pipelines.fits(Float, Float) and pipelines.fits(Int, Float)
    assert not pipelines.fits(Float, Int) and not pipelines.fits(Pose, Float)
    assert pipelines.fits(Value, Pose) and pipelines.fits(Pose, Value)
    assert pipelines.fits(Pose, Optional(Pose)) and pipelines.fits(Array("float64", (4, 4)), Pose)
    assert pipelines.fits(Array("float64", (None, 3)), Array("float64", (5, 3)))
    assert not pipelines.fits(Array("float64", (None, 3)), Array("float64", (None, 2)))
    assert pipelines.fits(List(Float), List(Float)) and not pipelines.fits(List(Float), Float)


@pytest.fixture(scope="module")
def services(cluster: Cluster) -> dict[str, str]:
    split, echo = cluster.load(SPLIT), cluster.load(ECHO)
    cluster.worker(split)
    cluster.worker(echo)
    return {"split": split, "echo": echo}


def _run(cluster: Cluster, body: dict, **params: str):
    return cluster.http.post("/pipelines", json=body, params=params)


def test_two_steps_equal_the_client_side_composition(cluster: Cluster, services):
    split = services["split"]
    steps = [
        {"name": "a", "service": split, "method": "split", "from": {"x": "inputs.x"}},
        {"name": "b", "service": split, "method": "split", "from": {"x": "a.double"}},
    ]
    outputs = brass.pipeline(steps, {"x": 1.5}, ["b.double", "a.half"], url=cluster.url)
    proxy = brass.connect(f"{cluster.url}/services/{split}")
    first = proxy.split(1.5)
    assert outputs == {"b.double": proxy.split(first.double).double, "a.half": first.half}
    # Every output of the last step by default; each step's call id and time recorded.
    answer = _run(cluster, {"inputs": {"x": 2.0}, "steps": steps})
    body = answer.json()
    assert answer.status_code == 200 and body["outputs"] == {"b.double": 8.0, "b.half": 2.0}
    assert [s["status"] for s in body["steps"]] == ["done", "done"]
    assert all(len(s["call_ids"]) == 1 and s["elapsed_ms"] > 0 for s in body["steps"])


def test_asynchronous_with_a_fan_out(cluster: Cluster, services):
    steps = [
        {"name": "list", "service": services["echo"], "method": "echo",
         "inputs": {"value": [1, 2, 3]}},
        {"name": "halves", "service": services["split"], "method": "split",
         "each": "list.value", "from": {"x": "each"}},
    ]  # fmt: skip
    started = _run(cluster, {"steps": steps}, **{"async": "1"})
    assert started.status_code == 202, started.text
    pipeline_id = started.json()["pipeline_id"]
    assert started.headers["location"] == f"/pipelines/{pipeline_id}"
    deadline = time.monotonic() + 20
    while (body := cluster.http.get(f"/pipelines/{pipeline_id}").json())["status"] != "done":
        assert time.monotonic() < deadline and body["status"] in ("queued", "running"), body
        time.sleep(0.05)
    assert body["outputs"] == {"halves.double": [2.0, 4.0, 6.0], "halves.half": [0.5, 1.0, 1.5]}
    assert len(body["steps"][1]["call_ids"]) == 3


def test_checked_before_anything_runs(cluster: Cluster, services):
    split = services["split"]
    cases = [
        (  # a Pose into a number
            [{"name": "p", "service": split, "method": "identity"},
             {"name": "s", "service": split, "method": "split", "from": {"x": "p.pose"}}],
            "steps.s.from.x", "is a 4x4 rigid transform",
        ),
        ([{"name": "s", "service": split, "method": "nope"}], "steps.s.method", "nope"),
        ([{"name": "s", "service": split, "method": "split"}], "steps.s.inputs.x", "required"),
        (
            [{"name": "s", "service": split, "method": "split", "inputs": {"x": "text"}}],
            "steps.s.inputs.x", "number",
        ),
        (
            [{"name": "s", "service": split, "method": "split", "inputs": {"x": 1},
              "bindings": {"robot": "robots/PR2"}}],
            "steps.s.bindings.robot", "unknown data resource",
        ),
    ]  # fmt: skip
    for steps, field, says in cases:
        answer = _run(cluster, {"steps": steps})
        assert answer.status_code == 400, answer.text
        error = answer.json()["error"]
        assert error["field"] == field and says in error["message"], error
    missing = _run(cluster, {"steps": [{"name": "s", "service": "tests/Nope", "method": "m"}]})
    assert missing.status_code == 404


def test_a_failed_step_names_itself_and_skips_the_rest(cluster: Cluster, services):
    split = services["split"]
    steps = [
        {"name": "claim", "service": split, "method": "claim", "inputs": {"name": "x"}},
        {"name": "after", "service": split, "method": "split", "inputs": {"x": 1}},
    ]
    answer = _run(cluster, {"steps": steps})
    assert answer.status_code == 409  # the step's own status
    body = answer.json()
    assert body["status"] == "failed" and body["error"]["step"] == "claim"
    assert body["error"]["cause"]["type"] == "Conflict" and "claim" in body["error"]["message"]
    assert [s["status"] for s in body["steps"]] == ["failed", "skipped"]
    with pytest.raises(brass.BrassError, match="claim"):
        brass.pipeline(steps, url=cluster.url)


def test_cancelled_while_a_step_runs(cluster: Cluster, services):
    echo = services["echo"]
    steps = [
        {"name": "slow", "service": echo, "method": "sleep", "inputs": {"seconds": 5}},
        {"name": "never", "service": echo, "method": "echo", "inputs": {"value": 1}},
    ]
    pipeline_id = _run(cluster, {"steps": steps}, **{"async": "1"}).json()["pipeline_id"]
    time.sleep(0.5)
    began = time.monotonic()
    cancelled = cluster.http.delete(f"/pipelines/{pipeline_id}")
    assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelling"
    while (body := cluster.http.get(f"/pipelines/{pipeline_id}").json())["status"] == "running":
        assert time.monotonic() - began < 5, body
        time.sleep(0.05)
    assert body["status"] == "cancelled" and time.monotonic() - began < 3
    assert [s["status"] for s in body["steps"]] == ["cancelled", "skipped"]
    call_id = body["steps"][0]["call_ids"][0]
    call = cluster.http.get(f"/calls/{call_id}?wait_s=10").json()
    assert call["status"] == "cancelled"
    assert cluster.http.get("/pipelines/00ff").status_code == 404


def test_each_step_call_counts_against_the_call_rate(valkey, tmp_path):
    limited = Cluster(valkey, tmp_path, call_rate_per_s=1)  # a burst of 2 calls, then 1/s
    try:
        echo, split = limited.load(ECHO), limited.load(SPLIT)
        limited.worker(echo)
        limited.worker(split)
        steps = [
            {"name": "list", "service": echo, "method": "echo", "inputs": {"value": [1, 2, 3]}},
            {"name": "halves", "service": split, "method": "split",
             "each": "list.value", "from": {"x": "each"}},
        ]  # fmt: skip
        answer = limited.http.post("/pipelines", json={"steps": steps})
        assert answer.status_code == 429, answer.text
        body = answer.json()
        assert body["error"]["type"] == "TooManyRequests" and body["status"] == "failed"
        assert body["error"]["step"] == "halves" and body["error"]["retry_after_s"] >= 1
    finally:
        limited.close()
