"""A point-cloud filter and consumers, for ``bench/pipelines.py``."""

from __future__ import annotations

import numpy as np

from brass import (
    Array,
    Float,
    List,
    Optional,
    PointCloud,
    Pose,
    Record,
    Service,
    String,
    input,
    output,
)

#: As ``services/trajopt`` declares it, so a pipeline may feed one to the other.
Obstacle = Record(
    "Obstacle",
    type=String,
    pose=Pose,
    size=Optional[Float[3]],
    radius=Optional[Float],
    length=Optional[Float],
    vertices=Optional[Float[None, 3]],
    faces=Optional[Array("int64", (None, 3))],
)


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

    @input(PointCloud, "cloud")
    @input(Float[3], "centre", doc="where the object is")
    @input(Float, "radius", doc="keep the points this close to the centre")
    @output(List[Obstacle], "obstacles", doc="the kept points as one mesh obstacle")
    def obstacle(self, cloud: np.ndarray, centre: np.ndarray, radius: float) -> list[dict]:
        """Crop a scene's cloud to the object around ``centre``, as a Trajopt obstacle (its
        points' convex hull)."""
        kept = cloud[np.linalg.norm(cloud - centre, axis=1) <= radius]
        return [{"type": "mesh", "pose": np.eye(4), "vertices": kept}]
