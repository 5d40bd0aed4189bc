"""The echo and the forward kinematics as a BentoML 1.4 service with 2 workers:
``bentoml serve bento_service:Peer --port P`` (run from this folder)."""

from __future__ import annotations

from typing import Any

import bentoml
from fk import RightArm


@bentoml.service(workers=2, traffic={"timeout": 60})
class Peer:
    def __init__(self) -> None:
        self.arm = RightArm()

    @bentoml.api
    def echo(self, value: Any) -> Any:
        return {"value": value}

    @bentoml.api
    def forwardKinematics(self, manipulator: str, joints: list[float]) -> Any:
        return {"pose": self.arm.pose(joints)}
