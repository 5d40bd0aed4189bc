"""Two versions of Brass timed side by side: sequential echo latency, A against B.

    python bench/side_by_side.py OLD_TREE NEW_TREE [--rounds 20] [--block 200] [--workers 2]
                                 [--wrk 0] [--b-socket]

Each tree is a checkout (``git worktree add /tmp/old <commit>``). Both stacks (Valkey, gateway,
workers, each from its own tree) run at once and the client alternates blocks of sequential
JSON ``echo`` calls between them, so both see the same machine: on our VM the speed moves by
30% within minutes, and runs one after the other cannot tell 5% apart. Prints each one's
p50/p99 and the per-block difference of medians (B - A), with how many blocks B won. With
``--wrk N``, then N rounds of ``wrk`` at 64 connections for 3 s on each stack in turn: each
one's median calls/s, and B's over A's per round. With ``--b-socket``, B's gateway and
workers reach its Valkey through a Unix socket, as under ``brass up`` (A's over loopback TCP;
give the same tree twice to compare the two alone).
"""

from __future__ import annotations

import argparse
import http.client
import os
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.echo import throughput, timed_posts
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster


class _Stack:
    """One tree's Valkey, gateway and workers (started from that tree), and a connection."""

    def __init__(self, tree: Path, workers: int, socket: bool = False) -> None:
        self.tree = tree
        self.name = f"{tree} (Valkey's socket)" if socket else str(tree)
        self.times: list[float] = []
        self.scratch = Path(tempfile.mkdtemp(prefix="brass-side-"))
        here = Path.cwd()
        os.chdir(tree)  # ``python -m brass_server`` imports from the working directory first
        os.environ["PYTHONPATH"] = str(tree)
        try:
            unix_socket = self.scratch / "valkey.sock" if socket else None
            self.valkey = EmbeddedValkey(persist=False, unix_socket=unix_socket).start()
            url = self.valkey.socket_url if socket else self.valkey.url
            self.cluster = LocalCluster(url, self.scratch)
            service = self.cluster.load(tree / "services" / "echo" / "service.py", "bench/Echo")
            for _ in range(workers):
                self.cluster.worker(service)
        finally:
            os.chdir(here)
        self.path = f"/services/{service}/echo"
        self.connection = http.client.HTTPConnection("127.0.0.1", self.cluster.port)

    def close(self) -> None:
        self.connection.close()
        self.cluster.close()
        self.valkey.stop()
        shutil.rmtree(self.scratch, ignore_errors=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--block", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--wrk", type=int, default=0, help="rounds of wrk after the latency")
    parser.add_argument(
        "--b-socket", action="store_true", help="B reaches Valkey by its Unix socket, not TCP"
    )
    args = parser.parse_args()
    stacks: list[_Stack] = []
    rates: list[list[float]] = [[], []]
    try:
        stacks.append(_Stack(args.a.resolve(), args.workers))
        stacks.append(_Stack(args.b.resolve(), args.workers, socket=args.b_socket))
        for stack in stacks:
            timed_posts(stack.connection, stack.path, 300)  # warm-up
        for round_ in range(args.rounds):
            for stack in stacks if round_ % 2 == 0 else stacks[::-1]:
                stack.times += timed_posts(stack.connection, stack.path, args.block)
        for round_ in range(args.wrk):
            for i in (0, 1) if round_ % 2 == 0 else (1, 0):
                url = f"http://127.0.0.1:{stacks[i].cluster.port}{stacks[i].path}"
                rates[i].append(throughput(url, 3)["calls_per_s"])
    finally:
        for stack in stacks:
            stack.close()
    for stack in stacks:
        p99 = statistics.quantiles(stack.times, n=100)[98]
        print(f"{stack.name}: p50 {statistics.median(stack.times):.3f} ms, p99 {p99:.3f} ms")
    a, b = (stack.times for stack in stacks)
    block = args.block
    diffs = [
        statistics.median(b[i * block : (i + 1) * block])
        - statistics.median(a[i * block : (i + 1) * block])
        for i in range(args.rounds)
    ]
    won = sum(d < 0 for d in diffs)
    print(f"B - A, per block: {statistics.median(diffs):+.3f} ms (B faster in {won}/{args.rounds})")
    if args.wrk:
        ratios = [b / a for a, b in zip(*rates, strict=True)]
        print(
            f"64 connections: A {statistics.median(rates[0]):,.0f} calls/s, B "
            f"{statistics.median(rates[1]):,.0f} calls/s; B / A per round: median "
            f"{statistics.median(ratios):.3f} (B ahead in {sum(r > 1 for r in ratios)}/{args.wrk})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
