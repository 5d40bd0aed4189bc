"""A pipeline against the same steps composed by the client (issue 18): a 10,000-point cloud
cropped by one service, then its centroid taken by another.

    python bench/pipelines.py [--points 10000] [--calls 30]

Starts its own Valkey, gateway and one worker per method (real processes, loopback only),
then prints, for each way: bytes over the client's link (request and response bodies) and
the median wall time. Through the client, the cropped cloud comes back to it and goes out
again; in the pipeline it stays in the cluster.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from brass import codecs
from orchestrator.local import scratch_cluster

CLOUD = Path(__file__).resolve().parent / "services" / "cloud" / "service.py"
MSGPACK = {"Content-Type": codecs.MSGPACK, "Accept": codecs.MSGPACK}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=10_000)
    parser.add_argument("--calls", type=int, default=30)
    args = parser.parse_args()
    cloud = np.random.default_rng(0).normal(size=(args.points, 3))
    with scratch_cluster() as (_, cluster):
        service = cluster.load(CLOUD, "bench/Cloud")
        cluster.worker(service)
        cluster.worker(service)
        http = httpx.Client(base_url=cluster.url, timeout=60)

        def post(path: str, body: dict) -> tuple[dict, int]:
            content = codecs.encode(body, codecs.MSGPACK)
            answer = http.post(path, content=content, headers=MSGPACK)
            answer.raise_for_status()
            return codecs.decode(answer.content, codecs.MSGPACK), len(content) + len(answer.content)

        def by_client() -> tuple[np.ndarray, int]:
            kept, sent = post(f"/services/{service}/crop", {"cloud": cloud, "radius": 1.5})
            centre, more = post(f"/services/{service}/centroid", {"cloud": kept["kept"]})
            return np.asarray(centre["centroid"]), sent + more

        steps = [
            {"name": "crop", "service": service, "method": "crop",
             "inputs": {"radius": 1.5}, "from": {"cloud": "inputs.cloud"}},
            {"name": "centre", "service": service, "method": "centroid",
             "from": {"cloud": "crop.kept"}},
        ]  # fmt: skip

        def by_pipeline() -> tuple[np.ndarray, int]:
            body, sent = post("/pipelines", {"inputs": {"cloud": cloud}, "steps": steps})
            return np.asarray(body["outputs"]["centre.centroid"]), sent

        results = {}
        for name, way in (("through the client", by_client), ("pipeline", by_pipeline)):
            way()  # warm-up
            times, sizes = [], []
            for _ in range(args.calls):
                began = time.perf_counter()
                centre, size = way()
                times.append((time.perf_counter() - began) * 1000)
                sizes.append(size)
            results[name] = (centre, statistics.median(times), sizes[-1])
        assert np.allclose(results["pipeline"][0], results["through the client"][0])
        for name, (_, ms, size) in results.items():
            print(f"{name:20} {size / 1024:8.1f} KiB over the client's link, p50 {ms:.1f} ms")


if __name__ == "__main__":
    main()
