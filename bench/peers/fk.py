"""The forward kinematics every peer serves: the PR2's right arm tip pose with Pinocchio, from
the URDF in ``BRASS_PEER_URDF`` (the ``robots/PR2`` dataset's model), as Brass computes it."""

from __future__ import annotations

import os

import numpy as np
import pinocchio as pin

ARM = [
    "r_shoulder_pan_joint",
    "r_shoulder_lift_joint",
    "r_upper_arm_roll_joint",
    "r_elbow_flex_joint",
    "r_forearm_roll_joint",
    "r_wrist_flex_joint",
    "r_wrist_roll_joint",
]
TIP = "r_gripper_tool_frame"


class RightArm:
    def __init__(self, urdf: str | None = None) -> None:
        self.model = pin.buildModelFromUrdf(urdf or os.environ["BRASS_PEER_URDF"])
        self.data = self.model.createData()
        self.slots = [self.model.joints[self.model.getJointId(n)].idx_q for n in ARM]
        self.tip = self.model.getFrameId(TIP)
        self.q = pin.neutral(self.model)

    def pose(self, joints: list[float]) -> list[list[float]]:
        q = self.q.copy()
        q[self.slots] = np.asarray(joints, dtype=float)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.tip].homogeneous.tolist()
