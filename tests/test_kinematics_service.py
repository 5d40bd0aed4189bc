"""``example/Kinematics`` through a real gateway and worker, on the recipe's robot datasets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import brass
from brass import codecs
from tests.conftest import KINEMATICS, Cluster


@pytest.fixture(scope="module")
def kinematics(cluster: Cluster, robot_datasets: None) -> str:
    service = cluster.load(KINEMATICS)
    cluster.worker(service, "robot=robots/PR2@1")
    cluster.worker(service, "robot=robots/Panda@1")
    return service


def _connect(cluster: Cluster, service: str, robot: str) -> brass.ServiceProxy:
    return brass.connect(f"{cluster.url}/services/{service}", robot=robot)


def test_describe_robot(cluster: Cluster, kinematics: str):
    described = _connect(cluster, kinematics, "robots/PR2").describeRobot()
    assert described["name"] == "pr2"
    manipulators = {m["name"]: m for m in described["manipulators"]}
    assert manipulators["rightarm"]["tip"] == "r_gripper_tool_frame"
    assert len(manipulators["rightarm"]["joints"]) == 7
    joints = {j["name"]: j for j in described["joints"]}
    assert joints["r_forearm_roll_joint"]["type"] == "continuous"
    assert joints["r_elbow_flex_joint"]["upper"] == pytest.approx(0.0)
    assert "r_gripper_tool_frame" in described["frames"]


def test_batches_equal_single_calls(cluster: Cluster, kinematics: str):
    panda = _connect(cluster, kinematics, "robots/Panda")
    rng = np.random.default_rng(5)
    joints = rng.uniform(-1, 1, (20, 7)) * 0.5 + np.array([0, 0, 0, -1.5, 0, 1.8, 0])
    poses = panda.forwardKinematicsBatch("arm", joints)
    assert poses.shape == (20, 4, 4)
    for row, pose in zip(joints, poses, strict=True):
        assert np.allclose(panda.forwardKinematics("arm", row), pose, atol=1e-12)
    # A budget no solve comes near, even on a slow machine: the same answers either way.
    solved = panda.inverseKinematicsBatch("arm", poses, timeout_s=1.0)
    assert solved.success.dtype == bool and solved.success.all()
    for i in range(5):
        single = panda.inverseKinematics("arm", poses[i], timeout_s=1.0)
        assert single.success
        assert np.allclose(single.joints, solved.joints[i])
        assert np.allclose(panda.forwardKinematics("arm", single.joints), poses[i], atol=1e-4)


def test_position_mode_and_jacobian(cluster: Cluster, kinematics: str):
    pr2 = _connect(cluster, kinematics, "robots/PR2")
    result = pr2.inverseKinematics(
        "rightarm", position=[0.6, -0.3, 0.9], mode="position", timeout_s=0.05
    )
    assert result.success and result.error[0] <= 1e-5
    reached = pr2.forwardKinematics("rightarm", result.joints)
    assert np.allclose(reached[:3, 3], [0.6, -0.3, 0.9], atol=1e-5)
    jacobian = pr2.jacobian("rightarm", result.joints)
    assert jacobian.shape == (6, 7)


def _error(cluster: Cluster, service: str, method: str, body: dict, robot: str = "robots/PR2"):
    response = cluster.post(service, method, body, params={"robot": robot})
    return response.status_code, codecs.decode(response.content, codecs.JSON)["error"]


def test_bad_input_names_the_field(cluster: Cluster, kinematics: str):
    status, error = _error(
        cluster, kinematics, "forwardKinematics", {"manipulator": "rihgtarm", "joints": [0] * 7}
    )
    assert status == 404 and "rightarm" in error["message"] and "rihgtarm" in error["message"]
    status, error = _error(
        cluster, kinematics, "forwardKinematics", {"manipulator": "rightarm", "joints": [0] * 6}
    )
    assert status == 400 and error["field"] == "joints"
    status, error = _error(
        cluster,
        kinematics,
        "forwardKinematicsBatch",
        {"manipulator": "rightarm", "joints": [[0] * 6]},
    )
    assert status == 400 and error["field"] == "joints"
    skewed = np.eye(4)
    skewed[0, 1] = 0.3
    status, error = _error(
        cluster,
        kinematics,
        "inverseKinematics",
        {"manipulator": "rightarm", "pose": skewed.tolist()},
    )
    assert status == 400 and error["field"] == "pose"
    status, error = _error(
        cluster,
        kinematics,
        "inverseKinematicsBatch",
        {"manipulator": "rightarm", "poses": [np.eye(4).tolist(), skewed.tolist()]},
    )
    assert status == 400 and error["field"] == "poses[1]"
    status, error = _error(
        cluster,
        kinematics,
        "inverseKinematics",
        {"manipulator": "rightarm", "pose": np.eye(4).tolist(), "timeout_s": 0},
    )
    assert status == 400 and error["field"] == "timeout_s"
    response = cluster.http.post(
        f"/services/{kinematics}/forwardKinematics",
        params={"robot": "robots/PR2"},
        content=b'{"manipulator": "rightarm", "joints": [0, 0, 0, NaN, 0, 0, 0]}',
        headers={"Content-Type": "application/json"},
    )
    assert response.status_code == 400 and response.json()["error"]["field"] == "joints"


def test_robot_datasets_resolve_their_meshes(cluster: Cluster, kinematics: str):
    for robot in ("PR2", "Panda", "UR5"):
        root = cluster.data_dir / "datasets" / "robots" / robot / "versions" / "1"
        model = pin.buildModelFromUrdf(str(root / "model"))
        geometry = pin.buildGeomFromUrdf(
            model,
            str(root / "model"),
            pin.GeometryType.COLLISION,
            package_dirs=[str(root / "packages")],
        )
        assert geometry.ngeoms > 0
        meshes = [g.meshPath for g in geometry.geometryObjects if g.meshPath.endswith(".stl")]
        assert meshes and all(Path(m).is_relative_to(root) and Path(m).is_file() for m in meshes)
