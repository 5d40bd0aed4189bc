"""Soak (issue 12): mixed calls for 10 minutes (sync, failing, async with progress, cancelled
while queued, withdrawn, past their deadline) against a gateway and 2 workers; the gateway's
and workers' RSS and Valkey's memory after a 30 s warm-up and at the end (goal: flat).

    python bench/soak.py [--minutes 10]
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from measure import rss_mib  # noqa: E402  (bench/, the script's folder)

from orchestrator.embedded import EmbeddedValkey  # noqa: E402
from orchestrator.local import LocalCluster  # noqa: E402

ECHO = ROOT / "services" / "echo" / "service.py"


def _snapshot(cluster: LocalCluster, workers: list) -> dict[str, float]:
    info = cluster.redis.info("memory")
    return {
        "gateway_rss_mib": round(rss_mib(cluster.gateway.pid), 1),
        "workers_rss_mib": round(sum(rss_mib(w.pid) for w in workers), 1),
        "valkey_used_mib": round(info["used_memory"] / 2**20, 2),
        "keys": cluster.redis.dbsize(),
    }


async def _mixed(url: str, echo: str, idle: str, key: str, seconds: float) -> Counter[int]:
    statuses: Counter[int] = Counter()
    headers = {"Authorization": f"Bearer {key}"}
    async with httpx.AsyncClient(base_url=url, timeout=60, headers=headers) as client:

        async def one(i: int) -> None:
            kind = i % 6
            if kind == 0:
                r = await client.post(f"/services/{echo}/echo", json={"value": [i] * 50})
            elif kind == 1:
                r = await client.post(f"/services/{echo}/fail", json={"message": "soak"})
            elif kind == 2:
                r = await client.post(f"/services/{echo}/sleep?async=1", json={"seconds": 0.01})
            elif kind == 3:
                r = await client.post(f"/services/{idle}/echo?async=1", json={"value": i})
                r = await client.delete(f"/calls/{r.json()['call_id']}")
            elif kind == 4:
                r = await client.post(f"/services/{idle}/echo", json={"value": i})
            else:
                r = await client.post(
                    f"/services/{echo}/sleep?timeout_s=0.05", json={"seconds": 0.2}
                )
            statuses[r.status_code] += 1

        end = time.monotonic() + seconds
        i = 0
        while time.monotonic() < end:
            await asyncio.gather(*(one(i + j) for j in range(60)))
            i += 60
    return statuses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        valkey = EmbeddedValkey(persist=False).start()
        cluster = LocalCluster(
            valkey.url, Path(tmp), queue_wait_s=0.2, sync_result_ttl_s=30, result_ttl_s=60
        )
        try:
            echo = cluster.load(ECHO, "bench/Echo")
            idle = cluster.load(ECHO, "bench/Idle")  # never gets a worker
            workers = [cluster.worker(echo) for _ in range(2)]
            key = cluster.admin_key
            warm = asyncio.run(_mixed(cluster.url, echo, idle, key, 30))
            start = _snapshot(cluster, workers)
            print(f"after 30 s warm-up ({sum(warm.values())} calls): {start}", flush=True)
            statuses = asyncio.run(_mixed(cluster.url, echo, idle, key, args.minutes * 60))
            time.sleep(35)  # past the sync results' TTL
            end = _snapshot(cluster, workers)
            print(f"after {args.minutes:g} min ({sum(statuses.values())} calls, {dict(statuses)})")
            print(f"end: {end}")
        finally:
            cluster.close()
            valkey.stop()


if __name__ == "__main__":
    main()
