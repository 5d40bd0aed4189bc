"""Robot models for the kinematics service: a Pinocchio model plus named manipulators.

Manipulators come from the SRDF's groups (a ``<chain>`` or a list of ``<joint>``s); the tip is
the link an ``<end_effector>`` names for that group, else the chain's tip link. A robot with
no groups gets ``arm``: the longest serial chain from the root. A dataset may add or rename
manipulators in ``/manipulators`` (JSON: ``{"rightarm": {"group": "right_arm", "tip":
"r_gripper_tool_frame"}}``), and any ``"root_link:tip_link"`` pair can be asked for by name.
"""

from __future__ import annotations

import json
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from chain import Chain

from brass.errors import InputError, NotFound

__all__ = ["Manipulator", "Robot"]


class ManipulatorNotFound(NotFound):
    pass


@dataclass(frozen=True)
class Manipulator:
    name: str
    joints: tuple[str, ...]
    joint_ids: tuple[int, ...]
    tip: str
    tip_frame: int


class Robot:
    def __init__(
        self,
        urdf: str,
        srdf: str | None = None,
        package_dirs: list[str] | None = None,
        manipulators: dict[str, Any] | None = None,
    ) -> None:
        self.model = pin.buildModelFromUrdf(urdf)
        self.data = self.model.createData()
        # Scratch space for forward(), one per thread: creating it per call cost more than
        # the kinematics (~150 us for the PR2). It holds nothing between calls that matters.
        self._scratch = threading.local()
        self.name = self.model.name
        self.package_dirs = package_dirs or []
        groups, effectors = _read_srdf(srdf) if srdf else ({}, {})
        self.manipulators: dict[str, Manipulator] = {}
        for group, spec in groups.items():
            found = self._from_group(group, spec, effectors.get(group))
            if found is not None:
                self.manipulators[group] = found
        if not self.manipulators:
            self.manipulators["arm"] = self._longest_chain("arm")
        self.chains: dict[str, Chain] = {}
        for alias, override in (manipulators or {}).items():
            base = self.manipulators.get(override.get("group", alias))
            if base is None:
                raise ValueError(f"/manipulators: {alias!r} names unknown group {override!r}")
            tip = override.get("tip", base.tip)
            self.manipulators[alias] = Manipulator(
                alias, base.joints, base.joint_ids, tip, self._frame(tip)
            )
        # Built once, at startup: read-only afterwards, so calls share them safely.
        for name, manipulator in self.manipulators.items():
            self.chains[name] = self._build_chain(manipulator)

    # --- building manipulators ---------------------------------------------------------------

    def _frame(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise ValueError(f"robot {self.name} has no link or frame {name!r}")
        return int(self.model.getFrameId(name))

    def _chain(self, name: str, base: str, tip: str) -> Manipulator:
        base_joint = self.model.frames[self._frame(base)].parentJoint
        joint = self.model.frames[self._frame(tip)].parentJoint
        path = []
        while joint != base_joint:
            if joint == 0:
                raise ValueError(f"{tip!r} is not below {base!r} in robot {self.name}")
            if self.model.joints[joint].nq > 0:
                path.append(joint)
            joint = self.model.parents[joint]
        path.reverse()
        names = tuple(self.model.names[j] for j in path)
        return Manipulator(name, names, tuple(path), tip, self._frame(tip))

    def _from_group(
        self, group: str, spec: dict[str, Any], effector: str | None
    ) -> Manipulator | None:
        if "chain" in spec:
            base, tip = spec["chain"]
            chain = self._chain(group, base, tip)
            tip = effector or tip
            return Manipulator(group, chain.joints, chain.joint_ids, tip, self._frame(tip))
        ids = [
            self.model.getJointId(j) for j in spec.get("joints", []) if self.model.existJointName(j)
        ]
        ids = [j for j in ids if self.model.joints[j].nq > 0]
        if not ids:
            return None
        if effector is None:
            body = [f for f in self.model.frames if f.parentJoint == ids[-1]]
            effector = body[-1].name if body else self.model.names[ids[-1]]
        return Manipulator(
            group,
            tuple(self.model.names[j] for j in ids),
            tuple(ids),
            effector,
            self._frame(effector),
        )

    def _longest_chain(self, name: str) -> Manipulator:
        def depth(joint: int) -> int:
            return 0 if joint == 0 else 1 + depth(self.model.parents[joint])

        frames = [f for f in self.model.frames if f.type == pin.FrameType.BODY]
        deepest = max(depth(f.parentJoint) for f in frames)
        tip = [f for f in frames if depth(f.parentJoint) == deepest][-1].name
        root = (
            self.model.frames[0].name
            if self.model.frames[0].type == pin.FrameType.BODY
            else frames[0].name
        )
        return self._chain(name, root, tip)

    def _build_chain(self, manipulator: Manipulator) -> Chain:
        chain = Chain(self.model, manipulator.joint_ids, manipulator.tip)
        names = tuple(chain.model.names[1:])
        if names != manipulator.joints:
            raise ValueError(
                f"{manipulator.name}: joints {manipulator.joints} are not in tree order"
            )
        return chain

    # --- queries ---------------------------------------------------------------------------

    def chain(self, name: str) -> tuple[Manipulator, Chain]:
        """A manipulator by name (or ``root:tip``) and its kinematic chain."""
        manipulator = self.manipulator(name)
        chain = self.chains.get(manipulator.name)
        return manipulator, chain if chain is not None else self._build_chain(manipulator)

    def describe(self) -> dict[str, Any]:
        """The robot's joints, manipulators and frames, for clients to build a UI from."""
        model = self.model
        joints = []
        for j in range(1, model.njoints):
            joint = model.joints[j]
            if joint.nv != 1:
                continue
            continuous = joint.nq == 2
            joints.append(
                {
                    "name": model.names[j],
                    "type": "continuous"
                    if continuous
                    else joint.shortname().replace("JointModel", ""),
                    "lower": None if continuous else float(model.lowerPositionLimit[joint.idx_q]),
                    "upper": None if continuous else float(model.upperPositionLimit[joint.idx_q]),
                    "velocity": float(model.velocityLimit[joint.idx_v]),
                }
            )
        return {
            "name": self.name,
            "joints": joints,
            "manipulators": [
                {"name": m.name, "joints": list(m.joints), "tip": m.tip}
                for m in self.manipulators.values()
            ],
            "frames": [f.name for f in model.frames],
        }

    def manipulator(self, name: str) -> Manipulator:
        found = self.manipulators.get(name)
        if found is not None:
            return found
        if ":" in name:
            base, _, tip = name.partition(":")
            try:
                return self._chain(name, base, tip)
            except ValueError as exc:
                raise ManipulatorNotFound(str(exc), field="manipulator") from None
        raise ManipulatorNotFound(
            f"robot {self.name} has no manipulator {name!r}; its manipulators are "
            + ", ".join(sorted(self.manipulators))
            + " (or ask for 'root_link:tip_link')",
            field="manipulator",
            manipulators=sorted(self.manipulators),
        )

    def configuration(self, manipulator: Manipulator, joints: np.ndarray) -> np.ndarray:
        """The full configuration: ``joints`` on the manipulator, every other joint at zero."""
        if joints.shape != (len(manipulator.joint_ids),):
            raise InputError(
                "joints",
                f"{manipulator.name} has {len(manipulator.joint_ids)} joints "
                f"({', '.join(manipulator.joints)}), got {joints.size} values",
            )
        q = pin.neutral(self.model)
        for joint_id, angle in zip(manipulator.joint_ids, joints, strict=True):
            joint = self.model.joints[joint_id]
            if joint.nq == 2:  # a continuous joint is stored as (cos, sin)
                q[joint.idx_q : joint.idx_q + 2] = (np.cos(angle), np.sin(angle))
            else:
                q[joint.idx_q] = angle
        return q

    def forward(
        self, manipulator: Manipulator, joints: np.ndarray, frame: str | None = None
    ) -> np.ndarray:
        """The 4x4 pose of the tip (or ``frame``) in the robot's root frame."""
        frame_id = manipulator.tip_frame if frame is None else self._query_frame(frame)
        q = self.configuration(manipulator, joints)
        data = getattr(self._scratch, "data", None)
        if data is None:
            data = self._scratch.data = self.model.createData()
        pin.forwardKinematics(self.model, data, q)
        return np.array(pin.updateFramePlacement(self.model, data, frame_id).homogeneous)

    def _query_frame(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise InputError("frame", f"robot {self.name} has no frame {name!r}")
        return int(self.model.getFrameId(name))


def _read_srdf(path: str) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    root = ET.parse(path).getroot()
    groups: dict[str, dict[str, Any]] = {}
    for group in root.iter("group"):
        name = group.get("name")
        if not name or groups.get(name):
            continue
        chain = group.find("chain")
        if chain is not None:
            groups[name] = {"chain": (chain.get("base_link"), chain.get("tip_link"))}
        else:
            joints = [j.get("name") for j in group.findall("joint") if j.get("name")]
            if joints:
                groups[name] = {"joints": joints}
    effectors: dict[str, str] = {}
    for effector in root.iter("end_effector"):
        link = effector.get("parent_link")
        for key in ("parent_group", "group"):
            group_name = effector.get(key)
            if link and group_name in groups and group_name not in effectors:
                effectors[group_name] = link
    return groups, effectors


def load_overrides(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text())
    return data
