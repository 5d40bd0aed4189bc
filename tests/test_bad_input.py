"""Bad input is a 4xx naming what is wrong, never a 500; odd but valid results are encoded in a
documented way. Against a real gateway and worker (the session's Echo)."""

from __future__ import annotations

import datetime

import bson
import pytest

from brass import codecs
from tests.conftest import Cluster, decode


@pytest.mark.parametrize(
    ("body", "says"),
    [
        (b'{"value": NaN}', "NaN is not a JSON number"),
        (b'{"value": -Infinity}', "-Infinity is not a JSON number"),
        (b'{"value": 1e400}', "too large for a float64"),
        (b'{"value": 18446744073709551616}', "does not fit in 64 bits"),
        (b'{"value": -9223372036854775809}', "does not fit in 64 bits"),
        (b'{"value": "\\ud800"}', "not valid Unicode"),
    ],
)
def test_json_that_cannot_be_carried_is_a_400(cluster: Cluster, echo: str, body, says):
    answer = cluster.http.post(
        f"/services/{echo}/echo", content=body, headers={"Content-Type": codecs.JSON}
    )
    assert answer.status_code == 400, answer.text
    error = answer.json()["error"]
    assert error["type"] == "InputError" and error["field"] == "value"
    assert says in error["message"]


def test_the_largest_64_bit_integers_pass(cluster: Cluster, echo: str):
    for value in (2**64 - 1, -(2**63)):
        answer = cluster.post(echo, "echo", {"value": value})
        assert answer.status_code == 200 and answer.json() == {"value": value}


def test_foreign_bson_types_are_a_400_naming_the_field(cluster: Cluster, echo: str):
    body = bson.encode({"value": {"when": [datetime.datetime(2026, 1, 1)]}})
    answer = cluster.http.post(
        f"/services/{echo}/echo",
        content=body,
        headers={"Content-Type": codecs.BSON, "Accept": codecs.JSON},
    )
    assert answer.status_code == 400, answer.text
    error = answer.json()["error"]
    assert error["field"] == "value.when[0]" and "datetime" in error["message"]


def test_a_non_finite_result_is_written_as_a_string_in_json(cluster: Cluster, echo: str):
    # msgpack carries NaN and infinities; a JSON answer spells them out instead of failing.
    body = {"value": [float("nan"), float("inf"), -float("inf"), 1.5]}
    answer = cluster.post(echo, "echo", body, fmt=codecs.MSGPACK, accept=codecs.JSON)
    assert answer.status_code == 200, answer.text
    assert answer.json() == {"value": ["NaN", "Infinity", "-Infinity", 1.5]}
    call_id = answer.headers["X-Brass-Call-Id"]
    again = cluster.http.get(f"/calls/{call_id}")
    assert again.status_code == 200 and again.json()["outputs"]["value"][0] == "NaN"
    # msgpack gives them back as they are.
    raw = cluster.post(echo, "echo", body, fmt=codecs.MSGPACK)
    assert decode(raw)["value"][1] == float("inf")


@pytest.mark.parametrize("ref", ["example/Echo@²", "example/Echo@٣", "example/Echo@0"])
def test_versions_are_ascii_digits(cluster: Cluster, ref: str):
    answer = cluster.http.get(f"/services/{ref}")
    assert answer.status_code == 400, answer.text
    assert "a version is a positive integer" in answer.json()["error"]["message"]


def test_upload_paths_are_checked_without_naming_server_paths(cluster: Cluster):
    headers = {"Authorization": f"Bearer {cluster.admin_key}"}
    assert cluster.http.post("/datasets/tests/paths", headers=headers).status_code in (200, 201)
    base = "/datasets/tests/paths/files"
    ok = cluster.http.put(f"{base}/a", content=b"x", headers=headers)
    assert ok.status_code in (200, 201), ok.text
    for path, status, says in [
        ("b%00c", 400, "control character"),
        ("x" * 300, 400, "too long"),
        ("a/under", 409, "is a file"),
    ]:
        answer = cluster.http.put(f"{base}/{path}", content=b"y", headers=headers)
        assert answer.status_code == status, (path, answer.text)
        assert says in answer.json()["error"]["message"]
        assert str(cluster.data_dir) not in answer.text
    missing = cluster.http.get(f"{base}/a/under")
    assert missing.status_code == 404


@pytest.mark.parametrize(
    "spec",
    [
        {"class": "X", "doc": "", "methods": [], "data_resources": []},
        {"class": "X", "doc": "", "methods": {"m": 3}, "data_resources": []},
        "not an object",
    ],
)
def test_a_bad_spec_is_a_400(cluster: Cluster, spec):
    headers = {"Authorization": f"Bearer {cluster.admin_key}"}
    launch = {"kind": "image", "image": "sha256:0", "module": "service", "class": "X"}
    answer = cluster.http.post(
        "/services/tests/BadSpec", json={"spec": spec, "launch": launch}, headers=headers
    )
    assert answer.status_code == 400, answer.text
    assert answer.json()["error"]["field"] == "spec"
