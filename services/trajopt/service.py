"""``example/Trajopt``: collision-free motion plans for a robot dataset's manipulators, by
sequential convex optimisation in the style of TrajOpt (see optimizer.py)."""

from __future__ import annotations

import sys
import time
from typing import Any

import decomposition
import numpy as np
from chain import Chain
from collision import CollisionModel, Scene, disabled_pairs, robot_geometry
from optimizer import Goal, Planner

# robot.py and chain.py (loading robot models) are the kinematics service's, shared here as
# symbolic links: one source, and an image of this folder holds copies of them.
from robot import Robot, load_overrides

from brass import (
    Array,
    Bool,
    Float,
    Int,
    List,
    Optional,
    Pose,
    Record,
    Service,
    String,
    data_resource,
    input,
    output,
    startup,
)
from brass.errors import InputError

Obstacle = Record(
    "Obstacle",
    type=String,
    pose=Pose,
    size=Optional[Float[3]],
    radius=Optional[Float],
    length=Optional[Float],
    vertices=Optional[Float[None, 3]],
    faces=Optional[Array("int64", (None, 3))],
)
MAX_OBSTACLES = 500
IK_ATTEMPTS = 200  # inverse kinematics runs for a pose goal, until IK_GOALS are collision-free
IK_GOALS = 3  # distinct IK solutions that end the initial paths of a pose goal
SAME_SOLUTION = 1e-3  # rad (m): IK solutions closer than this are one (they meet 1e-5)
IK_RESTARTS = 10  # random restarts per run (a solution took at most 6 in the hard bench)


@data_resource("robot", type="binary")
class Trajopt(Service):
    """Plans joint trajectories for a manipulator of the robot in the bound ``robot`` dataset
    (as the kinematics service reads it) among obstacles given in each call. Obstacles are
    boxes (``size``: full side lengths), spheres (``radius``), cylinders along their local z
    (``radius``, ``length``) and meshes (``vertices``; checked as their convex hull, so split
    a concave obstacle into convex pieces), each placed by a 4x4 ``pose`` in the robot's root
    frame. The robot's own links are checked as the convex pieces the dataset ships at
    ``/collision`` (one hull per link without it), and whether a configuration is in
    collision is decided on the raw meshes."""

    @startup
    def load_robot(self) -> None:
        dataset = self.data_resources["robot"]
        srdf_path = dataset.root / "srdf"
        srdf = str(srdf_path) if srdf_path.exists() else None
        overrides = dataset.root / "manipulators"
        urdf = dataset.get_file_path_for("/model")
        packages = [str(dataset.root / "packages")]
        self.robot = Robot(
            urdf,
            srdf,
            package_dirs=packages,
            manipulators=load_overrides(overrides) if overrides.exists() else None,
        )
        # Hulls and convex pieces of every collision mesh, once (the pieces as the dataset
        # ships them at /collision); each manipulator's reduced model.
        shipped = dataset.root / "collision"
        pieces = decomposition.load(shipped) if shipped.exists() else None
        geometry = robot_geometry(self.robot.model, urdf, packages, pieces)
        if geometry.undecomposed:
            print(
                f"trajopt: no convex pieces shipped for {', '.join(geometry.undecomposed)}: "
                "one hull each (see datasets/robots/recipe.py --decompose)",
                file=sys.stderr,
            )
        disabled = disabled_pairs(srdf)
        self.collision = {
            name: CollisionModel(self.robot.model, geometry, m.joint_ids, disabled)
            for name, m in self.robot.manipulators.items()
        }

    @input(String, "manipulator", doc="a manipulator of the robot (see Kinematics.describeRobot)")
    @input(Float[...], "start", doc="joint values to start from, in chain order")
    @input(Optional[Float[...]], "goal_joints", doc="joint values to end at", default=None)
    @input(Optional[Pose], "goal_pose", doc="a 4x4 pose of the tip to end at", default=None)
    @input(Optional[Float[3]], "goal_position", doc="a tip position to end at", default=None)
    @input(List[Obstacle], "obstacles", doc="boxes, spheres, cylinders, meshes", default=[])
    @input(Int, "n_steps", doc="waypoints, start and goal included", default=20)
    @input(Float, "safety_margin", doc="metres of clearance to aim for", default=0.025)
    @input(Float, "time_limit_s", doc="time budget of the whole plan", default=10.0)
    @input(Int, "seed", doc="seeds the random initialisations", default=0)
    @output(Float[None, None], "trajectory", doc="n_steps x k joint values")
    @output(Bool, "collision_free", doc="proven for the whole path, between waypoints too")
    @output(Bool, "goal_reached", doc="within 1e-3 (rad, m) of the goal")
    @output(Float, "cost", doc="sum of squared joint steps")
    @output(Float, "min_distance", doc="smallest clearance found along the path (m)")
    @output(Int, "iterations", doc="convex subproblems solved")
    @output(Int, "initialisations", doc="initial paths tried")
    @output(Float, "time_s", doc="planning time")
    @output(
        String,
        "status",
        doc="converged, proven_free_margin_not_met, goal_not_reached, not_proven, timed_out, "
        "start_in_collision or goal_in_collision",
    )
    @output(String, "detail", doc="the closest pair and its distance; what stopped the plan")
    def plan(
        self,
        manipulator: str,
        start: np.ndarray,
        goal_joints: np.ndarray | None,
        goal_pose: np.ndarray | None,
        goal_position: np.ndarray | None,
        obstacles: list[dict[str, Any]],
        n_steps: int,
        safety_margin: float,
        time_limit_s: float,
        seed: int,
    ) -> dict[str, Any]:
        """A smooth path from ``start`` to the goal (``goal_joints``, ``goal_pose`` or
        ``goal_position``: exactly one) that keeps ``safety_margin`` from the obstacles and
        between the robot's links where it can; ``collision_free`` says whether the whole
        path, including between waypoints, is proven free of contact. ``time_limit_s``
        counts from the call's start and is kept to within a fraction of a second."""
        started = time.perf_counter()
        manip, chain = self.robot.chain(manipulator)
        collision = self.collision.get(manip.name)
        if collision is None:
            raise InputError("manipulator", "plan for a named manipulator (see describeRobot)")
        _check_settings(n_steps, safety_margin, time_limit_s, len(obstacles))
        start = _joints(start, collision, manip.name, "start")
        goals = [g for g in (goal_joints, goal_pose, goal_position) if g is not None]
        if len(goals) != 1:
            raise InputError(
                "goal_joints", "give exactly one of goal_joints, goal_pose, goal_position"
            )
        scene = collision.scene(obstacles)  # checks every obstacle
        if goal_joints is not None:
            goal = Goal(joints=_joints(goal_joints, collision, manip.name, "goal_joints"))
        else:
            target = np.eye(4)
            if goal_pose is not None:
                target = np.asarray(goal_pose, dtype=float)
            else:
                target[:3, 3] = goal_position
            position_only = goal_pose is None
            rng = np.random.default_rng(seed)
            deadline = started + time_limit_s / 4
            field = "goal_pose" if goal_pose is not None else "goal_position"
            candidates = pose_goals(chain, scene, target, start, position_only, rng, deadline)
            if not candidates:
                raise InputError(
                    field, "no inverse kinematics solution reaches it (within the joint limits)"
                )
            goal = Goal(
                pose=target,
                position_only=position_only,
                forward=chain.forward,
                jacobian=chain.jacobian,
                candidates=tuple(candidates),
            )
        planner = Planner(scene, start, goal, n_steps, safety_margin, time_limit_s, seed, started)
        result = planner.plan()
        return {
            "trajectory": result.trajectory,
            "collision_free": result.collision_free,
            "goal_reached": result.goal_reached,
            "cost": result.cost,
            "min_distance": result.min_distance,
            "iterations": result.iterations,
            "initialisations": result.initialisations,
            "time_s": result.time_s,
            "status": result.status,
            "detail": result.detail,
        }


