"""The trajopt planner in process, on real Pinocchio and coal models: known answers, the proof
of collision-freedom between waypoints, gradients, determinism, bad input."""

from __future__ import annotations

import importlib.util
import itertools
import math
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from brass.errors import InputError

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE)]
import decomposition  # noqa: E402
import optimizer  # noqa: E402
from collision import CollisionModel, Scene, disabled_pairs, robot_geometry  # noqa: E402
from optimizer import (  # noqa: E402
    HOPELESS_DEPTH,
    MARGIN_NOT_MET,
    STATUSES,
    TIMED_OUT,
    VIA_POINT_TRIES,
    Goal,
    Planner,
    PlanResult,
)
from robot import Robot  # noqa: E402

_recipe_spec = importlib.util.spec_from_file_location(
    "robots_recipe_trajopt", HERE.parent.parent / "datasets" / "robots" / "recipe.py"
)
recipe = importlib.util.module_from_spec(_recipe_spec)  # type: ignore[arg-type]
_recipe_spec.loader.exec_module(recipe)  # type: ignore[union-attr]
PLANAR = HERE.parent.parent / "datasets" / "robots" / "planar"


def _collision(name: str, manipulator: str = "arm") -> tuple[Robot, CollisionModel]:
    spec = recipe.ROBOTS[name]
    root = recipe.HERE if spec.get("local") else recipe.robots_root()
    urdf = str(root / spec["urdf"])
    srdf = str(root / spec["srdf"]) if spec.get("srdf") else None
    packages = [str(recipe.robots_root().parent.parent)]
    robot = Robot(urdf, srdf, package_dirs=packages, manipulators=spec.get("manipulators"))
    joints = robot.manipulator(manipulator).joint_ids
    shipped = spec.get("collision")
    pieces = decomposition.load(recipe.HERE / shipped) if shipped else None
    geometry = robot_geometry(robot.model, urdf, packages, pieces)
    return robot, CollisionModel(robot.model, geometry, joints, disabled_pairs(srdf))


@pytest.fixture(scope="module")
def point() -> CollisionModel:
    return _collision("PointRobot")[1]


@pytest.fixture(scope="module")
def panda() -> tuple[Robot, CollisionModel]:
    return _collision("Panda")


def _box(x: float, y: float, z: float, size: list[float]) -> dict:
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return {"type": "box", "pose": pose, "size": size}


def _dense_clearance(scene: Scene, path: np.ndarray, per_segment: int = 100) -> float:
    s = np.linspace(0, 1, per_segment + 1)[:, None]
    return min(
        scene.distances(q).clearance
        for a, b in itertools.pairwise(path)
        for q in (1 - s) * a + s * b
    )


def _plan(scene: Scene, start, goal, steps: int = 20, seed: int = 0):
    return Planner(
        scene, np.array(start, float), Goal(joints=np.array(goal, float)), steps, 0.025, 10, seed
    ).plan()


def test_free_space_gives_the_straight_line(point: CollisionModel):
    result = _plan(point.scene([]), [-1, -0.5], [1, 0.5])
    line = np.linspace([-1, -0.5], [1, 0.5], 20)
    assert result.collision_free and result.goal_reached
    assert np.allclose(result.trajectory, line, atol=1e-6)
    assert result.cost == pytest.approx(np.sum(np.diff(line, axis=0) ** 2))


def test_a_wall_between_start_and_goal_gives_a_path_around_it(point: CollisionModel):
    scene = point.scene([_box(0, 0, 0, [0.2, 1.0, 0.3])])
    result = _plan(scene, [-1, 0], [1, 0])
    assert result.collision_free and result.goal_reached, result.status
    assert np.abs(result.trajectory[:, 1]).max() > 0.5 + 0.1  # around the wall's end
    assert _dense_clearance(scene, result.trajectory) > 0
    assert result.min_distance > 0


def test_a_thin_obstacle_between_waypoints_is_never_called_free(point: CollisionModel):
    # Five waypoints at x = -1, -0.5, 0, 0.5, 1: each clear of the 2 cm wall at x = 0.25,
    # the segment between two of them straight through it.
    scene = point.scene([_box(0.25, 0, 0, [0.02, 0.6, 0.3])])
    naive = np.linspace([-1, 0], [1, 0], 5)
    assert min(scene.distances(q).clearance for q in naive) > 0.1
    free, _, contacts = scene.check_segment(naive[2], naive[3])
    assert not free and contacts
    result = _plan(scene, [-1, 0], [1, 0], steps=5)
    assert _dense_clearance(scene, result.trajectory) > 0 or not result.collision_free
    assert result.collision_free, result.status  # and it finds the way around
    assert np.abs(result.trajectory[:, 1]).max() > 0.3


