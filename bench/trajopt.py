"""Trajopt figures: deterministic suites of planning problems, planned through a real gateway
and worker (or in process).

    python bench/trajopt.py [--per-scene 35] [--in-process] [--robots Panda,PR2]
                            [--time-limit 10] [--margin 0.025] [--suite standard|hard]

``standard``: Panda and the PR2 right arm in three scenes (a tabletop with clutter, a
bookshelf, a kitchen counter with an overhead cabinet). ``hard`` (robots Panda, PR2, UR5 by
default): a table cluttered with ten boxes, cylinders and balls; a closed cabinet whose three
levels the arm moves between; a wall with a 0.24 x 0.30 m window and a box behind it, the
goal through the window.

Problems: start and goal configurations drawn by inverse kinematics to random tip positions in
two regions of the scene (random seeds), each kept only when it is 3 cm clear of everything
(``standard``: by ``Scene.distances``, the hulls and, near contact, the convex pieces; ``hard``:
on the raw meshes, so the hulls' slack is the planner's problem), the two tips 20 cm apart or
more; every fourth problem asks for the goal's full tip pose instead of its joints. ``hard``
draws the IK seeds within one turn of zero (a UR5's joints span two turns each way; seeds
across them make problems that turn a joint by 10 rad). Success = the plan reaches the goal
(1e-3) and an independent dense check finds it collision-free: ``standard`` checks 100
interpolated configurations per segment by ``Scene.distances``; ``hard`` checks joint limits
and 100 per segment with
coal's collision test on the raw meshes, and plans the planner calls collision-free again at
500 (the optimiser's own flag is not used). Prints success, median and p95 time per problem,
mean iterations, how far past the time limit the planner ran, the statuses, and every failure
with its status.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

import brass
from brass.errors import BrassError
from brass.service import DataResource

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "services" / "trajopt")]
import decomposition  # noqa: E402
from collision import CollisionModel, Scene, disabled_pairs, robot_geometry  # noqa: E402
from robot import Robot  # noqa: E402

from orchestrator.embedded import EmbeddedValkey  # noqa: E402
from orchestrator.local import LocalCluster  # noqa: E402

_spec = importlib.util.spec_from_file_location("recipe", ROOT / "datasets/robots/recipe.py")
recipe = importlib.util.module_from_spec(_spec)  # type: ignore[arg-type]
_spec.loader.exec_module(recipe)  # type: ignore[union-attr]

#: Per robot: its manipulator, where its workspace starts in front (x), the work surface
#: height (z) and the workspace's lateral centre (y).
ROBOTS = {
    "Panda": {"manipulator": "arm", "x": 0.3, "z": 0.0, "y": 0.0},
    "PR2": {"manipulator": "rightarm", "x": 0.45, "z": 0.62, "y": -0.25},
    "UR5": {"manipulator": "arm", "x": 0.3, "z": 0.0, "y": 0.0},
}
SCENES = ("tabletop", "bookshelf", "kitchen")
HARD_SCENES = ("clutter", "cabinet", "window")
CLEARANCE = 0.03
SELF_CLEARANCE = 0.01  # hard suite: a UR5's wrist links sit ~1 cm apart on the raw meshes


def box(center: tuple[float, float, float], size: tuple[float, float, float]) -> dict[str, Any]:
    pose = np.eye(4)
    pose[:3, 3] = center
    return {"type": "box", "pose": pose.tolist(), "size": list(size)}


def cylinder(center: tuple[float, float, float], radius: float, length: float) -> dict[str, Any]:
    pose = np.eye(4)
    pose[:3, 3] = center
    return {"type": "cylinder", "pose": pose.tolist(), "radius": radius, "length": length}


def sphere(center: tuple[float, float, float], radius: float) -> dict[str, Any]:
    pose = np.eye(4)
    pose[:3, 3] = center
    return {"type": "sphere", "pose": pose.tolist(), "radius": radius}


Region = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


def scene(name: str, x: float, y: float, z: float) -> tuple[list[dict[str, Any]], list[Region]]:
    """Obstacles of a scene, and the regions (x, y, z ranges) where tips start and end."""
    if name == "tabletop":
        obstacles = [box((x + 0.35, y, z - 0.02), (0.7, 1.2, 0.04))]
        for i, (dx, dy, h) in enumerate(
            [
                (0.15, -0.35, 0.2),
                (0.3, 0.1, 0.25),
                (0.45, -0.1, 0.15),
                (0.2, 0.4, 0.12),
                (0.5, 0.35, 0.22),
                (0.4, -0.45, 0.18),
            ]
        ):
            if i % 2:
                obstacles.append(cylinder((x + dx, y + dy, z + h / 2), 0.04, h))
            else:
                obstacles.append(box((x + dx, y + dy, z + h / 2), (0.07, 0.07, h)))
        regions = [
            ((x + 0.05, x + 0.3), (y - 0.45, y - 0.1), (z + 0.1, z + 0.35)),
            ((x + 0.05, x + 0.3), (y + 0.1, y + 0.45), (z + 0.1, z + 0.35)),
        ]
    elif name == "bookshelf":
        front, depth, width = x + 0.25, 0.3, 0.8
        back = front + depth
        obstacles = [
            box((back + 0.01, y, z + 0.45), (0.02, width, 0.9)),  # back
            box((front + depth / 2, y - width / 2, z + 0.45), (depth, 0.02, 0.9)),  # sides
            box((front + depth / 2, y + width / 2, z + 0.45), (depth, 0.02, 0.9)),
            box((front + depth / 2, y, z + 0.45), (depth, 0.02, 0.9)),  # divider
        ]
        for level in (0.0, 0.3, 0.6, 0.9):  # boards
            obstacles.append(box((front + depth / 2, y, z + level), (depth, width, 0.02)))
        regions = [
            ((front + 0.05, front + 0.15), side, (z + lo, z + lo + 0.1))
            for side in ((y - 0.3, y - 0.1), (y + 0.1, y + 0.3))
            for lo in (0.1, 0.4)
        ]
        regions.append(((x - 0.1, x + 0.1), (y - 0.3, y + 0.3), (z + 0.3, z + 0.6)))
    elif name == "clutter":
        obstacles = [box((x + 0.35, y, z - 0.02), (0.7, 1.2, 0.04))]
        objects = [
            (0.15, -0.4, 0.2),
            (0.3, -0.2, 0.12),
            (0.45, -0.35, 0.25),
            (0.2, 0.0, 0.16),
            (0.5, 0.05, 0.22),
            (0.35, 0.2, 0.1),
            (0.15, 0.35, 0.24),
            (0.5, 0.4, 0.14),
            (0.6, -0.1, 0.18),
            (0.3, 0.45, 0.2),
        ]
        for i, (dx, dy, h) in enumerate(objects):
            if i % 3 == 0:
                obstacles.append(box((x + dx, y + dy, z + h / 2), (0.06, 0.08, h)))
            elif i % 3 == 1:
                obstacles.append(cylinder((x + dx, y + dy, z + h / 2), 0.035, h))  # a bottle
            else:
                obstacles.append(sphere((x + dx, y + dy, z + 0.045), 0.045))  # a ball
        regions = [
            ((x + 0.1, x + 0.45), (y - 0.45, y - 0.05), (z + 0.06, z + 0.25)),
            ((x + 0.1, x + 0.45), (y + 0.05, y + 0.45), (z + 0.06, z + 0.25)),
        ]
    elif name == "cabinet":
        front, depth, width, height = x + 0.1, 0.35, 0.7, 1.05
        back = front + depth
        obstacles = [
            box((back + 0.01, y, z + height / 2), (0.02, width, height)),
            box((front + depth / 2, y - width / 2, z + height / 2), (depth, 0.02, height)),
            box((front + depth / 2, y + width / 2, z + height / 2), (depth, 0.02, height)),
        ]
        for level in (0.0, 0.35, 0.7, 1.05):
            obstacles.append(box((front + depth / 2, y, z + level), (depth, width, 0.02)))
        regions = [
            ((front + 0.04, front + 0.2), (y - 0.25, y + 0.25), (z + lo + 0.08, z + lo + 0.25))
            for lo in (0.0, 0.35, 0.7)
        ]
    elif name == "window":
        wall, thick, half_w, half_h = x + 0.15, 0.02, 0.12, 0.15
        cy, cz = y, z + 0.3  # the window's centre
        wx = wall + thick / 2
        obstacles = [
            box((wx, cy - (half_w + 0.6) / 2, cz), (thick, 0.6 - half_w, 1.2)),
            box((wx, cy + (half_w + 0.6) / 2, cz), (thick, 0.6 - half_w, 1.2)),
            box((wx, cy, cz + half_h + 0.225), (thick, 2 * half_w, 0.45)),
            box((wx, cy, cz - half_h - 0.225), (thick, 2 * half_w, 0.45)),
            box((wall + 0.32, cy, cz), (0.1, 0.3, 0.3)),  # the box behind
        ]
        regions = [
            ((x - 0.1, x + 0.05), (y - 0.25, y + 0.25), (z + 0.15, z + 0.5)),
            ((wall + 0.05, wall + 0.14), (cy - 0.06, cy + 0.06), (cz - 0.08, cz + 0.08)),
        ]
    else:  # kitchen
        obstacles = [
            box((x + 0.3, y, z - 0.02), (0.6, 1.4, 0.04)),  # counter
            box((x + 0.61, y, z + 0.5), (0.02, 1.4, 1.0)),  # wall
            box((x + 0.45, y, z + 0.7), (0.3, 1.0, 0.3)),  # overhead cabinet
            box((x + 0.4, y + 0.3, z + 0.1), (0.12, 0.12, 0.2)),
            cylinder((x + 0.35, y - 0.35, z + 0.09), 0.05, 0.18),
        ]
        regions = [
            ((x + 0.05, x + 0.3), (y - 0.3, y + 0.3), (z + 0.08, z + 0.3)),
            ((x - 0.05, x + 0.15), (y - 0.3, y + 0.3), (z + 0.55, z + 0.8)),
        ]
    return obstacles, regions


def load(name: str) -> tuple[Robot, CollisionModel]:
    spec, root = recipe.ROBOTS[name], recipe.robots_root()
    urdf = str(root / spec["urdf"])
    srdf = str(root / spec["srdf"]) if spec.get("srdf") else None
    packages = [str(root.parent.parent)]
    robot = Robot(urdf, srdf, package_dirs=packages, manipulators=spec.get("manipulators"))
    manipulator = robot.manipulator(ROBOTS[name]["manipulator"])
    shipped = spec.get("collision")
    pieces = decomposition.load(recipe.HERE / shipped) if shipped else None
    geometry = robot_geometry(robot.model, urdf, packages, pieces)
    return robot, CollisionModel(robot.model, geometry, manipulator.joint_ids, disabled_pairs(srdf))


#: Restarts of a draw's IK (successes here take at most 6; a failure used 13-15 in 10 ms).
IK_RESTARTS = 10


def sample(
    chain: Any, scene_: Scene, region: Region, rng: np.random.Generator, raw: bool
) -> np.ndarray | None:
    """A configuration with the tip in ``region`` (IK from a random seed), CLEARANCE clear on
    the hulls, or (``raw``) CLEARANCE from obstacles and SELF_CLEARANCE between links on the
    raw meshes; or None."""
    target = np.eye(4)
    target[:3, 3] = [rng.uniform(*span) for span in region]
    lower, upper = chain.sample_lower, chain.sample_upper
    if raw:  # hard suite: seeds within one turn (a UR5's joints span two each way)
        lower, upper = np.maximum(lower, -np.pi), np.minimum(upper, np.pi)
    seed = rng.uniform(lower, upper)
    # Bounded by restarts, not time (the second never comes first): the same suite on any
    # machine and under any load, since every draw after this one depends on its restarts.
    solved = chain.inverse(
        target, seed, 1e-4, 1.0, 1.0, rng, position_only=True, max_restarts=IK_RESTARTS
    )
    if not solved.success:
        return None
    if not raw:
        return solved.joints if scene_.distances(solved.joints).clearance >= CLEARANCE else None
    found = scene_.raw_distances(solved.joints)
    clear = found.obstacle_min >= CLEARANCE and found.self_min >= SELF_CLEARANCE
    return solved.joints if clear else None


def problems(per_scene: int, robots: list[str], hard: bool = False) -> list[dict[str, Any]]:
    """The deterministic suite (seeded)."""
    suite = []
    scenes = HARD_SCENES if hard else SCENES
    for name in robots:
        robot, collision = load(name)
        _, chain = robot.chain(ROBOTS[name]["manipulator"])
        for scene_name in scenes:
            obstacles, regions = scene(
                scene_name, ROBOTS[name]["x"], ROBOTS[name]["y"], ROBOTS[name]["z"]
            )
            scene_ = collision.scene(obstacles)
            rng = np.random.default_rng([scenes.index(scene_name), len(name), 2014])
            made = tries = 0
            while made < per_scene:
                tries += 1
                if tries > 2000 * per_scene:
                    raise RuntimeError(f"{name}/{scene_name}: too few valid problems")
                a, b = rng.choice(len(regions), 2, replace=False)
                start = sample(chain, scene_, regions[a], rng, hard)
                goal = sample(chain, scene_, regions[b], rng, hard) if start is not None else None
                if start is None or goal is None:
                    continue
                tips = chain.forward(start)[:3, 3], chain.forward(goal)[:3, 3]
                if np.linalg.norm(tips[0] - tips[1]) < 0.2:
                    continue
                problem = {
                    "robot": name,
                    "scene": scene_name,
                    "manipulator": ROBOTS[name]["manipulator"],
                    "obstacles": obstacles,
                    "start": start,
                    "goal_joints": goal,
                }
                if made % 4 == 3:
                    problem["goal_pose"] = chain.forward(goal)
                    del problem["goal_joints"]
                suite.append(problem)
                made += 1
    return suite


def raw_dense_check(scene_: Scene, trajectory: np.ndarray, per_segment: int) -> bool:
    """Whether every configuration (``per_segment`` per segment, interpolated) keeps the joint
    limits and coal's collision test finds no raw meshes in contact."""
    collision = scene_.collision
    if np.any(trajectory < collision.lower - 1e-9) or np.any(trajectory > collision.upper + 1e-9):
        return False
    data, geometry_data = collision.model.createData(), pin.GeometryData(scene_.raw)
    s = np.linspace(0.0, 1.0, per_segment, endpoint=False)[:, None]
    configurations = [q for a, b in itertools.pairwise(trajectory) for q in (1 - s) * a + s * b]
    for q in [*configurations, trajectory[-1]]:
        if pin.computeCollisions(
            collision.model, data, scene_.raw, geometry_data, collision.q(q), True
        ):
            return False
    return True


