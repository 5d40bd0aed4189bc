"""The gateway's parts, built once per process and handed to every handler."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from dataclasses import dataclass, field
from typing import Any

import redis.asyncio as aioredis

from brass import protocol as p
from brass import valkey
from brass.settings import Settings
from brass_server.auth import Authenticate, KeyStore, RateLimit
from brass_server.calls import CallBroker
from brass_server.commits import Committer
from brass_server.datasets import DatasetStore
from brass_server.edge import HostCheck, OriginCheck
from brass_server.metrics import GatewayMetrics
from brass_server.middleware import BodyLimit, Chain, Middleware, RequestStats
from brass_server.pipelines import PipelineRunner
from brass_server.registry import Registry

__all__ = ["Gateway", "default_middleware"]

log = logging.getLogger("brass.gateway")

#: Redis connections per gateway process: a burst of calls queues for one of these.
POOL_SIZE = 32
#: How long a request waits for a free Redis connection before it fails.
POOL_TIMEOUT_S = 30


def default_middleware(settings: Settings) -> list[Middleware]:
    """The chain every gateway runs, outermost first (``settings`` for the middleware that
    read them)."""
    return [
        RequestStats(),
        HostCheck(),
        OriginCheck(),
        BodyLimit(),
        Authenticate(),
        RateLimit(),
    ]


@dataclass
class Gateway:
    settings: Settings
    redis: aioredis.Redis
    registry: Registry
    broker: CallBroker
    datasets: DatasetStore
    keys: KeyStore
    middleware: Chain
    #: ``Host`` names answered (None: any) and origins allowed, from the settings.
    host_names: frozenset[str] | None
    origins: frozenset[str]
    metrics: GatewayMetrics = field(default_factory=GatewayMetrics)
    #: Set at shutdown: requests on connections still open are answered 503.
    stopping: bool = False
    #: Queues whose service cannot start (the orchestrator says so): their calls fail at once.
    unavailable: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: Pipelines this gateway checks and runs (``brass_server/pipelines.py``).
    pipelines: PipelineRunner = field(init=False)
    #: Applies what calls wrote to writable resources (``brass_server/commits.py``).
    committer: Committer = field(init=False)
    _listener: asyncio.Task[None] = field(init=False)

    def __post_init__(self) -> None:
        self.pipelines = PipelineRunner(self)
        self.committer = Committer(self.redis, self.datasets)

    _pubsub: Any = field(init=False)

    @classmethod
    def create(cls, settings: Settings, middleware: list[Middleware] | None = None) -> Gateway:
        # A bounded pool: a burst of calls queues for a connection instead of opening one
        # each; waiting for results needs none (one reader serves every waiting call).
        redis = valkey.connect_async(
            settings.redis_url, max_connections=POOL_SIZE, timeout_s=POOL_TIMEOUT_S
        )
        return cls(
            settings=settings,
            redis=redis,
            registry=Registry(redis),
            broker=CallBroker(redis, settings),
            datasets=DatasetStore(settings.data_dir, redis),
            keys=KeyStore(redis),
            host_names=settings.host_names(),
            origins=settings.origins(),
            middleware=Chain(default_middleware(settings) if middleware is None else middleware),
        )

    async def start(self) -> None:
        await self.redis.ping()
        self._pubsub = self.redis.pubsub()
        await self._pubsub.subscribe(p.REGISTRY_CHANNEL)
        await self._load_unavailable()
        self._listener = asyncio.create_task(self._listen(self._pubsub))
        await self.broker.start()
        await self.committer.start()

    async def stop(self) -> None:
        await self.pipelines.stop()
        await self.broker.stop()
        await self.committer.stop()
        self._listener.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._listener
        await self._pubsub.aclose()
        await self.redis.aclose()

    async def _listen(self, pubsub: Any) -> None:
        """Drop cached specs and dataset versions when another process announces a change."""
        while True:
            try:
                message = await pubsub.get_message(ignore_subscribe_messages=True, timeout=5.0)
            except (aioredis.ConnectionError, OSError):  # missed announcements: forget all
                self.registry.forget()
                self.datasets.forget()
                self.keys.forget()
                await asyncio.sleep(0.5)
                with contextlib.suppress(aioredis.ConnectionError, OSError):
                    await self._load_unavailable()
                continue
            if message and message.get("type") == "message":
                try:
                    await self._announced(*p.parse_announcement(message["data"]))
                except Exception:  # the listener must outlive any one announcement
                    log.exception("handling %r", message["data"])

    async def _announced(self, kind: str, name: str) -> None:
        if kind == "key":
            self.keys.forget(name)
        elif kind == "unavailable":
            await self._load_unavailable(name)
        elif kind == "withdraw":
            await self.broker.withdraw_here(name)
        else:
            (self.registry if kind == "service" else self.datasets).forget(name)

    async def _load_unavailable(self, queue: str | None = None) -> None:
        """Read which queues cannot start: all of them, or ``queue`` only."""
        found: dict[Any, Any]
        if queue is None:
            found = await self.redis.hgetall(p.UNAVAILABLE_KEY)
            self.unavailable.clear()
        else:
            raw = await self.redis.hget(p.UNAVAILABLE_KEY, queue)
            self.unavailable.pop(queue, None)
            found = {queue: raw} if raw else {}
        for name, raw in found.items():
            with contextlib.suppress(ValueError, TypeError):
                described = json.loads(raw)
                if isinstance(described, dict):
                    self.unavailable[name.decode() if isinstance(name, bytes) else name] = described
