"""Collision geometry of one manipulator among obstacles: signed distances with their gradients,
and a certified check of straight-line motions.

Each collision mesh is held three ways (``RobotGeometry``): as loaded (the raw triangles, for
coal's BVH distance), as its convex hull (one GJK query per pair: the broad phase) and as the
convex pieces of a decomposition (``decomposition.py``, shipped by the robot dataset). A pair's
signed distance is its hulls' unless the hulls come within ``REFINE_BELOW`` (or the gradient
threshold asked for) of each other, when it is the least over the pieces' pairs: tight on
concave links, at the price of the few pairs near contact. The optimiser gets one term per
pair of pieces near contact (each smooth, as TrajOpt treats compound shapes), not their
minimum, whose gradient jumps where the nearest pieces change. Every distance used is a lower
bound on the raw meshes' (hulls and pieces contain the raw surface), so proofs stay sound.
Whether a configuration is in collision at all is decided on the raw meshes: a start or goal
that only a piece's or hull's slack touches is free.

The optimiser's calls measure only the pairs whose boxes come near (``Scene.distances`` with
``within``); a link's swept volume is the hull of a few of its vertices at both ends, grown
to cover the rest (``SWEEP_VERTICES``).

Pinocchio's geometry models are reduced to the manipulator's joints (the rest of the robot is
fixed geometry); the pairs checked are the manipulator's links against every obstacle and
against every other link, less the pairs the SRDF disables and adjacent links (which touch
at their joint). Obstacles are added per call to clones of the models, so calls share
nothing mutable.

Signed distances ``sd`` come with coal's witness points and normal (from the link to the other
body); the gradient of ``sd`` in the joints is ``-n^T (J_a(p_a) - J_b(p_b))`` with the point
Jacobians of the witness points on the two bodies.
"""

from __future__ import annotations

import math
import operator
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any

import coal
import decomposition
import numpy as np
import pinocchio as pin
from scipy.spatial import ConvexHull

from brass.errors import InputError

__all__ = [
    "CollisionModel",
    "Distances",
    "RobotGeometry",
    "Scene",
    "disabled_pairs",
    "obstacle_geometry",
    "robot_geometry",
]

OBSTACLE_TYPES = ("box", "sphere", "cylinder", "mesh")
REFINE_BELOW = 0.05  # m: hulls nearer than this are measured by their pieces
BROAD_PHASE_PAIRS = 100  # pairs in a scene from which the optimiser's calls cull by boxes
SWEEP_VERTICES = 48  # vertices per link in swept volumes (grown by ~4 mm to cover the rest)
_SIGNED_BY_DEFAULT = bool(coal.DistanceRequest().enable_signed_distance)
_FRESH_GUESS = np.array(coal.DistanceRequest().cached_gjk_guess)  # a new request's warm start
_FRESH_SUPPORT = np.array(coal.DistanceRequest().cached_support_func_guess)
_MIN_DISTANCE = operator.attrgetter("min_distance")


@dataclass
class RobotGeometry:
    """A robot's collision geometry three ways; ``raw`` and ``hulls`` hold the same objects in
    the same order, ``pieces`` one or more per object (``piece_of``: the object's index)."""

    raw: pin.GeometryModel
    hulls: pin.GeometryModel
    pieces: pin.GeometryModel
    piece_of: list[int]
    undecomposed: list[str]  # objects whose meshes had no pieces shipped (their hull serves)


def robot_geometry(
    model: pin.Model,
    urdf: str,
    package_dirs: list[str],
    pieces: dict[str, list[np.ndarray]] | None = None,
) -> RobotGeometry:
    """The URDF's collision meshes as loaded, as convex hulls, and as the convex ``pieces``
    (by mesh key, ``decomposition.load``) where given."""
    raw = pin.buildGeomFromUrdf(model, urdf, pin.GeometryType.COLLISION, package_dirs=package_dirs)
    hulls, parts = pin.GeometryModel(), pin.GeometryModel()
    piece_of, undecomposed = [], []
    for index, obj in enumerate(raw.geometryObjects):
        shape = obj.geometry
        split: list[coal.CollisionGeometry] = []
        if isinstance(shape, coal.BVHModelBase):
            vertices, triangles = decomposition.mesh_arrays(shape)
            found = (pieces or {}).get(decomposition.mesh_key(vertices, triangles))
            if found is None:
                undecomposed.append(obj.name)
            elif len(found) > 1:
                split = [_hull(points) for points in found]
            hull = shape.clone()
            hull.buildConvexHull(True, "Qt")
            shape = hull.convex
        hulls.addGeometryObject(_placed(obj, obj.name, shape))
        for k, piece in enumerate(split or [shape]):
            parts.addGeometryObject(_placed(obj, f"{obj.name}#{k}", piece))
            piece_of.append(index)
    return RobotGeometry(raw, hulls, parts, piece_of, undecomposed)


