"""``example/Kinematics``: forward kinematics with Pinocchio, from a bound robot dataset."""

from __future__ import annotations

from typing import Any

import numpy as np
from robot import Robot, load_overrides

from brass import Float, Optional, Pose, Service, String, data_resource, input, output, startup


@data_resource("robot", type="binary")
class Kinematics(Service):
    """Kinematics of the robot in the bound ``robot`` dataset (URDF at ``/model``, SRDF at
    ``/srdf``). Poses are 4x4 transforms in the robot's root frame, in metres."""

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

    @input(String, "manipulator", doc="a manipulator of the robot (see the dataset's SRDF)")
    @input(Float[...], "joints", doc="joint values of the manipulator, in chain order (rad, m)")
    @input(Optional[String], "frame", doc="another frame to give the pose of", default=None)
    @output(Pose, "pose", doc="the tip's pose in the robot's root frame")
    def forwardKinematics(
        self, manipulator: str, joints: np.ndarray, frame: str | None = None
    ) -> Any:
        """Pose of the manipulator's tip for the given joint values; other joints at zero."""
        chain = self.robot.manipulator(manipulator)
        return self.robot.forward(chain, joints, frame)
