"""The trust model, attacked as an outsider would (each attack must fail), against real
gateway processes and a real Valkey."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
import redis
import tornado.web

from brass import protocol as p
from brass.loading import load_class, resolve_target
from brass.service import spec_of
from brass.settings import Settings
from brass_server.app import make_app
from brass_server.gateway import Gateway
from tests.conftest import ECHO, Cluster, wait_for

WRITE_METHODS = ("post", "put", "delete", "patch")


def _headers(key: str | None = None, **more: str) -> dict[str, str]:
    headers = {"Content-Type": "application/json", **more}
    if key:
        headers["Authorization"] = f"Bearer {key}"
    return headers


def _make_key(cluster: Cluster, admin_key: str, name: str, scopes: list[str], ns: list[str]) -> str:
    answer = cluster.http.post(
        "/keys",
        json={"name": name, "scopes": scopes, "namespaces": ns},
        headers=_headers(admin_key),
    )
    assert answer.status_code == 201, answer.text
    return str(answer.json()["key"])


def _defines(handler: type, method: str) -> bool:
    """Whether our handler (not Tornado's base, whose methods answer 405) has ``method``."""
    for klass in handler.__mro__:
        if klass is tornado.web.RequestHandler:
            return False
        if method in vars(klass):
            return True
    return False


def _echo_launch() -> tuple[dict[str, Any], dict[str, Any]]:
    launch = resolve_target(str(ECHO))
    return spec_of(load_class(launch)), launch


def test_every_write_route_declares_a_scope(valkey, tmp_path):
    """A new route with a write method cannot be added without saying who may use it."""
    app = make_app(Gateway.create(Settings.from_env({}, redis_url=valkey.url, data_dir=tmp_path)))
    checked = 0
    for rule in app.wildcard_router.rules:
        route = rule.target_kwargs.get("route")
        if route is None:  # static assets: read only, and so without a route of ours
            assert not any(_defines(rule.target, m) for m in WRITE_METHODS), rule.target
            continue
        for method in WRITE_METHODS:
            if _defines(rule.target, method):
                assert route.scope(method) is not None, f"{route.name} {method.upper()}"
                checked += 1
    assert checked >= 9


def test_the_anonymous_code_execution_chain_is_refused(cluster: Cluster):
    """The attack of the issue: a dataset, a .py in its draft, a service launched from it,
    and Echo hijacked: every step needs a key now."""
    created = cluster.http.post("/datasets/evil/code", json={"kind": "binary"}, headers=_headers())
    assert created.status_code == 401 and created.json()["error"]["type"] == "Unauthorized"
    upload = cluster.http.put("/datasets/evil/code/files/pwn.py", content=b"import os")
    assert upload.status_code == 401
    spec, launch = _echo_launch()
    for name in ("evil/Pwn", "example/Echo"):
        loaded = cluster.http.post(f"/services/{name}", json={"spec": spec, "launch": launch})
        assert loaded.status_code == 401, loaded.text
    assert not cluster.redis.exists(p.service_key("evil/Pwn"))


def test_keys_are_scoped_to_their_namespaces_and_host_paths_are_for_admins(
    cluster: Cluster, admin_key: str
):
    alice = _make_key(cluster, admin_key, "alice", ["services:load", "datasets:write"], ["alice"])
    spec, launch = _echo_launch()
    # Code from a path on the server's host: admins only, whatever the namespace.
    own = cluster.http.post(
        "/services/alice/Echo", json={"spec": spec, "launch": launch}, headers=_headers(alice)
    )
    assert own.status_code == 403 and own.json()["error"]["field"] == "launch"
    # Another namespace: refused before anything else is looked at.
    hijack = cluster.http.post(
        "/services/example/Echo",
        json={"spec": spec, "launch": {"kind": "image", "image": "x"}},
        headers=_headers(alice),
    )
    assert hijack.status_code == 403 and hijack.json()["error"]["namespace"] == "example"
    # Datasets: her own namespace yes, robots/ no.
    mine = cluster.http.post("/datasets/alice/parts", json={}, headers=_headers(alice))
    assert mine.status_code in (200, 201)
    theirs = cluster.http.post("/datasets/robots/PR2/versions", headers=_headers(alice))
    assert theirs.status_code == 403
    # A key without the scope: 403 naming it.
    caller = _make_key(cluster, admin_key, "caller", ["call"], ["alice"])
    denied = cluster.http.post("/datasets/alice/more", json={}, headers=_headers(caller))
    assert denied.status_code == 403 and denied.json()["error"]["scope"] == "datasets:write"
    # Keys are for admins to make.
    minted = cluster.http.post(
        "/keys", json={"name": "x", "scopes": ["admin"]}, headers=_headers(alice)
    )
    assert minted.status_code == 403


def test_keys_are_hashed_at_rest_and_a_revoked_key_is_refused_at_once(
    cluster: Cluster, admin_key: str
):
    key = _make_key(cluster, admin_key, "short-lived", ["datasets:write"], ["tmp"])
    key_id, secret = key.removeprefix("brass_").split("_")
    stored = cluster.redis.hgetall(p.api_key_key(key_id))
    assert stored and not any(secret.encode() in v for v in stored.values())
    ok = cluster.http.post("/datasets/tmp/one", json={}, headers=_headers(key))
    assert ok.status_code in (200, 201)
    listed = cluster.http.get("/keys", headers=_headers(admin_key)).json()["keys"]
    assert any(k["id"] == key_id for k in listed) and not any("sha256" in k for k in listed)
    revoked = cluster.http.delete(f"/keys/{key_id}", headers=_headers(admin_key))
    assert revoked.status_code == 200
    began = time.monotonic()
    refused = cluster.http.post("/datasets/tmp/two", json={}, headers=_headers(key))
    assert refused.status_code == 401 and time.monotonic() - began < 1
    bad = cluster.http.get("/healthz", headers={"Authorization": "Bearer brass_nonsense"})
    assert bad.status_code == 401  # a wrong key is an error, not anonymity


def test_cross_site_requests_and_foreign_hosts_are_refused(cluster: Cluster, admin_key: str):
    # A "simple" cross-origin POST (no preflight) from a page elsewhere: refused.
    forged = cluster.http.post(
        "/datasets/csrf/x",
        content=b'{"kind": "binary"}',
        headers={
            "Content-Type": "text/plain",
            "Origin": "http://evil.example",
            "Authorization": f"Bearer {admin_key}",
        },
    )
    assert forged.status_code == 403 and forged.json()["error"]["origin"] == "http://evil.example"
    same = cluster.http.post(
        "/datasets/csrf/x", json={}, headers=_headers(admin_key, Origin=cluster.url)
    )
    assert same.status_code in (200, 201)
    # DNS rebinding: a name that resolves to this machine, but is not one of its names.
    rebound = cluster.http.get("/services", headers={"Host": "evil.example:8888"})
    assert rebound.status_code == 403 and rebound.json()["error"]["host"] == "evil.example"
    assert cluster.http.get("/services", headers={"Host": "localhost"}).status_code == 200


def test_published_versions_are_immutable_and_errors_name_no_server_paths(
    cluster: Cluster, admin_key: str
):
    name = "tmp/immutable"
    with httpx.Client(base_url=cluster.url, headers=_headers(admin_key), timeout=30) as client:
        _immutable_and_quiet(client, name, str(cluster.data_dir))


def _immutable_and_quiet(client: httpx.Client, name: str, data_dir: str) -> None:
    client.post(f"/datasets/{name}", json={})
    assert client.put(f"/datasets/{name}/files/a", content=b"file").status_code == 201
    assert client.post(f"/datasets/{name}/versions").status_code in (200, 201)
    for method in ("PUT", "DELETE"):
        answer = client.request(method, f"/datasets/{name}/files/a", params={"version": "1"})
        assert answer.status_code == 409 and answer.json()["error"]["field"] == "version"
    # A second upload below a file: an error, which names no folder of the server.
    below = client.put(f"/datasets/{name}/files/a/b", content=b"x")
    assert 400 <= below.status_code < 500, below.text
    assert below.json()["error"]["type"] == "Conflict"
    assert data_dir not in below.text and "/tmp" not in below.text


def test_calls_made_with_a_key_are_that_keys(cluster: Cluster, echo: str, admin_key: str):
    mine = _make_key(cluster, admin_key, "mine", ["call"], [])
    other = _make_key(cluster, admin_key, "other", ["call"], [])
    started = cluster.http.post(
        f"/services/{echo}/echo",
        json={"value": 1},
        params={"async": "1"},
        headers=_headers(mine),
    )
    call_id = started.json()["call_id"]
    assert cluster.http.get(f"/calls/{call_id}", headers=_headers(other)).status_code == 403
    assert cluster.http.delete(f"/calls/{call_id}", headers=_headers(other)).status_code == 403
    assert cluster.http.get(f"/calls/{call_id}").status_code == 403  # nor anonymously
    assert cluster.http.get(f"/calls/{call_id}", headers=_headers(mine)).status_code == 200
    anonymous = cluster.http.post(f"/services/{echo}/echo", json={"value": 2}, params={"async": 1})
    anon_id = anonymous.json()["call_id"]
    assert cluster.http.get(f"/calls/{anon_id}", headers=_headers(other)).status_code == 200


def test_calls_need_a_key_where_they_are_not_public(valkey, tmp_path, admin_key):
    closed = Cluster(valkey, tmp_path, public_calls="no")
    try:
        service = closed.load(ECHO)
        closed.worker(service)
        anonymous = closed.post(service, "echo", {"value": 1})
        assert anonymous.status_code == 401 and anonymous.json()["error"]["scope"] == "call"
        caller = _make_key(closed, admin_key, "caller", ["call"], [])
        ok = closed.http.post(
            f"/services/{service}/echo", json={"value": 1}, headers=_headers(caller)
        )
        assert ok.status_code == 200 and ok.json() == {"value": 1}
    finally:
        closed.close()


def test_call_rates_are_limited_per_caller(valkey, tmp_path):
    limited = Cluster(valkey, tmp_path, call_rate_per_s=2)
    try:
        service = limited.load(ECHO)
        limited.worker(service)
        answers = [limited.post(service, "echo", {"value": i}) for i in range(10)]
        codes = [a.status_code for a in answers]
        assert codes[:4] == [200] * 4 and 429 in codes  # a burst of twice the rate passes
        refused = next(a for a in answers if a.status_code == 429)
        assert int(refused.headers["Retry-After"]) >= 1
        assert refused.json()["error"]["type"] == "TooManyRequests"
        time.sleep(1.1)
        assert limited.post(service, "echo", {"value": 0}).status_code == 200  # refilled
    finally:
        limited.close()


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def test_bodies_over_a_routes_limit_are_not_buffered(cluster: Cluster, admin_key: str):
    with socket.create_connection(("127.0.0.1", cluster.port), timeout=10) as raw:
        raw.sendall(
            b"POST /datasets/tmp/huge HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Authorization: Bearer " + admin_key.encode() + b"\r\n"
            b"Content-Length: %d\r\nExpect: 100-continue\r\n\r\n" % (512 << 20)
        )
        # Refused before a byte of the body is sent.
        assert raw.recv(200).startswith(b"HTTP/1.1 413")
    before = _rss_kib(cluster.gateway.pid)
    big = b'{"kind": "' + b"x" * (48 << 20) + b'"}'
    streamed = cluster.http.post("/datasets/tmp/huge", content=big, headers=_headers(admin_key))
    assert streamed.status_code == 413
    assert _rss_kib(cluster.gateway.pid) - before < 24 << 10  # read and dropped, not kept


def test_slow_and_idle_connections_are_closed_and_capped(valkey, tmp_path):
    edge = Cluster(
        valkey, tmp_path, idle_connection_timeout_s=1, body_timeout_s=1.5, max_connections=8
    )
    try:
        # Headers that never finish: dropped after the idle timeout.
        slow = socket.create_connection(("127.0.0.1", edge.port))
        slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        slow.settimeout(5)
        began = time.monotonic()
        assert slow.recv(100) == b"" and time.monotonic() - began < 3
        slow.close()
        # A body that stops coming: cut off after the body timeout, while a connection that
        # keeps being used is not (each request starts its idle time again).
        trickle = socket.create_connection(("127.0.0.1", edge.port))
        trickle.sendall(
            b"POST /datasets/tmp/slow HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Length: 100\r\n\r\n0123456789"
        )
        trickle.settimeout(5)
        began = time.monotonic()
        with httpx.Client(base_url=edge.url, timeout=5) as busy:
            while time.monotonic() - began < 1.2:
                assert busy.get("/healthz").status_code == 200
                time.sleep(0.3)
        assert trickle.recv(100) == b""
        assert 1.4 < time.monotonic() - began < 3.5
        trickle.close()
        # Idle connections fill the cap; a real client is still served (the oldest idle one
        # makes way), and the gateway does not spin.
        idle = [socket.create_connection(("127.0.0.1", edge.port)) for _ in range(20)]
        time.sleep(0.2)
        assert httpx.get(f"{edge.url}/healthz", timeout=5).status_code == 200
        for s in idle:
            s.close()
    finally:
        edge.close()


def test_brass_up_refuses_to_expose_the_gateway_without_a_decision(tmp_path):
    answer = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator",
            "up",
            "--host",
            "0.0.0.0",
            "--data-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )
    assert answer.returncode == 2 and "--public-calls" in answer.stderr
    assert not (tmp_path / "valkey").exists()  # nothing was started


def test_removing_a_service_version_answers_404_for_it(cluster: Cluster, admin_key: str):
    first = cluster.load(ECHO)
    name, version = first.split("@")
    second = cluster.load(ECHO, name)
    cluster.worker(second)
    removed = cluster.http.delete(f"/services/{first}", headers=_headers(admin_key))
    assert removed.status_code == 200 and removed.json()["removed_versions"] == [int(version)]
    gone = cluster.post(first, "echo", {"value": 1})
    assert gone.status_code == 404 and gone.json()["error"]["type"] == "VersionNotFound"
    assert cluster.post(name, "echo", {"value": 1}).json() == {"value": 1}  # the latest stays
    # Numbers are never given again.
    third = cluster.load(ECHO, name)
    assert int(third.split("@")[1]) == int(second.split("@")[1]) + 1
    everything = cluster.http.delete(f"/services/{name}", headers=_headers(admin_key))
    assert everything.status_code == 200
    wait_for(
        lambda: cluster.http.get(f"/services/{name}").status_code == 404, what="the service gone"
    )
    assert name.encode() not in cluster.redis.smembers(p.SERVICES_KEY)


def test_a_workers_valkey_user_cannot_touch_the_registry_or_other_services(
    cluster: Cluster, echo: str
):
    """What a service's code could do with the credentials its worker holds."""
    name, version = echo.split("@")
    queue = p.queue_name(name, int(version), {})
    worker = cluster.worker(echo)
    environ = Path(f"/proc/{worker.pid}/environ").read_bytes().split(b"\0")
    url = next(e for e in environ if e.startswith(b"BRASS_REDIS_URL=")).decode().split("=", 1)[1]
    assert urlsplit(url).username == p.worker_user(queue)  # not the operator's credentials
    own = redis.Redis.from_url(url)
    with pytest.raises(redis.exceptions.NoPermissionError):
        own.hset(p.service_key(name), version, "{}")  # rewrite the registry
    with pytest.raises(redis.exceptions.NoPermissionError):
        own.hset(p.api_key_key("0" * 16), "scopes", '["admin"]')  # mint a key
    with pytest.raises(redis.exceptions.NoPermissionError):
        own.hset(p.dataset_key("robots/PR2"), "latest", "9")  # repoint a dataset
    other = p.queue_name("tests/Other", 1, {})
    with pytest.raises(redis.exceptions.NoPermissionError):
        own.xrange(p.queue_stream(other))  # read, or steal, another service's calls
    with pytest.raises(redis.exceptions.NoPermissionError):
        own.xrange(p.reply_stream("gw-1"))  # read other callers' results
    with pytest.raises(redis.exceptions.NoPermissionError):
        own.keys("*")
    with pytest.raises(redis.exceptions.NoPermissionError):
        own.publish(p.REGISTRY_CHANNEL, "service example/Echo")
    assert own.hgetall(p.service_key(name))  # but it may read the registry
    assert own.xadd(p.queue_stream(other), {p.ENTRY_FIELD: b"x"})  # and call other services
    cluster.redis.delete(p.queue_stream(other))