def _placed(
    obj: pin.GeometryObject, name: str, shape: coal.CollisionGeometry
) -> pin.GeometryObject:
    return pin.GeometryObject(name, obj.parentJoint, obj.parentFrame, obj.placement, shape)


def _hull(points: np.ndarray) -> coal.ConvexBase:
    vector = coal.StdVec_Vec3s()
    vector.extend(list(np.asarray(points, dtype=float)))
    return coal.Convex.convexHull(vector, False, "Qt")


def _reduced(points: np.ndarray) -> tuple[np.ndarray, float]:
    """At most SWEEP_VERTICES of the vertices of a convex shape, and a radius that grows
    their hull to contain all of them: the swept-volume cost's stand-in for the shape,
    conservative and 5x cheaper for qhull (two poses of 48 vertices, not of 150-220). Greedy:
    the extremes along 14 directions, then the vertex farthest outside the hull so far."""
    if len(points) <= SWEEP_VERTICES:
        return points, 0.0
    keep = sorted({int(np.argmax(points @ d)) for d in _DIRECTIONS})
    while len(keep) < SWEEP_VERTICES:
        planes = ConvexHull(points[keep]).equations
        outside = (points @ planes[:, :3].T + planes[:, 3]).max(axis=1)
        farthest = int(np.argmax(outside))
        if outside[farthest] <= 1e-9:
            break
        keep.append(farthest)
    reduced = _hull(points[keep])
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    dot, radius = coal.Sphere(1e-9), 0.0
    for point in points:  # exact: GJK from each vertex to the reduced hull
        result.clear()
        gap = coal.distance(
            reduced, coal.Transform3s(), dot, coal.Transform3s(np.eye(3), point), request, result
        )
        radius = max(radius, gap + 1e-9)
    return points[keep], radius


_DIRECTIONS = np.vstack(
    [np.eye(3), -np.eye(3), np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T]
)


def disabled_pairs(srdf: str | None) -> set[frozenset[str]]:
    """Link pairs the SRDF's ``<disable_collisions>`` exempt from checking."""
    if not srdf:
        return set()
    root = ET.parse(srdf).getroot()
    return {
        frozenset((e.get("link1", ""), e.get("link2", ""))) for e in root.iter("disable_collisions")
    }


