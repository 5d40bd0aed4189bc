"""``brass up`` without the examples, in one process: a Valkey with a password, a gateway, and
the orchestrator over the process backend in a thread. For tests and benchmarks that need the
system as it runs, scaling included (``LocalCluster`` alone starts no orchestrator)."""

from __future__ import annotations

import asyncio
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from brass.settings import Settings
from orchestrator.control import Orchestrator
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster
from orchestrator.process import ProcessBackend

__all__ = ["LocalSystem"]

ClusterFactory = Callable[[EmbeddedValkey, Path], LocalCluster]


def _default_cluster(valkey: EmbeddedValkey, data_dir: Path) -> LocalCluster:
    return LocalCluster(valkey.url, data_dir, queue_wait_s=60)


class LocalSystem:
    def __init__(
        self,
        root: Path,
        *,
        persist: bool = False,
        fsync: str = "everysec",
        cluster: ClusterFactory = _default_cluster,
        **settings: Any,
    ) -> None:
        self.valkey = EmbeddedValkey(
            root / "valkey", persist=persist, password=secrets.token_hex(8), fsync=fsync
        ).start()
        self.cluster = cluster(self.valkey, root / "data")
        self.settings = Settings.from_env(
            {}, redis_url=self.valkey.url, data_dir=root / "data", **settings
        )
        self.backend = ProcessBackend(self.settings)
        #: Headers of the admin key, for calls that write.
        self.headers = {"Authorization": f"Bearer {self.cluster.admin_key}"}
        self.orchestrator = self.start_loop()
        # The gateway's Valkey user, as `brass up` has the orchestrator make it (and make it
        # again after a Valkey restart).
        self.orchestrator.users.gateway()

    def start_loop(self) -> Orchestrator:
        """A control loop over this system's backend (adopting what it runs), in a thread."""
        self.orchestrator = Orchestrator(self.settings, self.backend)
        self.stop = threading.Event()
        self.runner = threading.Thread(target=self.orchestrator.run, args=(self.stop,))
        self.runner.start()
        return self.orchestrator

    def workers(self, queue: str) -> list[Any]:
        """The orchestrator's starting and ready workers of ``queue``."""
        state = self.orchestrator.queues.get(queue)
        return list(state.workers) if state else []

    def burst(self, service: str, n: int, seconds: float) -> list[tuple[httpx.Response, float]]:
        """``n`` concurrent synchronous ``sleep(seconds)`` calls: each answer, and its time."""

        async def one(client: httpx.AsyncClient) -> tuple[httpx.Response, float]:
            began = time.perf_counter()
            answer = await client.post(f"/services/{service}/sleep", json={"seconds": seconds})
            return answer, time.perf_counter() - began

        async def run() -> list[tuple[httpx.Response, float]]:
            async with httpx.AsyncClient(
                base_url=self.cluster.url,
                timeout=300,
                limits=httpx.Limits(max_connections=n + 8),
                headers=self.headers,
            ) as client:
                return list(await asyncio.gather(*(one(client) for _ in range(n))))

        return asyncio.run(run())

    def close(self) -> None:
        self.stop.set()
        self.runner.join(120)
        self.cluster.close()
        self.valkey.stop()
