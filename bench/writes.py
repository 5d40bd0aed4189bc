"""Calls that write a dataset (writable data resources): what a commit costs, and how many
reports a second one dataset takes when robots report at once.

    python bench/writes.py [--reports 200] [--clients 8]

Starts its own Valkey, gateway and two ``example/GraspLearning`` workers (real processes,
loopback only); every report is a call that appends a line to the part's log and becomes the
dataset's next version. Prints the p50 of one report alone, of a read-only call on the same
binding (``prior``: the lock and working copy, no commit) and of echo for scale, then the
throughput of ``--clients`` reporting at once (they serialise on the dataset's lock).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import brass
from orchestrator.local import scratch_cluster

ROOT = Path(__file__).resolve().parent.parent
LEARNING = ROOT / "services" / "learning" / "service.py"
ECHO = ROOT / "services" / "echo" / "service.py"


def p50_ms(post, n: int) -> float:
    times = []
    for i in range(n):
        began = time.perf_counter()
        post(i)
        times.append((time.perf_counter() - began) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reports", type=int, default=200)
    parser.add_argument("--clients", type=int, default=8)
    args = parser.parse_args()
    with scratch_cluster() as (_, cluster):
        name = "bench/outcomes"
        brass.connect_to_dataset(name, url=cluster.url, create=True, api_key=cluster.admin_key)
        learning = cluster.load(LEARNING, "bench/GraspLearning")
        echo = cluster.load(ECHO, "bench/Echo")
        for _ in range(2):
            cluster.worker(learning, f"outcomes={name}@rw")
        cluster.worker(echo)
        http = httpx.Client(
            base_url=cluster.url,
            timeout=60,
            headers={"Authorization": f"Bearer {cluster.admin_key}"},
        )

        def call(service: str, method: str, body: dict) -> dict:
            answer = http.post(
                f"/services/{service}/{method}", json=body, params={"outcomes": name}
            )
            if answer.status_code != 200:
                raise SystemExit(f"{method}: {answer.status_code} {answer.text[:300]}")
            return answer.json()

        def report(i: int) -> dict:
            body = {"part": f"p{i % 4}", "angle": (i * 37) % 360, "success": i % 3 == 0}
            return call(learning, "report", body)

        for i in range(10):  # warm-up
            report(i)
        alone = p50_ms(report, args.reports)
        prior = p50_ms(lambda i: call(learning, "prior", {"part": "p0"}), args.reports)
        echoed = p50_ms(
            lambda i: http.post(f"/services/{echo}/echo", json={"value": i}), args.reports
        )
        began = time.perf_counter()
        with ThreadPoolExecutor(args.clients) as pool:
            list(pool.map(report, range(args.reports)))
        rate = args.reports / (time.perf_counter() - began)
        latest = brass.connect_to_dataset(name, url=cluster.url).info()["latest"]
        expected = 10 + 2 * args.reports
        assert latest == expected, f"{latest} versions, expected {expected}"
        print(f"one report (a commit, a new version)   p50 {alone:.2f} ms")
        print(f"prior (lock + working copy, no commit) p50 {prior:.2f} ms")
        print(f"echo, for scale                        p50 {echoed:.2f} ms")
        print(f"{args.clients} clients reporting at once         {rate:,.0f} reports/s")
        print(f"versions made: {latest} (one per report, none lost)")


if __name__ == "__main__":
    main()
