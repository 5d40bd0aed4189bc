"""The gateway's Tornado application and its entry point (``python -m brass_server``)."""

from __future__ import annotations

import asyncio
import logging
import signal
from typing import Any

import tornado.httpserver
import tornado.web

from brass.settings import Settings
from brass_server import dataset_handlers
from brass_server.gateway import Gateway
from brass_server.handlers import (
    CallHandler,
    CallStatusHandler,
    HealthHandler,
    NotFoundHandler,
    OpenAPIHandler,
    ServiceHandler,
    ServicesHandler,
)

__all__ = ["make_app", "serve"]

log = logging.getLogger("brass.gateway")


def make_app(gateway: Gateway) -> tornado.web.Application:
    kw = {"gateway": gateway}
    segment = r"[^/]+"
    routes: list[Any] = [
        (r"/healthz", HealthHandler, kw),
        (r"/openapi.json", OpenAPIHandler, kw),
        (r"/services/?", ServicesHandler, kw),
        (rf"/services/({segment})/({segment})/?", ServiceHandler, kw),
        (rf"/services/({segment})/({segment})/({segment})", CallHandler, kw),
        (r"/calls/([0-9a-f]+)", CallStatusHandler, kw),
        *dataset_handlers.routes(gateway),
    ]
    return tornado.web.Application(
        routes,
        default_handler_class=NotFoundHandler,
        default_handler_args=kw,
        compress_response=False,
        debug=False,
    )


async def serve(
    settings: Settings, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None
) -> None:
    """Run the gateway until ``stop`` is set (or SIGTERM/SIGINT when run standalone)."""
    if not settings.debug:
        # One line per request is too much for a server meant to take thousands a second;
        # errors (5xx) are still logged.
        logging.getLogger("tornado.access").setLevel(logging.ERROR)
    gateway = Gateway.create(settings)
    await gateway.start()
    server = tornado.httpserver.HTTPServer(
        make_app(gateway),
        max_body_size=max(settings.max_body_bytes, settings.max_upload_bytes),
    )
    server.listen(settings.port, settings.host)
    log.info("gateway listening on http://%s:%d", settings.host, settings.port)
    if stop is None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
    if ready is not None:
        ready.set()
    await stop.wait()
    server.stop()
    await server.close_all_connections()
    await gateway.stop()
