"""``example/Kinematics``: forward and inverse kinematics with Pinocchio, from a robot dataset."""

from __future__ import annotations

from typing import Any

import numpy as np
from chain import Chain, IKResult
from robot import Robot, load_overrides

from brass import (
    Array,
    Bool,
    Float,
    Int,
    Optional,
    Pose,
    Service,
    String,
    Value,
    data_resource,
    input,
    output,
    startup,
)
from brass.errors import InputError

MODES = ("pose", "position")


@data_resource("robot", type="binary")
class Kinematics(Service):
    """Kinematics of the robot in the bound ``robot`` dataset (URDF at ``/model``, SRDF at
    ``/srdf``). Poses are 4x4 transforms in the robot's root frame, in metres; joint values
    are in radians (revolute) or metres (prismatic), in the manipulator's chain order."""

    @startup
    def load_robot(self) -> None:
        dataset = self.data_resources["robot"]
        srdf = dataset.root / "srdf"
        overrides = dataset.root / "manipulators"
        self.robot = Robot(
            dataset.get_file_path_for("/model"),
            str(srdf) if srdf.exists() else None,
            package_dirs=[str(dataset.root / "packages")],
            manipulators=load_overrides(overrides) if overrides.exists() else None,
        )

    @output(Value, "robot", doc="name, joints (limits, velocity), manipulators, frames")
    def describeRobot(self) -> dict[str, Any]:
        """The robot's joints, manipulators (joints in order, tip) and frames."""
        return self.robot.describe()

    @input(String, "manipulator", doc="a manipulator of the robot (see describeRobot)")
    @input(Float[...], "joints", doc="joint values of the manipulator, in chain order")
    @input(Optional[String], "frame", doc="another frame to give the pose of", default=None)
    @output(Pose, "pose", doc="the tip's (or frame's) pose in the robot's root frame")
    def forwardKinematics(
        self, manipulator: str, joints: np.ndarray, frame: str | None = None
    ) -> np.ndarray:
        """Pose of the manipulator's tip for the given joint values; other joints at zero."""
        chain = self.robot.manipulator(manipulator)
        return self.robot.forward(chain, joints, frame)

    @input(String, "manipulator")
    @input(Float[None, None], "joints", doc="N x k joint values, one configuration per row")
    @output(Float[None, 4, 4], "poses", doc="N x 4 x 4 tip poses")
    def forwardKinematicsBatch(self, manipulator: str, joints: np.ndarray) -> np.ndarray:
        """Tip poses of many configurations in one call (vectorised)."""
        _, chain = self.robot.chain(manipulator)
        _check_columns(joints, chain.size, manipulator)
        return chain.forward_batch(joints)

    @input(String, "manipulator")
    @input(Float[...], "joints")
    @output(Float[6, None], "jacobian", doc="6 x k: rows vx vy vz wx wy wz")
    def jacobian(self, manipulator: str, joints: np.ndarray) -> np.ndarray:
        """The geometric Jacobian of the tip: linear velocity of the tip's origin and angular
        velocity, both expressed in the root frame's axes (Pinocchio's LOCAL_WORLD_ALIGNED)."""
        manip, chain = self.robot.chain(manipulator)
        self.robot.configuration(manip, joints)  # checks the joint count
        return chain.jacobian(joints)

    @input(String, "manipulator")
    @input(Optional[Pose], "pose", doc="the target pose of the tip", default=None)
    @input(Optional[Float[3]], "position", doc="a 3-D target (mode 'position')", default=None)
    @input(Optional[Float[...]], "seed", doc="where to start (default: mid-limits)", default=None)
    @input(Float, "position_tolerance", doc="metres", default=1e-5)
    @input(Float, "orientation_tolerance", doc="radians", default=1e-5)
    @input(Float, "timeout_s", doc="time budget of the solve", default=0.005)
    @input(String, "mode", doc="'pose' (6-D) or 'position' (3-D)", default="pose")
    @input(Int, "random_seed", doc="seeds the random restarts", default=0)
    @output(Float[...], "joints", doc="the solution, within the joint limits (or the best found)")
    @output(Bool, "success", doc="whether the tolerances were met")
    @output(Float[2], "error", doc="position (m) and orientation (rad) residuals")
    def inverseKinematics(
        self,
        manipulator: str,
        pose: np.ndarray | None,
        position: np.ndarray | None,
        seed: np.ndarray | None,
        position_tolerance: float,
        orientation_tolerance: float,
        timeout_s: float,
        mode: str,
        random_seed: int,
    ) -> dict[str, Any]:
        """Joint values putting the tip at ``pose`` (or ``position``), within joint limits."""
        manip, chain = self.robot.chain(manipulator)
        target = _target(pose, position, mode)
        _check_solver(position_tolerance, orientation_tolerance, timeout_s)
        if seed is not None:
            self.robot.configuration(manip, seed)  # checks the count
        tolerances = (position_tolerance, orientation_tolerance)
        result = _solve(chain, target, seed, tolerances, timeout_s, mode, random_seed)
        return {
            "joints": result.joints,
            "success": result.success,
            "error": [result.position_error, result.orientation_error],
        }

    @input(String, "manipulator")
    @input(Float[None, 4, 4], "poses", doc="N x 4 x 4 target poses")
    @input(Optional[Float[None, None]], "seeds", doc="N x k starts", default=None)
    @input(Float, "position_tolerance", default=1e-5)
    @input(Float, "orientation_tolerance", default=1e-5)
    @input(Float, "timeout_s", doc="time budget of each solve", default=0.005)
    @input(String, "mode", default="pose")
    @input(Int, "random_seed", default=0)
    @output(Float[None, None], "joints", doc="N x k solutions")
    @output(Array("bool", (None,)), "success", doc="where the tolerances were met")
    @output(Float[None, 2], "error", doc="N x 2 residuals (m, rad)")
    def inverseKinematicsBatch(
        self,
        manipulator: str,
        poses: np.ndarray,
        seeds: np.ndarray | None,
        position_tolerance: float,
        orientation_tolerance: float,
        timeout_s: float,
        mode: str,
        random_seed: int,
    ) -> dict[str, Any]:
        """Many solves in one call; element i equals ``inverseKinematics`` on poses[i]."""
        _, chain = self.robot.chain(manipulator)
        _check_solver(position_tolerance, orientation_tolerance, timeout_s)
        if mode not in MODES:
            raise InputError("mode", f"must be one of {', '.join(MODES)}, not {mode!r}")
        if seeds is not None:
            _check_columns(seeds, chain.size, manipulator, "seeds")
            if len(seeds) != len(poses):
                raise InputError(
                    "seeds", f"needs one row per pose ({len(poses)}), got {len(seeds)}"
                )
        # Every target is checked before any is solved: a bad one fails the call at once.
        targets = [_target(pose, None, mode, field=f"poses[{i}]") for i, pose in enumerate(poses)]
        tolerances = (position_tolerance, orientation_tolerance)
        joints = np.empty((len(poses), chain.size))
        success = np.zeros(len(poses), dtype=bool)
        error = np.empty((len(poses), 2))
        for i, target in enumerate(targets):
            seed = None if seeds is None else seeds[i]
            result = _solve(chain, target, seed, tolerances, timeout_s, mode, random_seed)
            joints[i], success[i] = result.joints, result.success
            error[i] = (result.position_error, result.orientation_error)
        return {"joints": joints, "success": success, "error": error}