class CollisionModel:
    """A manipulator's collision geometry, built once per robot and manipulator."""

    def __init__(
        self,
        model: pin.Model,
        robot: RobotGeometry,
        joint_ids: tuple[int, ...],
        disabled: set[frozenset[str]],
    ) -> None:
        locked = [j for j in range(1, model.njoints) if j not in joint_ids]
        self.model, (self.geometry, self.raw, self.pieces) = pin.buildReducedModel(
            model, [robot.hulls, robot.raw, robot.pieces], locked, pin.neutral(model)
        )
        self.undecomposed = robot.undecomposed
        # pieces_of[i]: the indices of object i's pieces.
        self.pieces_of: list[list[int]] = [[] for _ in range(self.geometry.ngeoms)]
        for piece, index in enumerate(robot.piece_of):
            self.pieces_of[index].append(piece)
        joints = [self.model.joints[j] for j in range(1, self.model.njoints)]
        self.size = len(joints)
        self.idx_q = np.array([j.idx_q for j in joints])
        self.continuous = np.array([j.nq == 2 for j in joints])
        # JointModelPX, PY, PZ, PrismaticUnaligned
        self.prismatic = np.array([j.shortname().startswith("JointModelP") for j in joints])
        lower = np.array([self.model.lowerPositionLimit[i] for i in self.idx_q])
        upper = np.array([self.model.upperPositionLimit[i] for i in self.idx_q])
        self.lower = np.where(self.continuous, -np.inf, lower)
        self.upper = np.where(self.continuous, np.inf, upper)

        objects = list(self.geometry.geometryObjects)
        self.link_of = [self.model.frames[o.parentFrame].name for o in objects]
        self.joint_of = np.array([o.parentJoint for o in objects])
        for shape in (o.geometry for o in objects):
            shape.computeLocalAABB()
        self.moving = [i for i, o in enumerate(objects) if o.parentJoint != 0]
        # Self pairs: a moving link against any link on another joint, unless disabled.
        self.self_pairs = []
        for a in self.moving:
            for b in range(len(objects)):
                if b == a or (b in self.moving and b < a):
                    continue
                if self.joint_of[a] == self.joint_of[b]:
                    continue
                if frozenset((self.link_of[a], self.link_of[b])) in disabled:
                    continue
                ja, jb = int(self.joint_of[a]), int(self.joint_of[b])
                if self.model.parents[ja] == jb or self.model.parents[jb] == ja:
                    continue  # adjacent links touch at their joint
                self.self_pairs.append((a, b))
        # Each self pair's pairs of pieces, registered once (empty where neither is split).
        self.piece_pairs = [self.add_piece_pairs(self.pieces, a, b) for a, b in self.self_pairs]
        #: link_radii[i] @ |dq| bounds how far object i moves in a step dq; radii @ |dq|,
        #: how far any does.
        self.link_radii = self._motion_radii(objects)
        self.radii = self.link_radii.max(axis=0, initial=0.0)
        # The swept-volume cost's stand-in for each link: a few of its hull's vertices and
        # how far to grow their hull to cover the rest.
        self.sweep_points, self.sweep_radii = zip(
            *(
                _reduced(_shape_points(o.geometry)) if i in self.moving else (np.empty((0, 3)), 0.0)
                for i, o in enumerate(objects)
            ),
            strict=True,
        )
        # support[j, i]: whether joint i moves the body of joint j (row 0: the fixed world).
        self.support = np.zeros((self.model.njoints, self.model.nv))
        for j in range(1, self.model.njoints):
            for i in self.model.supports[j][1:]:
                self.support[j, self.model.joints[i].idx_v] = 1.0

    def add_piece_pairs(
        self, pieces: pin.GeometryModel, a: int, b: int, b_pieces: list[int] | None = None
    ) -> list[int]:
        """Register the piece pairs of objects ``a`` and ``b`` (or of ``a`` and the pieces
        ``b_pieces``) in ``pieces``; their indices, none when each side is one piece."""
        first, second = self.pieces_of[a], b_pieces or self.pieces_of[b]
        if len(first) * len(second) <= 1:
            return []
        start = len(pieces.collisionPairs)
        for i in first:
            for j in second:
                pieces.addCollisionPair(pin.CollisionPair(i, j))
        return list(range(start, len(pieces.collisionPairs)))

    def _motion_radii(self, objects: list[pin.GeometryObject]) -> np.ndarray:
        """For each geometry object and joint, a bound on how far any point of the object
        moves per radian (or metre) of that joint: the distance from the joint to the
        object's far side along the chain, with prismatic joints at their largest extension
        (zero for joints that do not carry it)."""
        radii = np.zeros((len(objects), self.size))
        model = self.model
        for index, obj in enumerate(objects):
            joint = obj.parentJoint
            reach = float(np.linalg.norm(obj.placement.translation)) + float(
                obj.geometry.aabb_radius + np.linalg.norm(obj.geometry.aabb_center)
            )
            while joint != 0:
                column = joint - 1
                if self.prismatic[column]:
                    radii[index, column] = 1.0
                    reach += max(abs(self.lower[column]), abs(self.upper[column]))
                else:
                    radii[index, column] = reach
                reach += float(np.linalg.norm(model.jointPlacements[joint].translation))
                joint = model.parents[joint]
        return radii

    def q(self, values: np.ndarray) -> np.ndarray:
        """Pinocchio's configuration for joint values (continuous joints as cos, sin)."""
        if not self.continuous.any():
            return np.asarray(values, dtype=float)
        q = np.empty(self.model.nq)
        plain = ~self.continuous
        q[self.idx_q[plain]] = values[plain]
        angles = values[self.continuous]
        q[self.idx_q[self.continuous]] = np.cos(angles)
        q[self.idx_q[self.continuous] + 1] = np.sin(angles)
        return q

    def scene(self, obstacles: list[dict[str, Any]]) -> Scene:
        return Scene(self, obstacles)


def obstacle_geometry(obstacle: dict[str, Any], field: str) -> coal.CollisionGeometry:
    """A coal shape for an obstacle record; ``InputError`` naming the field for a bad one."""
    kind = obstacle.get("type")
    if kind not in OBSTACLE_TYPES:
        raise InputError(
            f"{field}.type", f"must be one of {', '.join(OBSTACLE_TYPES)}, not {kind!r}"
        )
    if kind == "box":
        size = np.asarray(obstacle.get("size"), dtype=float)
        if size.shape != (3,):
            raise InputError(f"{field}.size", "a box needs size [x, y, z]")
        if not np.all(size > 0):
            raise InputError(f"{field}.size", "every side must be positive")
        return coal.Box(*size)
    if kind == "sphere":
        return coal.Sphere(_positive(obstacle, "radius", field))
    if kind == "cylinder":
        radius = _positive(obstacle, "radius", field)
        return coal.Cylinder(radius, _positive(obstacle, "length", field))
    vertices = np.asarray(obstacle.get("vertices"), dtype=float)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
        raise InputError(f"{field}.vertices", "a mesh needs at least 4 vertices, as N x 3")
    if not np.isfinite(vertices).all():
        raise InputError(f"{field}.vertices", "must be finite")
    spread = np.linalg.svd(vertices - vertices.mean(axis=0), compute_uv=False)
    if spread[2] <= 1e-9 * max(spread[0], 1e-12):  # qhull would fail (or crash) on it
        raise InputError(f"{field}.vertices", "the vertices span no volume (flat or a line)")
    faces = obstacle.get("faces")
    mesh = coal.BVHModelOBBRSS()
    mesh.beginModel(0, len(vertices))
    mesh.addVertices(vertices)
    if faces is not None:
        triangles = np.asarray(faces)
        if triangles.ndim != 2 or triangles.shape[1] != 3:
            raise InputError(f"{field}.faces", "must be M x 3 vertex indices")
        if triangles.min(initial=0) < 0 or triangles.max(initial=0) >= len(vertices):
            raise InputError(f"{field}.faces", f"indices must be in [0, {len(vertices)})")
    mesh.endModel()
    mesh.buildConvexHull(True, "Qt")
    return mesh.convex


