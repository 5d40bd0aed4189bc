"""Core figures with ``example/Echo``: latency, throughput, large arrays.

    python bench/echo.py [--calls 3000] [--duration-s 10] [--workers 2] [--gateway-processes 1]

Starts its own Valkey, gateway and workers (real processes, loopback only), then prints:
- ``echo`` over HTTP JSON, one client in a loop: p50 / p99 end to end;
- calls/s with 64 concurrent connections from ``wrk`` (a separate load generator);
- echo of a 10,000 x 9 float64 array through the Python proxy in msgpack and in JSON
  (end to end: encode, HTTP, queue, worker, back, decode).
"""

from __future__ import annotations

import argparse
import http.client
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import brass
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster

ROOT = Path(__file__).resolve().parent.parent
ECHO = ROOT / "services" / "echo" / "service.py"


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values), q))


ECHO_BODY = b'{"value": 42}'


def timed_posts(
    connection: http.client.HTTPConnection, path: str, calls: int, body: bytes = ECHO_BODY
) -> list[float]:
    """POST JSON ``body`` to ``path`` ``calls`` times in a row on ``connection`` (kept
    alive); each call's time in ms. An answer other than 200 stops the bench, saying what."""
    headers = {"Content-Type": "application/json"}
    times = []
    for _ in range(calls):
        began = time.perf_counter()
        connection.request("POST", path, body, headers)
        response = connection.getresponse()
        payload = response.read()
        times.append((time.perf_counter() - began) * 1000)
        if response.status != 200:
            raise SystemExit(f"{path} answered {response.status}: {payload!r}")
    return times


def latency(port: int, path: str, calls: int, body: bytes = ECHO_BODY) -> dict[str, float]:
    """One client in a loop (``http.client``, one kept-alive connection): POST ``body`` to
    ``path`` ``calls`` times after 200 warm-up calls."""
    connection = http.client.HTTPConnection("127.0.0.1", port)
    timed_posts(connection, path, 200, body)  # warm-up, not counted
    times = timed_posts(connection, path, calls, body)
    connection.close()
    return {
        "p50_ms": percentile(times, 50),
        "p99_ms": percentile(times, 99),
        "mean_ms": statistics.fmean(times),
    }


def throughput(
    url: str, duration_s: int, body: bytes = ECHO_BODY, connections: int = 64
) -> dict[str, float]:
    """``wrk -t2 -c64`` (or ``connections``) POSTing ``body`` to ``url`` for ``duration_s``."""
    wrk = shutil.which("wrk")
    if wrk is None:
        raise SystemExit("wrk is not installed: apt-get install wrk")
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as script:
        script.write(
            f"wrk.method = \"POST\"\nwrk.body = '{body.decode()}'\n"
            'wrk.headers["Content-Type"] = "application/json"\n'
        )
    out = subprocess.run(
        [
            wrk,
            f"-t{min(2, connections)}",
            f"-c{connections}",
            f"-d{duration_s}s",
            "--latency",
            "-s",
            script.name,
            url,
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    Path(script.name).unlink()
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    p99 = re.search(r"99%\s+([\d.]+)(us|ms|s)", out)
    scale = {"us": 0.001, "ms": 1.0, "s": 1000.0}
    return {
        "calls_per_s": rate,
        "non_2xx": int(errors.group(1)) if errors else 0,
        "p99_ms": float(p99.group(1)) * scale[p99.group(2)] if p99 else float("nan"),
    }


def _median_run(url: str, service: str, duration_s: int, repeat: int) -> dict[str, Any]:
    runs = [throughput(f"{url}/services/{service}/echo", duration_s) for _ in range(repeat)]
    runs.sort(key=lambda r: r["calls_per_s"])
    return {**runs[len(runs) // 2], "runs": [round(r["calls_per_s"]) for r in runs]}


def big_array(url: str, service: str, fmt: str, calls: int) -> dict[str, float]:
    proxy = brass.connect(f"{url}/services/{service}", format=fmt)
    array = np.random.default_rng(0).normal(size=(10_000, 9))
    times = []
    for i in range(calls + 3):
        began = time.perf_counter()
        back = proxy.echo(array)
        elapsed = time.perf_counter() - began
        if i >= 3:
            times.append(elapsed * 1000)
    assert np.allclose(np.asarray(back), array)
    return {"p50_ms": percentile(times, 50), "p90_ms": percentile(times, 90)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--duration-s", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3, help="throughput runs (median shown)")
    parser.add_argument(
        "--gateway-processes", type=int, default=1, help="BRASS_GATEWAY_PROCESSES (SO_REUSEPORT)"
    )
    args = parser.parse_args()
    valkey = EmbeddedValkey(persist=False).start()
    data = tempfile.mkdtemp(prefix="brass-bench-")
    cluster = LocalCluster(valkey.url, Path(data), gateway_processes=args.gateway_processes)
    try:
        service = cluster.load(ECHO, "bench/Echo")
        for _ in range(args.workers):
            cluster.worker(service)
        results = {
            "latency_json": latency(cluster.port, f"/services/{service}/echo", args.calls),
            "throughput_64": _median_run(cluster.url, service, args.duration_s, args.repeat),
            "array_10000x9_msgpack": big_array(cluster.url, service, "msgpack", 30),
            "array_10000x9_json": big_array(cluster.url, service, "json", 10),
        }
    finally:
        cluster.close()
        valkey.stop()
        shutil.rmtree(data, ignore_errors=True)
    lat, thr = results["latency_json"], results["throughput_64"]
    print(f"echo JSON, one client:   p50 {lat['p50_ms']:.3f} ms   p99 {lat['p99_ms']:.3f} ms")
    print(
        f"64 connections ({args.workers} workers): {thr['calls_per_s']:.0f} calls/s "
        f"(median of {thr['runs']}; p99 {thr['p99_ms']:.1f} ms, non-2xx {thr['non_2xx']})"
    )
    for fmt in ("msgpack", "json"):
        big = results[f"array_10000x9_{fmt}"]
        print(
            f"10000x9 float64 echo, {fmt:7}: p50 {big['p50_ms']:.1f} ms  p90 {big['p90_ms']:.1f} ms"
        )
    print(json.dumps(results), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
