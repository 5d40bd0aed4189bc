"""Swarm replicas: ``forwardKinematics`` throughput with 1, 2 and 4 replicas of a CPU-limited
worker (each replica standing for a worker host), against linear scaling.

    python bench/swarm_replicas.py [--cpus 0.08] [--per-replica 32] [--seconds 10]

Makes a one-node swarm if the engine is in none (and leaves it after), builds (or reuses) the
Kinematics image, starts a Valkey with a Unix socket, a gateway, and an orchestrator over the
Swarm backend. For each count the queue's maximum is set to N, ``wrk``'s load (``32 N``
connections: a throttled replica stalls for the rest of its CFS period, and fewer
connections cannot keep it busy when it runs) has the orchestrator scale the service to N,
and once N replicas are ready it is measured for ``--seconds``. Each replica is limited to
``--cpus`` of a core, so the replicas, not the gateway, Valkey or ``wrk`` (which share this
machine's cores), bound the throughput; the ratio to ``N x`` the one-replica rate is the
figure.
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

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from echo import throughput  # noqa: E402

from brass import protocol as p  # noqa: E402
from brass.settings import Settings  # noqa: E402
from brass_client import images  # noqa: E402
from orchestrator.control import Orchestrator  # noqa: E402
from orchestrator.embedded import EmbeddedValkey  # noqa: E402
from orchestrator.local import LocalCluster  # noqa: E402
from orchestrator.swarm_backend import SwarmBackend  # noqa: E402

JOINTS = [0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3]
FK_BODY = json.dumps({"manipulator": "rightarm", "joints": JOINTS}).encode()


def ensure_swarm(client: object) -> bool:
    """Make a one-node swarm if there is none; True if this made it."""
    info = client.info()  # type: ignore[attr-defined]
    if info.get("Swarm", {}).get("LocalNodeState") == "active":
        return False
    subprocess.run(
        ["docker", "swarm", "init", "--advertise-addr", "127.0.0.1"],
        check=True,
        capture_output=True,
    )
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpus", type=float, default=0.08, help="CPU limit of one replica")
    parser.add_argument("--seconds", type=int, default=10)
    parser.add_argument("--counts", default="1,2,4")
    parser.add_argument("--per-replica", type=int, default=4, help="wrk connections per replica")
    args = parser.parse_args()
    counts = [int(n) for n in args.counts.split(",")]
    client = images.docker_client()
    had_bridge = bool(client.networks.list(names=["docker_gwbridge"]))
    made = ensure_swarm(client)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            (root / "cache").mkdir()
            built = images.build_service(
                client, "example/Kinematics", ROOT / "services" / "kinematics", root / "cache"
            )
            socket = root / "valkey" / "socket" / "valkey.sock"
            valkey = EmbeddedValkey(
                persist=False, password=secrets.token_hex(8), unix_socket=socket
            ).start()
            cluster = LocalCluster(valkey.url, root / "data")
            settings = Settings.from_env(
                {}, redis_url=valkey.url, data_dir=root / "data", valkey_socket=str(socket),
                backend="swarm", worker_cpus=args.cpus, min_workers=0, downscale_delay_s=60,
            )  # fmt: skip
            orchestrator = Orchestrator(settings, SwarmBackend(settings))
            stop = threading.Event()
            loop = threading.Thread(target=orchestrator.run, args=(stop,))
            headers = {"Authorization": f"Bearer {cluster.admin_key}"}
            try:
                subprocess.run(
                    [sys.executable, str(ROOT / "datasets/robots/recipe.py"), "--url",
                     cluster.url, "--robot", "PR2"],
                    env=cluster.client_env, check=True, capture_output=True,
                )  # fmt: skip
                answer = httpx.post(
                    f"{cluster.url}/services/example/Kinematics",
                    json={"spec": built.spec, "launch": built.launch},
                    headers=headers,
                )
                answer.raise_for_status()
                version = int(answer.json()["version"])
                queue = p.queue_name("example/Kinematics", version, {"robot": "robots/PR2@1"})
                url = (
                    f"{cluster.url}/services/example/Kinematics@{version}/forwardKinematics"
                    "?robot=robots/PR2"
                )
                loop.start()
                rates: dict[int, float] = {}
                for n in counts:
                    httpx.put(
                        f"{cluster.url}/services/example/Kinematics/_scaling",
                        json={"min": 0, "max": n},
                        headers=headers,
                    ).raise_for_status()
                    # A bound queue keeps no minimum: the load itself scales it to the max.
                    began = time.monotonic()
                    while True:
                        throughput(url, 2, FK_BODY, connections=args.per_replica * n)
                        state = orchestrator.queues.get(queue)
                        if state and state.ready == n and not state.draining:
                            break
                        if time.monotonic() - began > 180:
                            raise SystemExit(f"{n} replicas not ready after 180 s")
                    throughput(url, 2, FK_BODY, connections=args.per_replica * n)  # warm-up
                    run = throughput(url, args.seconds, FK_BODY, connections=args.per_replica * n)
                    if run["non_2xx"]:
                        raise SystemExit(f"{run['non_2xx']} failed calls with {n} replicas")
                    rates[n] = run["calls_per_s"]
                    print(
                        f"{n} replica(s) of {args.cpus:g} CPU: {rates[n]:.0f} calls/s, "
                        f"p99 {run['p99_ms']:.1f} ms, "
                        f"{rates[n] / (n * rates[counts[0]] / counts[0]):.2f} x linear",
                        flush=True,
                    )
                print(json.dumps({"cpus": args.cpus, "calls_per_s": rates}))
            finally:
                stop.set()
                if loop.is_alive():
                    loop.join(120)
                else:
                    orchestrator.shutdown()
                cluster.close()
                valkey.stop()
    finally:
        if made:
            subprocess.run(["docker", "swarm", "leave", "--force"], capture_output=True)
            if not had_bridge:
                subprocess.run(["docker", "network", "rm", "docker_gwbridge"], capture_output=True)


if __name__ == "__main__":
    main()