def _positive(obstacle: dict[str, Any], key: str, field: str) -> float:
    value = obstacle.get(key)
    if value is None:
        raise InputError(f"{field}.{key}", f"a {obstacle['type']} needs a number {key}")
    if not (value > 0 and math.isfinite(value)):
        raise InputError(f"{field}.{key}", "must be positive")
    return float(value)


def _shape_points(shape: coal.CollisionGeometry) -> np.ndarray:
    """Points whose convex hull is the shape (exact for hulls and boxes; 16 around each
    end of a cylinder, and an octahedron-and-cube for a sphere, slightly inside them)."""
    if isinstance(shape, coal.ConvexBase):
        return np.array(shape.points())
    if isinstance(shape, coal.Box):
        half = np.asarray(shape.halfSide)
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        return corners * half
    if isinstance(shape, coal.Cylinder):
        angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) * shape.radius
        return np.vstack(
            [np.c_[ring, np.full(16, z)] for z in (-shape.halfLength, shape.halfLength)]
        )
    if isinstance(shape, coal.Sphere):
        axes = np.vstack([np.eye(3), -np.eye(3)])
        cube = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T / np.sqrt(3)
        return np.vstack([axes, cube]) * shape.radius
    shape.computeLocalAABB()
    box = shape.aabb_local
    corners = np.array(np.meshgrid(*zip(box.min_, box.max_, strict=True))).reshape(3, -1).T
    return corners


@dataclass
class Distances:
    """Signed distances of the checked pairs at one configuration; the gradients (in the
    joints) of the pairs nearer than the threshold asked for."""

    sd: np.ndarray  # (m,) every pair (with a broad phase, a lower bound for the far ones)
    near: np.ndarray  # per gradient row, its pair (a pair measured by pieces may have several)
    near_sd: np.ndarray  # per gradient row, its signed distance
    gradient: np.ndarray  # (len(near), k)
    obstacle_min: float  # over link-obstacle pairs (inf without obstacles)
    self_min: float  # over self pairs
    # Where they were taken, and each pair's hulls' distance there (a lower bound where not
    # measured), before any pieces: what a later call's ``since`` bounds from.
    values: np.ndarray | None = None
    hulls: np.ndarray | None = None

    @property
    def clearance(self) -> float:
        return min(self.obstacle_min, self.self_min)


