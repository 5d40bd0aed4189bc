"""The gateway's seams, in process against a real Valkey: the middleware chain (hooks run
forward, then in reverse, for errors too; a hook's error answers the request), the routes'
declared needs, request statistics, and HTML pages whose errors are pages."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import httpx
import redis
import tornado.httpserver
import tornado.testing

from brass import core
from brass import protocol as p
from brass.errors import Conflict, NotFound
from brass.loading import load_class, resolve_target
from brass.service import spec_of
from brass.settings import Settings
from brass_server.app import make_app
from brass_server.gateway import Gateway, default_middleware
from brass_server.handlers import BaseHandler
from brass_server.middleware import Middleware, RequestStats, Route
from brass_server.pages import PageHandler
from orchestrator.embedded import EmbeddedValkey
from tests.conftest import ECHO


class Recorder(Middleware):
    def __init__(self, name: str, events: list[tuple[Any, ...]]) -> None:
        self.name = name
        self.events = events

    async def before_request(self, handler: BaseHandler) -> None:
        self.events.append(("before", self.name, handler.route.name))

    def after_request(self, handler: BaseHandler) -> None:
        self.events.append(("after", self.name, handler.get_status()))


class SyncRecorder(Recorder):
    """``Recorder`` as a hook that never waits: a plain function."""

    def before_request(self, handler: BaseHandler) -> None:
        self.events.append(("before", self.name, handler.route.name))


class Refuse(Middleware):
    """Answers any request carrying ``X-Refuse`` with a 409, before the handler runs (a
    plain function: hooks that wait and hooks that do not run in one chain, in order)."""

    def before_request(self, handler: BaseHandler) -> None:
        if handler.request.headers.get("X-Refuse"):
            raise Conflict("refused by a middleware", header="X-Refuse")


class MissingPage(PageHandler):
    async def get(self) -> None:
        raise NotFound("no <part> named 'x' here")


async def _with_gateway(
    valkey: EmbeddedValkey,
    data_dir: Path,
    middleware: list[Middleware],
    body: Any,
    **settings: Any,
) -> Any:
    config = Settings.from_env({}, redis_url=valkey.url, data_dir=data_dir, **settings)
    gateway = Gateway.create(config, middleware=middleware)
    await gateway.start()
    app = make_app(gateway)
    page = {"gateway": gateway, "route": Route("missing_page", page=True)}
    app.add_handlers(r".*", [(r"/missing-page", MissingPage, page)])
    server = tornado.httpserver.HTTPServer(app)
    sock, port = tornado.testing.bind_unused_port()
    server.add_sockets([sock])
    try:
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}") as client:
            return await body(client)
    finally:
        server.stop()
        await gateway.stop()


def test_hooks_run_forward_then_in_reverse_and_a_hook_can_answer(valkey, tmp_path):
    events: list[tuple[Any, ...]] = []
    # A plain hook, then one that waits, then a plain one that refuses.
    chain = [SyncRecorder("outer", events), Recorder("inner", events), Refuse()]

    async def requests(client: httpx.AsyncClient) -> list[httpx.Response]:
        return [
            await client.get("/healthz"),
            await client.get("/no/such/route/at/all"),
            await client.get("/healthz", headers={"X-Refuse": "1"}),
        ]

    ok, missing, refused = asyncio.run(_with_gateway(valkey, tmp_path, chain, requests))
    assert ok.status_code == 200 and missing.status_code == 404
    assert refused.status_code == 409
    assert refused.json()["error"] == {
        "type": "Conflict",
        "message": "refused by a middleware",
        "header": "X-Refuse",
    }
    assert events == [
        ("before", "outer", "health"),
        ("before", "inner", "health"),
        ("after", "inner", 200),
        ("after", "outer", 200),
        ("before", "outer", "not_found"),
        ("before", "inner", "not_found"),
        ("after", "inner", 404),
        ("after", "outer", 404),
        ("before", "outer", "health"),
        ("before", "inner", "health"),
        ("after", "inner", 409),
        ("after", "outer", 409),
    ]


def test_default_chain_counts_requests_and_bounds_bodies_by_route(valkey, tmp_path, admin_key):
    chain = default_middleware(Settings())
    stats = next(m for m in chain if isinstance(m, RequestStats))

    async def requests(client: httpx.AsyncClient) -> list[httpx.Response]:
        big = b'{"kind": "binary", "pad": "' + b"x" * 500 + b'"}'
        headers = {"Content-Type": "application/json", "Authorization": f"Bearer {admin_key}"}
        return [
            await client.get("/healthz"),
            # Over the small limit of every route that is not a call or an upload.
            await client.post("/datasets/t/big", content=big, headers=headers),
            await client.post("/datasets/t/small", content=b'{"kind": "binary"}', headers=headers),
        ]

    health, big, small = asyncio.run(
        _with_gateway(valkey, tmp_path, chain, requests, max_request_bytes=100)
    )
    assert health.status_code == 200
    assert big.status_code == 413 and big.json()["error"]["limit_bytes"] == 100
    assert small.status_code == 201
    assert stats.count[("health", "GET", 200)] == 1
    assert stats.count[("dataset", "POST", 413)] == 1
    assert stats.seconds[("dataset", "POST", 201)] > 0


def test_pages_answer_errors_as_pages(valkey, tmp_path):
    async def requests(client: httpx.AsyncClient) -> list[httpx.Response]:
        return [await client.get("/"), await client.get("/missing-page")]

    index, missing = asyncio.run(_with_gateway(valkey, tmp_path, [], requests))
    assert index.status_code == 200 and index.headers["Content-Type"].startswith("text/html")
    assert "/openapi.json" in index.text
    assert "frame-ancestors 'none'" in index.headers["Content-Security-Policy"]
    assert index.headers["X-Frame-Options"] == "DENY"
    assert missing.status_code == 404 and missing.headers["Content-Type"].startswith("text/html")
    # The message is shown, escaped: a page never echoes markup it was given.
    assert (
        "no &lt;part&gt; named &#x27;x&#x27; here" in missing.text and "<part>" not in missing.text
    )


def test_every_route_declares_its_needs(valkey, tmp_path):
    settings = Settings.from_env({}, redis_url=valkey.url, data_dir=tmp_path)
    app = make_app(Gateway.create(settings))
    routes = {  # static assets (read only) have no route of ours
        rule.target_kwargs["route"].name: rule.target_kwargs["route"]
        for rule in app.wildcard_router.rules
        if "route" in rule.target_kwargs
    }
    assert routes["call"].scope("POST") == "call"
    assert routes["call"].max_body_bytes == settings.max_body_bytes
    assert routes["dataset_file"].max_body_bytes == settings.max_upload_bytes
    assert (
        routes["service"].scope("POST") == "services:load"
        and routes["service"].scope("GET") is None
    )
    writes = {"POST", "PUT", "DELETE"}
    for name, route in routes.items():
        if name.startswith("dataset"):
            assert all(route.scope(m) in (None, "datasets:write") for m in writes), name


def test_a_service_loads_with_launch_and_with_its_old_name_start(valkey, tmp_path, admin_key):
    launch = resolve_target(str(ECHO))
    spec = spec_of(load_class(launch))

    async def requests(client: httpx.AsyncClient) -> list[Any]:
        client.headers["Authorization"] = f"Bearer {admin_key}"
        new = await client.post("/services/t/Launch", json={"spec": spec, "launch": launch})
        old = await client.post("/services/t/Start", json={"spec": spec, "start": launch})
        neither = await client.post("/services/t/None", json={"spec": spec})
        return [new, old, neither]

    new, old, neither = asyncio.run(
        _with_gateway(valkey, tmp_path, default_middleware(Settings()), requests)
    )
    assert new.status_code == 201 and old.status_code == 201
    assert neither.status_code == 400 and "launch" in neither.json()["error"]["message"]
    r = redis.Redis.from_url(valkey.url)
    stored = core.decode_service_hash("t/Start", r.hgetall(p.service_key("t/Start"))).record()
    assert stored.launch == launch
    assert json.loads(r.hget(p.service_key("t/Start"), "1"))["launch"] == launch
