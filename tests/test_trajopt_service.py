"""``example/Trajopt`` through a real gateway and workers, on the recipe's robot datasets
(Panda, the PR2 with the convex pieces its dataset ships, and the planar robots with the
kinematics service too)."""

from __future__ import annotations

import numpy as np
import pytest

import brass
from brass import codecs
from tests.conftest import KINEMATICS, ROOT, Cluster

TRAJOPT = ROOT / "services" / "trajopt" / "service.py"


@pytest.fixture(scope="module")
def trajopt(cluster: Cluster, robot_datasets: None) -> str:
    service = cluster.load(TRAJOPT)
    for robot in ("Panda", "PR2", "PlanarArm", "PointRobot"):
        cluster.worker(service, f"robot=robots/{robot}@1")
    return service


def _box(x: float, y: float, z: float, size: list[float]) -> dict:
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return {"type": "box", "pose": pose.tolist(), "size": size}


def test_plans_around_a_wall_for_the_point_robot(cluster: Cluster, trajopt: str):
    planner = brass.connect(f"{cluster.url}/services/{trajopt}", robot="robots/PointRobot")
    result = planner.plan(
        "arm", [-1.0, 0.0], goal_joints=[1.0, 0.0], obstacles=[_box(0, 0, 0, [0.2, 1.0, 0.3])]
    )
    assert result.collision_free and result.goal_reached, result.status
    assert result.trajectory.shape == (20, 2)
    assert np.abs(result.trajectory[:, 1]).max() > 0.6
    assert result.min_distance > 0 and result.iterations > 0


def test_planar_arm_with_kinematics_and_trajopt(cluster: Cluster, trajopt: str):
    kinematics = cluster.load(KINEMATICS)
    cluster.worker(kinematics, "robot=robots/PlanarArm@1")
    arm = brass.connect(f"{cluster.url}/services/{kinematics}", robot="robots/PlanarArm")
    described = arm.describeRobot()
    assert described["manipulators"][0]["joints"] == ["joint1", "joint2", "joint3"]
    pose = arm.forwardKinematics("arm", [0.0, 0.0, 0.0])
    assert np.allclose(pose[:3, 3], [0.9, 0, 0])
    planner = brass.connect(f"{cluster.url}/services/{trajopt}", robot="robots/PlanarArm")
    result = planner.plan(
        "arm",
        [0.3, 0.5, 0.5],
        goal_position=[0.2, -0.6, 0.0],
        obstacles=[_box(0.8, 0, 0, [0.1, 0.1, 0.3])],
        n_steps=15,
    )
    assert result.collision_free and result.goal_reached, result.status
    reached = arm.forwardKinematics("arm", result.trajectory[-1])
    assert np.allclose(reached[:3, 3], [0.2, -0.6, 0.0], atol=1e-3)


def test_panda_pose_goal_over_msgpack(cluster: Cluster, trajopt: str):
    planner = brass.connect(
        f"{cluster.url}/services/{trajopt}", robot="robots/Panda", format="msgpack"
    )
    goal = np.array([[0, 1, 0, 0.4], [1, 0, 0, 0.3], [0, 0, -1, 0.3], [0, 0, 0, 1.0]])
    start = [0.0, 0.0, 0.0, -1.8, 0.0, 1.8, 0.8]
    table = _box(0.5, 0, -0.03, [0.8, 1.2, 0.04])
    result = planner.plan("arm", start, goal_pose=goal, obstacles=[table], seed=1)
    assert result.collision_free and result.goal_reached, result.status
    assert result.trajectory.shape == (20, 7)


def _error(cluster: Cluster, service: str, body: dict, robot: str = "robots/PointRobot"):
    response = cluster.post(service, "plan", body, params={"robot": robot})
    return response.status_code, codecs.decode(response.content, codecs.JSON)


def test_bad_input_is_a_400_naming_the_field(cluster: Cluster, trajopt: str):
    base = {"manipulator": "arm", "start": [-1, 0], "goal_joints": [1, 0]}
    cases = [
        ({"obstacles": [{"type": "cone", "pose": np.eye(4).tolist()}]}, "obstacles[0].type"),
        ({"obstacles": [_box(0, 0, 0, [0.1, -0.2, 0.1])]}, "obstacles[0].size"),
        (
            {"obstacles": [{"type": "box", "pose": [[2, 0], [0, 1]], "size": [1, 1, 1]}]},
            "obstacles[0].pose",
        ),
        ({"start": [-1, 0, 0]}, "start"),
        ({"start": [-3, 0]}, "start"),
        ({"goal_pose": np.eye(4).tolist()}, "goal_joints"),
        ({"n_steps": 1}, "n_steps"),
        ({"safety_margin": -0.1}, "safety_margin"),
    ]
    for change, field in cases:
        status, body = _error(cluster, trajopt, {**base, **change})
        assert status == 400, (change, body)
        assert body["error"]["field"] == field, (change, body)


def test_start_in_collision_is_a_status(cluster: Cluster, trajopt: str):
    body = {
        "manipulator": "arm",
        "start": [-1, 0],
        "goal_joints": [1, 0],
        "obstacles": [_box(-1, 0, 0, [0.3, 0.3, 0.3])],
    }
    status, result = _error(cluster, trajopt, body)
    assert status == 200
    assert result["status"] == "start_in_collision" and result["collision_free"] is False


def test_pr2_starts_beside_its_base_inside_the_base_hull(cluster: Cluster, trajopt: str):
    """The PR2's forearm 4 cm from its base: inside the base's one convex hull, clear of the
    pieces the dataset ships at /collision, so the worker plans instead of refusing."""
    planner = brass.connect(f"{cluster.url}/services/{trajopt}", robot="robots/PR2")
    start = np.array([-0.209, 1.05, -1.91, -1.699, -3.053, -0.105, -2.959])
    goal = start + np.array([-0.3, -0.5, 0.0, 0.5, 0.0, 0.0, 0.0])
    result = planner.plan("rightarm", start.tolist(), goal_joints=goal.tolist())
    assert result.collision_free and result.goal_reached, (result.status, result.detail)
    assert result.status in ("converged", "proven_free_margin_not_met")