def test_a_link_that_stays_put_near_an_obstacle_is_proven_by_its_own_motion(
    panda: tuple[Robot, CollisionModel],
):
    """The wrist turns 1.0 and 1.5 rad while the shoulder link, 1.5 cm from a box behind
    the base, does not move: pair by pair the proof needs a midpoint or so, where one bound
    for the whole arm against the least clearance (the hand's reach against 1.5 cm) took 31."""
    _, collision = panda
    scene = collision.scene([_box(-0.12, 0, 0.1, [0.1, 0.3, 0.2])])
    a = np.array([0.0, 0.3, 0.0, -1.8, 0.0, 2.0, 0.8])
    b = a + np.array([0, 0, 0, 0, 0, 1.0, 1.5])
    at_a = scene.distances(a)
    assert 0.01 < at_a.clearance < 0.02
    assert scene.closest_pair(at_a) == "panda_link1 / obstacle 0"
    measured = []
    distances = scene.distances

    def counted(values, *args, **kwargs):
        measured.append(values)
        return distances(values, *args, **kwargs)

    scene.distances = counted  # type: ignore[method-assign]
    free, clearance, _ = scene.check_segment(a, b)
    assert free and clearance == pytest.approx(at_a.clearance)
    assert len(measured) <= 2 + 4  # the two ends, and a few midpoints
    assert _dense_clearance(scene, np.array([a, b]), 200) > 0


def test_the_segment_proof_agrees_with_dense_checks(panda: tuple[Robot, CollisionModel]):
    _, collision = panda
    scene = collision.scene(
        [_box(0.5, 0.0, 0.4, [0.05, 0.6, 0.6]), _box(0.4, 0, -0.05, [1, 1, 0.1])]
    )
    rng = np.random.default_rng(1)
    proven = 0
    for _ in range(40):
        a = rng.uniform(collision.lower, collision.upper)
        b = np.clip(a + rng.normal(0, 0.4, collision.size), collision.lower, collision.upper)
        free, _, _ = scene.check_segment(a, b)
        if free:
            proven += 1
            assert _dense_clearance(scene, np.array([a, b]), 200) > 0
    assert proven >= 5  # the proof is not vacuous


def test_gradients_match_finite_differences(panda: tuple[Robot, CollisionModel]):
    _, collision = panda
    scene = collision.scene([_box(0.45, 0.1, 0.5, [0.1, 0.1, 0.1])])
    q = np.array([0.2, 0.3, 0.0, -1.8, 0.0, 2.0, 0.5])
    found = scene.distances(q, within=1.0)
    assert len(found.near) > 10
    numeric = np.empty_like(found.gradient)
    for j in range(collision.size):
        step = np.zeros(collision.size)
        step[j] = 1e-6
        numeric[:, j] = (
            scene.distances(q + step).sd[found.near] - scene.distances(q - step).sd[found.near]
        ) / 2e-6
    errors = np.abs(numeric - found.gradient).max(axis=1)
    assert np.median(errors) < 1e-5  # witness features can switch for a few pairs


def test_plans_are_deterministic_for_a_seed(panda: tuple[Robot, CollisionModel]):
    _, collision = panda
    scene = collision.scene([_box(0.5, 0, 0.3, [0.2, 0.05, 0.6])])
    start, goal = [-1.0, 0.3, 0, -1.8, 0, 2.0, 0.8], [1.0, 0.3, 0, -1.8, 0, 2.0, 0.8]
    first, second = _plan(scene, start, goal, seed=3), _plan(scene, start, goal, seed=3)
    assert np.array_equal(first.trajectory, second.trajectory)
    assert first.iterations == second.iterations
    assert first.collision_free == (_dense_clearance(scene, first.trajectory) > 0)


def test_pose_goal_through_the_kinematics_chain(panda: tuple[Robot, CollisionModel]):
    robot, collision = panda
    _, chain = robot.chain("arm")
    goal_joints = np.array([0.8, 0.2, 0, -2.0, 0, 2.2, 0.3])
    target = chain.forward(goal_joints)
    rng = np.random.default_rng(0)
    seed_goal = chain.inverse(target, None, 1e-5, 1e-5, 0.05, rng).joints
    goal = Goal(
        pose=target, forward=chain.forward, jacobian=chain.jacobian, candidates=(seed_goal,)
    )
    start = np.array([-0.8, 0.2, 0, -2.0, 0, 2.2, 0.3])
    result = Planner(collision.scene([]), start, goal, 15, 0.025, 10, 0).plan()
    assert result.goal_reached and result.collision_free
    assert np.allclose(chain.forward(result.trajectory[-1])[:3, 3], target[:3, 3], atol=1e-3)


def test_start_in_collision_is_a_status_not_a_crash(point: CollisionModel):
    scene = point.scene([_box(-1, 0, 0, [0.3, 0.3, 0.3])])
    result = _plan(scene, [-1, 0], [1, 0])
    assert (
        not result.collision_free and result.status == "start_in_collision" and "/" in result.detail
    )


