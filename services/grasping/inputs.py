"""The grasping service's records, shared input declarations and input checks."""

from __future__ import annotations

import math
from typing import Any

import analysis
import numpy as np
from shapely.geometry import Point
from shapely.geometry import Polygon as ShapelyPolygon

from brass import Array, Bool, Float, Int, List, Optional, Polygon, Record, String, input
from brass.errors import InputError

__all__ = [
    "MAX_CANDIDATES",
    "MAX_SAMPLES",
    "POSE_BATCH",
    "WEIGHTINGS",
    "Grasp",
    "Grasps",
    "PoseGraspRecord",
    "check_seed",
    "diameter_of",
    "non_negative",
    "one_of",
    "part",
    "shape_inputs",
]

Grasp = Record("Grasp", point=Float[2], edge=Int, angle=Float, quality=Float, eliminated=Bool)
#: Every candidate, as columns (row i is candidate i): compact in every format.
Grasps = Record(
    "Grasps",
    points=Float[None, 2],
    edges=Array("int64", (None,)),
    angles=Float[...],
    quality=Float[...],
    eliminated=Array("bool", (None,)),
)
PoseGraspRecord = Record(
    "PoseGrasp", direction=Float[2], point=Float[2], offset=Float, quality=Float
)
WEIGHTINGS = ("density", "mean")
POSE_BATCH = 100  # simulated samples per pymunk space (and per sub-call chunk)
MAX_CANDIDATES = 20000
MAX_SAMPLES = 200000


def part(
    polygon: np.ndarray, center_of_mass: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Counter-clockwise vertices, the centre of mass, and the input index of each vertex."""
    try:
        points, order = analysis.vertices_in_order(polygon)
    except ValueError as exc:
        field, reason = exc.args
        raise InputError(field, reason) from None
    shape = ShapelyPolygon(points)
    if center_of_mass is None:
        centroid = shape.centroid
        return points, np.array([centroid.x, centroid.y]), order
    if not np.isfinite(center_of_mass).all():
        raise InputError("center_of_mass", "must be finite")
    if not shape.buffer(1e-9 * diameter_of(points)).covers(Point(*center_of_mass)):
        raise InputError("center_of_mass", "must lie inside the part (or on its boundary)")
    return points, np.asarray(center_of_mass, dtype=float), order


def check_seed(seed: int, field: str = "seed") -> int:
    """A seed numpy takes: a whole number in [0, 2^63)."""
    if not 0 <= seed < 2**63:
        raise InputError(field, f"must be a whole number from 0 to 2^63 - 1, got {seed}")
    return seed


def one_of(value: str, choices: tuple[str, ...], field: str) -> str:
    if value not in choices:
        raise InputError(field, f"must be one of {', '.join(choices)}")
    return value


def non_negative(value: float, field: str) -> float:
    if not (math.isfinite(value) and value >= 0):
        raise InputError(field, f"must be a non-negative number, got {value}")
    return float(value)


def diameter_of(points: np.ndarray) -> float:
    """The part's diameter: its largest vertex-to-vertex distance (between hull vertices)."""
    hull = np.asarray(ShapelyPolygon(points).convex_hull.exterior.coords)[:-1]
    return float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=2)))


def shape_inputs(fn: Any) -> Any:
    """The inputs of the shape-uncertainty methods (one list for both)."""
    for decorator in reversed(_SHAPE_INPUTS):
        fn = decorator(fn)
    return fn


_SHAPE_INPUTS = [
    input(Polygon, "polygon", doc="the nominal part, N x 2 vertices"),
    input(Optional[Float[2]], "center_of_mass", doc="default: the centroid", default=None),
    input(Float, "vertex_std", doc="std of every vertex (isotropic Gaussian)", default=0.0),
    input(
        Optional[Float[...]],
        "vertex_stds",
        doc="one std per vertex (overrides vertex_std)",
        default=None,
    ),
    input(Float, "com_std", doc="std of the centre of mass", default=0.0),
    input(
        Bool,
        "relative",
        doc="stds and filter_distance as fractions of the part's "
        "maximum radius, gripper_width of its maximum diameter",
        default=False,
    ),
    input(Optional[Float], "gripper_width", doc="default: 25% of the diameter", default=None),
    input(Float, "friction", doc="jaw-part friction coefficient mu", default=0.7),
    input(Float, "filter_distance", doc="d_C of the polygon filter", default=0.0),
    input(Float, "density", doc="rho: candidate points per mean edge length", default=1.5),
    input(
        Optional[Float[...]],
        "approach_angles",
        doc="Phi, degrees (default 5 in [-15, 15])",
        default=None,
    ),
    input(List[Int], "perturbations", doc="the schedule M, e.g. [19, 81]", default=[100]),
    input(Float, "elimination", doc="R: fraction dropped after each set but the last", default=0.0),
    input(String, "weighting", doc="'density' (the paper's) or 'mean'", default="density"),
    input(
        String,
        "push_model",
        doc="'conservative_slip' (the paper's: zero-slip and conservative-slip pushes) or "
        "'zero_slip' (pushes that never slip)",
        default="conservative_slip",
    ),
    input(Int, "seed", default=0),
    input(Int, "workers", doc="jobs per perturbation set, spread over workers", default=1),
    input(
        Int,
        "spare",
        doc="copies of jobs launched to hedge slow workers (the first copy back is used; "
        "the answer is the same)",
        default=0,
    ),
]