class Scene:
    """A collision model plus one call's obstacles: the geometry and data of that call."""

    def __init__(self, collision: CollisionModel, obstacles: list[dict[str, Any]]) -> None:
        self.collision = collision
        geometry, raw, pieces = (
            g.clone() for g in (collision.geometry, collision.raw, collision.pieces)
        )
        first, first_piece = geometry.ngeoms, pieces.ngeoms
        for i, obstacle in enumerate(obstacles):
            shape = obstacle_geometry(obstacle, f"obstacles[{i}]")
            pose = pin.SE3(np.asarray(obstacle["pose"], dtype=float))
            for model in (geometry, raw, pieces):
                model.addGeometryObject(pin.GeometryObject(f"obstacle_{i}", 0, 0, pose, shape))
        pairs = [(a, first + i) for a in collision.moving for i in range(len(obstacles))]
        self.obstacle_count = len(pairs)
        # refine[k]: pair k's piece pairs (empty: its hulls are its pieces).
        refine = [
            collision.add_piece_pairs(pieces, a, -1, [first_piece + i])
            for a in collision.moving
            for i in range(len(obstacles))
        ]
        pairs += collision.self_pairs
        refine += collision.piece_pairs
        for a, b in pairs:
            geometry.addCollisionPair(pin.CollisionPair(a, b))
            raw.addCollisionPair(pin.CollisionPair(a, b))
        self.pairs = np.array(pairs, dtype=int).reshape(-1, 2)
        self.refine = refine
        self.refinable = np.array([bool(r) for r in refine], dtype=bool)
        self.geometry, self.raw, self.pieces = geometry, raw, pieces
        self.data = collision.model.createData()
        self.geometry_data = pin.GeometryData(geometry)
        self.raw_data = pin.GeometryData(raw)
        self.pieces_data = pin.GeometryData(pieces)
        # Live views of the hull pairs' results (each computeDistances writes them in place):
        # listing the vector anew costs a quarter of a distances() call.
        self._hull_results = list(self.geometry_data.distanceResults)
        # The pieces' pairs are measured only where their hulls come near: coal measures the
        # active pairs in one call (computeDistances skips the rest), far cheaper than one
        # Python call per pair.
        self._piece_results = list(self.pieces_data.distanceResults)
        self._pieces_active = _ActivePairs(self.pieces_data)
        joint_of = np.concatenate([collision.joint_of, np.zeros(len(obstacles), dtype=int)])
        self.joint_a = joint_of[self.pairs[:, 0]]
        self.joint_b = joint_of[self.pairs[:, 1]]
        # Broad phase for the optimiser's calls (``distances`` with ``within``): each object's
        # box (local AABB) in its joint's frame; only pairs whose world boxes come near are
        # measured, on a GeometryData of their own. On the hard scenes about a tenth of the
        # pairs; worth it where there are many (placing the boxes costs what ~60 pairs do).
        objects = list(geometry.geometryObjects)
        for obj in objects[first:]:
            obj.geometry.computeLocalAABB()
        moving = np.array([o.parentJoint != 0 for o in objects])
        order = np.concatenate([np.flatnonzero(moving), np.flatnonzero(~moving)])
        row = np.empty(len(objects), dtype=int)
        row[order] = np.arange(len(objects))  # boxes: the moving objects' first
        self._box_pairs = row[self.pairs]
        centres, halves = [], []
        for obj in (objects[i] for i in order):
            box = obj.geometry.aabb_local
            low, high = np.asarray(box.min_), np.asarray(box.max_)
            centres.append(obj.placement.act((low + high) / 2))
            half = (high - low) / 2
            # Fixed objects' boxes in the world, moving ones' in their placement's axes.
            halves.append(np.abs(obj.placement.rotation) @ half if obj.parentJoint == 0 else half)
        self._box_count = int(moving.sum())
        self._box_joint = np.array([objects[i].parentJoint for i in order[: self._box_count]])
        self._box_joints = sorted(set(self._box_joint.tolist()))
        self._box_axes = np.array([objects[i].placement.rotation for i in order[: self._box_count]])
        self._box_centre = np.array(centres)  # joint frame (moving), world (the rest)
        self._box_half = np.array(halves)
        self.broad_phase = len(self.pairs) >= BROAD_PHASE_PAIRS
        self._near_data = pin.GeometryData(geometry)
        if not _SIGNED_BY_DEFAULT:  # coal 3 signs by default; a loop over 3,000+ requests
            for data in (self.geometry_data, self.pieces_data, self._near_data):
                for request in data.distanceRequests:
                    request.enable_signed_distance = True
        self._near_results = list(self._near_data.distanceResults)
        self._near_active = _ActivePairs(self._near_data)
        # Coal starts each pair's GJK from where its last one ended (the requests' cached
        # guesses), which moves a distance by up to ~1e-6 m with what was measured before.
        # Live views of every request, so that the planner can give each attempt its own.
        self._requests = [
            request
            for data in (self.geometry_data, self.pieces_data, self._near_data, self.raw_data)
            for request in data.distanceRequests
        ]

    def warm_starts(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Coal's warm starts for every pair, as ``restore_warm_starts`` takes them."""
        return [
            (request.cached_gjk_guess.copy(), request.cached_support_func_guess.copy())
            for request in self._requests
        ]

    def restore_warm_starts(self, saved: list[tuple[np.ndarray, np.ndarray]] | None) -> None:
        """Put back ``saved`` (``warm_starts``), or with None the fresh scene's: the
        distances after that are the same whatever was measured before (~1 ms on the UR5's
        800 requests, ~3 ms on the PR2's 4,600)."""
        if saved is None:
            for request in self._requests:
                request.cached_gjk_guess = _FRESH_GUESS
                request.cached_support_func_guess = _FRESH_SUPPORT
            return
        for request, (guess, support) in zip(self._requests, saved, strict=True):
            request.cached_gjk_guess = guess
            request.cached_support_func_guess = support

    def distances(
        self, values: np.ndarray, within: float | None = None, since: Distances | None = None
    ) -> Distances:
        """Signed distances of every pair at ``values`` (hulls, or pieces near contact), and
        the gradients of those below ``within`` (none when ``within`` is None). With
        ``within``, pairs certain to stay farther apart than ``within`` (and REFINE_BELOW)
        get a lower bound instead of a measurement, since the optimiser only needs the near
        ones: in a scene of many pairs (``broad_phase``) the distance of their boxes; in
        another, given ``since`` (this scene's distances at other values), their hulls'
        distance there less how far each link can have moved since
        (``CollisionModel.link_radii``, the bound the proof uses). (Both at once cost more
        than they saved on the Panda and PR2 hard scenes.)"""
        model, data = self.collision.model, self.data
        q = self.collision.q(values)
        lower = None
        if within is not None and self.broad_phase:
            pin.forwardKinematics(model, data, q)
            lower = self._box_gaps()
        elif within is not None and since is not None and since.hulls is not None:
            assert since.values is not None
            lower = since.hulls - self.pair_motion(np.asarray(values) - since.values)
            pin.forwardKinematics(model, data, q)
        if lower is None:
            pin.computeDistances(model, data, self.geometry, self.geometry_data, q)
            results = self._hull_results
            sd = np.fromiter(map(_MIN_DISTANCE, results), float, len(results))
        else:
            assert within is not None
            sd = lower
            measured = np.flatnonzero(sd < max(within, REFINE_BELOW))
            self._near_active.only(set(measured.tolist()))
            pin.updateGeometryPlacements(model, data, self.geometry, self._near_data)
            pin.computeDistances(self.geometry, self._near_data)
            results = self._near_results
            sd[measured] = [results[k].min_distance for k in measured]
        hulls = sd.copy() if within is not None else None
        closer = np.flatnonzero(self.refinable & (sd < max(within or 0.0, REFINE_BELOW)))
        pieces: dict[int, list[Any]] = {}
        if len(closer):
            self._pieces_active.only({p for k in closer.tolist() for p in self.refine[k]})
            # computeDistances left the joints' placements in data: place the pieces.
            pin.updateGeometryPlacements(model, data, self.pieces, self.pieces_data)
            pin.computeDistances(self.pieces, self.pieces_data)
            for k in closer.tolist():
                found = [self._piece_results[p] for p in self.refine[k]]
                pieces[k] = found
                sd[k] = min(map(_MIN_DISTANCE, found))
        result = self._summary(q, sd, results, pieces, within)
        if hulls is not None:  # what the optimiser's next call at these values bounds from
            result.values, result.hulls = np.array(values, dtype=float), hulls
        return result

    def pair_motion(self, delta: np.ndarray) -> np.ndarray:
        """Per pair, how much nearer its two objects can come over the straight step
        ``delta``: both links' motion bounds (``CollisionModel.link_radii``; obstacles stay)."""
        moved = np.zeros(self.geometry.ngeoms)
        radii = self.collision.link_radii
        moved[: len(radii)] = radii @ np.abs(delta)
        return moved[self.pairs[:, 0]] + moved[self.pairs[:, 1]]

    def _box_gaps(self) -> np.ndarray:
        """Per pair, the distance between the two objects' world boxes (a lower bound on
        their hulls'), with the joints placed in ``self.data``."""
        poses = self.data.oMi
        rotation = np.zeros((len(poses), 3, 3))
        translation = np.zeros((len(poses), 3))
        for j in self._box_joints:
            pose = poses[j]
            rotation[j], translation[j] = pose.rotation, pose.translation
        count = self._box_count
        rotations = rotation[self._box_joint]
        centres = self._box_centre.copy()
        halves = self._box_half.copy()
        centres[:count] = (rotations @ centres[:count, :, None])[:, :, 0] + translation[
            self._box_joint
        ]
        axes = np.abs(rotations @ self._box_axes)
        halves[:count] = (axes @ halves[:count, :, None])[:, :, 0]
        a, b = self._box_pairs[:, 0], self._box_pairs[:, 1]
        gap = np.maximum(np.abs(centres[a] - centres[b]) - halves[a] - halves[b], 0.0)
        return np.sqrt((gap * gap).sum(axis=1))

    def raw_distances(self, values: np.ndarray) -> Distances:
        """Distances between the raw meshes (coal's BVH distance; 0 or less in contact) for
        the pairs whose pieces come within ``REFINE_BELOW``, and the pieces' (or hulls')
        distance, a lower bound, for the rest; no gradients. Slower than ``distances``: the
        truth that the hulls and pieces bound from below."""
        return self._raw_near(self.distances(values))

    def _raw_near(self, found: Distances) -> Distances:
        """``raw_distances`` from ``distances`` just taken at the same configuration."""
        sd = found.sd.copy()
        closer = np.flatnonzero(sd < REFINE_BELOW)
        if len(closer):
            # distances() left the joints' placements in data: place the raw meshes.
            collision = self.collision
            pin.updateGeometryPlacements(collision.model, self.data, self.raw, self.raw_data)
            for k in closer:
                sd[k] = pin.computeDistance(self.raw, self.raw_data, int(k)).min_distance
        return self._summary(np.empty(0), sd, None, {}, None)

    def colliding(self, values: np.ndarray) -> Distances | None:
        """The raw meshes' distances where ``values`` is in collision; None where it is free
        (decided on the hulls and pieces where they clear it, else on the raw meshes)."""
        found = self.distances(values)
        if found.clearance > 0:
            return None
        raw = self._raw_near(found)
        return raw if raw.clearance <= 0 else None

    def _summary(
        self,
        q: np.ndarray,
        sd: np.ndarray,
        results: Any,
        pieces: dict[int, list[Any]],
        within: float | None,
    ) -> Distances:
        """Per-pair minima, and a gradient row for each pair below ``within``: for a pair
        measured by its pieces, one row per pair of pieces below it (each smooth, as TrajOpt
        treats compound shapes; their minimum is not)."""
        obstacles, count = self.obstacle_count, len(sd)
        obstacle_min = float(sd[:obstacles].min()) if obstacles else math.inf
        self_min = float(sd[obstacles:].min()) if count > obstacles else math.inf
        nv = self.collision.model.nv
        if within is None:
            return Distances(
                sd, np.empty(0, dtype=int), np.empty(0), np.zeros((0, nv)), obstacle_min, self_min
            )
        rows, chosen = [], []
        for k in np.flatnonzero(sd < within).tolist():
            for result in pieces.get(k, (results[k],)):
                if result.min_distance < within:
                    rows.append(k)
                    chosen.append(result)
        near = np.array(rows, dtype=int)
        near_sd = np.array([r.min_distance for r in chosen])
        gradient = self._gradients(q, chosen, near) if rows else np.zeros((0, nv))
        return Distances(sd, near, near_sd, gradient, obstacle_min, self_min)

    def _gradients(self, q: np.ndarray, chosen: list[Any], near: np.ndarray) -> np.ndarray:
        """Rows d sd / dq for the distance results ``chosen`` of the pairs ``near``,
        vectorised: with the joints' Jacobians in the world frame (spatial velocity at the
        origin: v + w x p at point p), n . v_p = n . v + (p x n) . w, restricted to the joints
        that move the body."""
        model, data = self.collision.model, self.data
        pin.computeJointJacobians(model, data, q)
        linear, angular = data.J[:3], data.J[3:]
        n = len(chosen)
        # found[0]: the results' normals; found[1], found[2]: their witness points on a, on b.
        rows = [(r.normal, r.getNearestPoint1(), r.getNearestPoint2()) for r in chosen]
        found = np.array(rows).transpose(1, 0, 2).copy()
        normal = found[0]
        points = found[1:].reshape(2 * n, 3)
        support = self.collision.support
        along = normal @ linear
        crossed = _cross(points, np.concatenate([normal, normal]))
        # One product per half: for a single row numpy's other kernel rounds differently.
        grad_a = (along + crossed[:n] @ angular) * support[self.joint_a[near]]
        grad_b = (along + crossed[n:] @ angular) * support[self.joint_b[near]]
        out: np.ndarray = grad_b - grad_a
        return out

    def swept(
        self, qa: np.ndarray, qb: np.ndarray, at_a: Distances, at_b: Distances, within: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distances between each link's swept volume over the straight motion
        qa -> qb (the convex hull of the link at both ends, as TrajOpt's continuous cost;
        here of its ``sweep_points``, grown to cover the link) and the obstacles, for the
        link-obstacle pairs that may come within ``within``; and their gradients in the
        joints at qa and at qb. A crossing that the waypoints alone cannot see (a thin
        obstacle passed between them) pushes the whole segment aside."""
        collision = self.collision
        # How far each link can move: a link near the base sweeps little of what the tip does.
        reach = self.pair_motion(qb - qa)[: self.obstacle_count] + 2 * within
        candidates = np.flatnonzero(
            at_a.sd[: self.obstacle_count] + at_b.sd[: self.obstacle_count] < reach
        ).tolist()
        if not candidates:
            empty = np.zeros((0, collision.size))
            return np.zeros(0), empty, empty
        model, data = collision.model, self.data
        placements = []
        for q in (qa, qb):
            pin.forwardKinematics(model, data, collision.q(q))
            pin.updateGeometryPlacements(model, data, self.geometry, self.geometry_data)
            placements.append(
                [self.geometry_data.oMg[i].copy() for i in range(self.geometry.ngeoms)]
            )
        request, result = coal.DistanceRequest(), coal.DistanceResult()
        request.enable_signed_distance = True
        sds, normals, supports, links = [], [], [], []
        swept_hulls: dict[int, tuple[list[np.ndarray], coal.ConvexBase]] = {}
        for k in candidates:
            a, b = int(self.pairs[k, 0]), int(self.pairs[k, 1])
            if a not in swept_hulls:  # one per link, for every obstacle near it
                local = collision.sweep_points[a]
                placed = [
                    p.rotation @ local.T + p.translation[:, None]
                    for p in (placements[0][a], placements[1][a])
                ]
                hull = _hull(np.hstack(placed).T)
                hull.setSweptSphereRadius(collision.sweep_radii[a])
                swept_hulls[a] = (placed, hull)
            ends, hull = swept_hulls[a]
            other = placements[0][b]
            result.clear()
            sd = coal.distance(
                hull,
                coal.Transform3s(),
                self.geometry.geometryObjects[b].geometry,
                coal.Transform3s(other.rotation, other.translation),
                request,
                result,
            )
            if sd >= within:
                continue
            normal = np.array(result.normal)
            reach = [end.T @ normal for end in ends]  # how far each end extends toward b
            supports.append([end[:, int(np.argmax(r))] for end, r in zip(ends, reach, strict=True)])
            extents = [float(r.max()) for r in reach]
            sds.append(sd)
            normals.append(normal)
            links.append((a, extents))
        m = len(sds)
        grads = [np.zeros((m, collision.size)), np.zeros((m, collision.size))]
        for end, q in enumerate((qa, qb)):
            if not m:
                break
            pin.computeJointJacobians(model, data, collision.q(q))
            linear, angular = data.J[:3], data.J[3:]
            for row in range(m):
                a, extents = links[row]
                gap = extents[1 - end] - extents[end]
                # The end that reaches farther toward the obstacle carries the gradient;
                # both do, equally, when they reach about as far.
                weight = 1.0 if gap < -1e-3 else 0.0 if gap > 1e-3 else 0.5
                if not weight:
                    continue
                normal, point = normals[row], supports[row][end]
                joint = int(collision.joint_of[a])
                velocity = normal @ linear + np.cross(point, normal) @ angular
                grads[end][row] = -weight * velocity * collision.support[joint]
        return np.array(sds), grads[0], grads[1]

    # --- certified motion check ---------------------------------------------------------

    def closest_pair(self, distances: Distances) -> str:
        """The names of the pair with the least signed distance ("link / link" or "link /
        obstacle i", obstacles numbered as given); "nothing" with no pairs to check."""
        if not len(distances.sd):
            return "nothing"
        a, b = self.pairs[int(np.argmin(distances.sd))]
        return f"{self._name(int(a))} / {self._name(int(b))}"

    def _name(self, index: int) -> str:
        links = self.collision.link_of
        return str(links[index]) if index < len(links) else f"obstacle {index - len(links)}"

    def provable(self, delta: np.ndarray, at_a: Distances, at_b: Distances) -> bool:
        """Whether the straight motion ``delta`` between two configurations with these
        distances is collision-free: for each pair, its distances at the two ends sum to
        more than the pair can close in over the motion (``pair_motion``: both links'
        bounds; an obstacle stays put). The distance of a pair changes no faster than its
        objects move, so it cannot reach zero in between."""
        return bool(np.all(at_a.sd + at_b.sd > self.pair_motion(delta)))

    def check_segment(
        self,
        a: np.ndarray,
        b: np.ndarray,
        at_a: Distances | None = None,
        at_b: Distances | None = None,
        max_depth: int = 12,
        deadline: float | None = None,
        raw: bool = False,
    ) -> tuple[bool, float, list[float]]:
        """Whether the straight motion a -> b is collision-free, proven by subdivision: a pair
        with distances d_a, d_b at the ends whose two objects can close in by at most L
        between them (``pair_motion``) cannot touch when L < d_a + d_b (``provable``);
        a piece where some pair is not proven so is halved. (Pair by pair, and each link's
        own bound: a link near the base that passes close to something is proven by its
        own small motion, not the hand's.)
        Returns (free, smallest clearance seen, where along the segment it found contact).
        Past ``deadline`` (``time.perf_counter()``) the pieces not yet proven count as
        contact: the answer is never "free" without a proof. ``raw``: on the raw meshes
        (slower; for what the hulls and pieces cannot prove)."""
        measure = self.raw_distances if raw else self.distances
        at_a = at_a or measure(a)
        at_b = at_b or measure(b)
        smallest = min(at_a.clearance, at_b.clearance)
        contacts: list[float] = []
        stack = [(0.0, 1.0, a, b, at_a, at_b, 0)]
        while stack:
            s0, s1, qa, qb, da, db, depth = stack.pop()
            if deadline is not None and time.perf_counter() > deadline:
                contacts.extend((piece[0] + piece[1]) / 2 for piece in [*stack, (s0, s1)])
                break
            if da.clearance <= 0:
                contacts.append(s0)
                continue
            if db.clearance <= 0:
                contacts.append(s1)
                continue
            if self.provable(qb - qa, da, db):
                continue
            if depth >= max_depth:
                contacts.append((s0 + s1) / 2)  # not provable at this resolution: treat as contact
                continue
            mid = (qa + qb) / 2
            dm = measure(mid)
            smallest = min(smallest, dm.clearance)
            sm = (s0 + s1) / 2
            stack.append((sm, s1, mid, qb, dm, db, depth + 1))
            stack.append((s0, sm, qa, mid, da, dm, depth + 1))
        return not contacts, smallest, sorted(set(contacts))


class _ActivePairs:
    """Which pairs of a ``pin.GeometryData`` its computeDistances measures (none at first),
    switched pair by pair where the choice changed since the last call."""

    def __init__(self, data: pin.GeometryData) -> None:
        self.data = data
        data.deactivateAllCollisionPairs()
        self.active: set[int] = set()

    def only(self, wanted: set[int]) -> None:
        """Measure the pairs ``wanted`` (a set: a call switches a few pairs of a few dozen,
        where numpy's fixed costs, a mask and iterating numpy integers, were most of it)."""
        for k in self.active - wanted:
            self.data.deactivateCollisionPair(k)
        for k in wanted - self.active:
            self.data.activateCollisionPair(k)
        self.active = wanted


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of (n, 3) arrays: np.cross costs ~100 us a call in its axis handling,
    more than the rest of a gradient here."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out