@pytest.mark.parametrize(
    ("obstacle", "field"),
    [
        ({"type": "cone", "pose": np.eye(4)}, "obstacles[0].type"),
        ({"type": "box", "pose": np.eye(4), "size": [0.1, -0.1, 0.1]}, "obstacles[0].size"),
        ({"type": "sphere", "pose": np.eye(4), "radius": -1.0}, "obstacles[0].radius"),
        ({"type": "cylinder", "pose": np.eye(4), "radius": 0.1}, "obstacles[0].length"),
        (
            {"type": "mesh", "pose": np.eye(4), "vertices": np.zeros((4, 3))},
            "obstacles[0].vertices",
        ),
    ],
)
def test_bad_obstacles_name_the_field(point: CollisionModel, obstacle: dict, field: str):
    with pytest.raises(InputError) as caught:
        point.scene([obstacle])
    assert caught.value.field == field


def test_mesh_obstacles_are_their_convex_hull(point: CollisionModel):
    corners = np.array(np.meshgrid([-0.1, 0.1], [-0.1, 0.1], [-0.1, 0.1])).reshape(3, -1).T
    mesh = {"type": "mesh", "pose": np.eye(4), "vertices": corners, "faces": None}
    scene = point.scene([mesh])
    assert scene.distances(np.array([0.5, 0.0])).obstacle_min == pytest.approx(0.3, abs=1e-6)


def test_the_time_limit_holds_inside_the_optimisation_and_the_proof(
    panda: tuple[Robot, CollisionModel],
):
    """A cluttered reach at margin 0 in 60 steps, which one initialisation cannot finish in
    0.3 s (it takes 0.75 s at full speed): the plan comes back at the limit (not after the
    initialisation or the proof ends), says ``timed_out`` and claims no proof it did not
    finish."""
    _, collision = panda
    boxes = [
        _box(0.5, 0, 0.3, [0.2, 0.05, 0.6]),
        _box(0.45, 0.25, 0.5, [0.1, 0.1, 0.1]),
        _box(0.45, -0.25, 0.5, [0.1, 0.1, 0.1]),
        _box(0.3, 0, 0.8, [0.6, 0.6, 0.05]),
    ]
    scene = collision.scene(boxes)
    start, goal = [-1.0, 0.3, 0, -1.8, 0, 2.0, 0.8], [1.0, 0.3, 0, -1.8, 0, 2.0, 0.8]
    began = time.perf_counter()
    planner = Planner(scene, np.array(start), Goal(joints=np.array(goal)), 60, 0.0, 0.3, 0, began)
    result = planner.plan()
    elapsed = time.perf_counter() - began
    assert elapsed < 0.3 + 0.5, elapsed  # bench/trajopt.py measures the 0.2 s goal
    assert result.status == TIMED_OUT and result.detail
    if result.collision_free:
        assert _dense_clearance(scene, result.trajectory) > 0


def test_a_proven_path_closer_than_the_margin_says_so_and_names_the_pair(point: CollisionModel):
    # A corridor 0.015 m wider than the disc on each side, walls across the whole workspace.
    walls = [_box(0, 1.365, 0, [1.2, 2.5, 0.3]), _box(0, -1.365, 0, [1.2, 2.5, 0.3])]
    result = _plan(point.scene(walls), [-1, 0], [1, 0])
    assert result.collision_free and result.goal_reached
    assert result.status == MARGIN_NOT_MET and result.status in STATUSES
    assert "body / obstacle" in result.detail and "0.015" in result.detail


# The PR2's right forearm beside its base, 4 cm clear on the raw meshes: inside the base's
# (concave) hull, clear of its convex pieces.
PR2_BESIDE_BASE = [-0.209, 1.05, -1.91, -1.699, -3.053, -0.105, -2.959]


@pytest.fixture(scope="module")
def pr2() -> tuple[Robot, CollisionModel]:
    return _collision("PR2", "rightarm")


def _every_pair(scene: Scene, geometry, values: np.ndarray) -> np.ndarray:
    """Distances of every pair of ``geometry`` (scene.geometry: hulls; scene.raw: the raw
    meshes), straight from Pinocchio and coal."""
    collision = scene.collision
    data = pin.GeometryData(geometry)
    pin.computeDistances(
        collision.model, collision.model.createData(), geometry, data, collision.q(values)
    )
    return np.array([r.min_distance for r in data.distanceResults])


def _raw_contact_free(scene: Scene, path: np.ndarray, per_segment: int = 100) -> bool:
    collision = scene.collision
    data, geometry_data = collision.model.createData(), pin.GeometryData(scene.raw)
    s = np.linspace(0, 1, per_segment + 1)[:, None]
    return not any(
        pin.computeCollisions(collision.model, data, scene.raw, geometry_data, collision.q(q), True)
        for a, b in itertools.pairwise(path)
        for q in (1 - s) * a + s * b
    )


