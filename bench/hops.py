"""Where a sequential call's time goes, hop by hop, from the kernel's scheduler events
(issue 15): Brass's JSON echo against the HTTP floor of ``bench/floor.py --http`` (the same
queue behind a bare Tornado delegate), on the same machine, in alternating rounds.

    python bench/hops.py [--calls 1500] [--rounds 2] [--workers 2]

A call passes six hops, each a process waking the next: the client's request wakes the front
(gateway or bare delegate), whose submission wakes Valkey, which wakes a worker (service
process or bare consumer), whose result wakes Valkey, which wakes the front, whose answer
wakes the client. ``perf record`` takes the scheduler's ``sched_waking`` and ``sched_switch``
events of every CPU; each hop is then the time from one wake-up to the next, split into the
woken process's wait for a CPU (``wake``: on a VM an idle vCPU must be woken by its host)
and its work until it wakes the next (``work``). Calls whose chain is not six wake-ups (a
process was still running when its input came, so no wake-up was needed) are left out; how
many were kept is printed. Also the CPU each process ran per call (all of its work, before
and after the hop that counts).

Needs ``perf`` (``apt-get install linux-perf``) and the right to trace the scheduler (root,
or ``kernel.perf_event_paranoid`` ≤ -1). Nothing here is timed by the call path itself.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import multiprocessing
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import redis

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.echo import ECHO
from bench.floor import GROUP, STREAM, HttpClient, consumer, http_front
from orchestrator.embedded import EmbeddedValkey, free_port
from orchestrator.local import scratch_cluster

HOPS = (
    ("client -> front", "client", "front"),
    ("front -> Valkey (submit)", "front", "valkey"),
    ("Valkey -> worker", "valkey", "worker"),
    ("worker -> Valkey (result)", "worker", "valkey"),
    ("Valkey -> front", "valkey", "front"),
    ("front -> client (answer, the next request)", "front", "client"),
)
_WAKING = re.compile(r"\[(\d+)\]\s+([\d.]+):\s+sched:sched_waking: .*? pid=(\d+) ")
_SWITCH = re.compile(
    r"\[(\d+)\]\s+([\d.]+):\s+sched:sched_switch: .*? prev_pid=(\d+) .*? prev_state=(\S+) "
    r".*? next_pid=(\d+) "
)
#: Wake-ups (time µs, waker pid, woken pid); each pid's times put on a CPU and times it went
#: to sleep (sorted); each pid's time run (µs).
Events = tuple[
    list[tuple[float, int, int]], dict[int, list[float]], dict[int, list[float]], dict[int, float]
]
#: Each whole call's hops as (wait for a CPU, work) in µs.
Hops = list[list[tuple[float, float]]]


def _events(path: str) -> Events:
    """From a ``perf record`` file: ``Events``."""
    text = subprocess.run(
        ["perf", "script", "-i", path, "-F", "cpu,time,event,trace"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    current: dict[int, int] = {}
    since: dict[int, float] = {}
    wakes: list[tuple[float, int, int]] = []
    runs: dict[int, list[float]] = defaultdict(list)
    sleeps: dict[int, list[float]] = defaultdict(list)
    ran: dict[int, float] = defaultdict(float)
    for line in text.splitlines():
        if (m := _WAKING.search(line)) is not None:
            cpu, at, woken = int(m[1]), float(m[2]) * 1e6, int(m[3])
            wakes.append((at, current.get(cpu, -1), woken))
        elif (m := _SWITCH.search(line)) is not None:
            cpu, at, prev, nxt = int(m[1]), float(m[2]) * 1e6, int(m[3]), int(m[5])
            if prev in since:
                ran[prev] += at - since.pop(prev)
            if m[4].startswith("S"):  # waits for something (not preempted)
                sleeps[prev].append(at)
            current[cpu] = nxt
            since[nxt] = at
            runs[nxt].append(at)
    return wakes, runs, sleeps, ran


def _hops(path: str, roles: dict[str, set[int]]) -> tuple[Hops, dict[int, float]]:
    """Each whole call's six hops as (wake, work) in µs, and each pid's time run."""
    wakes, runs, sleeps, ran = _events(path)
    role = {pid: name for name, pids in roles.items() for pid in pids}
    chain: list[tuple[float, int]] = []
    chains = []
    for at, waker, woken in wakes:
        step = (role.get(waker), role.get(woken))
        if step == HOPS[len(chain)][1:]:
            chain.append((at, woken))
            if len(chain) == len(HOPS):
                chains.append(chain)
                chain = []
        elif step == HOPS[0][1:]:
            chain = [(at, woken)]
    whole = []
    for this in chains:
        client = this[-1][1]
        k = bisect.bisect_right(sleeps[client], this[-1][0])
        if k == len(sleeps[client]):
            continue  # the last call: nothing marks the end of its answer's hop
        # A hop runs from its wake-up to the next hop's; the last, until the client sleeps
        # again (its next request sent).
        marks = [at for at, _ in this] + [sleeps[client][k]]
        hops = []
        for i, (at, woken) in enumerate(this):
            ins = runs[woken]
            n = bisect.bisect_left(ins, at)
            began = min(ins[n] if n < len(ins) else marks[i + 1], marks[i + 1])
            hops.append((began - at, marks[i + 1] - began))
        whole.append(hops)
    return whole, ran


class _Record:
    """``perf record`` of the scheduler's events on every CPU, while the block runs."""

    def __init__(self, out: str) -> None:
        self.process = subprocess.Popen(
            ["perf", "record", "-q", "-a", "-e", "sched:sched_waking", "-e", "sched:sched_switch",
             "-o", out],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        time.sleep(1.0)  # perf opens its buffers

    def stop(self) -> None:
        self.process.send_signal(signal.SIGINT)
        self.process.wait(60)


def _check_perf() -> None:
    if shutil.which("perf") is None:
        raise SystemExit("bench/hops.py needs perf: apt-get install linux-perf")
    probe = subprocess.run(
        ["perf", "record", "-q", "-a", "-e", "sched:sched_switch", "-o", os.devnull, "true"],
        capture_output=True, text=True,
    )  # fmt: skip
    if probe.returncode != 0:
        raise SystemExit(f"perf cannot trace the scheduler here: {probe.stderr.strip()[:300]}")


def _children(pid: int) -> set[int]:
    """A process's children (Linux's ``/proc``, as ``perf`` is Linux's)."""
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        found.update(int(child) for child in (task / "children").read_text().split())
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=1500, help="per stack per round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2, help="Brass's Echo workers")
    args = parser.parse_args()
    if args.calls < 10 or args.rounds < 1 or args.workers < 1:
        parser.error("--calls must be at least 10, --rounds and --workers at least 1")
    _check_perf()
    scratch = Path(tempfile.mkdtemp(prefix="brass-hops-"))
    context = multiprocessing.get_context("spawn")
    valkey = EmbeddedValkey(persist=False).start()
    children: list[Any] = []
    stacks: dict[str, tuple[Any, dict[str, set[int]]]] = {}
    with contextlib.ExitStack() as brass:
        try:
            r = redis.Redis.from_url(valkey.url)
            r.xgroup_create(STREAM, GROUP, id="0", mkstream=True)
            r.close()
            worker = context.Process(target=consumer, args=(valkey.url,), daemon=True)
            port, ready = free_port(), context.Event()
            front = context.Process(target=http_front, args=(valkey.url, port, ready), daemon=True)
            for child in (worker, front):
                child.start()
                children.append(child)
            if not ready.wait(30):
                raise SystemExit("the HTTP floor's server did not start")
            assert valkey.process is not None and front.pid and worker.pid
            stacks["HTTP floor"] = (
                HttpClient(port, "/floor"),
                {"front": {front.pid}, "worker": {worker.pid}, "valkey": {valkey.process.pid}},
            )
            brass_valkey, cluster = brass.enter_context(scratch_cluster())
            service = cluster.load(ECHO, "bench/Echo")
            workers = [cluster.worker(service) for _ in range(args.workers)]
            assert brass_valkey.process is not None
            stacks["Brass"] = (
                HttpClient(cluster.port, f"/services/{service}/echo"),
                {"front": {cluster.gateway.pid}, "valkey": {brass_valkey.process.pid}},
            )
            for client, roles in stacks.values():
                roles["client"] = {os.getpid()}
                client.block(300)  # warm-up
            # The workers' service processes (each worker's child) have started by now.
            stacks["Brass"][1]["worker"] = {c for w in workers for c in _children(w.pid)}
            hops: dict[str, Hops] = defaultdict(list)
            cpu: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
            for round_ in range(args.rounds):
                for name, (client, roles) in stacks.items():
                    out = str(scratch / f"{round_}-{name.replace(' ', '_')}.data")
                    record = _Record(out)
                    client.block(args.calls)
                    record.stop()
                    found, ran = _hops(out, roles)
                    hops[name] += found
                    for role, pids in roles.items():
                        cpu[name][role].append(sum(ran.get(p, 0.0) for p in pids) / args.calls)
        finally:
            for client, _ in stacks.values():
                client.close()
            for child in children:
                child.terminate()
            valkey.stop()
    shutil.rmtree(scratch, ignore_errors=True)
    _print(hops, cpu, args.calls * args.rounds)


def _print(
    hops: dict[str, Hops],
    cpu: dict[str, dict[str, list[float]]],
    calls: int,
) -> None:
    names = list(hops)
    kept = ", ".join(f"{n} {len(hops[n])} of {calls}" for n in names)
    print(f"hops of a sequential call, median µs over the calls whose chain was whole ({kept}):")
    print(f"{'hop':44s}" + "".join(f"{n + ' wake/work':>24s}" for n in names) + "   Brass - floor")
    totals = {n: 0.0 for n in names}
    for i, (hop, _, _) in enumerate(HOPS):
        cells, sums = [], []
        for n in names:
            wake = statistics.median(h[i][0] for h in hops[n]) if hops[n] else float("nan")
            work = statistics.median(h[i][1] for h in hops[n]) if hops[n] else float("nan")
            cells.append(f"{wake:10.0f} / {work:5.0f}")
            sums.append(wake + work)
            totals[n] += wake + work
        print(f"{hop:44s}" + "".join(f"{c:>24s}" for c in cells) + f"   {sums[-1] - sums[0]:+8.0f}")
    print(
        f"{'sum of the medians':44s}"
        + "".join(f"{totals[n]:>24.0f}" for n in names)
        + f"   {totals[names[-1]] - totals[names[0]]:+8.0f}"
    )
    print("CPU per call, µs (all of each process's running, median of the rounds):")
    for role in ("client", "front", "valkey", "worker"):
        print(
            f"  {role:8s}"
            + "".join(f"{n}: {statistics.median(cpu[n][role]):6.0f}   " for n in names)
        )


if __name__ == "__main__":
    main()
