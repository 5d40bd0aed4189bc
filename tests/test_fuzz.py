"""Every route of ``/openapi.json`` against generated requests (hypothesis, bounded): bodies of
any shape and format, odd numbers and strings, odd query values. The gateway may refuse them
(4xx) and services may fail on purpose, but it never answers with an internal error."""

from __future__ import annotations

import json
import re
import urllib.parse
from typing import Any

import bson
import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from brass import codecs
from tests.conftest import Cluster

#: Service errors a method raises on purpose, or a call past its (short) deadline.
ALLOWED_5XX = {"ServiceError", "DeadlineExceeded", "NoWorkerAvailable", "WorkerLost"}
#: Methods that take as long as they are told: not fuzzed (their inputs are checked elsewhere).
SLOW = {"sleep", "block"}

scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.sampled_from(["²", "٣", "\x00", "../..", "a" * 300, "1e400"])
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=12,
)


def _encode(body: Any, fmt: str) -> bytes:
    if fmt == codecs.JSON:
        return json.dumps(body).encode()  # NaN and Infinity included, as sloppy clients send
    if fmt == codecs.MSGPACK:
        try:
            return msgpack.packb(body)
        except (OverflowError, ValueError, TypeError, UnicodeEncodeError):
            return b"\xc1"
    if fmt == codecs.BSON:
        try:
            return bson.encode(body if isinstance(body, dict) else {"x": body})
        except Exception:
            return b"\x05\x00\x00\x00\x00"
    return b"\x00garbage{"


def _check(answer: Any) -> None:
    if answer.status_code < 500:
        return
    try:
        kind = answer.json()["error"]["type"]
    except (ValueError, KeyError, TypeError):
        kind = "unparsed"
    assert kind in ALLOWED_5XX, (answer.status_code, answer.text[:500])


def test_no_route_answers_with_an_internal_error(cluster: Cluster, echo: str):
    document = cluster.http.get("/openapi.json").json()
    routes = []
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            if method == "parameters" or path.rsplit("/", 1)[-1] in SLOW:
                continue
            inputs = []
            schema = (
                operation.get("requestBody", {})
                .get("content", {})
                .get(codecs.JSON, {})
                .get("schema", {})
            )
            inputs = list(schema.get("properties", {}))
            routes.append((method.upper(), path, inputs))
    assert any(path.endswith("/echo") for _, path, _ in routes)

    @settings(
        max_examples=300,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )
    @given(
        route=st.sampled_from(routes),
        body=st.dictionaries(st.text(max_size=8), values, max_size=4),
        known=st.dictionaries(st.sampled_from(["value", "message", "x"]), values, max_size=2),
        fmt=st.sampled_from([codecs.JSON, codecs.MSGPACK, codecs.BSON, "text/plain"]),
        segment=st.text(min_size=1, max_size=12).filter(lambda s: "/" not in s),
        query=st.dictionaries(
            st.sampled_from(["timeout_s", "async", "version", "data"]),
            st.text(max_size=10),
            max_size=2,
        ),
    )
    def fuzz(route, body, known, fmt, segment, query) -> None:
        method, path, inputs = route
        path = re.sub(r"\{[^}]+\}", urllib.parse.quote(segment, safe=""), path)
        payload = {**body, **{k: v for k, v in known.items() if k in inputs or k == "x"}}
        query = {**query, "timeout_s": query.get("timeout_s", "2")}
        answer = cluster.http.request(
            method,
            path,
            params=query,
            content=_encode(payload, fmt) if method == "POST" else None,
            headers={"Content-Type": fmt, "Accept": codecs.JSON},
            timeout=30,
        )
        _check(answer)

    fuzz()