def test_a_start_inside_a_hull_but_clear_of_the_mesh_is_planned_from(pr2):
    _, collision = pr2
    assert not collision.undecomposed  # the recipe ships the PR2's pieces
    scene = collision.scene([])
    start = np.array(PR2_BESIDE_BASE)
    assert _every_pair(scene, scene.geometry, start).min() < -0.03  # one hull per link
    assert _every_pair(scene, scene.raw, start).min() > 0.03
    assert scene.distances(start).clearance > 0.02  # the pieces see the gap
    assert scene.colliding(start) is None
    goal = start + np.array([-0.3, -0.5, 0.0, 0.5, 0.0, 0.0, 0.0])  # up and away
    assert np.all((goal >= collision.lower) & (goal <= collision.upper))
    result = _plan(scene, start, goal)
    assert result.status != "start_in_collision"
    assert result.collision_free and result.goal_reached, (result.status, result.detail)
    assert _raw_contact_free(scene, result.trajectory)


def test_pieces_and_hulls_never_overstate_the_raw_distance(pr2):
    """Soundness of every proof: each pair's distance is a lower bound on its raw meshes'."""
    _, collision = pr2
    scene = collision.scene([_box(0.6, -0.3, 0.8, [0.3, 0.3, 0.3])])
    rng = np.random.default_rng(3)
    lower = np.where(np.isfinite(collision.lower), collision.lower, -np.pi)
    upper = np.where(np.isfinite(collision.upper), collision.upper, np.pi)
    refined = 0
    for _ in range(60):
        q = rng.uniform(lower, upper)
        pieces, raw = scene.distances(q).sd, _every_pair(scene, scene.raw, q)
        separated = raw > 0
        assert np.all(pieces[separated] <= raw[separated] + 1e-6)
        near = scene.raw_distances(q).sd < 0.05  # exact on the raw meshes near contact
        assert np.allclose(scene.raw_distances(q).sd[near], raw[near], atol=1e-9)
        refined += int(np.sum(scene.refinable & (pieces < 0.05)))
    assert refined > 0  # some pairs were measured by their pieces


def test_a_start_whose_raw_meshes_touch_is_refused_naming_the_pair(pr2):
    _, collision = pr2
    start = np.array(PR2_BESIDE_BASE)
    pose = np.eye(4)
    scene = collision.scene([])
    pin.forwardKinematics(collision.model, scene.data, collision.q(start))
    wrist = scene.data.oMi[collision.model.njoints - 2].translation
    pose[:3, 3] = wrist
    blocked = collision.scene([{"type": "sphere", "pose": pose, "radius": 0.05}])
    result = _plan(blocked, start, start + 0.1)
    assert result.status == "start_in_collision"
    assert "obstacle 0" in result.detail and "raw meshes" in result.detail


def test_gradients_of_pairs_measured_by_their_pieces_match_finite_differences():
    """A UR5 (7 of its 8 meshes split into pieces) near a box: each pair of pieces below the
    threshold is its own row, smooth while they are apart, so its gradient matches the finite
    difference."""
    _, collision = _collision("UR5")
    scene = collision.scene([_box(0.4, 0.1, 0.3, [0.1, 0.1, 0.1])])
    rng = np.random.default_rng(2)
    errors, pieces_rows = [], 0
    for _ in range(30):
        q = rng.uniform(-np.pi, np.pi, collision.size)
        found = scene.distances(q, within=0.1)
        columns = []
        for j in range(collision.size):
            step = np.zeros(collision.size)
            step[j] = 1e-5
            ahead, behind = scene.distances(q + step, 0.1), scene.distances(q - step, 0.1)
            if not (
                np.array_equal(ahead.near, found.near) and np.array_equal(behind.near, found.near)
            ):
                break  # a row crossed the threshold: compare elsewhere
            columns.append((ahead.near_sd - behind.near_sd) / 2e-5)
        else:
            apart = found.near_sd > 1e-3  # separated: GJK's distance is smooth there
            errors += list(np.abs(np.array(columns).T - found.gradient)[apart].max(axis=1))
            pieces_rows += int(np.sum(scene.refinable[found.near[apart]]))
    assert pieces_rows > 20
    assert np.median(errors) < 1e-5 and np.percentile(errors, 80) < 1e-3