def pose_goals(
    chain: Chain,
    scene: Scene,
    target: np.ndarray,
    start: np.ndarray,
    position_only: bool,
    rng: np.random.Generator,
    deadline: float,
) -> list[np.ndarray]:
    """Up to IK_GOALS distinct IK solutions for ``target``, each turned by whole turns to lie
    nearest ``start`` (the same pose), the collision-free ones if any, nearest first; [] when
    none reaches it. Attempts stop at ``deadline`` (after the first)."""
    candidates: list[np.ndarray] = []
    colliding: list[np.ndarray] = []
    for attempt in range(IK_ATTEMPTS):
        if attempt and time.perf_counter() > deadline:
            break
        # From the start first (often the nearest solution), then from random seeds:
        # another branch of the arm (elbow, wrist) each time it can.
        guess = start if attempt == 0 else rng.uniform(chain.sample_lower, chain.sample_upper)
        # Bounded by restarts (the time only on a machine ten times slower), so the same
        # seed gives the same goals under any load.
        solved = chain.inverse(
            target,
            guess,
            1e-5,
            1e-5,
            0.2,
            rng,
            position_only=position_only,
            max_restarts=IK_RESTARTS,
        )
        if not solved.success:
            continue
        # A joint turned the long way round would sweep the whole arm through the scene.
        joints = chain.nearest_turns(solved.joints, start)
        if any(np.abs(joints - seen).max() < SAME_SOLUTION for seen in candidates + colliding):
            continue
        free = scene.colliding(joints) is None
        (candidates if free else colliding).append(joints)
        if len(candidates) >= IK_GOALS:
            break
    # Solutions in collision still seed paths: the pose goal is a penalty, so the optimiser
    # may move the end out of contact (the proof decides the status). The nearest first:
    # the straight line to it is the shortest path to try.
    nearest = sorted(candidates or colliding, key=lambda q: float(np.linalg.norm(q - start)))
    return nearest[:IK_GOALS]


def _joints(values: np.ndarray, collision: CollisionModel, name: str, field: str) -> np.ndarray:
    if values.shape != (collision.size,):
        raise InputError(field, f"{name} has {collision.size} joints, got {values.size} values")
    if not np.isfinite(values).all():
        raise InputError(field, "must be finite")
    outside = np.flatnonzero((values < collision.lower - 1e-9) | (values > collision.upper + 1e-9))
    if len(outside):
        i = int(outside[0])
        raise InputError(
            field,
            f"joint {i} is {values[i]:.4g}, outside its limits "
            f"[{collision.lower[i]:.4g}, {collision.upper[i]:.4g}]",
        )
    return np.asarray(values, dtype=float)


def _check_settings(n_steps: int, margin: float, time_limit_s: float, obstacles: int) -> None:
    if not 3 <= n_steps <= 200:
        raise InputError("n_steps", "must be in [3, 200]")
    if not 0 <= margin <= 1:
        raise InputError("safety_margin", "must be in [0, 1] metres")
    if not 0 < time_limit_s <= 120:
        raise InputError("time_limit_s", "must be in (0, 120] seconds")
    if obstacles > MAX_OBSTACLES:
        raise InputError("obstacles", f"at most {MAX_OBSTACLES}, got {obstacles}")