def dense_check(scene_: Scene, trajectory: np.ndarray, per_segment: int = 100) -> float:
    """The smallest clearance at ``per_segment`` interpolated configurations per segment."""
    smallest = np.inf
    s = np.linspace(0.0, 1.0, per_segment, endpoint=False)[:, None]
    for a, b in itertools.pairwise(trajectory):
        for q in (1 - s) * a + s * b:
            smallest = min(smallest, scene_.distances(q).clearance)
    return float(min(smallest, scene_.distances(trajectory[-1]).clearance))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--per-scene", type=int, default=35)
    parser.add_argument("--robots", help="default: Panda,PR2 (standard), Panda,PR2,UR5 (hard)")
    parser.add_argument("--suite", choices=("standard", "hard"), default="standard")
    parser.add_argument("--in-process", action="store_true", help="no gateway: call the planner")
    parser.add_argument("--time-limit", type=float, default=10.0)
    parser.add_argument("--margin", type=float, default=0.025, help="safety_margin (m)")
    args = parser.parse_args()
    hard = args.suite == "hard"
    robots = (args.robots or ("Panda,PR2,UR5" if hard else "Panda,PR2")).split(",")
    began = time.perf_counter()
    suite = problems(args.per_scene, robots, hard)
    print(f"{len(suite)} problems generated in {time.perf_counter() - began:.1f} s", flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="brass-bench-"))
    valkey = cluster = None
    try:
        if args.in_process:
            call = in_process_planner()
        else:
            valkey = EmbeddedValkey(persist=False).start()
            cluster = LocalCluster(valkey.url, tmp / "data", call_timeout_s=120)
            subprocess.run(
                [sys.executable, str(ROOT / "datasets/robots/recipe.py"), "--url", cluster.url]
                + [f"--robot={r}" for r in robots],
                env=cluster.client_env,
                check=True,
                capture_output=True,
            )
            service = cluster.load(ROOT / "services/trajopt/service.py")
            proxies = {}
            for r in robots:
                cluster.worker(service, f"robot=robots/{r}@1")
                proxies[r] = brass.connect(
                    f"{cluster.url}/services/{service}", robot=f"robots/{r}", format="msgpack"
                )
            call = service_planner(proxies)
        report(suite, call, robots, args.time_limit, args.margin, hard)
    finally:
        if cluster is not None:
            cluster.close()
        if valkey is not None:
            valkey.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def in_process_planner() -> Any:
    import service as trajopt_service  # the service module, without a gateway

    planners: dict[str, Any] = {}

    def call(problem: dict[str, Any], time_limit: float, margin: float) -> dict[str, Any]:
        name = problem["robot"]
        if name not in planners:
            root = recipe.robots_root()
            spec = recipe.ROBOTS[name]
            tree = _recipe_tree(root, spec)
            service = trajopt_service.Trajopt({"robot": DataResource("robot", tree)})
            service.load_robot()
            planners[name] = service
        args = {k: v for k, v in problem.items() if k not in ("robot", "scene")}
        return planners[name].plan(  # type: ignore[no-any-return]
            goal_joints=args.pop("goal_joints", None),
            goal_pose=args.pop("goal_pose", None),
            goal_position=None,
            n_steps=20,
            safety_margin=margin,
            time_limit_s=time_limit,
            seed=0,
            **{**args, "obstacles": _coerced(args["obstacles"])},
        )

    return call


