"""Overload (issue 12): 10,000 concurrent synchronous ``sleep(5)`` calls with ``timeout_s=20``
on 8 workers. Prints connection errors (goal 0), the gateway's peak RSS (goal < 1 GiB), and how
late the 504s arrive after their deadline (goal <= 1 s), as the gateway set it (the request's
arrival + timeout) and as the client sees it (its send + timeout: also how long a request
waited to be read).

    python bench/overload.py [--calls 10000] [--workers 8]

The client is plain asyncio sockets (one connection per call, opened 500 at a time), so it
costs little next to the gateway on a 2-core machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from measure import rss_mib  # noqa: E402  (bench/, the script's folder)

from orchestrator.embedded import EmbeddedValkey  # noqa: E402
from orchestrator.local import LocalCluster  # noqa: E402

ECHO = ROOT / "services" / "echo" / "service.py"


async def _one(port: int, request: bytes, timeout_s: float) -> tuple[int | str, float, float]:
    """(status or error, seconds after the gateway's deadline, seconds after send + timeout)."""
    sent = time.time()
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(request)
        await writer.drain()
        status_line = await reader.readline()
        headers = {}
        while True:
            line = await reader.readline()
            if line in (b"\r\n", b""):
                break
            key, _, value = line.decode().partition(":")
            headers[key.strip().lower()] = value.strip()
        body = await reader.readexactly(int(headers.get("content-length", "0")))
        writer.close()
        status = int(status_line.split()[1])
        deadline_ms = json.loads(body).get("error", {}).get("deadline_ms") if body else None
        now = time.time()
        if status == 504 and deadline_ms:
            return status, now - deadline_ms / 1000, now - sent - timeout_s
        return status, 0.0, now - sent
    except (OSError, asyncio.IncompleteReadError, ValueError, IndexError) as exc:
        return type(exc).__name__, 0.0, time.time() - sent


async def _run(port: int, service: str, calls: int, timeout_s: float) -> list[tuple]:
    body = json.dumps({"seconds": 5.0}).encode()
    request = (
        f"POST /services/{service}/sleep?timeout_s={timeout_s:g} HTTP/1.1\r\n"
        f"Host: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    ).encode() + body
    tasks = []
    for start in range(0, calls, 500):
        for _ in range(min(500, calls - start)):
            tasks.append(asyncio.create_task(_one(port, request, timeout_s)))
        await asyncio.sleep(0.05)
    return list(await asyncio.gather(*tasks))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=10_000)
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--timeout-s", type=float, default=20.0)
    args = parser.parse_args()
    _soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    with tempfile.TemporaryDirectory() as tmp:
        valkey = EmbeddedValkey(persist=False).start()
        cluster = LocalCluster(
            valkey.url, Path(tmp), max_connections=args.calls + 2000, queue_wait_s=60
        )
        try:
            service = cluster.load(ECHO, "bench/Echo")
            for _ in range(args.workers):
                cluster.worker(service)
            peak = [0.0]
            done = threading.Event()

            def watch() -> None:
                while not done.is_set():
                    peak[0] = max(peak[0], rss_mib(cluster.gateway.pid))
                    time.sleep(0.2)

            watcher = threading.Thread(target=watch)
            watcher.start()
            rss_before = rss_mib(cluster.gateway.pid)
            began = time.monotonic()
            results = asyncio.run(_run(cluster.port, service, args.calls, args.timeout_s))
            took = time.monotonic() - began
            done.set()
            watcher.join()
            statuses = Counter(status for status, *_ in results)
            print(f"{args.calls} calls in {took:.1f} s: {dict(statuses)}")
            errors = sum(n for s, n in statuses.items() if not isinstance(s, int))
            print(f"connection errors: {errors}")
            print(f"gateway RSS: {rss_before:.0f} MiB before, {peak[0]:.0f} MiB at peak")
            for column, seen_by in ((1, "the deadline the gateway set"), (2, "send + timeout")):
                late = [r[column] for r in results if r[0] == 504]
                if len(late) < 2:
                    continue
                q = statistics.quantiles(late, n=100)
                print(
                    f"504 after {seen_by}: median {statistics.median(late):+.2f} s, "
                    f"p90 {q[89]:+.2f} s, p99 {q[98]:+.2f} s, latest {max(late):+.2f} s "
                    f"({sum(x > 1 for x in late)} over 1 s)"
                )
        finally:
            cluster.close()
            valkey.stop()


if __name__ == "__main__":
    main()
