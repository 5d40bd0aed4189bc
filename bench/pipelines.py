"""Pipelines against the same steps composed by the client (issue 18), in two scenes:

- ``crop``: a 10,000-point cloud cropped by one service, then its centroid taken by another;
- ``ik-trajopt``: the issue's figure. Inverse kinematics (``example/Kinematics``) finds goal
  joints for a pose; a 10,000-point scene cloud is cropped to the object near the path (the
  bench's ``Cloud.obstacle``); Trajopt plans the Panda's arm to the IK answer around that
  obstacle.

    python bench/pipelines.py [--scene crop|ik-trajopt|all] [--points 10000] [--calls 30]

Starts its own Valkey, gateway and workers (real processes, loopback only), then prints, for
each way: bytes over the client's link (request and response bodies) and the median wall
time. Through the client, intermediate results come back to it and go out again; in the
pipeline they stay in the cluster.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from brass import codecs
from orchestrator.local import LocalCluster, scratch_cluster

ROOT = Path(__file__).resolve().parent.parent

CLOUD = ROOT / "bench" / "services" / "cloud" / "service.py"
KINEMATICS = ROOT / "services" / "kinematics" / "service.py"
TRAJOPT = ROOT / "services" / "trajopt" / "service.py"
ROBOTS = ROOT / "datasets" / "robots" / "recipe.py"
MSGPACK = {"Content-Type": codecs.MSGPACK, "Accept": codecs.MSGPACK}

#: The Panda's arm: from its ready pose to a goal behind a box-shaped object on the table.
START = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
GOAL = np.array([0.9, 0.3, 0.3, -1.9, -0.1, 2.2, 1.3])
OBJECT = np.array([0.45, 0.25, 0.25])  # the object's centre, metres in the robot's base
HALF = np.array([0.04, 0.04, 0.08])  # its half sizes


def scene_cloud(points: int) -> np.ndarray:
    """A scene: 60% of the points on the object's surface, the rest on a table and walls
    farther off (what a crop around the object drops)."""
    rng = np.random.default_rng(0)
    on = int(points * 0.6)
    face = rng.integers(0, 3, on)
    surface = rng.uniform(-1, 1, (on, 3))
    surface[np.arange(on), face] = rng.choice([-1.0, 1.0], on)
    cloud = OBJECT + surface * HALF
    table = np.column_stack(
        [rng.uniform(0.1, 1.0, points - on), rng.uniform(-0.6, 0.6, points - on),
         np.full(points - on, -0.02)]
    )  # fmt: skip
    return np.vstack([cloud, table])


Way = Callable[[], tuple[Any, int]]


def measure(ways: dict[str, Way], calls: int) -> dict[str, tuple[Any, float, int]]:
    results = {}
    for name, way in ways.items():
        way()  # warm-up
        times, sizes = [], []
        for _ in range(calls):
            began = time.perf_counter()
            answer, size = way()
            times.append((time.perf_counter() - began) * 1000)
            sizes.append(size)
        results[name] = (answer, statistics.median(times), sizes[-1])
    for name, (_, ms, size) in results.items():
        print(f"  {name:20} {size / 1024:8.1f} KiB over the client's link, p50 {ms:.1f} ms")
    return results


def poster(cluster: LocalCluster) -> Callable[[str, dict], tuple[dict, int]]:
    http = httpx.Client(base_url=cluster.url, timeout=120)

    def post(path: str, body: dict) -> tuple[dict, int]:
        content = codecs.encode(body, codecs.MSGPACK)
        answer = http.post(path, content=content, headers=MSGPACK)
        if answer.status_code != 200:
            raise SystemExit(f"{path}: {answer.status_code} {answer.text[:300]}")
        return codecs.decode(answer.content, codecs.MSGPACK), len(content) + len(answer.content)

    return post


def crop_scene(cluster: LocalCluster, points: int, calls: int) -> None:
    print(f"crop then centroid, a {points:,}-point cloud:")
    cloud = np.random.default_rng(0).normal(size=(points, 3))
    service = cluster.load(CLOUD, "bench/Cloud")
    cluster.worker(service)
    cluster.worker(service)
    post = poster(cluster)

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

    results = measure({"through the client": by_client, "pipeline": by_pipeline}, calls)
    assert np.allclose(results["pipeline"][0], results["through the client"][0])


def ik_trajopt_scene(cluster: LocalCluster, points: int, calls: int) -> None:
    print(f"IK then Trajopt around an object cropped from a {points:,}-point cloud (Panda):")
    subprocess.run(
        [sys.executable, str(ROBOTS), "--url", cluster.url, "--robot", "Panda"],
        env=cluster.client_env,
        check=True,
        capture_output=True,
    )
    cloud_service = cluster.load(CLOUD, "bench/Cloud")
    kinematics = cluster.load(KINEMATICS, "bench/Kinematics")
    trajopt = cluster.load(TRAJOPT, "bench/Trajopt")
    cluster.worker(cloud_service)
    cluster.worker(kinematics, "robot=robots/Panda@1")
    cluster.worker(trajopt, "robot=robots/Panda@1")
    post = poster(cluster)
    robot = "?robot=robots/Panda"
    goal_pose = post(
        f"/services/{kinematics}/forwardKinematics{robot}", {"manipulator": "arm", "joints": GOAL}
    )[0]["pose"]
    cloud = scene_cloud(points)
    plan_options = {"manipulator": "arm", "start": START, "n_steps": 20, "time_limit_s": 10.0}

    def by_client() -> tuple[dict, int]:
        ik, sent = post(
            f"/services/{kinematics}/inverseKinematics{robot}",
            {"manipulator": "arm", "pose": goal_pose, "seed": START, "timeout_s": 0.05},
        )
        obstacle, more = post(
            f"/services/{cloud_service}/obstacle",
            {"cloud": cloud, "centre": OBJECT, "radius": 0.15},
        )
        plan, last = post(
            f"/services/{trajopt}/plan{robot}",
            {**plan_options, "goal_joints": ik["joints"], "obstacles": obstacle["obstacles"]},
        )
        return plan, sent + more + last

    steps = [
        {"name": "ik", "service": kinematics, "method": "inverseKinematics",
         "bindings": {"robot": "robots/Panda"},
         "inputs": {"manipulator": "arm", "timeout_s": 0.05},
         "from": {"pose": "inputs.goal_pose", "seed": "inputs.start"}},
        {"name": "object", "service": cloud_service, "method": "obstacle",
         "inputs": {"centre": OBJECT, "radius": 0.15}, "from": {"cloud": "inputs.cloud"}},
        {"name": "plan", "service": trajopt, "method": "plan",
         "bindings": {"robot": "robots/Panda"},
         "inputs": {k: v for k, v in plan_options.items() if k != "start"},
         "from": {"start": "inputs.start", "goal_joints": "ik.joints",
                  "obstacles": "object.obstacles"}},
    ]  # fmt: skip
    inputs = {"cloud": cloud, "goal_pose": goal_pose, "start": START}

    def by_pipeline() -> tuple[dict, int]:
        wanted = [f"plan.{o}" for o in ("trajectory", "status", "min_distance", "collision_free")]
        body, sent = post("/pipelines", {"inputs": inputs, "steps": steps, "outputs": wanted})
        outputs = body["outputs"]
        return {k.removeprefix("plan."): v for k, v in outputs.items()}, sent

    results = measure({"through the client": by_client, "pipeline": by_pipeline}, calls)
    mine, theirs = results["pipeline"][0], results["through the client"][0]
    assert np.allclose(mine["trajectory"], theirs["trajectory"]), "the two ways disagree"
    print(f"  plan: {theirs['status']}, min distance {theirs['min_distance']:.3f} m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", choices=["crop", "ik-trajopt", "all"], default="all")
    parser.add_argument("--points", type=int, default=10_000)
    parser.add_argument("--calls", type=int, default=30)
    args = parser.parse_args()
    with scratch_cluster() as (_, cluster):
        if args.scene in ("crop", "all"):
            crop_scene(cluster, args.points, args.calls)
        if args.scene in ("ik-trajopt", "all"):
            ik_trajopt_scene(cluster, args.points, args.calls)


if __name__ == "__main__":
    main()
