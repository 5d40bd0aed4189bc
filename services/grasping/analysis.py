"""Push grasps of 2-D polygonal parts under shape uncertainty (after Kehoe et al., chapter 3 of
the original dissertation: Algorithms 1 and 2), vectorised with numpy over candidate grasps.

A candidate grasp is a nominal contact point ``p`` on the part and an approach direction
``d`` (the filtered edge's inward normal turned by the approach angle phi). The first jaw, of
width ``w``, sweeps in from infinity along ``d`` with one corner on the approach line (the
jaw lies to the left of the line for phi >= 0, to the right for phi < 0, left and right seen
along ``d``). For each perturbed part (every vertex and the centre of mass drawn from
isotropic Gaussians) a grasp succeeds when:

1. ``f_C``: the jaw's first contact is its corner on an edge of the part (a part vertex on
   the jaw's face is counted as a failure: conservative);
2. ``f_alpha``, zero-slip push: the push direction lies in the friction cone of that edge,
   Mason's voting theorem (the cone's two edges and the push direction) turns the part
   toward alignment with the jaw, the jaw can lie flush on the edge, and the centre of mass
   projects inside the jaw's contact segment; conservative-slip push: outside the cone the
   corner slides along the edge, which is accepted only when the sliding moves it toward the
   centre of mass's foot on the edge and the rotation is toward alignment; the aligned
   position is then anywhere between the first contact and the foot;
3. ``f_beta``, force closure with the second jaw closing parallel to the first over the same
   lateral span, on every aligned position the push can end in: convex-vertex closure (the
   second jaw's first contact is a convex vertex whose projection falls inside the first
   jaw's contact segment), friction closure (its corner meets an edge, and some line
   between the two contacts lies in both friction cones: Nguyen's condition), or slip
   closure (outside that cone the corner slides down the edge into the concave corner it
   makes with the next edge, the part shifting along the jaws by as much, and friction
   closure holds there with the first jaw still flush over the centre of mass).

Where this reading is stricter than the paper's (a first contact of a part vertex on the
jaw's face, a slip past a convex corner), the grasp counts as a failure, so Q stays a lower
bound on the probability of force closure.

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
    "Candidates",
    "Evaluator",
    "analyze",
    "candidates",
    "chunks",
    "evaluate_chunk",
    "filter_polygon",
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
    merged = _merge_collinear(points, 1e-9)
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
        if not ring.is_simple or Polygon(candidate).area <= _EPS:
            continue
        candidate = _merge_collinear(candidate if ring.is_ccw else candidate[::-1], 1e-9)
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
    points: np.ndarray, filter_distance: float, density: float, approach_angles: np.ndarray
) -> Candidates:
    """Algorithm 2's candidates: on each filtered edge, density x (length / mean length)
    points evenly spaced inside the edge, mapped to the nearest point of the original
    polygon's boundary; each with every approach angle."""
    filtered = filter_polygon(points, filter_distance)
    starts, ends = filtered, np.roll(filtered, -1, axis=0)
    lengths = np.linalg.norm(ends - starts, axis=1)
    mean = lengths.mean()
    nominal, normals, edges = [], [], []
    for e, (a, b, length) in enumerate(zip(starts, ends, lengths, strict=True)):
        count = max(1, round(density * length / mean))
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
    """The nearest point of the polygon's boundary to each point (M x 2), vectorised."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    rel = points[:, None, :] - a[None, :, :]  # M x E x 2
    t = np.clip(np.einsum("mek,ek->me", rel, ab) / np.einsum("ek,ek->e", ab, ab), 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    distance = np.linalg.norm(points[:, None, :] - nearest, axis=2)
    pick = np.argmin(distance, axis=1)
    return np.asarray(nearest[np.arange(len(points)), pick])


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


def _centroids(vertices: np.ndarray) -> np.ndarray:
    """Area centroids of many polygons (count x N x 2), by the shoelace formula."""
    x, y = vertices[..., 0], vertices[..., 1]
    xn, yn = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * yn - xn * y
    area = cross.sum(axis=1) / 2
    cx = ((x + xn) * cross).sum(axis=1) / (6 * area)
    cy = ((y + yn) * cross).sum(axis=1) / (6 * area)
    return np.stack([cx, cy], axis=1)


def _first_contact(
    vertices: np.ndarray,
    depth_axis: np.ndarray,
    lateral_axis: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where a segment jaw spanning lateral coordinates [lo, hi], swept along +depth_axis from
    -infinity, first touches the polygon: the depth, the point, the edge index, and whether
    the touch is a jaw corner on an edge (True) or a polygon vertex on the jaw face (False).
    Vectorised over G jaws (axes G x 2, lo/hi G)."""
    starts, ends = vertices, np.roll(vertices, -1, axis=0)
    ls, le = lateral_axis @ starts.T, lateral_axis @ ends.T  # G x E
    hs, he = depth_axis @ starts.T, depth_axis @ ends.T
    span = le - ls
    safe = np.where(np.abs(span) > _EPS, span, np.inf)
    t_lo = (lo[:, None] - ls) / safe
    t_hi = (hi[:, None] - ls) / safe
    t0 = np.clip(np.minimum(t_lo, t_hi), 0.0, 1.0)
    t1 = np.clip(np.maximum(t_lo, t_hi), 0.0, 1.0)
    flat = np.abs(span) <= _EPS  # an edge along the depth axis: in the strip or not at all
    inside_flat = flat & (ls >= lo[:, None] - _EPS) & (ls <= hi[:, None] + _EPS)
    t0 = np.where(flat, 0.0, t0)
    t1 = np.where(flat, 1.0, t1)
    overlaps = np.where(flat, inside_flat, t1 > t0 + _EPS)
    d0 = hs + t0 * (he - hs)
    d1 = hs + t1 * (he - hs)
    pick_first = d0 <= d1
    depth = np.where(overlaps, np.where(pick_first, d0, d1), np.inf)
    t = np.where(pick_first, t0, t1)
    edge = np.argmin(depth, axis=1)
    rows = np.arange(len(lo))
    best_t = t[rows, edge]
    best_depth = depth[rows, edge]
    point = starts[edge] + best_t[:, None] * (ends[edge] - starts[edge])
    on_edge = (best_t > 1e-7) & (best_t < 1 - 1e-7)
    return best_depth, point, edge, on_edge


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.asarray(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def success(
    grasps: Candidates, vertices: np.ndarray, center: np.ndarray, width: float, friction: float
) -> np.ndarray:
    """Whether each grasp achieves a conservative-slip push grasp with force closure on one
    (perturbed) part: a boolean per candidate."""
    alpha = math.atan(friction)
    d = grasps.directions
    u = np.stack([-d[:, 1], d[:, 0]], axis=1)  # left of the approach direction
    side = np.where(grasps.angles >= 0, 1.0, -1.0)
    a = np.einsum("ij,ij->i", grasps.points, u)
    lo = np.where(side > 0, a, a - width)
    hi = np.where(side > 0, a + width, a)
    _, contact, edge, on_edge = _first_contact(vertices, d, u, lo, hi)
    starts, ends = vertices[edge], np.roll(vertices, -1, axis=0)[edge]
    lengths = np.linalg.norm(ends - starts, axis=1)
    tangent = (ends - starts) / lengths[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # inward (counter-clockwise)
    # phi': the signed angle from the push direction to the edge's inward normal.
    phi = np.arctan2(_cross(d, normal), np.einsum("ij,ij->i", d, normal))
    ok = on_edge & (np.abs(phi) < math.pi / 2 - 1e-6)

    # Mason's voting theorem: the torque sense about the centre of mass of the cone's edges
    # and the push direction; the part must turn toward alignment (phi' toward 0).
    lever = contact - center
    votes = (
        np.sign(_cross(lever, _rotate(normal, alpha)))
        + np.sign(_cross(lever, _rotate(normal, -alpha)))
        + np.sign(_cross(lever, d))
    )
    turn = np.sign(votes)
    toward = (np.abs(phi) < 1e-9) | (turn == -np.sign(phi))
    ok &= toward
    # The jaw's extension along the edge once flush, and the centre of mass's foot.
    # (the jaw extends from the touching corner toward its middle: either corner can touch)
    toward_middle = (lo + hi) / 2 - np.einsum("ij,ij->i", contact, u)
    along_jaw = np.sign(np.einsum("ij,ij->i", tangent, u) * toward_middle)
    along_jaw = np.where(along_jaw == 0, 1.0, along_jaw)
    s_contact = np.einsum("ij,ij->i", contact - starts, tangent)
    s_foot = np.einsum("ij,ij->i", center - starts, tangent)
    sticks = np.abs(phi) <= alpha
    # A slipping corner slides along the edge with the push's tangential component; it must
    # slide toward the foot, and the foot must be within one jaw width of the contact.
    slide = np.sign(np.einsum("ij,ij->i", d, tangent))
    toward_foot = slide * (s_foot - s_contact) > 0
    ok &= sticks | toward_foot
    # The aligned corner positions: the contact (zero slip), or anywhere from the contact to
    # the foot (conservative slip): check the two ends and the middle.
    far = np.where(sticks, s_contact, s_foot)
    result = ok.copy()
    for fraction in (0.0, 0.5, 1.0):
        rows = np.flatnonzero(result)  # only the candidates still in the running
        if not len(rows):
            break
        corner = s_contact[rows] + fraction * (far[rows] - s_contact[rows])
        result[rows] = _aligned_closure(
            vertices,
            center,
            starts[rows],
            tangent[rows],
            normal[rows],
            lengths[rows],
            corner,
            along_jaw[rows],
            width,
            alpha,
        )
    return result


@dataclass(frozen=True)
class _Jaw:
    """The first jaw flush on an edge, per candidate: the edge's start point, tangent and
    inward normal, its length, and the jaw's span [a, b] in arc length along the edge."""

    starts: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    lengths: np.ndarray
    a: np.ndarray
    b: np.ndarray

    def take(self, rows: np.ndarray) -> _Jaw:
        return _Jaw(
            *(getattr(self, f)[rows] for f in ("starts", "tangent", "normal", "lengths", "a", "b"))
        )

    def shifted(self, by: np.ndarray) -> _Jaw:
        return _Jaw(self.starts, self.tangent, self.normal, self.lengths, self.a + by, self.b + by)

    def holds(self, vertices: np.ndarray, center: np.ndarray) -> np.ndarray:
        """Whether the jaw lies flush on the edge (no vertex within its span beyond the
        edge's line) and its contact segment holds the centre of mass's foot."""
        seg_a, seg_b = self.segment()
        s_foot = np.einsum("ij,ij->i", center - self.starts, self.tangent)
        ok = (seg_b > seg_a + 1e-9) & (s_foot > seg_a) & (s_foot < seg_b)
        rel = vertices[None, :, :] - self.starts[:, None, :]  # G x N x 2
        s_v = np.einsum("gnk,gk->gn", rel, self.tangent)
        h_v = np.einsum("gnk,gk->gn", rel, self.normal)
        within = (s_v > self.a[:, None] + 1e-9) & (s_v < self.b[:, None] - 1e-9)
        return ok & ~(within & (h_v < -1e-9)).any(axis=1)

    def segment(self) -> tuple[np.ndarray, np.ndarray]:
        """The contact segment: the jaw's span on the edge."""
        return np.maximum(self.a, 0.0), np.minimum(self.b, self.lengths)

    def coordinates(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length along the edge and height above its line (into the part)."""
        rel = points - self.starts
        return np.einsum("ij,ij->i", rel, self.tangent), np.einsum("ij,ij->i", rel, self.normal)


def _edge_normals(vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    starts, ends = vertices[edges], vertices[(edges + 1) % len(vertices)]
    tangent = (ends - starts) / np.linalg.norm(ends - starts, axis=1)[:, None]
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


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
        ray_h = np.einsum("ij,ij->i", ray, jaw.normal)
        ray_s = np.einsum("ij,ij->i", ray, jaw.tangent)
        reach = np.where(ray_h < -1e-12, q_h / np.maximum(-ray_h, 1e-12), np.inf)
        hit = q_s + reach * ray_s
        hits.append(np.where(np.isfinite(reach), hit, np.where(ray_s > 0, np.inf, -np.inf)))
    cone_lo, cone_hi = np.minimum(hits[0], hits[1]), np.maximum(hits[0], hits[1])
    # The far normal must point back toward the first jaw for its cone to reach the line.
    facing = np.einsum("ij,ij->i", far_normal, jaw.normal) < 0
    low = np.maximum.reduce([seg_a, lo1, cone_lo])
    high = np.minimum.reduce([seg_b, hi1, cone_hi])
    return np.asarray(facing & (high > low + 1e-12))


def _aligned_closure(
    vertices: np.ndarray,
    center: np.ndarray,
    starts: np.ndarray,
    tangent: np.ndarray,
    normal: np.ndarray,
    lengths: np.ndarray,
    corner: np.ndarray,
    along_jaw: np.ndarray,
    width: float,
    alpha: float,
) -> np.ndarray:
    """The first jaw flush on ``edge`` with its corner at arc length ``corner``, extending
    ``along_jaw`` (+-1 along the edge) by ``width``: does it hold (flush, over the centre of
    mass), and does the second jaw, closing parallel to it over the same span, reach force
    closure: on a convex vertex over the contact segment, by friction (Nguyen) where its
    corner meets an edge, or by slip closure, its corner slipping down that edge to the
    next one (a concave corner), where friction closure holds with the jaws shifted along
    by the slip?"""
    jaw = _Jaw(
        starts,
        tangent,
        normal,
        lengths,
        np.minimum(corner, corner + along_jaw * width),
        np.maximum(corner, corner + along_jaw * width),
    )
    ok = jaw.holds(vertices, center)
    # The second jaw sweeps from deep inside back toward the edge's line over the same span:
    # its first contact is the part's deepest point in the strip.
    origin = np.einsum("ij,ij->i", starts, tangent)
    depth, point, far_edge, on_edge = _first_contact(
        vertices, -normal, tangent, origin + jaw.a, origin + jaw.b
    )
    q_s, q_h = jaw.coordinates(point)
    ok &= np.isfinite(depth) & (q_h > 1e-9)
    n = len(vertices)
    seg_a, seg_b = jaw.segment()
    # Convex-vertex closure: a convex vertex (the polygon is counter-clockwise) projecting
    # inside the contact segment.
    at_start = np.linalg.norm(point - vertices[far_edge], axis=1) < 1e-7
    before = np.where(at_start[:, None], vertices[(far_edge - 1) % n], vertices[far_edge])
    after = np.where(at_start[:, None], vertices[(far_edge + 1) % n], vertices[(far_edge + 2) % n])
    convex = _cross(point - before, after - point) > 0
    vertex_closure = ~on_edge & convex & (q_s > seg_a) & (q_s < seg_b)
    friction = on_edge & _friction_closure(jaw, q_s, q_h, _edge_normals(vertices, far_edge), alpha)
    # Slip closure: the corner slides down the far edge (toward the first jaw) to the
    # vertex v at its lower end, the part shifting along the jaws by as much; there, in the
    # concave corner, it meets the adjacent edge, and friction closure must hold on that
    # edge with the jaws at their shifted span (which must still hold the part flush over
    # the centre of mass).
    slipping = on_edge & ~friction & ~vertex_closure & ok
    slip = np.zeros_like(slipping)
    rows = np.flatnonzero(slipping)
    if len(rows):  # only where it can matter: the arrays below are per slipping candidate
        sub, edges, qs, qh = jaw.take(rows), far_edge[rows], q_s[rows], q_h[rows]
        ends = np.stack([vertices[edges], vertices[(edges + 1) % n]], axis=1)
        heights = np.stack([sub.coordinates(ends[:, 0])[1], sub.coordinates(ends[:, 1])[1]], 1)
        lower = np.argmin(heights, axis=1)  # 0: the far edge's start, 1: its end
        v = ends[np.arange(len(rows)), lower]
        v_s, v_h = sub.coordinates(v)
        adjacent = np.where(lower == 0, (edges - 1) % n, (edges + 1) % n)
        v_before = np.where((lower == 0)[:, None], vertices[(edges - 1) % n], ends[:, 0])
        v_after = np.where((lower == 0)[:, None], ends[:, 1], vertices[(edges + 2) % n])
        # The corner lodges where the far edge meets the adjacent one: a concave corner
        # (past a convex one it would leave the part's edge).
        v_concave = _cross(v - v_before, v_after - v) < 0
        moved = sub.shifted(v_s - qs)
        slip[rows] = (
            v_concave
            & (v_h > 1e-9)
            & (v_h < qh)
            & moved.holds(vertices, center)
            & _friction_closure(moved, v_s, v_h, _edge_normals(vertices, adjacent), alpha)
        )
    # Two frictionless contacts (mu = 0) never close: nothing resists a force along the
    # jaws, however the part lies between them.
    return ok & (vertex_closure | friction | slip) & (alpha > 0)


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
) -> tuple[np.ndarray, float]:
    """Perturbations first .. first+count-1: each candidate's weighted successes, and their
    total weight."""
    indices = np.arange(first, first + count)
    vertices, centers, log_density = perturb(points, center, vertex_std, com_std, indices, seed)
    # Densities share one constant across chunks and sets, so the weights add up.
    weights = np.exp(log_density) if weighting == "density" else np.ones(count)
    wins = np.zeros(len(grasps))
    for k in range(count):
        wins += weights[k] * success(grasps, vertices[k], centers[k], width, friction)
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
