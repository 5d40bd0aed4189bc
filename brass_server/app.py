"""The gateway's Tornado application and its entry point (``python -m brass_server``)."""

from __future__ import annotations

import asyncio
import logging
import signal
from typing import Any

import tornado.web

from brass.settings import Settings
from brass_server import dataset_handlers, headers, key_handlers, pipeline_handlers
from brass_server.edge import BoundedHTTPServer, raise_open_file_limit
from brass_server.gateway import Gateway
from brass_server.handlers import (
    CallHandler,
    CallStatusHandler,
    HealthHandler,
    MetricsHandler,
    NotFoundHandler,
    OpenAPIHandler,
    ScalingHandler,
    ServiceHandler,
    StatusHandler,
)
from brass_server.lane import CallLane
from brass_server.middleware import Route, access_log, namespace_is_first
from brass_server.web import (
    WEB_DIR,
    AssetHandler,
    CatalogueHandler,
    WebPageHandler,
    swagger_dir,
)

__all__ = ["make_app", "serve"]

log = logging.getLogger("brass.gateway")


def make_app(gateway: Gateway) -> tornado.web.Application:
    """The routes, each with what it needs declared (``Route``: scopes, body limit)."""

    def kw(name: str, **needs: Any) -> dict[str, Any]:
        return {"gateway": gateway, "route": Route(name, **needs)}

    segment = r"[^/]+"
    call = kw("call", scopes={"POST": "call"}, max_body_bytes=gateway.settings.max_body_bytes)
    routes: list[Any] = [
        (
            # First, for speed (Tornado tries the routes in order), and the scaling route
            # before the call route: a method name never starts with "_".
            rf"/services/({segment})/({segment})/_scaling",
            ScalingHandler,
            kw(
                "scaling",
                scopes={"PUT": "services:load", "DELETE": "services:load"},
                namespace=namespace_is_first,
            ),
        ),
        (rf"/services/({segment})/({segment})/({segment})", CallHandler, call),
        (r"/", WebPageHandler, {**kw("index", page=True), "page": "index.html"}),
        (
            r"/apps/kinematics/?",
            WebPageHandler,
            {**kw("app_kinematics", page=True), "page": "kinematics.html"},
        ),
        (
            r"/apps/grasping/?",
            WebPageHandler,
            {**kw("app_grasping", page=True), "page": "grasping.html"},
        ),
        (r"/docs/?", WebPageHandler, {**kw("docs", page=True), "page": "docs.html"}),
        (r"/web/(.+)", AssetHandler, {"path": str(WEB_DIR)}),
        (r"/docs/static/(.+)", AssetHandler, {"path": str(swagger_dir())}),
        (r"/healthz", HealthHandler, kw("health")),
        (r"/openapi.json", OpenAPIHandler, kw("openapi")),
        (r"/status", StatusHandler, kw("status")),
        (r"/metrics", MetricsHandler, kw("metrics")),
        (r"/services/?", CatalogueHandler, kw("services")),
        (
            rf"/services/({segment})/({segment})/?",
            ServiceHandler,
            kw(
                "service",
                scopes={"POST": "services:load", "DELETE": "services:load"},
                namespace=namespace_is_first,
            ),
        ),
        (
            r"/calls/([0-9a-f]+)",
            CallStatusHandler,
            kw("call_status", scopes={"GET": "call", "DELETE": "call"}),
        ),
        *dataset_handlers.routes(gateway),
        *pipeline_handlers.routes(gateway),
        *key_handlers.routes(gateway),
    ]
    return tornado.web.Application(
        routes,
        default_handler_class=NotFoundHandler,
        default_handler_args=kw("not_found"),
        compress_response=False,
        debug=False,
        log_function=access_log,
        brass_debug=gateway.settings.debug,
        brass_call_route=call["route"],  # the call lane's too (``serve``)
    )


async def serve(
    settings: Settings, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None
) -> None:
    """Run the gateway until ``stop`` is set (or SIGTERM/SIGINT when run standalone)."""
    headers.install()
    gateway = Gateway.create(settings)
    await gateway.start()
    app = make_app(gateway)
    server = BoundedHTTPServer(
        app,
        max_body_size=max(settings.max_body_bytes, settings.max_upload_bytes),
        idle_timeout_s=settings.idle_connection_timeout_s,
        body_timeout_s=settings.body_timeout_s,
    )
    server.max_connections = raise_open_file_limit(settings.max_connections)
    server.lane = CallLane(gateway, app.settings["brass_call_route"], app)
    server.listen(
        settings.port,
        settings.host,
        backlog=settings.listen_backlog,
        reuse_port=settings.gateway_processes > 1,  # the others bind the same port
    )
    log.info("gateway listening on http://%s:%d", settings.host, settings.port)
    if stop is None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
    if ready is not None:
        ready.set()
    await stop.wait()
    # Stop accepting; answer every synchronous call in flight (its result, or a 503 after the
    # grace period), then close the connections left (idle ones, and answered ones).
    server.stop()
    gateway.stopping = True
    log.info("stopping: %d synchronous calls in flight", gateway.broker.in_flight)
    await gateway.broker.drain(settings.shutdown_grace_s)
    await asyncio.sleep(0.1)  # let the last answers reach their sockets
    await server.close_all_connections()
    await gateway.stop()