def _solve(
    chain: Chain,
    target: np.ndarray,
    seed: np.ndarray | None,
    tolerances: tuple[float, float],
    timeout_s: float,
    mode: str,
    random_seed: int,
) -> IKResult:
    """One solve, the same for the single and the batched method (the same seeded restarts)."""
    return chain.inverse(
        target,
        seed,
        *tolerances,
        timeout_s,
        np.random.default_rng(random_seed),
        position_only=mode == "position",
    )


def _check_columns(values: np.ndarray, size: int, manipulator: str, field: str = "joints") -> None:
    if values.shape[1] != size:
        raise InputError(field, f"{manipulator} has {size} joints, got rows of {values.shape[1]}")


def _check_solver(
    position_tolerance: float, orientation_tolerance: float, timeout_s: float
) -> None:
    if position_tolerance <= 0:
        raise InputError("position_tolerance", "must be positive")
    if orientation_tolerance <= 0:
        raise InputError("orientation_tolerance", "must be positive")
    if not 0 < timeout_s <= 10:
        raise InputError("timeout_s", "must be in (0, 10] seconds")


def _target(
    pose: np.ndarray | None, position: np.ndarray | None, mode: str, field: str = "pose"
) -> np.ndarray:
    if mode not in MODES:
        raise InputError("mode", f"must be one of {', '.join(MODES)}, not {mode!r}")
    if mode == "position" and position is not None:
        target = np.eye(4)
        target[:3, 3] = position
        return target
    if pose is None:
        raise InputError(field, "missing: give a pose (or, with mode='position', a position)")
    if mode == "pose":
        return Pose.coerce(pose, field)  # batched poses arrive as plain arrays: check each
    return pose
