"""A test service taking the kinds of input a web form can carry as files: an image, raw bytes,
an array, and plain fields."""

from __future__ import annotations

from typing import Any

import numpy as np

from brass import Bytes, Float, Image, Optional, PointCloud, Service, String, Value, input, output


class Media(Service):
    @input(Image, "image")
    @input(Bytes, "blob")
    @input(Optional(PointCloud), "points")
    @input(String, "label")
    @input(Float, "scale")
    @output(Value, "summary")
    def describe(
        self, image: np.ndarray, blob: bytes, points: np.ndarray | None, label: str, scale: float
    ) -> dict[str, Any]:
        return {
            "summary": {
                "image_shape": list(image.shape),
                "image_sum": int(image.astype(np.int64).sum()),
                "blob": blob.hex(),
                "points": None if points is None else points.tolist(),
                "label": label,
                "scaled": scale * 2,
            }
        }
