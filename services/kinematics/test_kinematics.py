"""The kinematics service's robot models: FK equals Pinocchio's own, manipulators by name."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from brass.errors import InputError, NotFound

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from robot import Robot  # noqa: E402

_recipe_spec = importlib.util.spec_from_file_location(
    "robots_recipe", HERE.parent.parent / "datasets" / "robots" / "recipe.py"
)
recipe = importlib.util.module_from_spec(_recipe_spec)  # type: ignore[arg-type]
_recipe_spec.loader.exec_module(recipe)  # type: ignore[union-attr]
ROOT = recipe.robots_root()


def _robot(name: str) -> Robot:
    spec = recipe.ROBOTS[name]
    srdf = str(ROOT / spec["srdf"]) if spec.get("srdf") else None
    return Robot(str(ROOT / spec["urdf"]), srdf, manipulators=spec.get("manipulators"))


@pytest.fixture(scope="module")
def pr2() -> Robot:
    return _robot("PR2")


def _reference(robot: Robot, manipulator, joints: np.ndarray, frame: int) -> np.ndarray:
    """Pinocchio's own answer, built independently from a fresh model."""
    model = robot.model
    q = pin.neutral(model)
    for joint_id, value in zip(manipulator.joint_ids, joints, strict=True):
        joint = model.joints[joint_id]
        if joint.nq == 2:
            q[joint.idx_q : joint.idx_q + 2] = (np.cos(value), np.sin(value))
        else:
            q[joint.idx_q] = value
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[frame].homogeneous


@pytest.mark.parametrize(
    ("robot_name", "manipulator", "tip"),
    [
        ("PR2", "rightarm", "r_gripper_tool_frame"),
        ("PR2", "leftarm", "l_gripper_tool_frame"),
        ("Panda", "arm", "panda_hand_tcp"),
        ("UR5", "arm", "tool0"),
    ],
)
def test_fk_equals_pinocchio_for_random_configurations(robot_name, manipulator, tip):
    robot = _robot(robot_name)
    chain = robot.manipulator(manipulator)
    assert chain.tip == tip
    model = robot.model
    lower = np.array([model.lowerPositionLimit[model.joints[j].idx_q] for j in chain.joint_ids])
    upper = np.array([model.upperPositionLimit[model.joints[j].idx_q] for j in chain.joint_ids])
    lower, upper = np.maximum(lower, -np.pi), np.minimum(upper, np.pi)
    rng = np.random.default_rng(7)
    for _ in range(50):
        joints = rng.uniform(lower, upper)
        expected = _reference(robot, chain, joints, model.getFrameId(tip))
        assert np.allclose(robot.forward(chain, joints), expected, atol=1e-12)


def test_pr2_arms_are_the_srdf_chains_in_order(pr2: Robot):
    right = pr2.manipulator("rightarm")
    assert right.joints == (
        "r_shoulder_pan_joint",
        "r_shoulder_lift_joint",
        "r_upper_arm_roll_joint",
        "r_elbow_flex_joint",
        "r_forearm_roll_joint",
        "r_wrist_flex_joint",
        "r_wrist_roll_joint",
    )
    assert pr2.manipulator("right_arm").tip == "r_wrist_roll_link"  # the SRDF's own chain tip
    # Zero joints: the tool frame sits in front of the right shoulder.
    pose = pr2.forward(right, np.zeros(7))
    assert np.allclose(pose[:3, :3], np.eye(3)) and pose[0, 3] > 0.8 and pose[1, 3] < 0


def test_root_to_tip_pairs_and_other_frames(pr2: Robot):
    pair = pr2.manipulator("torso_lift_link:r_wrist_roll_link")
    assert len(pair.joints) == 7
    right = pr2.manipulator("rightarm")
    elbow = pr2.forward(right, np.zeros(7), frame="r_elbow_flex_link")
    assert elbow.shape == (4, 4)


def test_bad_requests_name_the_field(pr2: Robot):
    with pytest.raises(NotFound, match="rightarm") as info:
        pr2.manipulator("rihgtarm")
    assert "leftarm" in info.value.message
    with pytest.raises(InputError) as bad:
        pr2.configuration(pr2.manipulator("rightarm"), np.zeros(6))
    assert bad.value.field == "joints" and "7 joints" in bad.value.message
    with pytest.raises(InputError, match="frame"):
        pr2.forward(pr2.manipulator("rightarm"), np.zeros(7), frame="nowhere")