def test_a_pose_goal_starts_from_distinct_ik_solutions_nearest_the_start_first():
    """A UR5 pose a turn away on four joints: the initial paths end at distinct solutions
    (other branches of the arm, not one solution repeated), each at the pose, within half a
    turn of the start on every joint that spans two turns, nearest first."""
    # By path: another service's ``service`` module may be imported already in this run.
    spec = importlib.util.spec_from_file_location("trajopt_service", HERE / "service.py")
    trajopt_service = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(trajopt_service)  # type: ignore[union-attr]

    robot, collision = _collision("UR5")
    _, chain = robot.chain("arm")
    scene = collision.scene([])
    start = np.array([0.3, -1.2, 1.0, -1.4, -1.5, 0.2])
    far = start + np.array([2 * np.pi, 0.4, 0.3, -2 * np.pi, 2 * np.pi, -2 * np.pi])
    target = chain.forward(far)
    goals = trajopt_service.pose_goals(
        chain, scene, target, start, False, np.random.default_rng(0), time.perf_counter() + 5
    )
    assert len(goals) == trajopt_service.IK_GOALS
    for i, q in enumerate(goals):
        reached = chain.forward(q)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) <= 1e-5
        assert np.linalg.norm(pin.log3(reached[:3, :3].T @ target[:3, :3])) <= 1e-5
        assert chain.within_limits(q)
        assert (np.abs(q - start)[[0, 1, 3, 4, 5]] <= np.pi + 1e-9).all()
        for other in goals[:i]:
            assert np.abs(q - other).max() > 1e-2  # distinct
    distances = [np.linalg.norm(q - start) for q in goals]
    assert distances == sorted(distances)
    # The nearest is the solution the pose was made from, turned back.
    np.testing.assert_allclose(goals[0], chain.nearest_turns(far, start), atol=1e-4)


def test_corner_paths_move_some_joints_first_the_clearest_first(point: CollisionModel):
    """A square block on the diagonal from (-1, -1) to (1, 1), a second block at the corner
    (-1, 1): of the start-goal box's two corners, the path through (1, -1) is the clear one,
    and it is tried first after the straight line."""
    scene = point.scene([_box(0, 0, 0, [1.6, 1.6, 0.3]), _box(-1.2, 1.2, 0, [0.6, 0.6, 0.3])])
    start, goal = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    planner = Planner(scene, start, Goal(joints=goal), 20, 0.025, 10, 0)
    corners = planner._corners(goal)
    np.testing.assert_array_equal(corners, [[1.0, -1.0], [-1.0, 1.0]])
    path = planner._along([start, corners[0], goal])
    assert len(path) == 20 and np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
    assert _dense_clearance(scene, path) > 0  # clear as it is
    assert _dense_clearance(scene, np.linspace(start, goal, 20)) < 0  # the straight line is not
    result = planner.plan()
    assert result.collision_free and result.goal_reached, result.status
    assert _dense_clearance(scene, result.trajectory) > 0


def test_after_the_corners_a_path_leaves_through_clear_space_and_comes_back(
    point: CollisionModel,
):
    """Start and goal each in a pocket between two blocks: the fourth initial path goes
    through a place near the start clearer than the start, then one near the goal clearer
    than the goal."""
    pockets = [_box(x, y, 0, [0.3, 0.3, 0.3]) for x in (-1.0, 1.0) for y in (-0.3, 0.3)]
    scene = point.scene(pockets)
    start, goal = np.array([-1.0, 0.0]), np.array([1.0, 0.0])
    planner = Planner(scene, start, Goal(joints=goal), 20, 0.025, 10, 0)
    paths = list(itertools.islice(planner._initialisations(), 5))
    out_and_back = paths[3]
    assert np.array_equal(out_and_back[0], start) and np.array_equal(out_and_back[-1], goal)
    clearance = [scene.distances(q).clearance for q in out_and_back]
    assert max(clearance[:10]) > clearance[0] + 0.1
    assert max(clearance[10:]) > clearance[-1] + 0.1
    # The first random via point after it is drawn as it was before this path came in.
    rng = np.random.default_rng(0)
    via = np.clip((start + goal) / 2 + rng.normal(0.0, 0.6, 2), point.lower, point.upper)
    np.testing.assert_array_equal(paths[4], planner._through(via, goal))


def _point_pose_goal(target: np.ndarray, candidates: list[np.ndarray]) -> Goal:
    """A position goal for the point robot, whose tip is its joints (x, y) at z 0."""

    def forward(q: np.ndarray) -> np.ndarray:
        pose = np.eye(4)
        pose[:2, 3] = q
        return pose

    jacobian = np.vstack([np.eye(2), np.zeros((4, 2))])
    pose = np.eye(4)
    pose[:2, 3] = target
    return Goal(
        pose=pose,
        position_only=True,
        forward=forward,
        jacobian=lambda q: jacobian,
        candidates=tuple(candidates),
    )


