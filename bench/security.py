"""The cost of the trust model, and what idle connections do to a gateway.

    python bench/security.py [--calls 4000] [--idle 20000]

Starts its own Valkey (with a password), gateway and one Echo worker (real processes,
loopback only), then prints:
- ``echo`` over HTTP JSON, one client alternating anonymous calls and calls with an API key
  (the same gateway, so the VM's noise hits both alike): p50 of each and the overhead;
- ``echo`` p50 from one client before and while ``--idle`` other connections sit open doing
  nothing, and the gateway's CPU use while they sit there.

The idle connections are held by helper processes of 5,000 each. The gateway holds as many
as its open-file limit allows (``ulimit -n``, 20,000 on the project's VM): past that, each new
connection evicts the one idle longest, which is what keeps it answering.
"""

from __future__ import annotations

import argparse
import http.client
import json
import multiprocessing
import multiprocessing.synchronize
import os
import resource
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster

ROOT = Path(__file__).resolve().parent.parent
ECHO = ROOT / "services" / "echo" / "service.py"
BODY = b'{"value": 42}'


def _call(connection: http.client.HTTPConnection, path: str, headers: dict[str, str]) -> float:
    began = time.perf_counter()
    connection.request("POST", path, BODY, headers)
    response = connection.getresponse()
    payload = response.read()
    elapsed = time.perf_counter() - began
    assert response.status == 200, payload
    return elapsed * 1000


def key_overhead(port: int, service: str, key: str, calls: int) -> dict[str, float]:
    plain = {"Content-Type": "application/json"}
    keyed = {**plain, "Authorization": f"Bearer {key}"}
    connections = {
        "anonymous": http.client.HTTPConnection("127.0.0.1", port),
        "key": http.client.HTTPConnection("127.0.0.1", port),
    }
    times: dict[str, list[float]] = {"anonymous": [], "key": []}
    path = f"/services/{service}/echo"
    for i in range(calls + 200):
        order = ("anonymous", "key") if i % 2 else ("key", "anonymous")
        for kind in order:
            elapsed = _call(connections[kind], path, keyed if kind == "key" else plain)
            if i >= 200:
                times[kind].append(elapsed)
    p50 = {k: float(np.percentile(v, 50)) for k, v in times.items()}
    return {
        "anonymous_p50_ms": p50["anonymous"],
        "key_p50_ms": p50["key"],
        "overhead_pct": 100 * (p50["key"] / p50["anonymous"] - 1),
    }


def _p50(port: int, service: str, calls: int) -> float:
    connection = http.client.HTTPConnection("127.0.0.1", port)
    headers = {"Content-Type": "application/json"}
    path = f"/services/{service}/echo"
    times = [_call(connection, path, headers) for _ in range(calls + 100)][100:]
    connection.close()
    return float(statistics.median(times))


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _hold(port: int, count: int, opened: multiprocessing.synchronize.Event, done: Any) -> None:
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    held = [socket.create_connection(("127.0.0.1", port)) for _ in range(count)]
    opened.set()
    done.wait()
    for s in held:
        s.close()


def idle_connections(
    cluster: LocalCluster, service: str, idle: int, calls: int
) -> dict[str, float]:
    before = _p50(cluster.port, service, calls)
    ctx = multiprocessing.get_context("fork")
    done = ctx.Event()
    helpers = []
    began = time.monotonic()
    for start in range(0, idle, _PER_HELPER):
        opened = ctx.Event()
        helper = ctx.Process(
            target=_hold, args=(cluster.port, min(_PER_HELPER, idle - start), opened, done)
        )
        helper.start()
        helpers.append((helper, opened))
    for _, opened in helpers:
        opened.wait(120)
    opened_s = time.monotonic() - began
    time.sleep(2)  # let the gateway accept them all
    cpu_before = _cpu_s(cluster.gateway.pid)
    time.sleep(5)
    cpu_pct = 100 * (_cpu_s(cluster.gateway.pid) - cpu_before) / 5
    during = _p50(cluster.port, service, calls)
    done.set()
    for helper, _ in helpers:
        helper.join(60)
    return {
        "idle": idle,
        "opened_s": opened_s,
        "p50_idle_ms": before,
        "p50_with_idle_ms": during,
        "ratio": during / before,
        "gateway_cpu_pct_while_idle": cpu_pct,
    }


_PER_HELPER = 5000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=4000)
    parser.add_argument("--idle", type=int, default=20_000)
    args = parser.parse_args()
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # the gateway inherits it
    with tempfile.TemporaryDirectory() as tmp:
        valkey = EmbeddedValkey(persist=False, password="bench-" + os.urandom(8).hex()).start()
        cluster = LocalCluster(
            valkey.url,
            Path(tmp),
            max_connections=args.idle + 1000,
            idle_connection_timeout_s=300,  # hold them: the worst case, not the default 30 s
        )
        try:
            service = cluster.load(ECHO, name="bench/Echo")
            cluster.worker(service)
            overhead = key_overhead(cluster.port, service, cluster.admin_key, args.calls)
            print(
                f"echo JSON p50: anonymous {overhead['anonymous_p50_ms']:.3f} ms, "
                f"with an API key {overhead['key_p50_ms']:.3f} ms "
                f"({overhead['overhead_pct']:+.1f}%)"
            )
            held = idle_connections(cluster, service, args.idle, args.calls // 2)
            print(
                f"{held['idle']} idle connections (opened in {held['opened_s']:.1f} s): echo p50 "
                f"{held['p50_idle_ms']:.3f} ms before, {held['p50_with_idle_ms']:.3f} ms with "
                f"them open ({held['ratio']:.2f}x); gateway CPU while they idle "
                f"{held['gateway_cpu_pct_while_idle']:.1f}%"
            )
            print(json.dumps({"key_overhead": overhead, "idle_connections": held}))
        finally:
            cluster.close()
            valkey.stop()


if __name__ == "__main__":
    main()