def _recipe_tree(root: Path, spec: dict[str, Any]) -> Path:
    """The recipe's files laid out as a mounted dataset would be (for --in-process)."""
    tree = Path(tempfile.mkdtemp(prefix="brass-robot-"))
    for path, source in recipe.files_of(spec, root).items():
        target = tree / path.lstrip("/")
        target.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(source, bytes):
            target.write_bytes(source)
        else:
            target.symlink_to(source)
    return tree


def _coerced(obstacles: list[dict[str, Any]]) -> list[dict[str, Any]]:
    from service import Obstacle

    return [Obstacle.coerce(o, f"obstacles[{i}]") for i, o in enumerate(obstacles)]


def service_planner(proxies: dict[str, Any]) -> Any:
    def call(problem: dict[str, Any], time_limit: float, margin: float) -> dict[str, Any]:
        args = {k: v for k, v in problem.items() if k not in ("robot", "scene")}
        result = proxies[problem["robot"]].plan(
            **args, safety_margin=margin, time_limit_s=time_limit, _timeout_s=120
        )
        return dict(result._asdict())

    return call


def report(
    suite: list[dict[str, Any]],
    call: Any,
    robots: list[str],
    limit: float,
    margin: float,
    hard: bool = False,
) -> None:
    checkers = {name: load(name)[1] for name in robots}
    times, iterations, failures, claims_wrong = [], [], [], 0
    over, statuses = [], Counter()
    for i, problem in enumerate(suite):
        began = time.perf_counter()
        try:
            result = call(problem, limit, margin)
        except BrassError as exc:  # in process; through the service, a 400
            result = {
                "trajectory": np.array([problem["start"]]),
                "time_s": time.perf_counter() - began,
                "status": f"error: {exc}",
                "iterations": 0,
                "collision_free": False,
                "goal_reached": False,
            }
        over.append(result["time_s"] - limit)
        statuses[result["status"]] += 1
        times.append(time.perf_counter() - began)
        iterations.append(result["iterations"])
        checker = checkers[problem["robot"]].scene(problem["obstacles"])
        trajectory = np.asarray(result["trajectory"])
        if hard:
            free = raw_dense_check(checker, trajectory, 100)
            if free and result["collision_free"]:
                free = raw_dense_check(checker, trajectory, 500)
            clearance = 1.0 if free else 0.0  # the raw check says contact or not
        else:
            clearance = dense_check(checker, trajectory)
        ok = result["goal_reached"] and clearance > 0
        if result["collision_free"] and clearance <= 0:
            claims_wrong += 1
        print(
            f"#{i} {problem['robot']}/{problem['scene']}: {times[-1]:.3f} s, "
            f"{result['iterations']} iterations, {'ok' if ok else 'FAILED'}",
            file=sys.stderr,
            flush=True,
        )
        if not ok:
            check = (
                f"raw check {'free' if clearance > 0 else 'CONTACT'}"
                if hard
                else f"dense clearance {clearance:.4f} m"
            )
            failures.append(
                f"  #{i} {problem['robot']}/{problem['scene']}: goal_reached="
                f"{result['goal_reached']} {check}, "
                f"status: {result['status']} ({result.get('detail', '')})"
            )
    t = np.array(times)
    print(f"problems: {len(suite)}")
    print(f"success: {100 * (len(suite) - len(failures)) / len(suite):.1f}%")
    print(
        f"time per problem: median {np.median(t):.3f} s, p95 {np.percentile(t, 95):.3f} s, "
        f"mean {t.mean():.3f} s, max {t.max():.3f} s"
    )
    print(f"mean iterations: {np.mean(iterations):.1f}")
    print(f"planner time past the limit ({limit} s): max {max(over):+.3f} s (goal <= +0.2 s)")
    print("statuses: " + ", ".join(f"{name} {count}" for name, count in statuses.most_common()))
    print(f"claimed collision-free but not (dense check): {claims_wrong}")
    for scene_name in HARD_SCENES if hard else SCENES:
        for name in robots:
            picked = [
                j for j, p in enumerate(suite) if p["robot"] == name and p["scene"] == scene_name
            ]
            print(f"  {name}/{scene_name}: median {np.median(t[picked]):.3f} s")
    if failures:
        print("failures:")
        print("\n".join(failures))


if __name__ == "__main__":
    main()
