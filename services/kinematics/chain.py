"""One manipulator as a kinematic chain: forward kinematics (single and batched), Jacobians,
and inverse kinematics.

The chain is a Pinocchio model reduced to the manipulator's joints (every other joint locked
at its neutral value), so a configuration is exactly the manipulator's joint values.
Continuous joints take an angle (Pinocchio stores them as cos, sin). Poses are in the robot's
root frame.

Inverse kinematics is Levenberg-Marquardt on the 6-D pose error (position, and the rotation
vector of R_target R^T, both in the root frame) with the damping proportional to the squared
error, steps capped in size and clamped to the joint limits (a joint pressed against its limit
is taken out of the step). It starts from the seed; a start that stalls (its squared error did
not halve in 6 steps) gives way to a random configuration within the limits, until the
tolerances are met or the time is up. (Searching 32 random starts in lockstep with
numpy-batched FK was tried: twice the mean time for no more success.)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

__all__ = ["Chain", "IKResult"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_EYE6 = np.eye(6)
_EYE3 = np.eye(3)
# Solver constants, tuned on Panda and the PR2 arm with bench/ik.py.
_DAMPING = 1e-2  # LM damping: lambda = _DAMPING * |e|^2
_MAX_STEP_RAD = 1.0  # the largest change of one joint in one iteration
_STALL_WINDOW = 6  # restart when the error did not fall to _STALL_RATIO of itself in 6 steps
_STALL_RATIO = 0.5
_MAX_ITERATIONS = 100  # per start


@dataclass(frozen=True)
class IKResult:
    joints: np.ndarray
    success: bool
    position_error: float
    orientation_error: float
    iterations: int


def _skew(axis: np.ndarray) -> np.ndarray:
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class Chain:
    def __init__(self, model: pin.Model, joint_ids: tuple[int, ...], tip: str) -> None:
        locked = [j for j in range(1, model.njoints) if j not in joint_ids]
        self.model = pin.buildReducedModel(model, locked, pin.neutral(model))
        self.frame = int(self.model.getFrameId(tip))
        joints = [self.model.joints[j] for j in range(1, self.model.njoints)]
        if any(j.nv != 1 for j in joints):
            raise ValueError("a manipulator's joints must each have one degree of freedom")
        self.size = len(joints)
        self.idx_q = np.array([j.idx_q for j in joints])
        self.continuous = np.array([j.nq == 2 for j in joints])
        self.has_continuous = bool(self.continuous.any())
        if not self.has_continuous and list(self.idx_q) != list(range(self.size)):
            raise ValueError("unexpected configuration layout of the reduced model")
        lower = np.array([self.model.lowerPositionLimit[i] for i in self.idx_q])
        upper = np.array([self.model.upperPositionLimit[i] for i in self.idx_q])
        self.lower = np.where(self.continuous, -np.inf, lower)
        self.upper = np.where(self.continuous, np.inf, upper)
        # Where random restarts draw from: continuous joints over one turn.
        self.sample_lower = np.where(self.continuous, -np.pi, self.lower)
        self.sample_upper = np.where(self.continuous, np.pi, self.upper)
        self.middle = (self.sample_lower + self.sample_upper) / 2
        self._build_batch_chain()
        self.revolute = np.zeros(self.size, dtype=bool)
        for _, kind, _, column in self._steps:
            self.revolute[column] = kind == "R"

    # --- configurations -----------------------------------------------------------------

    def q(self, values: np.ndarray) -> np.ndarray:
        if not self.has_continuous:
            return values
        q = np.empty(self.model.nq)
        plain = ~self.continuous
        q[self.idx_q[plain]] = values[plain]
        if self.continuous.any():
            angles = values[self.continuous]
            q[self.idx_q[self.continuous]] = np.cos(angles)
            q[self.idx_q[self.continuous] + 1] = np.sin(angles)
        return q

    def nearest_turns(self, values: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """``values`` with each revolute joint turned by whole turns to the value nearest
        ``reference`` within its limits: the same placement of every link. (A UR5's joints
        span two turns each way, so an IK solution may lie turns away from where it starts.)"""
        out = np.array(values, dtype=float)
        for i in np.flatnonzero(self.revolute):
            base = out[i] + 2 * math.pi * round((reference[i] - out[i]) / (2 * math.pi))
            options = [out[i]] + [base + 2 * math.pi * turn for turn in (0, -1, 1)]
            inside = [v for v in options if self.lower[i] - 1e-9 <= v <= self.upper[i] + 1e-9]
            out[i] = min(inside, key=lambda v: abs(v - reference[i]))
        return out

    def within_limits(self, values: np.ndarray, slack: float = 1e-9) -> bool:
        return bool(np.all(values >= self.lower - slack) and np.all(values <= self.upper + slack))

    # --- forward kinematics ---------------------------------------------------------------

    def forward(self, values: np.ndarray) -> np.ndarray:
        data = self.model.createData()  # per call: nothing persists between calls
        pin.forwardKinematics(self.model, data, self.q(values))
        return np.array(pin.updateFramePlacement(self.model, data, self.frame).homogeneous)

    def _build_batch_chain(self) -> None:
        """Placements and axes along the path to the tip, for numpy batched FK."""
        frame = self.model.frames[self.frame]
        path = []
        joint = frame.parentJoint
        while joint != 0:
            path.append(joint)
            joint = self.model.parents[joint]
        data = self.model.createData()
        self._steps = []
        for joint in reversed(path):
            placement = self.model.jointPlacements[joint].homogeneous
            probe = pin.neutral(self.model)
            model_joint = self.model.joints[joint]
            column = joint - 1
            if model_joint.nq == 2:
                probe[model_joint.idx_q : model_joint.idx_q + 2] = (0.0, 1.0)  # +90 degrees
            else:
                probe[model_joint.idx_q] = 0.5
            pin.forwardKinematics(self.model, data, probe)
            motion = _placement_inverse(placement) @ data.liMi[joint].homogeneous
            if np.linalg.norm(motion[:3, 3]) > 1e-9:  # prismatic: translation along the axis
                axis = motion[:3, 3] / np.linalg.norm(motion[:3, 3])
                self._steps.append((placement, "P", axis, column))
            else:
                axis = pin.log3(motion[:3, :3])
                axis /= np.linalg.norm(axis)
                self._steps.append((placement, "R", axis, column))
        self._tip_placement = frame.placement.homogeneous

    def forward_batch(self, values: np.ndarray) -> np.ndarray:
        """Tip poses for N configurations (N x size) at once: N x 4 x 4 (numpy; Pinocchio
        has no batched FK in Python). Built from the model's placements and axes, and tested
        equal to Pinocchio's FK."""
        count = values.shape[0]
        poses = np.broadcast_to(np.eye(4), (count, 4, 4)).copy()
        for placement, kind, axis, column in self._steps:
            poses = poses @ placement
            angle = values[:, column]
            if kind == "R":
                skew = _skew(axis)
                rotation = (
                    _EYE3
                    + np.sin(angle)[:, None, None] * skew
                    + (1 - np.cos(angle))[:, None, None] * (skew @ skew)
                )
                poses[:, :3, :3] = poses[:, :3, :3] @ rotation
            else:
                poses[:, :3, 3] += poses[:, :3, :3] @ axis * angle[:, None]
        return poses @ self._tip_placement

    def jacobian(self, values: np.ndarray) -> np.ndarray:
        """6 x size: rows vx vy vz wx wy wz of the tip, in the root frame's axes."""
        data = self.model.createData()
        return np.array(
            pin.computeFrameJacobian(self.model, data, self.q(values), self.frame, _LWA)
        )

    # --- inverse kinematics ---------------------------------------------------------------

    def inverse(
        self,
        target: np.ndarray,
        seed: np.ndarray | None,
        position_tolerance: float,
        orientation_tolerance: float,
        timeout_s: float,
        rng: np.random.Generator,
        position_only: bool = False,
        max_restarts: int | None = None,
    ) -> IKResult:
        """Joint values that put the tip at ``target``; the best found if time runs out.
        ``max_restarts`` also bounds the random restarts: with a ``timeout_s`` that does not
        come first, the answer depends on ``rng`` alone, not on the machine's speed."""
        deadline = time.perf_counter() + timeout_s
        tolerances = (position_tolerance, orientation_tolerance)
        start = np.clip(self.middle if seed is None else seed, self.lower, self.upper)
        found, best = self._from_seed(target, start, tolerances, deadline, position_only)
        restarts = 0
        while found is None and time.perf_counter() < deadline:
            if max_restarts is not None and restarts >= max_restarts:
                break
            restarts += 1
            # Stalled: start again from a random configuration within the limits.
            restart = rng.uniform(self.sample_lower, self.sample_upper)
            found, again = self._from_seed(target, restart, tolerances, deadline, position_only)
            if again[1] + again[2] < best[1] + best[2]:
                best = again
        if found is not None:
            return found
        values, p_err, o_err, iterations = best
        return self._result(values, False, p_err, o_err, iterations)

    def _from_seed(
        self,
        target: np.ndarray,
        values: np.ndarray,
        tolerances: tuple[float, float],
        deadline: float,
        position_only: bool,
    ) -> tuple[IKResult | None, tuple[np.ndarray, float, float, int]]:
        """LM from one start (Pinocchio's FK and Jacobian) until it converges or stalls."""
        data = self.model.createData()
        model, frame, lower, upper = self.model, self.frame, self.lower, self.upper
        rotation_target, position_target = target[:3, :3], target[:3, 3]
        rows = 3 if position_only else 6
        eye = _EYE6[:rows, :rows]
        best = (values, np.inf, np.inf, 0)
        history: list[float] = []
        error = np.empty(rows)
        at_limit = False  # whether the last step was clamped: only then look for pressed joints
        continuous = self.has_continuous
        for step in range(_MAX_ITERATIONS):
            q = self.q(values) if continuous else values
            jacobian = pin.computeFrameJacobian(model, data, q, frame, _LWA)
            placement = pin.updateFramePlacement(model, data, frame)
            error[:3] = position_target - placement.translation
            p_err = math.sqrt(error[:3] @ error[:3])
            if position_only:
                o_err = 0.0
            else:
                error[3:] = pin.log3(rotation_target @ placement.rotation.T)
                o_err = math.sqrt(error[3:] @ error[3:])
            if p_err + o_err < best[1] + best[2]:
                best = (values, p_err, o_err, step + 1)
            if p_err <= tolerances[0] and o_err <= tolerances[1]:
                return self._result(values, True, p_err, o_err, step + 1), best
            squared = p_err * p_err + o_err * o_err
            history.append(squared)
            if step >= _STALL_WINDOW and squared > _STALL_RATIO * history[step - _STALL_WINDOW]:
                break
            if time.perf_counter() > deadline:
                break
            jac = jacobian[:rows]
            delta = _step(jac, error, _DAMPING * squared + 1e-12, eye)
            if at_limit:
                pressed = ((values <= lower) & (delta < 0)) | ((values >= upper) & (delta > 0))
                if pressed.any():
                    delta = _step(jac * ~pressed, error, _DAMPING * squared + 1e-12, eye)
            largest = float(np.abs(delta).max())
            if largest > _MAX_STEP_RAD:
                delta *= _MAX_STEP_RAD / largest
            moved = values + delta
            values = np.minimum(np.maximum(moved, lower), upper)
            at_limit = not np.array_equal(values, moved)
        return None, best

    def _result(
        self, values: np.ndarray, ok: bool, p_err: float, o_err: float, iterations: int
    ) -> IKResult:
        wrapped = np.where(self.continuous, np.angle(np.exp(1j * values)), values)
        return IKResult(wrapped, ok, p_err, o_err, iterations)


def _step(jac: np.ndarray, error: np.ndarray, damping: float, eye: np.ndarray) -> np.ndarray:
    """Damped least squares, J^T (J J^T + damping I)^-1 e, by LAPACK's Cholesky solver (numpy's
    general solver costs five times more on a 6 x 6 system)."""
    _, solved, info = dposv(jac @ jac.T + damping * eye, error)
    if info:  # not positive definite: cannot happen with damping > 0, but be safe
        solved = np.linalg.lstsq(jac @ jac.T + damping * eye, error, rcond=None)[0]
    return jac.T @ solved


def _placement_inverse(matrix: np.ndarray) -> np.ndarray:
    inverse = np.eye(4)
    inverse[:3, :3] = matrix[:3, :3].T
    inverse[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return inverse
