"""The kinematics service's robot models: FK equals Pinocchio's own, manipulators by name."""

from __future__ import annotations

import importlib.util
import sys
import time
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


@pytest.mark.parametrize(
    ("robot_name", "manipulator"),
    [
        ("PR2", "rightarm"),
        ("PR2", "leftarm"),
        ("Panda", "arm"),
        ("UR5", "arm"),
    ],
)
def test_batched_fk_equals_single_fk(robot_name, manipulator):
    robot = _robot(robot_name)
    chain_spec, chain = robot.chain(manipulator)
    values = np.random.default_rng(3).uniform(
        chain.sample_lower, chain.sample_upper, (200, chain.size)
    )
    batch = chain.forward_batch(values)
    for pose, row in zip(batch, values, strict=True):
        assert np.allclose(pose, robot.forward(chain_spec, row), atol=1e-12)


@pytest.mark.parametrize(
    ("robot_name", "manipulator"),
    [
        ("PR2", "rightarm"),
        ("Panda", "arm"),
        ("UR5", "arm"),
    ],
)
def test_ik_solutions_reach_the_target_within_limits(robot_name, manipulator):
    robot = _robot(robot_name)
    _, chain = robot.chain(manipulator)
    rng = np.random.default_rng(11)
    solved = 0
    for _ in range(60):
        target = chain.forward(rng.uniform(chain.sample_lower, chain.sample_upper))
        result = chain.inverse(target, None, 1e-5, 1e-5, 0.05, rng)
        assert chain.within_limits(result.joints)
        if result.success:
            solved += 1
            reached = chain.forward(result.joints)
            assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) <= 1e-5
            assert np.linalg.norm(pin.log3(reached[:3, :3].T @ target[:3, :3])) <= 1e-5
    assert solved >= 58


def test_unreachable_targets_fail_promptly():
    robot = _robot("Panda")
    _, chain = robot.chain("arm")
    far = np.eye(4)
    far[:3, 3] = (3.0, 0.0, 0.5)  # well beyond the arm's reach
    began = time.perf_counter()
    result = chain.inverse(far, None, 1e-5, 1e-5, 0.01, np.random.default_rng(0))
    assert time.perf_counter() - began < 0.05
    assert not result.success and result.position_error > 1.0
    assert chain.within_limits(result.joints)


def test_ik_bounded_by_restarts_depends_on_its_seed_not_the_clock():
    robot = _robot("Panda")
    _, chain = robot.chain("arm")
    far = np.eye(4)
    far[:3, 3] = (3.0, 0.0, 0.5)  # never solved: every restart is used
    used = np.random.default_rng(0)
    result = chain.inverse(far, None, 1e-5, 1e-5, 10.0, used, max_restarts=3)
    assert not result.success
    # Three restarts drew three random starts from the generator, and no more.
    expected = np.random.default_rng(0)
    for _ in range(3):
        expected.uniform(chain.sample_lower, chain.sample_upper)
    assert used.bit_generator.state == expected.bit_generator.state
    rng = np.random.default_rng(5)
    targets = [chain.forward(rng.uniform(chain.sample_lower, chain.sample_upper)) for _ in range(5)]
    runs = [
        [
            chain.inverse(
                t, None, 1e-5, 1e-5, 5.0, np.random.default_rng(i), max_restarts=10
            ).joints
            for i, t in enumerate(targets)
        ]
        for _ in range(2)
    ]
    assert all(np.array_equal(a, b) for a, b in zip(*runs, strict=True))


def test_whole_turns_bring_a_solution_nearest_the_reference_with_the_same_pose():
    """A UR5's joints span two turns each way (its elbow one): a configuration a turn or two
    away on several joints comes back within half a turn of the reference where the limits
    allow, the elbow stays, and the tip does not move."""
    robot = _robot("UR5")
    _, chain = robot.chain("arm")
    assert chain.revolute.all()
    rng = np.random.default_rng(3)
    for _ in range(20):
        reference = rng.uniform(-np.pi, np.pi, chain.size)
        values = np.clip(
            reference
            + rng.uniform(-0.5, 0.5, chain.size)
            + 2 * np.pi * rng.integers(-1, 2, chain.size),
            chain.lower,
            chain.upper,
        )
        turned = chain.nearest_turns(values, reference)
        assert chain.within_limits(turned)
        np.testing.assert_allclose(chain.forward(turned), chain.forward(values), atol=1e-9)
        steps = np.abs(turned - reference)
        wide = chain.upper - chain.lower >= 4 * np.pi - 1e-9
        assert (steps[wide] <= np.pi + 1e-9).all()
        # Each joint moved by whole turns only, and never farther from the reference.
        turns = (turned - values) / (2 * np.pi)
        np.testing.assert_allclose(turns, np.round(turns), atol=1e-9)
        assert (steps <= np.abs(values - reference) + 1e-9).all()
    # Prismatic joints are never turned.
    _, point = Robot(str(recipe.HERE / "planar" / "PointRobot.urdf")).chain("arm")
    assert not point.revolute.any()
    np.testing.assert_array_equal(
        point.nearest_turns(np.full(point.size, 0.3), np.full(point.size, 7.0)),
        np.full(point.size, 0.3),
    )


def test_position_only_ik_ignores_orientation():
    robot = _robot("Panda")
    _, chain = robot.chain("arm")
    target = chain.forward(chain.middle + 0.3)
    target[:3, :3] = np.eye(3)  # an orientation the arm cannot have there
    result = chain.inverse(
        target, None, 1e-5, 1e-5, 0.05, np.random.default_rng(0), position_only=True
    )
    assert result.success
    assert np.linalg.norm(chain.forward(result.joints)[:3, 3] - target[:3, 3]) <= 1e-5


def test_jacobian_matches_finite_differences():
    robot = _robot("PR2")
    _, chain = robot.chain("rightarm")
    values = np.array([0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3])
    jacobian = chain.jacobian(values)
    step = 1e-7
    for column in range(chain.size):
        moved = values.copy()
        moved[column] += step
        before, after = chain.forward(values), chain.forward(moved)
        linear = (after[:3, 3] - before[:3, 3]) / step
        angular = pin.log3(after[:3, :3] @ before[:3, :3].T) / step
        assert np.allclose(jacobian[:3, column], linear, atol=1e-5)
        assert np.allclose(jacobian[3:, column], angular, atol=1e-5)
