"""The floor of a queued call on this machine (issue 15): a minimal asyncio client ``XADD``s a
message to a Valkey stream, a consumer process (``XREADGROUP``, blocking) ``XADD``s the answer to
the client's reply stream, and the client, blocked in ``XREAD``, takes it. Both use the leanest
clients we have (``brass.link``: hiredis packing and parsing, no pool), not redis-py's. No HTTP, no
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

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from brass.link import Link, SyncLink
from orchestrator.embedded import EmbeddedValkey

STREAM, GROUP, REPLY = "floor:queue", "workers", "floor:reply"


def consumer(url: str) -> None:
    link = SyncLink(url, timeout_s=3600)
    read = ("XREADGROUP", "GROUP", GROUP, "c1", "COUNT", 1, "BLOCK", 0, "STREAMS", STREAM, ">")
    while True:
        (got,) = link.execute([read], block_s=3600)
        for entry_id, fields in got[0][1]:
            link.execute(
                [
                    ("XADD", REPLY, "*", "r", fields[1]),
                    ("XACK", STREAM, GROUP, entry_id),
                    ("XDEL", STREAM, entry_id),
                ]
            )


async def client(url: str, calls: int) -> list[float]:
    link = Link(url)
    (last,) = await link.execute([("XADD", REPLY, "*", "hello", "1")])
    times = []
    for i in range(calls + 200):
        began = time.perf_counter()
        await link.execute([("XADD", STREAM, "*", "m", b'{"value": 42}')])
        (got,) = await link.execute([("XREAD", "COUNT", 1, "BLOCK", 0, "STREAMS", REPLY, last)])
        last = got[0][1][0][0]
        if i >= 200:
            times.append((time.perf_counter() - began) * 1000)
    await link.aclose()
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
