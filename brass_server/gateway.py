"""The gateway's parts, built once per process and handed to every handler."""

from __future__ import annotations

from dataclasses import dataclass

import redis.asyncio as aioredis

from brass.settings import Settings
from brass_server.calls import CallBroker
from brass_server.datasets import DatasetStore
from brass_server.registry import Registry

__all__ = ["Gateway"]

POOL_SIZE = 32


@dataclass
class Gateway:
    settings: Settings
    redis: aioredis.Redis
    registry: Registry
    broker: CallBroker
    datasets: DatasetStore

    @classmethod
    def create(cls, settings: Settings) -> Gateway:
        # A bounded pool: a burst of calls queues for a connection instead of opening one
        # each; waiting for results needs none (one reader serves every waiting call).
        pool = aioredis.BlockingConnectionPool.from_url(
            settings.redis_url, max_connections=POOL_SIZE, timeout=30
        )
        redis = aioredis.Redis(connection_pool=pool)
        return cls(
            settings=settings,
            redis=redis,
            registry=Registry(redis),
            broker=CallBroker(redis, settings),
            datasets=DatasetStore(settings.data_dir, redis),
        )

    async def start(self) -> None:
        await self.redis.ping()
        await self.registry.start()
        await self.broker.start()

    async def stop(self) -> None:
        await self.broker.stop()
        await self.registry.stop()
        await self.redis.aclose()
