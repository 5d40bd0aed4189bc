"""Docker workers: cold start, warm overhead, image sizes and build times.

    python bench/docker_workers.py [--calls 2000]

Builds (or reuses) the base, Echo and Kinematics images, starts a Valkey with a password and a
Unix socket, a gateway, and workers of both kinds (real processes and containers, loopback and
the socket only), then prints:
- cold start of ``example/Echo``: image present, no worker, a call waiting -> first result,
  broken down into container create+start, then imports, service process, ``@startup`` and
  the call;
- warm ``forwardKinematics`` p50 through a container worker and a process worker, one client
  alternating between them;
- image sizes, and build times with Docker's layer cache off (pip's wheel cache warm).
"""

from __future__ import annotations

import argparse
import json
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import brass
from brass import protocol as p
from brass.settings import Settings
from brass_client import images
from orchestrator.control import Orchestrator
from orchestrator.docker_backend import DockerBackend
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster

ROOT = Path(__file__).resolve().parent.parent


def _load(cluster: LocalCluster, name: str, image: images.BuiltImage) -> str:
    answer = httpx.post(
        f"{cluster.url}/services/{name}",
        json={"spec": image.spec, "launch": image.launch},
        headers={"Authorization": f"Bearer {cluster.admin_key}"},
    )
    return f"{name}@{answer.json()['version']}"


def cold_start(cluster: LocalCluster, orchestrator: Orchestrator, echo: str) -> dict[str, float]:
    backend = orchestrator.backend
    box: dict[str, float] = {}
    proxy = brass.connect(f"{cluster.url}/services/{echo}", api_key=cluster.admin_key)
    began = time.perf_counter()
    caller = threading.Thread(
        target=lambda: box.update(result=proxy.echo(1) and time.perf_counter())
    )
    caller.start()
    spec = orchestrator.worker_spec(
        echo, p.QueueInfo(*echo.split("@")[0:1], int(echo.split("@")[1]))
    )
    handle = backend.start(spec)
    started = time.perf_counter()
    caller.join(60)
    backend.stop_all([handle])
    return {
        "container_create_start_s": started - began,
        # Python and Brass imported, the service process spawned, @startup, the call.
        "start_to_result_s": box["result"] - started,
        "first_result_s": box["result"] - began,
    }


def warm(cluster: LocalCluster, in_image: str, on_host: str, calls: int) -> dict[str, float]:
    joints = np.array([0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3])
    proxies = {
        kind: brass.connect(
            f"{cluster.url}/services/{ref}", robot="robots/PR2", api_key=cluster.admin_key
        )
        for kind, ref in (("container", in_image), ("process", on_host))
    }
    times: dict[str, list[float]] = {"container": [], "process": []}
    for i in range(calls + 100):
        for kind in ("container", "process") if i % 2 else ("process", "container"):
            began = time.perf_counter()
            proxies[kind].forwardKinematics("rightarm", joints)
            if i >= 100:
                times[kind].append((time.perf_counter() - began) * 1000)
    p50 = {k: float(np.percentile(v, 50)) for k, v in times.items()}
    return {**{f"{k}_p50_ms": v for k, v in p50.items()},
            "overhead_pct": 100 * (p50["container"] / p50["process"] - 1)}  # fmt: skip


def builds(client: Any, cache: Path) -> dict[str, Any]:
    figures: dict[str, Any] = {}
    token = images._NO_CACHE.set(True)
    try:
        for name, folder in (("Echo", "echo"), ("Kinematics", "kinematics")):
            began = time.perf_counter()
            built = images.build_service(
                client,
                f"example/{name}",
                ROOT / "services" / folder,
                cache,
                progress=lambda _: None,
            )
            figures[f"{name}_build_s"] = time.perf_counter() - began
            figures[f"{name}_mb"] = client.images.get(built.tag).attrs["Size"] / 1e6
    finally:
        images._NO_CACHE.reset(token)
    figures["base_mb"] = client.images.get(images.base_tag()).attrs["Size"] / 1e6
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args()
    client = images.docker_client()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cache = root / "cache"
        cache.mkdir()
        built = {
            name: images.build_service(
                client, f"example/{name}", ROOT / "services" / name.lower(), cache
            )
            for name in ("Echo", "Kinematics")
        }
        socket = root / "valkey" / "socket" / "valkey.sock"
        valkey = EmbeddedValkey(persist=False, password=secrets.token_hex(8), unix_socket=socket)
        valkey.start()
        cluster = LocalCluster(valkey.url, root / "data")
        settings = Settings.from_env(
            {}, redis_url=valkey.url, data_dir=root / "data", valkey_socket=str(socket),
            backend="docker", min_workers=0,
        )  # fmt: skip
        orchestrator = Orchestrator(settings, DockerBackend(settings))
        try:
            echo = _load(cluster, "example/Echo", built["Echo"])
            cold = [cold_start(cluster, orchestrator, echo) for _ in range(3)]
            best = min(cold, key=lambda c: c["first_result_s"])
            print(
                "cold start, Echo (best of 3): first result "
                f"{best['first_result_s']:.2f} s = container create+start "
                f"{best['container_create_start_s']:.2f} s + imports, service process, "
                f"@startup and the call {best['start_to_result_s']:.2f} s; all: "
                + ", ".join(f"{c['first_result_s']:.2f}" for c in cold)
            )
            subprocess.run(
                [sys.executable, str(ROOT / "datasets/robots/recipe.py"), "--url", cluster.url,
                 "--robot", "PR2"],
                env=cluster.client_env, check=True, capture_output=True,
            )  # fmt: skip
            in_image = _load(cluster, "example/Kinematics", built["Kinematics"])
            on_host = cluster.load(ROOT / "services/kinematics/service.py", "bench/Kinematics")
            cluster.worker(on_host, "robot=robots/PR2@1")
            name, version = in_image.split("@")
            queue = p.queue_name(name, int(version), {"robot": "robots/PR2@1"})
            handle = orchestrator.backend.start(
                orchestrator.worker_spec(
                    queue, p.QueueInfo(name, int(version), {"robot": "robots/PR2@1"})
                )
            )
            overhead = warm(cluster, in_image, on_host, args.calls)
            orchestrator.backend.stop_all([handle])
            print(
                f"warm forwardKinematics p50: container {overhead['container_p50_ms']:.3f} ms, "
                f"process {overhead['process_p50_ms']:.3f} ms ({overhead['overhead_pct']:+.1f}%)"
            )
        finally:
            cluster.close()
            valkey.stop()
        sizes = builds(client, cache)
        print(
            f"images: base {sizes['base_mb']:.0f} MB, Echo {sizes['Echo_mb']:.0f} MB, Kinematics "
            f"{sizes['Kinematics_mb']:.0f} MB; builds without Docker's cache: Echo "
            f"{sizes['Echo_build_s']:.0f} s, Kinematics {sizes['Kinematics_build_s']:.0f} s"
        )
        print(json.dumps({"cold": cold, "warm": overhead, "images": sizes}))


if __name__ == "__main__":
    main()