def _recorded_attempts(planner: Planner) -> list[tuple[str, int]]:
    """("start" | "pause" | "end", attempt number) as the plan runs its attempts."""
    events: list[tuple[str, int]] = []
    attempt = planner._attempt

    def recorded(x: np.ndarray, began: float):
        number = sum(kind == "start" for kind, _ in events)
        events.append(("start", number))
        run = attempt(x, began)
        try:
            while True:
                next(run)
                events.append(("pause", number))
                yield
        except StopIteration as end:
            events.append(("end", number))
            return end.value

    planner._attempt = recorded  # type: ignore[method-assign]
    return events


def test_an_attempt_deep_in_collision_after_its_first_round_waits_for_the_others(
    point: CollisionModel,
):
    """The straight line through a 0.8 m block is still deeper than HOPELESS_DEPTH after its
    first penalty round: it waits, a path around the block is proven, and the straight
    attempt is never finished."""
    scene = point.scene([_box(0, 0, 0, [0.8, 0.8, 0.3])])
    planner = Planner(
        scene, np.array([-1.0, 0.0]), Goal(joints=np.array([1.0, 0.0])), 20, 0.025, 10, 0
    )
    events = _recorded_attempts(planner)
    result = planner.plan()
    assert result.collision_free and result.goal_reached, result.status
    assert events[:2] == [("start", 0), ("pause", 0)]
    assert ("end", 0) not in events and result.initialisations > 1


def test_a_waiting_attempt_goes_on_where_it_stopped(point: CollisionModel, monkeypatch):
    """With the straight line the only initial path, the attempt that waited is resumed and
    ends exactly as it does without waiting."""

    def plan(depth: float) -> tuple[PlanResult, list[tuple[str, int]]]:
        monkeypatch.setattr(optimizer, "HOPELESS_DEPTH", depth)
        scene = point.scene([_box(0, 0, 0, [0.8, 0.8, 0.3])])  # coal keeps state: a new one
        goal = Goal(joints=np.array([1.0, 0.0]))
        planner = Planner(scene, np.array([-1.0, 0.0]), goal, 20, 0.025, 10, 0)
        planner._initialisations = lambda: iter([planner._straight(goal.joints)])  # type: ignore[method-assign]
        events = _recorded_attempts(planner)
        return planner.plan(), events

    waited, events = plan(HOPELESS_DEPTH)
    assert events == [("start", 0), ("pause", 0), ("end", 0)]
    straight, events = plan(math.inf)
    assert events == [("start", 0), ("end", 0)]
    np.testing.assert_array_equal(waited.trajectory, straight.trajectory)
    assert (waited.iterations, waited.status) == (straight.iterations, straight.status)


def test_an_attempt_ends_the_same_whatever_ran_before_it():
    """Coal starts each pair's GJK where its last one ended, and the optimiser keeps the
    distances it measured along the path: still, a UR5's corner-path attempt run after the
    straight line's ends bit for bit as it does alone. (Without the planner's resets the
    two differ by ~1e-14 rad here, and on the hard bench by whole outcomes.)"""
    _, collision = _collision("UR5")
    obstacles = [
        _box(0.5, 0, 0.3, [0.2, 0.05, 0.6]),
        _box(0.4, 0, -0.05, [1, 1, 0.1]),
        _box(0.35, 0.3, 0.3, [0.1, 0.1, 0.1]),
    ]
    start = np.array([-2.7, -1.9, -0.2, -0.4, 0.2, 0.2])
    goal = Goal(joints=np.array([2.1, -1.1, -0.4, 2.0, 0.6, 0.7]))

    def run(paths: list[np.ndarray]) -> tuple[PlanResult, int]:
        planner = Planner(collision.scene(obstacles), start, goal, 20, 0.025, 10, 0)
        for path in paths:
            before = planner.iterations
            attempt = planner._attempt(path, time.perf_counter())
            while (result := optimizer._until_paused(attempt)) is None:
                pass
        return result, planner.iterations - before

    maker = Planner(collision.scene(obstacles), start, goal, 20, 0.025, 10, 0)
    straight, corner = itertools.islice(maker._initialisations(), 2)
    alone, iterations = run([corner])
    after, iterations_after = run([straight, corner])
    assert iterations > 3 and alone.collision_free  # optimised, then proven
    np.testing.assert_array_equal(after.trajectory, alone.trajectory)
    assert (iterations_after, after.status) == (iterations, alone.status)


