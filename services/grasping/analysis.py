"""Push grasps of 2-D polygonal parts under shape uncertainty (after Kehoe et al., chapter 3 of
the original dissertation: Algorithms 1 and 2), vectorised with numpy over candidate grasps and
perturbed parts.

A candidate grasp is a nominal contact point ``p`` on the part and an approach direction
``d`` (the filtered edge's inward normal turned by the approach angle phi). The first jaw, of
width ``w``, sweeps in from infinity along ``d`` with one corner on the approach line (the
jaw lies to the left of the line for phi >= 0, to the right for phi < 0, left and right seen
along ``d``). On each perturbed part (every vertex and the centre of mass drawn from
isotropic Gaussians, in the part's own frame) a grasp succeeds when:

1. ``f_C``, the first contact, by geometry alone: everything the jaw's face touches within a
   tolerance of TOLERANCE x the part's size. Touches spread along the face are a flush
   contact (a segment, both ends kept, or points at one height): already aligned. One point
   at a jaw corner is a corner on an edge; one point inside the face is a part vertex on the
   jaw. Ties are never broken by vertex order.
2. ``f_alpha``, the push, in the configuration space of Figure 3.5. In the frame of a corner
   on an edge: the centre of mass at height ``r`` above the edge, its foot ``sigma`` from
   the corner toward the jaw, the face leaning away by phi'. The inverse friction cone from
   the centre of mass meets the edge at ``|sigma| <= mu r`` (the bounds b1, b2).
   Zero slip: the corner inside it and the push line passing the centre of mass on the side
   that turns the edge onto the jaw (``sigma cos phi' > r sin phi'``): aligned with the
   corner where it touched. Conservative slip: beyond the cone on the jaw's side (``sigma >
   mu r``) the cone's edges turn the part toward the jaw and the corner slides toward the
   foot whatever the path, until it enters the cone at ``sigma = mu r``, where the push must
   lie in the friction cone (``phi' < atan mu``) to keep turning it the right way: aligned
   anywhere from the first contact to that bound. A part vertex on the jaw: the edge on the
   centre of mass's side comes down; inside the inverse cone the vertex sticks, outside it
   slides outward along the face and then the corner along that edge toward the foot (a
   conservative slip). ``push_model="zero_slip"`` leaves out the slips.
3. ``f_beta``, force closure with the second jaw closing parallel to the first over the same
   span, on *every* aligned position (SLIP_SAMPLES of a slip's range): the first jaw must lie
   flush with the centre of mass's foot on its contact segment; then a convex vertex, or a
   parallel face, within mu times the gap of the contact segment (Nguyen's test with the
   jaw's normal; no offset is the paper's convex-vertex closure), friction closure where the
   second jaw's corner meets an edge (Nguyen), or slip closure (that corner sliding down its
   edge into a concave corner, the part shifting along the jaws, friction closure there).
   With mu = 0 nothing closes.

Where this reading must guess (a vertex meeting a jaw corner, a path it cannot predict), the
grasp counts as a failure, so Q stays a lower bound on the probability of force closure; the
tests check that the pymunk simulation closes every grasp the analysis credits on the test
parts.

Q(g) is the fraction of perturbations on which g succeeds, each perturbation weighted by its
probability density (the paper's estimator; ``weighting="mean"`` gives the plain Monte Carlo
mean, an unbiased estimate of the success probability, where the density weighting favours
the perturbations nearest the nominal part; with a Gaussian in 2N + 2 dimensions a few
perturbations carry most of the weight, so a density-weighted Q from few perturbations is
close to a single verdict: see the adaptive-elimination figures in bench/RESULTS.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from shapely.geometry import LinearRing, LineString, Polygon

__all__ = [
    "CHUNK",
    "PUSH_MODELS",
    "PUSH_MODES",
    "Candidates",
    "Evaluator",
    "analyze",
    "candidates",
    "chunks",
    "evaluate_chunk",
    "filter_polygon",
    "jaw_faces",
    "local_evaluator",
    "max_radius",
    "perturb",
    "success",
    "validate_polygon",
    "vertices_in_order",
]

_EPS = 1e-9
#: The most vertices a part may have (the paper's parts have tens).
MAX_VERTICES = 1000


def validate_polygon(vertices: np.ndarray, field: str = "polygon") -> np.ndarray:
    """The polygon as counter-clockwise N x 2 vertices; ValueError(field, reason) if it is
    not a simple polygon of at least 3 vertices."""
    return vertices_in_order(vertices, field)[0]


def vertices_in_order(
    vertices: np.ndarray, field: str = "polygon"
) -> tuple[np.ndarray, np.ndarray]:
    """``validate_polygon``, and which input vertex each output vertex is (for per-vertex
    data given in the input's order)."""
    points = np.asarray(vertices, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(field, "must be N x 2 vertices")
    if len(points) < 3:
        raise ValueError(field, f"needs at least 3 vertices, got {len(points)}")
    if len(points) > MAX_VERTICES:  # before any work that grows with the square of it
        raise ValueError(field, f"at most {MAX_VERTICES} vertices, got {len(points)}")
    if not np.isfinite(points).all():
        raise ValueError(field, "vertices must be finite")
    # Coincidence is judged relative to the part's size, wherever the part is (a relative
    # tolerance on coordinates would merge real vertices of a part far from the origin).
    tolerance = _EPS * max(float(np.ptp(points, axis=0).max()), 1e-300)
    order = np.arange(len(points))
    if len(points) > 3 and np.abs(points[0] - points[-1]).max() <= tolerance:
        points, order = points[:-1], order[:-1]  # a closing vertex repeated
    steps = np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)
    if (steps <= tolerance).any():
        raise ValueError(field, "has repeated consecutive vertices")
    centred = (points - points.mean(axis=0)) / (tolerance / _EPS)
    if np.linalg.matrix_rank(centred, tol=_EPS) < 2:
        raise ValueError(field, "has no area: its vertices are collinear")
    ring = LinearRing(points)
    if not ring.is_simple:
        raise ValueError(field, "intersects itself")
    if ring.is_ccw:
        return points, order
    return points[::-1].copy(), order[::-1].copy()


def max_radius(vertices: np.ndarray, center: np.ndarray) -> float:
    """The largest distance from ``center`` to a vertex (the paper's unit for tolerances)."""
    return float(np.linalg.norm(vertices - center, axis=1).max())


def _merge_collinear(points: np.ndarray, tolerance: float) -> np.ndarray:
    keep = []
    n = len(points)
    for i in range(n):
        a, b, c = points[i - 1], points[i], points[(i + 1) % n]
        ab, bc = b - a, c - b
        cross = abs(ab[0] * bc[1] - ab[1] * bc[0]) / max(
            np.linalg.norm(ab) + np.linalg.norm(bc), _EPS
        )
        if cross > tolerance or ab @ bc < 0:
            keep.append(i)
    return points[keep] if len(keep) >= 3 else points


def filter_polygon(points: np.ndarray, distance: float) -> np.ndarray:
    """The paper's polygon extension of Ramer-Douglas-Peucker: remove each edge in turn,
    simplify the remaining polyline (through every vertex) with tolerance ``distance``, close
    it again, and keep the simple result with the fewest edges; collinear edges merged."""
    size = float(np.ptp(points, axis=0).max())
    merged = _merge_collinear(points, TOLERANCE * size)
    if distance <= 0:
        return merged
    best = merged
    n = len(merged)
    for i in range(n):
        # The polyline from vertex i+1 around to vertex i: edge (i, i+1) is removed.
        order = [(i + 1 + j) % n for j in range(n)]
        line = LineString(merged[order]).simplify(distance, preserve_topology=False)
        candidate = np.asarray(line.coords)
        if len(candidate) < 3:
            continue
        ring = LinearRing(candidate)
        if not ring.is_simple or Polygon(candidate).area <= (TOLERANCE * size) ** 2:
            continue
        candidate = _merge_collinear(
            candidate if ring.is_ccw else candidate[::-1], TOLERANCE * size
        )
        if len(candidate) < len(best):
            best = candidate
    return best


@dataclass(frozen=True)
class Candidates:
    """Candidate grasps: nominal contact points (on the original polygon), approach
    directions, approach angles, the filtered edge each came from, and the jaw's side."""

    points: np.ndarray  # G x 2
    directions: np.ndarray  # G x 2, unit
    angles: np.ndarray  # G, radians
    edges: np.ndarray  # G, index into the filtered polygon's edges
    filtered: np.ndarray  # the filtered polygon

    def __len__(self) -> int:
        return len(self.angles)

    def subset(self, keep: np.ndarray) -> Candidates:
        return Candidates(
            self.points[keep],
            self.directions[keep],
            self.angles[keep],
            self.edges[keep],
            self.filtered,
        )


def candidates(
    points: np.ndarray,
    filter_distance: float,
    density: float,
    approach_angles: np.ndarray,
    limit: int | None = None,
) -> Candidates:
    """Algorithm 2's candidates: on each filtered edge, density x (length / mean length)
    points evenly spaced inside the edge, mapped to the nearest point of the original
    polygon's boundary; each with every approach angle. More than ``limit`` is a
    ValueError("density", reason), raised before any work that grows with the count."""
    filtered = filter_polygon(points, filter_distance)
    starts, ends = filtered, np.roll(filtered, -1, axis=0)
    lengths = np.linalg.norm(ends - starts, axis=1)
    mean = lengths.mean()
    # Halves round up, judged within the tolerance (1.5 may come out as 1.4999999999999998
    # for a scaled or moved copy of the part).
    counts = np.maximum(1, np.floor(density * lengths / mean + 0.5 + TOLERANCE)).astype(int)
    total = int(counts.sum()) * len(approach_angles)
    if limit is not None and total > limit:
        raise ValueError("density", f"gives {total} candidates; at most {limit}")
    nominal, normals, edges = [], [], []
    for e, (a, b, length, count) in enumerate(zip(starts, ends, lengths, counts, strict=True)):
        tangent = (b - a) / length
        inward = np.array([-tangent[1], tangent[0]])  # counter-clockwise: left is inside
        for s in (np.arange(count) + 0.5) / count:
            nominal.append(a + s * (b - a))
            normals.append(inward)
            edges.append(e)
    contacts = _nearest_on_boundary(points, np.array(nominal))
    contacts_a, normals_a, edges_a = contacts, np.array(normals), np.array(edges)
    g = len(contacts_a)
    angles = np.repeat(np.asarray(approach_angles, dtype=float)[None, :], g, axis=0).reshape(-1)
    point = np.repeat(contacts_a, len(approach_angles), axis=0)
    normal = np.repeat(normals_a, len(approach_angles), axis=0)
    cos, sin = np.cos(angles), np.sin(angles)
    # Positive angles turn the approach clockwise (the paper's convention).
    direction = np.stack(
        [cos * normal[:, 0] + sin * normal[:, 1], -sin * normal[:, 0] + cos * normal[:, 1]], axis=1
    )
    return Candidates(point, direction, angles, np.repeat(edges_a, len(approach_angles)), filtered)


def _nearest_on_boundary(polygon: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The nearest point of the polygon's boundary to each point (M x 2), vectorised over
    blocks of points (memory stays bounded)."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    out = np.empty_like(points)
    block = max(1, _BATCH_ELEMENTS // len(polygon))
    for start in range(0, len(points), block):
        some = points[start : start + block]
        rel = some[:, None, :] - a[None, :, :]  # M x E x 2
        t = np.clip(np.einsum("mek,ek->me", rel, ab) / np.einsum("ek,ek->e", ab, ab), 0.0, 1.0)
        nearest = a[None] + t[..., None] * ab[None]
        distance = np.linalg.norm(some[:, None, :] - nearest, axis=2)
        out[start : start + block] = nearest[np.arange(len(some)), np.argmin(distance, axis=1)]
    return out


def perturb(
    points: np.ndarray,
    center: np.ndarray,
    vertex_std: float | np.ndarray,
    com_std: float | None,
    indices: np.ndarray,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The perturbed parts numbered ``indices``: vertices (count x N x 2), centres of mass
    (count x 2), and each one's log probability density (up to a constant). Perturbation k
    is drawn from its own seed sequence (seed, k), so it is the same part whatever the
    schedule, the chunking or the worker that draws it. ``com_std`` None puts each centre
    of mass at its perturbed part's centroid (the paper's tolerancing protocol)."""
    count = len(indices)
    std = np.broadcast_to(np.asarray(vertex_std, dtype=float), (len(points),))
    noise = np.empty((count, len(points) + 1, 2))
    for row, k in enumerate(indices):
        noise[row] = np.random.default_rng([seed, int(k)]).standard_normal((len(points) + 1, 2))
    # The draws are taken in the part's own frame (its first edge along x), so a turned
    # part is perturbed by the same shapes, turned with it.
    frame = _frame(points)
    noise = noise @ frame
    vertex_noise, com_noise = noise[:, :-1], noise[:, -1]
    vertices = points + vertex_noise * std[None, :, None]
    if com_std is None:
        centers = _centroids(vertices)
        com_part = np.zeros(count)
    else:
        centers = center + com_noise * com_std
        com_part = (com_noise**2).sum(axis=1) * (com_std > 0)
    # Only the random directions enter the density (a zero std contributes nothing).
    log_density = -0.5 * (
        np.where(std[None, :, None] > 0, vertex_noise**2, 0).sum(axis=(1, 2)) + com_part
    )
    return vertices, centers, log_density


def _frame(points: np.ndarray) -> np.ndarray:
    """A rotation taking the part's frame (x along its first edge) to the world's."""
    edge = points[1] - points[0]
    c, s = edge / np.linalg.norm(edge)
    return np.array([[c, s], [-s, c]])


def _centroids(vertices: np.ndarray) -> np.ndarray:
    """Area centroids of many polygons (count x N x 2), by the shoelace formula."""
    x, y = vertices[..., 0], vertices[..., 1]
    xn, yn = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * yn - xn * y
    area = cross.sum(axis=1) / 2
    cx = ((x + xn) * cross).sum(axis=1) / (6 * area)
    cy = ((y + yn) * cross).sum(axis=1) / (6 * area)
    return np.stack([cx, cy], axis=1)


@dataclass(frozen=True)
class _Touch:
    """Where a flat jaw spanning lateral coordinates [lo, hi], swept along +depth_axis from
    -infinity, first touches a polygon, per jaw: the depth (inf if the strip misses the
    part), the lateral extent [low, high] of everything it touches at that depth (within the
    tolerance), one touching point, its edge, and the polygon vertex it is (-1 if it is
    inside an edge). ``high - low`` above the tolerance is a flush (or several-point)
    contact; otherwise the contact is one point."""

    depth: np.ndarray
    low: np.ndarray
    high: np.ndarray
    point: np.ndarray
    edge: np.ndarray
    vertex: np.ndarray


def _clip(
    parts: np.ndarray,
    depth_axis: np.ndarray,
    lateral_axis: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    tol: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Every edge of R jaws' polygons clipped to the jaw's strip [lo, hi] (axes R x 2,
    spans and tolerances R; ``parts`` R x N x 2, or K x N x 2 for K blocks of jaws on one
    part each): the clipped ends' parameters t0, t1, lateral coordinates l0, l1 and depths
    d0, d1 (R x E), each edge's nearest depth in the strip (inf outside it), the nearest
    overall (R), and each row's part."""
    count, n = len(lo), parts.shape[1]
    if len(parts) == count:  # each vertex's coordinates
        lateral = np.einsum("rk,rek->re", lateral_axis, parts)
        height = np.einsum("rk,rek->re", depth_axis, parts)
        part_of = np.arange(count)
    else:  # K parts shared by blocks of R / K consecutive jaws: no copy of the parts
        block = count // len(parts)
        lateral = np.einsum("kgc,knc->kgn", lateral_axis.reshape(-1, block, 2), parts)
        height = np.einsum("kgc,knc->kgn", depth_axis.reshape(-1, block, 2), parts)
        lateral, height = lateral.reshape(count, n), height.reshape(count, n)
        part_of = np.arange(count) // block
    ls, le = lateral, np.roll(lateral, -1, axis=1)  # each edge's ends
    hs, he = height, np.roll(height, -1, axis=1)
    slack = tol[:, None]
    span = le - ls
    flat = np.abs(span) <= slack  # an edge along the depth axis: in the strip or not at all
    safe = np.where(flat, 1.0, span)
    t_lo = (lo[:, None] - ls) / safe
    t_hi = (hi[:, None] - ls) / safe
    t0 = np.where(flat, 0.0, np.clip(np.minimum(t_lo, t_hi), 0.0, 1.0))
    t1 = np.where(flat, 1.0, np.clip(np.maximum(t_lo, t_hi), 0.0, 1.0))
    l0, l1 = ls + t0 * span, ls + t1 * span
    inside = (np.minimum(l0, l1) <= hi[:, None] + slack) & (
        np.maximum(l0, l1) >= lo[:, None] - slack
    )
    rise = he - hs
    d0, d1 = hs + t0 * rise, hs + t1 * rise
    nearest = np.where(inside, np.minimum(d0, d1), np.inf)
    return t0, t1, l0, l1, d0, d1, nearest, nearest.min(axis=1), part_of


def _depth(
    parts: np.ndarray,
    depth_axis: np.ndarray,
    lateral_axis: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    tol: np.ndarray,
) -> np.ndarray:
    """How deep each jaw gets before it first touches its polygon (``_clip``)."""
    return _clip(parts, depth_axis, lateral_axis, lo, hi, tol)[7]


def _touch(
    parts: np.ndarray,
    depth_axis: np.ndarray,
    lateral_axis: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    tol: np.ndarray,
) -> _Touch:
    """The first contact of each jaw with its polygon (``_clip``): every clipped end within
    the tolerance of the nearest. Ties are decided by geometry alone (the extent of what
    touches), never by vertex order."""
    count, n = len(lo), parts.shape[1]
    t0, t1, l0, l1, d0, d1, nearest, depth, part_of = _clip(
        parts, depth_axis, lateral_axis, lo, hi, tol
    )
    slack = tol[:, None]
    # What touches is a few edges per jaw: resolve the ties on those alone.
    r, e = np.nonzero((nearest <= depth[:, None] + slack) & np.isfinite(nearest))
    limit, s = depth[r] + tol[r], tol[r]
    t0, t1, l0, l1 = t0[r, e], t1[r, e], l0[r, e], l1[r, e]
    touch0, touch1 = d0[r, e] <= limit, d1[r, e] <= limit
    low = np.full(count, np.inf)
    high = np.full(count, -np.inf)
    for touching, at in ((touch0, l0), (touch1, l1)):
        np.minimum.at(low, r[touching], at[touching])
        np.maximum.at(high, r[touching], at[touching])
    # A touching end that is a polygon vertex (within the tolerance of its edge's ends).
    a, b = parts[part_of[r], e], parts[part_of[r], (e + 1) % n]
    lengths = np.linalg.norm(b - a, axis=1)
    vertex = np.full(count, -1)
    ends = ((touch1 & ((1 - t1) * lengths <= s), (e + 1) % n), (touch0 & (t0 * lengths <= s), e))
    for is_vertex, index in ends:  # any claim will do: a single contact is one point
        vertex[r[is_vertex]] = index[is_vertex]
    edge = np.zeros(count, dtype=np.int64)
    point = np.zeros((count, 2))
    t = np.where(touch0, t0, t1)
    first_of_row = np.r_[True, r[1:] != r[:-1]] if len(r) else np.zeros(0, dtype=bool)
    edge[r[first_of_row]] = e[first_of_row]
    point[r[first_of_row]] = (a + t[:, None] * (b - a))[first_of_row]
    has_vertex = vertex >= 0
    point[has_vertex] = parts[part_of[has_vertex], vertex[has_vertex]]
    return _Touch(depth, low, high, point, edge, vertex)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.asarray(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.asarray(np.einsum("ij,ij->i", a, b))


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _vertex(parts: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Vertex ``index[r] mod N`` of each row's polygon."""
    return np.asarray(parts[np.arange(len(parts)), index % parts.shape[1]])


#: Push models: the paper's (zero-slip and conservative-slip pushes), and zero-slip only.
PUSH_MODELS = ("conservative_slip", "zero_slip")
#: How a push aligned the first jaw (``success(..., detail=True)``), by code.
PUSH_MODES = ("none", "flush", "zero_slip", "conservative_slip", "vertex")
NONE, FLUSH, ZERO_SLIP, SLIP, VERTEX = range(5)
#: Aligned positions checked along a conservative slip, as fractions of the way from where it
#: starts to where it must stop: the start first, then the far end (where most failures
#: are), then between.
SLIP_SAMPLES = (0.0, 1.0, 0.5, 0.25, 0.75)
#: Geometric ties (a flush contact, a touch at a jaw's corner, a centre of mass over a
#: contact's end) are judged within this fraction of the part's size: well above the
#: rounding of a small part's coordinates far from the origin (a part 0.001 across at 10^6
#: carries errors of 10^-7 of its size), far below any real feature.
TOLERANCE = 1e-6
#: success() works on at most about this many row-vertices at once (memory stays bounded).
_BATCH_ELEMENTS = 400_000


@dataclass(frozen=True)
class _Jaw:
    """The first jaw aligned on a line of the part, per row: a point on the line, its
    tangent and its normal into the part; what of the part lies on the line (arc length
    ``[c_lo, c_hi]`` from the point: an edge, or the extent of a flush contact) and the
    jaw's span ``[a, b]`` on it."""

    origin: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    c_lo: np.ndarray
    c_hi: np.ndarray
    a: np.ndarray
    b: np.ndarray

    _FIELDS = ("origin", "tangent", "normal", "c_lo", "c_hi", "a", "b")

    def take(self, rows: np.ndarray) -> _Jaw:
        return _Jaw(*(getattr(self, f)[rows] for f in self._FIELDS))

    @staticmethod
    def concat(jaws: list[_Jaw]) -> _Jaw:
        return _Jaw(*(np.concatenate([getattr(j, f) for j in jaws]) for f in _Jaw._FIELDS))

    def shifted(self, by: np.ndarray) -> _Jaw:
        return _Jaw(
            self.origin, self.tangent, self.normal, self.c_lo, self.c_hi, self.a + by, self.b + by
        )

    def segment(self) -> tuple[np.ndarray, np.ndarray]:
        """The contact segment: the jaw's span on what lies on the line."""
        return np.maximum(self.a, self.c_lo), np.minimum(self.b, self.c_hi)

    def coordinates(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length along the line and height above it (into the part)."""
        rel = points - self.origin
        return _dot(rel, self.tangent), _dot(rel, self.normal)

    def holds(self, parts: np.ndarray, centers: np.ndarray, tol: np.ndarray) -> np.ndarray:
        """Whether the jaw lies flush (nothing of the part below the line within its span)
        and its contact segment holds the centre of mass's foot (an end, within the
        tolerance, counts: the limit of a stable push)."""
        seg_a, seg_b = self.segment()
        s_foot, _ = self.coordinates(centers)
        ok = (seg_b > seg_a + tol) & (s_foot >= seg_a - tol) & (s_foot <= seg_b + tol)
        rows = np.flatnonzero(ok)  # the flush test only where the foot is covered
        if len(rows):
            jaw = self.take(rows)
            base = _dot(jaw.origin, jaw.tangent)
            t = tol[rows]
            under = _depth(parts[rows], jaw.normal, jaw.tangent, base + jaw.a, base + jaw.b, t)
            ok[rows] = under >= _dot(jaw.origin, jaw.normal) - t
        return ok


def _edge_frames(
    parts: np.ndarray, edges: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each row's edge: start, unit tangent, inward normal (counter-clockwise), length."""
    starts, ends = _vertex(parts, edges), _vertex(parts, edges + 1)
    lengths = np.linalg.norm(ends - starts, axis=1)
    tangent = (ends - starts) / lengths[:, None]
    return starts, tangent, np.stack([-tangent[:, 1], tangent[:, 0]], axis=1), lengths


def _edge_span(
    starts: np.ndarray,
    tangent: np.ndarray,
    normal: np.ndarray,
    lengths: np.ndarray,
    one: np.ndarray,
    two: np.ndarray,
) -> _Jaw:
    """The first jaw flush on an edge (per row), spanning arc lengths ``one`` to ``two`` (in
    either order) from the edge's start."""
    low, high = np.minimum(one, two), np.maximum(one, two)
    return _Jaw(starts, tangent, normal, np.zeros(len(starts)), lengths, low, high)


def success(
    grasps: Candidates,
    vertices: np.ndarray,
    center: np.ndarray,
    width: float,
    friction: float,
    push_model: str = "conservative_slip",
    detail: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Whether each grasp achieves a conservative-slip push grasp with force closure on a
    (perturbed) part: a boolean per candidate, or, for K parts (``vertices`` K x N x 2,
    ``center`` K x 2), K x G. With ``detail``, also each one's push mode (a code into
    PUSH_MODES). The push model is the configuration space of the paper's Figure 3.5; see
    the module's docstring."""
    parts = np.asarray(vertices, dtype=float)
    one = parts.ndim == 2
    parts = parts[None] if one else parts
    centers = np.asarray(center, dtype=float).reshape(-1, 2)
    g, n = len(grasps), parts.shape[1]
    # Every candidate on every part is one row, with arrays of a row per edge: a few parts
    # and a block of candidates at a time, so memory stays bounded for any input.
    block = max(1, min(g, _BATCH_ELEMENTS // n))
    step = max(1, _BATCH_ELEMENTS // (block * n))
    won = np.zeros((len(parts), g), dtype=bool)
    modes = np.zeros((len(parts), g), dtype=np.int64)
    for first in range(0, len(parts), step):
        batch = slice(first, first + step)
        for start in range(0, g, block):
            some = slice(start, start + block)
            subset = grasps if block >= g else grasps.subset(np.arange(g)[some])
            won[batch, some], modes[batch, some] = _success_rows(
                subset, parts[batch], centers[batch], width, friction, push_model
            )
    if one:
        won, modes = won[0], modes[0]
    return (won, modes) if detail else won


def _success_rows(
    grasps: Candidates,
    parts_k: np.ndarray,
    centers_k: np.ndarray,
    width: float,
    mu: float,
    push_model: str,
) -> tuple[np.ndarray, np.ndarray]:
    alpha = math.atan(mu)
    k_parts, g = len(parts_k), len(grasps)
    part_of = np.repeat(np.arange(k_parts), g)  # row k * g + i is candidate i on part k
    centers = np.repeat(centers_k, g, axis=0)
    tol = np.repeat(TOLERANCE * np.ptp(parts_k, axis=1).max(axis=1), g)
    d = np.tile(grasps.directions, (k_parts, 1))
    u = np.stack([-d[:, 1], d[:, 0]], axis=1)  # left of the approach direction
    side = np.where(np.tile(grasps.angles, k_parts) >= 0, 1.0, -1.0)
    a = _dot(np.tile(grasps.points, (k_parts, 1)), u)
    lo = np.where(side > 0, a, a - width)
    hi = np.where(side > 0, a + width, a)
    first = _touch(parts_k, d, u, lo, hi, tol)
    found = np.isfinite(first.depth)
    extended = found & (first.high - first.low > tol)
    single = found & ~extended
    at_corner = single & ((np.abs(first.low - lo) <= tol) | (np.abs(first.high - hi) <= tol))
    mode = np.full(len(d), NONE)
    # The aligned positions each push can end in, by sample (0: where it starts).
    aligned: dict[int, list[tuple[_Jaw, np.ndarray]]] = {}

    # Flush: the jaw lands on a segment (or on points spread along it): aligned already.
    rows = np.flatnonzero(extended)
    if len(rows):
        mode[rows] = FLUSH
        origin = first.depth[rows, None] * d[rows]  # the jaw's line, lateral coordinate 0
        flush = _Jaw(
            origin, u[rows], d[rows], first.low[rows], first.high[rows], lo[rows], hi[rows]
        )
        aligned.setdefault(0, []).append((flush, rows))

    # A jaw corner on an edge: the pushes of Figure 3.5, in the frame of that corner.
    rows = np.flatnonzero(at_corner & (first.vertex < 0))
    if len(rows):
        starts, tangent, normal, lengths = _edge_frames(parts_k[part_of[rows]], first.edge[rows])
        p, c, t = first.point[rows], centers[rows], tol[rows]
        # The jaw extends from the corner along the edge toward its middle (tangent * k).
        toward = np.sign((lo[rows] + hi[rows]) / 2 - _dot(p, u[rows]))
        k = np.where(np.sign(_dot(tangent, u[rows])) * toward >= 0, 1.0, -1.0)
        cos_phi = _dot(d[rows], normal)
        sin_phi = np.maximum(k * _dot(d[rows], tangent), 0.0)  # the face leans away: >= 0
        r = _dot(c - p, normal)  # the centre of mass's height above the edge
        sigma = k * _dot(c - p, tangent)  # its foot, from the corner toward the jaw
        pushed = (cos_phi > 0) & (r > t)
        # Zero slip: the corner inside the inverse friction cone from the centre of mass
        # (|sigma| <= mu r: its bounds b1, b2) and the push line passing the centre of mass
        # on the side that turns the edge down onto the jaw.
        zero = pushed & (np.abs(sigma) <= mu * r) & (sigma * cos_phi - r * sin_phi > t)
        # Conservative slip: beyond the cone on the jaw's side the part turns toward the
        # jaw and the corner slides toward the foot whatever the path, until the corner
        # enters the cone (at sigma = mu r), where the push must be in the friction cone to
        # keep turning it toward the jaw.
        slip = (
            pushed
            & ~zero
            & (push_model == "conservative_slip")
            & (sigma > mu * r)
            & (sin_phi < mu * cos_phi)
        )
        s_p = _dot(p - starts, tangent)
        mode[rows[zero]] = ZERO_SLIP
        mode[rows[slip]] = SLIP
        for j, fraction in enumerate(SLIP_SAMPLES):
            sub = np.flatnonzero(zero | slip if j == 0 else slip)
            if not len(sub):
                continue
            corner = s_p + k * np.where(slip, fraction * (sigma - mu * r), 0.0)
            jaw = _edge_span(starts, tangent, normal, lengths, corner, corner + k * width)
            aligned.setdefault(j, []).append((jaw.take(sub), rows[sub]))

    # A vertex of the part on the jaw's face, the contact normal the jaw's. The votes of
    # the cone's edges and the push turn the part about it toward the centre of mass's
    # side, bringing the edge on that side down onto the jaw. Inside the inverse friction
    # cone the vertex sticks; outside it slides along the face away from the centre of
    # mass (the friction on the part leans toward it) and, should it reach the jaw's end,
    # the jaw's corner slides on along that edge toward the foot as in a conservative slip.
    rows = np.flatnonzero(single & ~at_corner & (first.vertex >= 0))
    if len(rows):
        polys, c, t = parts_k[part_of[rows]], centers[rows], tol[rows]
        v_index = first.vertex[rows]
        v = _vertex(polys, v_index)
        lam = _dot(c - v, u[rows])  # the centre of mass's foot on the face, from v
        r = _dot(c - v, d[rows])
        toward = np.sign(lam)
        # Each neighbour edge's run toward the centre of mass's side and rise off the face:
        # the one with the lower slope meets the jaw first.
        slopes = []
        for neighbour in (v_index + 1, v_index - 1):
            w = _vertex(polys, neighbour) - v
            run = toward * _dot(w, u[rows])
            rise = _dot(w, d[rows])
            slopes.append(np.where(run > t, rise / np.where(run > t, run, 1.0), np.inf))
        take_next = slopes[0] <= slopes[1]
        slope = np.minimum(slopes[0], slopes[1])
        edge = np.where(take_next, v_index, v_index - 1)
        starts, tangent, normal, lengths = _edge_frames(polys, edge)
        k = np.where(take_next, 1.0, -1.0)  # away from the vertex along the edge
        s_v = np.where(take_next, 0.0, lengths)
        l_v = _dot(v, u[rows])
        reach = np.where(toward > 0, hi[rows] - l_v, l_v - lo[rows])  # toward the foot
        # The aligned edge's frame: the foot's distance from v along it, and the height.
        sigma2 = k * _dot(c - v, tangent)
        r2 = _dot(c - v, normal)
        turns = np.isfinite(slope) & (r > t) & (np.abs(lam) > t) & (r2 > t)
        # Sticking, checked where it is hardest: once aligned (the turn about the vertex
        # tilts the line to the centre of mass further from the normal as it goes).
        stick = turns & (np.abs(lam) <= mu * r) & (sigma2 <= mu * r2)
        slide = (
            turns
            & ~stick
            & (push_model == "conservative_slip")
            & (slope < mu)
            & ((sigma2 > mu * r2) | (slope * r2 < sigma2))
        )
        mode[rows[stick]] = VERTEX
        mode[rows[slide]] = SLIP
        # Where the jaw's back end can be once aligned, along the edge away from v: where
        # it started (stick), or anywhere from there to the corner's stop at the cone's
        # bound (slide).
        back_start = reach - width
        back_stop = np.where(slide, np.maximum(0.0, sigma2 - mu * r2), back_start)
        for j, fraction in enumerate(SLIP_SAMPLES):
            sub = np.flatnonzero(stick | slide if j == 0 else slide)
            if not len(sub):
                continue
            back = back_start + fraction * (back_stop - back_start)
            jaw = _edge_span(
                starts, tangent, normal, lengths, s_v + k * back, s_v + k * (back + width)
            )
            aligned.setdefault(j, []).append((jaw.take(sub), rows[sub]))

    result = np.zeros(len(d), dtype=bool)
    if aligned and alpha > 0:  # two frictionless contacts never close
        for j in sorted(aligned):
            jaw = _Jaw.concat([jaw for jaw, _ in aligned[j]])
            owner = np.concatenate([rows for _, rows in aligned[j]])
            if j == 0:
                result[owner] = True
            # Every aligned position a push can end in must close: each sample only for
            # the rows still in the running.
            keep = np.flatnonzero(result[owner])
            if not len(keep):
                continue
            jaw, owner = jaw.take(keep), owner[keep]
            polys = parts_k[part_of[owner]]
            ok = _aligned_closure(polys, centers[owner], jaw, alpha, tol[owner])
            result[owner[~ok]] = False
    return result.reshape(k_parts, g), mode.reshape(k_parts, g)


def jaw_faces(
    grasps: Candidates, vertices: np.ndarray, width: float
) -> tuple[np.ndarray, np.ndarray]:
    """Where each grasp's jaws first touch the part, before any push moves it: the first
    jaw's face and the second's (closing from the far side over the same span), each as its
    two end points (G x 2 x 2). A jaw that misses the part has NaN ends."""
    g = len(grasps)
    parts = np.broadcast_to(vertices, (g, *vertices.shape))
    tol = np.full(g, TOLERANCE * float(np.ptp(vertices, axis=0).max()))
    d = grasps.directions
    u = np.stack([-d[:, 1], d[:, 0]], axis=1)
    a = _dot(grasps.points, u)
    lo = np.where(grasps.angles >= 0, a, a - width)
    hi = lo + width
    faces = []
    for depth_axis, sign in ((d, 1.0), (-d, -1.0)):
        depth = sign * _depth(parts, depth_axis, u, lo, hi, tol)
        depth = np.where(np.isfinite(depth), depth, np.nan)
        faces.append(
            np.stack(
                [depth[:, None] * d + lo[:, None] * u, depth[:, None] * d + hi[:, None] * u], 1
            )
        )
    return faces[0], faces[1]


def _friction_closure(
    jaw: _Jaw, q_s: np.ndarray, q_h: np.ndarray, far_normal: np.ndarray, alpha: float
) -> np.ndarray:
    """Nguyen's test: some point a of the first jaw's contact segment with the line a-q
    inside the cone at a (the jaw's normal) and inside the cone at q (``far_normal``, the
    inward normal of the edge the second jaw's corner touches)."""
    seg_a, seg_b = jaw.segment()
    mu = math.tan(alpha)
    lo1, hi1 = q_s - mu * q_h, q_s + mu * q_h  # the cone at the first jaw
    # Rays from q along the far normal turned by +-alpha, to the first jaw's line (h = 0).
    hits = []
    for turn in (alpha, -alpha):
        ray = _rotate(far_normal, turn)
        ray_h = _dot(ray, jaw.normal)
        ray_s = _dot(ray, jaw.tangent)
        reach = np.where(ray_h < -1e-12, q_h / np.maximum(-ray_h, 1e-12), np.inf)
        hit = q_s + reach * ray_s
        hits.append(np.where(np.isfinite(reach), hit, np.where(ray_s > 0, np.inf, -np.inf)))
    cone_lo, cone_hi = np.minimum(hits[0], hits[1]), np.maximum(hits[0], hits[1])
    # The far normal must point back toward the first jaw for its cone to reach the line.
    facing = _dot(far_normal, jaw.normal) < 0
    low = np.maximum.reduce([seg_a, lo1, cone_lo])
    high = np.minimum.reduce([seg_b, hi1, cone_hi])
    return np.asarray(facing & (high > low + 1e-12))


def _aligned_closure(
    parts: np.ndarray, centers: np.ndarray, jaw: _Jaw, alpha: float, tol: np.ndarray
) -> np.ndarray:
    """Does the aligned first jaw hold (flush, over the centre of mass), and does the
    second jaw, closing parallel to it over the same span, reach force closure: on a convex
    vertex or a parallel face near enough the contact segment, by friction (Nguyen) where
    its corner meets an edge, or by slip closure, its corner slipping down that edge to the
    next one (a concave corner), where friction closure holds with the jaws shifted along
    by the slip? One row per aligned jaw, each with its own part."""
    ok = jaw.holds(parts, centers, tol)
    # The second jaw sweeps from deep inside back toward the line over the same span.
    base = _dot(jaw.origin, jaw.tangent)
    far = _touch(parts, -jaw.normal, jaw.tangent, base + jaw.a, base + jaw.b, tol)
    q_s, q_h = jaw.coordinates(far.point)
    ok &= np.isfinite(far.depth) & (q_h > tol)
    seg_a, seg_b = jaw.segment()
    # The far contact a vertex or points spread along the second jaw's face (a face
    # parallel to the first jaw, or several vertices at one height): the contact normal is
    # the jaw's, and Nguyen's test is whether the contacts come within mu times the gap of
    # the first jaw's contact segment, laterally (a convex vertex opposite the segment, the
    # paper's convex-vertex closure, is the case of no offset).
    mu = math.tan(alpha)
    point_contact = far.high - far.low <= tol
    vi = np.maximum(far.vertex, 0)
    here = _vertex(parts, vi)
    convex = _cross(here - _vertex(parts, vi - 1), _vertex(parts, vi + 1) - here) > 0
    on_face = ~point_contact | ((far.vertex >= 0) & convex)
    gap = np.maximum(far.low - base - seg_b, seg_a - (far.high - base))
    vertex_closure = on_face & (gap < mu * q_h)
    on_edge = point_contact & (far.vertex < 0)
    far_normal = _edge_frames(parts, far.edge)[2]
    friction = on_edge & _friction_closure(jaw, q_s, q_h, far_normal, alpha)
    # Slip closure: the corner slides down the far edge (toward the first jaw) to the
    # vertex v at its lower end, the part shifting along the jaws by as much; there, in the
    # concave corner, it meets the adjacent edge, and friction closure must hold on that
    # edge with the jaws at their shifted span (which must still hold the part flush over
    # the centre of mass).
    slipping = on_edge & ~friction & ok
    slip = np.zeros_like(slipping)
    rows = np.flatnonzero(slipping)
    if len(rows):  # only where it can matter: the arrays below are per slipping candidate
        sub, edges, qs, qh = jaw.take(rows), far.edge[rows], q_s[rows], q_h[rows]
        polys, t = parts[rows], tol[rows]
        ends = np.stack([_vertex(polys, edges), _vertex(polys, edges + 1)], axis=1)
        heights = np.stack([sub.coordinates(ends[:, 0])[1], sub.coordinates(ends[:, 1])[1]], 1)
        lower = np.argmin(heights, axis=1)  # 0: the far edge's start, 1: its end
        v = ends[np.arange(len(rows)), lower]
        v_s, v_h = sub.coordinates(v)
        adjacent = np.where(lower == 0, edges - 1, edges + 1)
        v_before = np.where((lower == 0)[:, None], _vertex(polys, edges - 1), ends[:, 0])
        v_after = np.where((lower == 0)[:, None], ends[:, 1], _vertex(polys, edges + 2))
        # The corner lodges where the far edge meets the adjacent one: a concave corner
        # (past a convex one it would leave the part's edge).
        v_concave = _cross(v - v_before, v_after - v) < 0
        moved = sub.shifted(v_s - qs)
        slip[rows] = (
            v_concave
            & (v_h > t)
            & (v_h < qh)
            & moved.holds(polys, centers[rows], t)
            & _friction_closure(moved, v_s, v_h, _edge_frames(polys, adjacent)[2], alpha)
        )
    return ok & (vertex_closure | friction | slip)


#: Perturbations are evaluated in chunks of this many consecutive indices (the unit of work
#: spread over workers, and of the sums, which are always added in chunk order).
CHUNK = 10

#: Evaluate one perturbation set: (alive candidates, index of its first perturbation, count)
#: -> (weighted wins per candidate, total weight, perturbations used).
Evaluator = Callable[[Candidates, int, int], tuple[np.ndarray, float, int]]


def chunks(start: int, count: int) -> list[tuple[int, int]]:
    """The chunks of perturbations start .. start+count-1: (first index, size) each."""
    return [
        (first, min(CHUNK, start + count - first)) for first in range(start, start + count, CHUNK)
    ]


def evaluate_chunk(
    points: np.ndarray,
    center: np.ndarray,
    grasps: Candidates,
    vertex_std: float | np.ndarray,
    com_std: float | None,
    width: float,
    friction: float,
    first: int,
    count: int,
    seed: int,
    weighting: str = "density",
    push_model: str = "conservative_slip",
) -> tuple[np.ndarray, float]:
    """Perturbations first .. first+count-1: each candidate's weighted successes, and their
    total weight."""
    indices = np.arange(first, first + count)
    vertices, centers, log_density = perturb(points, center, vertex_std, com_std, indices, seed)
    # Densities share one constant across chunks and sets, so the weights add up.
    weights = np.exp(log_density) if weighting == "density" else np.ones(count)
    won = np.asarray(success(grasps, vertices, centers, width, friction, push_model))
    wins = np.zeros(len(grasps))
    for k in range(count):  # in order: the same sums however the chunks are spread
        wins += weights[k] * won[k]
    return wins, float(weights.sum())


def local_evaluator(
    points: np.ndarray,
    center: np.ndarray,
    vertex_std: float | np.ndarray,
    com_std: float | None,
    width: float,
    friction: float,
    seed: int,
    weighting: str = "density",
    push_model: str = "conservative_slip",
) -> Evaluator:
    """Every chunk in this process."""

    def evaluate(grasps: Candidates, start: int, count: int) -> tuple[np.ndarray, float, int]:
        wins, total = np.zeros(len(grasps)), 0.0
        for first, size in chunks(start, count):
            chunk_wins, weight = evaluate_chunk(
                points,
                center,
                grasps,
                vertex_std,
                com_std,
                width,
                friction,
                first,
                size,
                seed,
                weighting,
                push_model,
            )
            wins += chunk_wins
            total += weight
        return wins, total, count

    return evaluate


def analyze(
    grasps: Candidates,
    schedule: list[int],
    elimination: float,
    evaluate: Evaluator,
    seed: int,
) -> tuple[np.ndarray, int, np.ndarray, int]:
    """Algorithm 1 with adaptive elimination: Q for every candidate (eliminated candidates
    keep the Q they had when removed), the number of grasp-perturbation evaluations, the
    indices still alive at the end, and the perturbations used."""
    alive = np.arange(len(grasps))
    wins = np.zeros(len(grasps))
    weights_seen = np.zeros(len(grasps))
    evaluations = used = 0
    ties = np.random.default_rng([seed, 2**31])
    start = 0
    for m, count in enumerate(schedule):
        set_wins, weight, done = evaluate(grasps.subset(alive), start, count)
        start += count
        wins[alive] += set_wins
        weights_seen[alive] += weight
        evaluations += done * len(alive)
        used += done
        if m < len(schedule) - 1 and elimination > 0 and len(alive) > 1:
            quality = wins[alive] / np.maximum(weights_seen[alive], 1e-300)
            # Rounded first: (1 - 0.1) * 50 is 45.000000000000007, and must keep 45.
            keep = max(1, math.ceil(round((1 - elimination) * len(alive), 9)))
            # The top candidates by Q so far, ties broken at random (seeded).
            order = np.lexsort((ties.random(len(alive)), -quality))
            alive = np.sort(alive[order[:keep]])
    quality = np.divide(wins, weights_seen, out=np.zeros_like(wins), where=weights_seen > 0)
    return np.clip(quality, 0.0, 1.0), evaluations, alive, used
