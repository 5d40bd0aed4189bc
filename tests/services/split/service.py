"""A test service with several outputs and a pose output."""

from __future__ import annotations

import numpy as np

from brass import Float, Pose, Service, input, output


class Split(Service):
    @input(Float, "x")
    @output(Float, "double")
    @output(Float, "half")
    def split(self, x: float) -> dict[str, float]:
        return {"half": x / 2, "double": x * 2}

    @output(Pose, "pose")
    def identity(self) -> np.ndarray:
        return np.eye(4)
