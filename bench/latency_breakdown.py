"""Where the time of one echo call goes, layer by layer (one client, sequential calls).

    python bench/latency_breakdown.py [--calls 2000]

- ``redis PING``: one round trip to Valkey from a Python client (the unit of cost);
- ``GET /healthz``: the gateway's HTTP handling plus one asyncio Redis command;
- ``echo, no HTTP``: the queue path alone (a service-to-service call: XADD, worker, reply);
- ``echo over HTTP``: the whole path, as ``bench/echo.py`` measures it.
"""

from __future__ import annotations

import argparse
import http.client
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import redis

import brass
from brass.context import ClusterContext, set_cluster
from orchestrator.local import scratch_cluster

ECHO = Path(__file__).resolve().parent.parent / "services" / "echo" / "service.py"


def timed(fn: Callable[[], object], calls: int) -> str:
    samples = []
    for i in range(calls + 100):
        began = time.perf_counter()
        fn()
        if i >= 100:
            samples.append((time.perf_counter() - began) * 1000)
    return f"p50 {np.percentile(samples, 50):6.3f} ms   p99 {np.percentile(samples, 99):6.3f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args()
    with scratch_cluster() as (valkey, cluster):
        service = cluster.load(ECHO, "bench/Echo")
        cluster.worker(service)
        client = redis.Redis.from_url(valkey.url)
        connection = http.client.HTTPConnection("127.0.0.1", cluster.port)

        def health() -> None:
            connection.request("GET", "/healthz")
            connection.getresponse().read()

        def echo_http() -> None:
            connection.request(
                "POST",
                f"/services/{service}/echo",
                b'{"value": 1}',
                {"Content-Type": "application/json"},
            )
            connection.getresponse().read()

        set_cluster(ClusterContext(valkey.url))
        direct = brass.connect(service)
        print(f"redis PING         {timed(client.ping, args.calls)}")
        print(f"GET /healthz       {timed(health, args.calls)}")
        print(f"echo, no HTTP      {timed(lambda: direct.echo(1), args.calls)}")
        print(f"echo over HTTP     {timed(echo_http, args.calls)}")
        connection.close()
        client.close()


if __name__ == "__main__":
    main()
