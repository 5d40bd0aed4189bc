"""Inverse kinematics figures, in TRAC-IK's published protocol, and the kinematics service.

    python bench/ik.py [--samples 10000] [--robots Panda:arm,PR2:rightarm,UR5:arm]

In process: ``samples`` joint configurations drawn uniformly within the limits, their FK
poses as targets, the full 6-D pose to 1e-5 (m and rad), a 5 ms budget per solve, the seed
in the middle of the limits; success rate and time per solve (mean including failures,
median, p99). Then through a real gateway and worker, in msgpack: ``inverseKinematicsBatch``
with 1,000 targets and ``forwardKinematicsBatch`` with 10,000 configurations, end to end.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import brass

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "services" / "kinematics"))
from robot import Robot  # noqa: E402

from orchestrator.embedded import EmbeddedValkey  # noqa: E402
from orchestrator.local import LocalCluster  # noqa: E402

_spec = importlib.util.spec_from_file_location("recipe", ROOT / "datasets/robots/recipe.py")
recipe = importlib.util.module_from_spec(_spec)  # type: ignore[arg-type]
_spec.loader.exec_module(recipe)  # type: ignore[union-attr]


def load(name: str) -> Robot:
    spec, root = recipe.ROBOTS[name], recipe.robots_root()
    srdf = str(root / spec["srdf"]) if spec.get("srdf") else None
    return Robot(str(root / spec["urdf"]), srdf, manipulators=spec.get("manipulators"))


def in_process(name: str, manipulator: str, samples: int) -> dict[str, float]:
    _, chain = load(name).chain(manipulator)
    rng = np.random.default_rng(2014)
    configurations = rng.uniform(chain.sample_lower, chain.sample_upper, (samples, chain.size))
    targets = chain.forward_batch(configurations)
    times, solved = np.empty(samples), 0
    solver_rng = np.random.default_rng(0)
    for i, target in enumerate(targets):
        began = time.perf_counter()
        result = chain.inverse(target, None, 1e-5, 1e-5, 0.005, solver_rng)
        times[i] = time.perf_counter() - began
        solved += result.success
        assert chain.within_limits(result.joints)
    ms = times * 1000
    return {
        "success_pct": 100 * solved / samples,
        "mean_ms": float(ms.mean()),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
    }


def through_service() -> dict[str, float]:
    valkey = EmbeddedValkey(persist=False).start()
    data = Path(tempfile.mkdtemp(prefix="brass-bench-"))
    cluster = LocalCluster(valkey.url, data)
    try:
        subprocess.run(
            [
                sys.executable,
                str(ROOT / "datasets/robots/recipe.py"),
                "--url",
                cluster.url,
                "--robot",
                "Panda",
            ],
            check=True,
            capture_output=True,
            env=cluster.client_env,
        )
        service = cluster.load(ROOT / "services/kinematics/service.py", "bench/Kinematics")
        cluster.worker(service, "robot=robots/Panda@1")
        panda = brass.connect(f"{cluster.url}/services/{service}", robot="robots/Panda")
        _, chain = load("Panda").chain("arm")
        rng = np.random.default_rng(1)
        configurations = rng.uniform(chain.sample_lower, chain.sample_upper, (10_000, 7))
        panda.forwardKinematicsBatch("arm", configurations[:10])  # warm the connection
        fk_times = []
        for _ in range(10):
            began = time.perf_counter()
            poses = panda.forwardKinematicsBatch("arm", configurations)
            fk_times.append(time.perf_counter() - began)
        began = time.perf_counter()
        solved = panda.inverseKinematicsBatch("arm", poses[:1000], timeout_s=0.005)
        ik_s = time.perf_counter() - began
        return {
            "fk_batch_10000_ms": 1000 * float(np.median(fk_times)),
            "ik_batch_1000_s": ik_s,
            "ik_batch_success_pct": 100 * float(solved.success.mean()),
        }
    finally:
        cluster.close()
        valkey.stop()
        shutil.rmtree(data, ignore_errors=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--robots", default="Panda:arm,PR2:rightarm,UR5:arm")
    parser.add_argument("--no-service", action="store_true")
    args = parser.parse_args()
    print(f"{'robot':16} {'success':>9} {'mean':>9} {'median':>9} {'p99':>9}")
    for item in args.robots.split(","):
        name, manipulator = item.split(":")
        r = in_process(name, manipulator, args.samples)
        print(
            f"{item:16} {r['success_pct']:8.2f}% {r['mean_ms']:7.3f}ms {r['median_ms']:7.3f}ms "
            f"{r['p99_ms']:7.3f}ms"
        )
    if not args.no_service:
        s = through_service()
        print(
            "forwardKinematicsBatch, 10,000 configurations, msgpack: "
            f"{s['fk_batch_10000_ms']:.1f} ms"
        )
        print(
            f"inverseKinematicsBatch, 1,000 targets, msgpack: {s['ik_batch_1000_s']:.3f} s "
            f"({s['ik_batch_success_pct']:.1f}% solved)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