def test_paths_after_an_attempt_that_ends_short_of_a_pose_goal_aim_at_the_next_solution(
    point: CollisionModel,
):
    """A target past the joint limits (x ≤ 2), which no attempt can reach: each attempt after
    one that ended short of it ends at the next of the goal's solutions, where before the
    straight line, both corner paths and the clear-out path all ended at the first. (A
    small post beside the line: no attempt is deep enough in it to wait, ``HOPELESS_DEPTH``.)"""
    scene = point.scene([_box(0.0, 0.3, 0, [0.1, 0.1, 0.3])])
    start = np.array([-1.0, 0.0])
    candidates = [np.array([2.0, y]) for y in (0.0, 0.05, -0.05, 0.1)]
    target = np.array([2.5, 0.0])
    planner = Planner(scene, start, _point_pose_goal(target, candidates), 20, 0.025, 10, 0)
    ends: list[np.ndarray] = []
    attempt = planner._attempt

    def recorded(x: np.ndarray, began: float):  # the end each attempt started from
        ends.append(x[-1].copy())
        return attempt(x, began)

    planner._attempt = recorded  # type: ignore[method-assign]
    result = planner.plan()
    assert not result.goal_reached and planner.missed == result.initialisations
    assert result.initialisations == 4 + VIA_POINT_TRIES  # every attempt was made
    # The first four attempts end at solutions 0, 1, 2 and 3 (each after a miss); the
    # via-point paths go on from there, one solution each (wrapping).
    tries = range(4, 4 + VIA_POINT_TRIES)
    expected = [candidates[i % len(candidates)] for i in [0, 1, 2, 3, *tries]]
    np.testing.assert_array_equal(ends, expected)


def test_swept_volumes_use_a_few_vertices_grown_to_cover_the_link(panda):
    """Each link's stand-in in the swept-volume cost: at most SWEEP_VERTICES of its hull's
    vertices, grown by a radius under a centimetre that reaches every vertex."""
    import coal
    from collision import SWEEP_VERTICES, _hull

    _, collision = panda
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    reduced_some = False
    for i in collision.moving:
        shape = collision.geometry.geometryObjects[i].geometry
        vertices = np.array(shape.points()) if hasattr(shape, "points") else None
        points, radius = collision.sweep_points[i], collision.sweep_radii[i]
        assert len(points) <= SWEEP_VERTICES and 0 <= radius < 0.01
        if vertices is None or len(vertices) <= SWEEP_VERTICES:
            continue
        reduced_some = True
        stand_in = _hull(points)
        for vertex in vertices:
            result.clear()
            gap = coal.distance(
                stand_in,
                coal.Transform3s(),
                coal.Sphere(1e-9),
                coal.Transform3s(np.eye(3), vertex),
                request,
                result,
            )
            assert gap <= radius + 1e-6
    assert reduced_some  # the Panda's arm links have 100-150 hull vertices


def test_each_links_motion_bound_holds_and_is_tighter_near_the_base(panda):
    """``link_radii[i] @ |dq|`` bounds how far any vertex of link i moves in a step dq (the
    swept-volume cost asks only the pairs a link can reach); ``radii`` is their maximum."""
    _, collision = panda
    model, data = collision.model, collision.model.createData()
    geometry = collision.geometry
    placed = pin.GeometryData(geometry)
    rng = np.random.default_rng(3)

    def vertices(q: np.ndarray, i: int) -> np.ndarray:
        pin.forwardKinematics(model, data, collision.q(q))
        pin.updateGeometryPlacements(model, data, geometry, placed)
        pose = placed.oMg[i]
        return collision.sweep_points[i] @ pose.rotation.T + pose.translation

    tighter = 0
    for _ in range(20):
        q = rng.uniform(collision.lower, collision.upper)
        dq = rng.normal(0.0, 0.05, collision.size)
        for i in collision.moving:
            moved = np.linalg.norm(vertices(q + dq, i) - vertices(q, i), axis=1).max()
            bound = collision.link_radii[i] @ np.abs(dq)
            assert moved <= bound + 1e-9
            tighter += bound < 0.5 * (collision.radii @ np.abs(dq))
    assert np.array_equal(collision.radii, collision.link_radii.max(axis=0))
    assert tighter  # the links near the base move far less than the hand


def _same_near_pairs_and_bounds_beyond(a, b, within: float) -> None:
    """``a`` (some pairs bounded) agrees with ``b`` (every pair measured) on the pairs nearer
    than ``within``, their distances and gradients, and bounds the rest from below, beyond
    ``within``."""
    np.testing.assert_array_equal(a.near, b.near)
    np.testing.assert_allclose(a.near_sd, b.near_sd, atol=1e-6)
    np.testing.assert_allclose(a.gradient, b.gradient, atol=1e-5)
    measured = b.sd < within
    np.testing.assert_allclose(a.sd[measured], b.sd[measured], atol=1e-6)
    assert np.all(a.sd <= b.sd + 1e-6) and np.all(a.sd[~measured] >= within - 1e-6)


