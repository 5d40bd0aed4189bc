"""No leaks: after a few thousand mixed calls every key Brass wrote either expires or has an
owner that deletes it (the registry, datasets, keys, queues the orchestrator prunes)."""

from __future__ import annotations

import asyncio
import re
import secrets

import httpx

from orchestrator.embedded import EmbeddedValkey
from tests.conftest import ECHO, Cluster

#: Keys without a TTL, and who owns them.
OWNED = [
    r"brass:services",  # the registry
    r"brass:service:\{.+\}",
    r"brass:datasets",
    r"brass:dataset:\{.+\}",
    r"brass:keys",  # API keys, until revoked
    r"brass:key:\{.+\}",
    r"brass:queues",  # registrations, pruned by the orchestrator
    r"brass:q:\{.+\}",  # queue streams: entries deleted when done, pruned with the queue
    r"brass:dlq:\{.+\}",  # dead letters, capped per queue
    r"brass:scaling",
    r"brass:commits",  # writes to commit: entries deleted once applied, capped
]


def test_mixed_calls_leave_no_key_without_an_owner(tmp_path):
    valkey = EmbeddedValkey(persist=False, password=secrets.token_hex(8)).start()
    cluster = Cluster(valkey, tmp_path, queue_wait_s=0.3, call_rate_per_s=100_000)
    try:
        echo = cluster.load(ECHO)
        idle = cluster.load(ECHO, name="tests/NoWorker")  # never gets a worker
        worker = cluster.worker(echo)
        headers = {"Authorization": f"Bearer {cluster.admin_key}"}

        async def run() -> list[int]:
            async with httpx.AsyncClient(
                base_url=cluster.url, timeout=60, headers=headers
            ) as client:
                statuses: list[int] = []

                async def one(i: int) -> None:
                    kind = i % 6
                    if kind == 0:  # sync, ok
                        r = await client.post(f"/services/{echo}/echo", json={"value": i})
                    elif kind == 1:  # sync, the service raises
                        r = await client.post(f"/services/{echo}/fail", json={"message": "x"})
                    elif kind == 2:  # async, with progress
                        r = await client.post(
                            f"/services/{echo}/sleep?async=1", json={"seconds": 0.01}
                        )
                    elif kind == 3:  # async, cancelled while queued
                        r = await client.post(f"/services/{idle}/echo?async=1", json={"value": i})
                        r = await client.delete(f"/calls/{r.json()['call_id']}")
                    elif kind == 4:  # sync, withdrawn: no worker
                        r = await client.post(f"/services/{idle}/echo", json={"value": i})
                    else:  # past its deadline
                        r = await client.post(
                            f"/services/{echo}/sleep?timeout_s=0.05", json={"seconds": 1}
                        )
                    statuses.append(r.status_code)

                for start in range(0, 1200, 100):
                    await asyncio.gather(*(one(i) for i in range(start, start + 100)))
                return statuses

        statuses = asyncio.run(run())
        assert {200, 500, 202, 503, 504} <= set(statuses), set(statuses)
        worker.terminate()
        worker.wait(30)
        r = cluster.redis
        forever = [k.decode() for k in r.scan_iter("brass:*", count=1000) if r.ttl(k) == -1]
        stray = [k for k in forever if not any(re.fullmatch(o, k) for o in OWNED)]
        assert stray == [], stray
        # The queue of the service without a worker holds nothing (its calls were
        # withdrawn or cancelled, entries and all).
        assert r.xlen(f"brass:q:{{{idle}}}") == 0
    finally:
        cluster.close()
        valkey.stop()
