"""A point-cloud filter and a consumer, for ``bench/pipelines.py``."""

from __future__ import annotations

import numpy as np

from brass import Float, PointCloud, Service, input, output


class Cloud(Service):
    @input(PointCloud, "cloud")
    @input(Float, "radius", doc="keep the points this close to the origin")
    @output(PointCloud, "kept")
    def crop(self, cloud: np.ndarray, radius: float) -> np.ndarray:
        return cloud[np.linalg.norm(cloud, axis=1) <= radius]

    @input(PointCloud, "cloud")
    @output(Float[3], "centroid")
    def centroid(self, cloud: np.ndarray) -> np.ndarray:
        return cloud.mean(axis=0) if len(cloud) else np.zeros(3)