def test_the_broad_phase_measures_the_near_pairs_and_bounds_the_rest(panda):
    """With many pairs, the optimiser's calls measure only pairs whose boxes come near: the
    same pairs near, the same distances and gradients, and for the rest a lower bound no
    nearer than the threshold."""
    _, collision = panda
    clutter = [
        _box(0.35 + 0.12 * (i % 4), -0.3 + 0.2 * (i // 4), 0.25, [0.06, 0.06, 0.5])
        for i in range(12)
    ]
    for i, box in enumerate(clutter):  # turned about a tilted axis: their boxes grow
        pose = np.array(box["pose"], dtype=float)
        pose[:3, :3] = pin.exp3(np.array([0.3, 0.2, 0.5]) * i)
        box["pose"] = pose
    culled, every = collision.scene(clutter), collision.scene(clutter)
    every.broad_phase = False
    assert culled.broad_phase and len(culled.pairs) >= 100
    rng = np.random.default_rng(3)
    within, skipped = 0.075, []
    for _ in range(20):
        q = rng.uniform(collision.lower, collision.upper)
        a, b = culled.distances(q, within), every.distances(q, within)
        _same_near_pairs_and_bounds_beyond(a, b, within)
        skipped.append(np.mean(a.sd != b.sd))
    assert np.mean(skipped) > 0.5  # most pairs were not measured


def test_pairs_that_cannot_have_come_near_since_the_last_call_are_bounded_not_measured():
    """A UR5 (too few pairs for the box broad phase) walking among boxes in steps the size
    of the optimiser's: each call bounded from the one before (``since``, a bound from a
    bound after the first) finds the same near pairs, distances and gradients as one that
    measures every pair, and for the rest a lower bound beyond the threshold."""
    _, collision = _collision("UR5")
    boxes = [
        _box(0.4 * np.cos(a), 0.4 * np.sin(a), 0.2 + 0.3 * (i % 2), [0.1, 0.1, 0.3])
        for i, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False))
    ]
    bounded, every = collision.scene(boxes), collision.scene(boxes)
    assert not bounded.broad_phase
    rng = np.random.default_rng(5)
    within, skipped = 0.075, []
    q = np.array([0.3, -1.2, 1.0, -1.4, -1.5, 0.2])
    last = bounded.distances(q, within)
    for _ in range(40):
        q = np.clip(q + rng.normal(0.0, 0.05, 6), collision.lower, collision.upper)
        a, b = bounded.distances(q, within, since=last), every.distances(q, within)
        _same_near_pairs_and_bounds_beyond(a, b, within)
        skipped.append(np.mean(np.abs(a.sd - b.sd) > 1e-9))
        last = a
    assert np.mean(skipped) > 0.3  # many pairs were not measured


def test_initial_paths_score_by_total_penetration_then_clearance(point: CollisionModel):
    """One point 10 cm deep beats three points 8 cm deep each; with no penetration, the
    clearer wins."""
    scene = point.scene([_box(0, 0, 0, [1.0, 1.0, 0.3])])
    planner = Planner(scene, np.array([-1.0, 0.0]), Goal(joints=np.array([1.0, 0.0])), 20, 0, 10, 0)
    radius = 0.1 - scene.distances(np.array([0.6, 0.0])).clearance  # the disc's
    at = lambda depth: np.array([0.5 + radius - depth, 0.0])  # noqa: E731
    one_deep = planner._score([at(0.1), np.array([-1.0, 1.0])])
    three_shallow = planner._score([at(0.08)] * 3)
    assert one_deep > three_shallow
    assert one_deep[0] == pytest.approx(-0.1, abs=1e-6)
    assert planner._score([at(-0.2)]) > planner._score([at(-0.1)])


def test_terms_the_trust_box_cannot_reach_are_left_out_of_the_qp_unchanged(panda):
    """A Panda among posts: at a small trust region many terms cannot become active and are
    left out; the QP's step and the model's merit are the same as with every term."""
    _, collision = panda
    posts = [_box(0.4, -0.3 + 0.15 * i, 0.3, [0.05, 0.05, 0.6]) for i in range(5)]
    scene = collision.scene(posts)
    start = np.array([-1.2, 0.4, 0.0, -1.6, 0.0, 2.0, 0.8])
    goal = np.array([1.2, 0.4, 0.0, -1.6, 0.0, 2.0, 0.8])
    planner = Planner(scene, start, Goal(joints=goal), 20, 0.025, 10, 0)
    x = planner._straight(goal)
    terms = planner._terms(x, {t: {0.5} for t in range(19)}, ())
    trust = 0.01
    kept = planner._reachable(terms, trust)
    assert 0 < len(kept.sd) < 0.8 * len(terms.sd)
    reduced = planner._subproblem(x, terms, 10.0, trust)
    planner._reachable = lambda terms, trust: terms  # every term in the QP
    full = planner._subproblem(x, terms, 10.0, trust)
    assert reduced[1] == pytest.approx(full[1], rel=1e-6)  # as good a step
    # the same step, up to the solver's tolerance along the QP's flattest directions
    np.testing.assert_allclose(reduced[0], full[0], atol=trust / 10)
