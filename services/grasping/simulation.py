"""Push grasps under pose uncertainty by quasi-static simulation with pymunk (section 3.8 of the
original dissertation, which used Box2D).

The grasp frame: the jaws close along x, the first jaw (at smaller x) pushes in +x, the
second closes in -x; both span ``[offset - width/2, offset + width/2]`` in y. The part lies
on the work surface seen from above: no gravity, and support friction from a pivot joint and
a gear joint to the static body with ``max_bias = 0`` (pymunk's top-down friction pattern),
whose force and torque limits are what the surface's friction can give. Each jaw is a
rotation-locked body pulled by a kinematic driver through a force-limited pivot joint, so a
jaw stops at the part instead of going through it. Each sample starts with the first jaw at
first contact (the paper's own suggestion), the second a little beyond the part's far side.
The first jaw pushes the part half a diameter; then the second closes and squeezes until
both rest. Success: Nguyen's two-contact test on the final contacts (some line between the
jaws' contact points within both friction cones).

Many samples run in one pymunk space, each in its own lane (far apart in y, so they never
touch): one ``space.step`` advances them all, in C.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk
from pymunk.autogeometry import convex_decomposition

__all__ = ["PoseGrasp", "simulate"]

STEPS_PER_SECOND = 120
PUSH_DIAMETERS = 0.5  # how far the first jaw pushes, in part diameters
SPEED_DIAMETERS = 1.0  # jaw speed, in diameters per second
SETTLE_S = 0.3  # after the second jaw's travel
JAW_THICKNESS = 0.05  # in diameters
LANE_SPACING = 20.0  # in diameters


@dataclass(frozen=True)
class PoseGrasp:
    """A pre-grasp in the part's frame: the first jaw approaches along ``direction`` (unit,
    part frame) with its centre line ``offset`` to the left of the part's centre of mass;
    ``width`` is the jaws' width, ``opening`` how far beyond the part's far side the second
    jaw starts."""

    direction: tuple[float, float]
    offset: float
    width: float
    opening: float


def _pieces(polygon: np.ndarray, tolerance: float) -> list[list[tuple[float, float]]]:
    points = [tuple(map(float, p)) for p in polygon]
    closed = [*points, points[0]]
    try:
        hulls = convex_decomposition(closed, tolerance)
    except Exception:  # pymunk needs a clean polyline; fall back to the hull
        hulls = [closed]
    return [[tuple(v) for v in hull] for hull in hulls if len(hull) >= 3]


def simulate(
    polygon: np.ndarray,
    center: np.ndarray,
    grasp: PoseGrasp,
    lateral: np.ndarray,
    rotation: np.ndarray,
    friction: float,
    iterations: int = 20,
) -> np.ndarray:
    """Whether the grasp ends in force closure for each sampled pose (the part shifted by
    ``lateral[i]`` perpendicular to the closing axis and turned by ``rotation[i]`` about its
    centre of mass). Deterministic: the same inputs give the same outcomes."""
    count = len(lateral)
    d = np.asarray(grasp.direction, dtype=float)
    d /= np.linalg.norm(d)
    # Part frame -> grasp frame: the approach direction becomes +x, the centre of mass 0.
    frame = np.array([[d[0], d[1]], [-d[1], d[0]]])
    local = (np.asarray(polygon, dtype=float) - center) @ frame.T
    diameter = float(np.max(np.linalg.norm(local[:, None] - local[None], axis=2)))
    scale = 1.0 / diameter  # simulate a part of diameter 1
    local = local * scale
    width = grasp.width * scale
    offset = grasp.offset * scale
    opening = grasp.opening * scale
    pieces = _pieces(local, 1e-3)

    space = pymunk.Space()
    space.iterations = iterations
    space.damping = 0.2  # quasi-static: motion dies out quickly
    static = space.static_body
    mass, moment = 1.0, 0.0
    for piece in pieces:
        moment += pymunk.moment_for_poly(mass / len(pieces), piece)
    support_force = 1.0  # what the surface's friction can give (mu_s m g), in model units
    support_torque = 0.3 * support_force  # about the contact patch: ~ 0.3 diameters
    jaw_force = 3.0 * support_force
    thickness = JAW_THICKNESS
    parts, jaws = [], []
    for i in range(count):
        y0 = i * LANE_SPACING
        body = pymunk.Body(mass, moment)
        body.position = (0.0, y0 + float(lateral[i]) * scale)
        body.angle = float(rotation[i])
        space.add(body)
        for piece in pieces:
            shape = pymunk.Poly(body, piece)
            shape.friction = friction
            space.add(shape)
        pivot = pymunk.PivotJoint(static, body, (0, 0), (0, 0))
        pivot.max_bias = 0
        pivot.max_force = support_force
        gear = pymunk.GearJoint(static, body, 0.0, 1.0)
        gear.max_bias = 0
        gear.max_force = support_torque
        space.add(pivot, gear)
        # Where the part is, seen along x over the jaws' span: the jaws start at its sides.
        c, s_ = math.cos(body.angle), math.sin(body.angle)
        vertices = local @ np.array([[c, s_], [-s_, c]]) + (0.0, body.position.y - y0)
        near, far = _extent(vertices, offset - width / 2, offset + width / 2)
        lane_jaws = []
        for _side, start in ((-1, near - thickness / 2 - 1e-4), (1, far + thickness / 2 + opening)):
            jaw = pymunk.Body(1.0, float("inf"))
            jaw.position = (start, y0 + offset)
            driver = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            driver.position = jaw.position
            shape = pymunk.Poly.create_box(jaw, (thickness, width))
            shape.friction = friction
            pull = pymunk.PivotJoint(driver, jaw, (0, 0), (0, 0))
            pull.max_force = jaw_force
            pull.max_bias = 4 * SPEED_DIAMETERS
            space.add(jaw, driver, shape, pull)
            lane_jaws.append((jaw, driver, shape))
        parts.append(body)
        jaws.append(lane_jaws)

    dt = 1.0 / STEPS_PER_SECOND
    speed = SPEED_DIAMETERS
    push_steps = math.ceil(PUSH_DIAMETERS / speed / dt)
    close_steps = math.ceil((opening + 0.5) / speed / dt)
    settle_steps = math.ceil(SETTLE_S / dt)
    for lane in jaws:
        lane[0][1].velocity = (speed, 0.0)
    for _ in range(push_steps):
        space.step(dt)
    for lane in jaws:
        lane[0][1].velocity = (0.0, 0.0)
        lane[1][1].velocity = (-speed, 0.0)
    for _ in range(close_steps):
        space.step(dt)
    for lane in jaws:
        lane[1][1].velocity = (0.0, 0.0)
    for _ in range(settle_steps):
        space.step(dt)

    mu = friction
    outcome = np.zeros(count, dtype=bool)
    if mu <= 0:  # two frictionless contacts never close, whatever the pose
        return outcome
    for i in range(count):
        first, second = (_contacts(parts[i], jaw) for jaw, _, _ in jaws[i])
        if not len(first) or not len(second):
            continue
        # Jaw normals are +-x: a line between contacts lies in both cones iff its slope
        # |dy / dx| is at most mu (some pair of points will do).
        dx = np.abs(second[:, None, 0] - first[None, :, 0])
        dy = np.abs(second[:, None, 1] - first[None, :, 1])
        outcome[i] = bool(np.any(dy <= mu * dx + 1e-9))
    return outcome


def _extent(vertices: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """The smallest and largest x of the polygon within lateral band [lo, hi] (or of the
    whole polygon if none of it is there)."""
    xs = []
    n = len(vertices)
    for k in range(n):
        a, b = vertices[k], vertices[(k + 1) % n]
        for p in (a, b):
            if lo <= p[1] <= hi:
                xs.append(p[0])
        if abs(b[1] - a[1]) > 1e-12:
            for y in (lo, hi):
                t = (y - a[1]) / (b[1] - a[1])
                if 0 <= t <= 1:
                    xs.append(a[0] + t * (b[0] - a[0]))
    if not xs:
        xs = list(vertices[:, 0])
    return min(xs), max(xs)


def _contacts(part: pymunk.Body, jaw: pymunk.Body) -> np.ndarray:
    points: list[tuple[float, float]] = []

    def collect(arbiter: pymunk.Arbiter) -> None:
        bodies = {shape.body for shape in arbiter.shapes}
        if jaw in bodies:
            for contact in arbiter.contact_point_set.points:
                points.append(tuple(contact.point_a))

    part.each_arbiter(collect)
    return np.array(points).reshape(-1, 2)
