"""The floor of a queued call on this machine (issue 15): a minimal asyncio client ``XADD``s a
message to a Valkey stream, a consumer process (``XREADGROUP``, blocking) ``XADD``s the answer to
the client's reply stream, and the client, blocked in ``XREAD``, takes it. No HTTP, no
validation, no call record: the two process wake-ups each way every queued call pays.
Prints p50/p99 of sequential round trips; Brass's echo p50 minus this is Brass's own cost.

    python bench/floor.py [--calls 3000]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import statistics
import sys
import time
from pathlib import Path

import redis
import redis.asyncio as aioredis

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from orchestrator.embedded import EmbeddedValkey

STREAM, GROUP, REPLY = "floor:queue", "workers", "floor:reply"


def consumer(url: str) -> None:
    r = redis.Redis.from_url(url)
    while True:
        got = r.xreadgroup(GROUP, "c1", {STREAM: ">"}, count=1, block=0)
        for _, entries in got:
            for entry_id, fields in entries:
                pipe = r.pipeline(transaction=False)
                pipe.xadd(REPLY, {b"r": fields[b"m"]})
                pipe.xack(STREAM, GROUP, entry_id)
                pipe.xdel(STREAM, entry_id)
                pipe.execute()


async def client(url: str, calls: int) -> list[float]:
    r = aioredis.Redis.from_url(url)
    last = "$"
    times = []
    for i in range(calls + 200):
        began = time.perf_counter()
        await r.xadd(STREAM, {b"m": b'{"value": 42}'})
        got = await r.xread({REPLY: last}, count=1, block=0)
        last = got[0][1][0][0]
        if i >= 200:
            times.append((time.perf_counter() - began) * 1000)
    await r.aclose()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    args = parser.parse_args()
    valkey = EmbeddedValkey(persist=False).start()
    try:
        r = redis.Redis.from_url(valkey.url)
        r.xgroup_create(STREAM, GROUP, id="0", mkstream=True)
        r.xadd(REPLY, {b"hello": b"1"})
        worker = multiprocessing.get_context("spawn").Process(
            target=consumer, args=(valkey.url,), daemon=True
        )
        worker.start()
        try:
            import uvloop

            uvloop.install()
        except ImportError:
            pass
        times = asyncio.run(client(valkey.url, args.calls))
        worker.terminate()
        q = statistics.quantiles(times, n=100)
        print(
            f"floor (asyncio client -> Valkey stream -> consumer -> reply stream): "
            f"p50 {statistics.median(times):.3f} ms, p99 {q[98]:.3f} ms ({args.calls} calls)"
        )
    finally:
        valkey.stop()


if __name__ == "__main__":
    main()
