"""A test service with several outputs, a pose output, and an error of its own choosing."""

from __future__ import annotations

import numpy as np

from brass import Float, Pose, Service, String, input, output
from brass.errors import Conflict


class Split(Service):
    @input(Float, "x")
    @output(Float, "double", doc="twice the input")
    @output(Float, "half")
    def split(self, x: float) -> dict[str, float]:
        return {"half": x / 2, "double": x * 2}

    @output(Pose, "pose")
    def identity(self) -> np.ndarray:
        return np.eye(4)

    @input(String, "name")
    def claim(self, name: str) -> None:
        """Refuse, as a service may on purpose: the name is taken (409)."""
        raise Conflict(f"{name} is taken", name=name)
