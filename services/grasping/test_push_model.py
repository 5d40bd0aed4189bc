"""The push model of chapter 3 (the configuration space of Figure 3.5) and the properties Q must
have: invariance, sure grasps, monotonicity in the tolerances, mu = 0, and agreement with the
pymunk simulation (the analysis never credits a grasp the simulation drops)."""

from __future__ import annotations

import itertools
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import LinearRing
from shapely.geometry import Polygon as ShapelyPolygon

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import analysis  # noqa: E402
from analysis import FLUSH, SLIP, VERTEX, ZERO_SLIP, Candidates  # noqa: E402
from simulation import PoseGrasp, simulate  # noqa: E402
from whiskers import diagram, whisker_png, whisker_svg  # noqa: E402

PARTS = HERE.parent.parent / "datasets" / "parts" / "brackets"
ANGLES = np.radians([-15.0, -7.5, 0.0, 7.5, 15.0])
#: More examples for a deeper run: GRASP_EXAMPLES=1500 pytest services/grasping
SLIPPY = settings(
    max_examples=int(os.environ.get("GRASP_EXAMPLES", "40")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def _part(name: str) -> tuple[np.ndarray, np.ndarray]:
    data = json.loads((PARTS / f"{name}.json").read_text())
    points = analysis.validate_polygon(np.array(data["polygon"], dtype=float))
    center = np.array(data.get("center_of_mass", _centroid(points)), dtype=float)
    return points, center


def _centroid(points: np.ndarray) -> np.ndarray:
    c = ShapelyPolygon(points).centroid
    return np.array([c.x, c.y])


def _quality(
    polygon: np.ndarray,
    width: float,
    std: float = 0.0,
    com_std: float = 0.0,
    friction: float = 0.7,
    center: np.ndarray | None = None,
    n: int = 100,
    push_model: str = "conservative_slip",
    density: float = 1.5,
    seed: int = 0,
) -> tuple[np.ndarray, Candidates]:
    """Q of every candidate, the way the service runs it (in the centre of mass's frame)."""
    points = analysis.validate_polygon(np.asarray(polygon, dtype=float))
    com = _centroid(points) if center is None else np.asarray(center, dtype=float)
    points = points - com
    grasps = analysis.candidates(points, 0.0, density, ANGLES)
    evaluate = analysis.local_evaluator(
        points, np.zeros(2), std, com_std, width, friction, seed, "mean", push_model
    )
    quality, *_ = analysis.analyze(grasps, [n], 0.0, evaluate, seed)
    return quality, grasps


def _one(point: tuple[float, float], tilt_deg: float) -> Candidates:
    """A jaw whose corner is at ``point`` on a bottom edge (y = 0, the part above), its face
    leaning away from the edge by ``tilt_deg`` and its body extending toward +x."""
    tilt = math.radians(tilt_deg)
    direction = np.array([[math.sin(tilt), math.cos(tilt)]])
    return Candidates(np.array([point], float), direction, np.array([-1.0]), np.array([0]), BOX)


BOX = np.array([[-5, 0], [5, 0], [5, 2], [-5, 2]], dtype=float)


@pytest.mark.parametrize(
    ("corner_x", "tilt", "mode", "slip_ok", "zero_ok"),
    [
        # mu 0.5, the centre of mass 1 above the edge at x = 0: the inverse friction cone
        # meets the edge at x = -0.5 .. 0.5 (b1, b2).
        (-0.3, 10, ZERO_SLIP, True, True),  # inside the cone, the push turns it onto the jaw
        (-0.1, 10, None, False, False),  # inside, but the push line passes the wrong side
        (0.3, 10, None, False, False),  # the foot behind the corner: turns away
        (-1.0, 10, SLIP, True, False),  # beyond the cone, toward the jaw: conservative slip
        (-1.0, 30, None, False, False),  # ... pushed outside the friction cone: not sure
        (-2.5, 10, None, False, False),  # the foot beyond the jaw's reach (width 2)
    ],
)
def test_the_configuration_space_of_figure_3_5(
    corner_x: float, tilt: float, mode: int | None, slip_ok: bool, zero_ok: bool
):
    grasp = _one((corner_x, 0.0), tilt)
    center = np.array([0.0, 1.0])
    ok, modes = analysis.success(grasp, BOX, center, 2.0, 0.5, detail=True)
    assert bool(ok[0]) is slip_ok
    if mode is not None:
        assert modes[0] == mode
    zero = analysis.success(grasp, BOX, center, 2.0, 0.5, "zero_slip")
    assert bool(zero[0]) is zero_ok


def test_a_vertex_on_the_jaw_turns_its_edge_down():
    # A jaw wider than the face meets the face's lower vertex first (the face tilted by
    # 0.6 degrees): inside the inverse friction cone it sticks and the face comes down.
    tall = np.array([[0, -0.01], [1, 0], [1, 3], [0, 3]], dtype=float)
    wide = Candidates(
        np.array([[2.0, 0.0]]), np.array([[0.0, 1.0]]), np.array([0.0]), np.array([0]), tall
    )
    ok, modes = analysis.success(wide, tall, np.array([0.5, 1.5]), 3.0, 0.7, detail=True)
    assert ok[0] and modes[0] == VERTEX
    # Far outside the cone (a flat part, the vertex 2 from the foot, 0.5 below the centre
    # of mass) the vertex slides outward while the face comes down: a conservative slip.
    flat = np.array([[0, -0.01], [4, 0], [4, 1], [0, 1]], dtype=float)
    grasp = Candidates(
        np.array([[3.0, 0.0]]), np.array([[0.0, 1.0]]), np.array([0.0]), np.array([0]), flat
    )
    ok, modes = analysis.success(grasp, flat, np.array([2.0, 0.5]), 3.5, 0.7, detail=True)
    assert ok[0] and modes[0] == SLIP
    assert not analysis.success(grasp, flat, np.array([2.0, 0.5]), 3.5, 0.7, "zero_slip")[0]


@SLIPPY
@given(
    length=st.floats(0.2, 10),
    height=st.floats(0.2, 10),
    width_ratio=st.floats(0.05, 3.0),
    place=st.floats(0.0, 1.0),
)
def test_a_flush_squeeze_over_the_foot_is_a_sure_grasp(
    length: float, height: float, width_ratio: float, place: float
):
    """Parallel faces squeezed flush with the jaw over the centre of mass's foot: Q = 1 at
    zero uncertainty, whether the jaw is narrower than the face, as wide, or wider."""
    part = np.array([[0, 0], [length, 0], [length, height], [0, height]], dtype=float)
    width = width_ratio * length
    # The jaw's span [x0, x0 + width] holds the foot (x = length / 2) anywhere along it.
    x0 = length / 2 - place * width
    grasp = Candidates(
        np.array([[x0 + width, 0.0]]), np.array([[0.0, 1.0]]), np.array([0.0]), np.array([0]), part
    )
    ok, modes = analysis.success(
        grasp, part, np.array([length / 2, height / 2]), width, 0.7, detail=True
    )
    assert ok[0] and modes[0] == FLUSH
    assert not analysis.success(grasp, part, np.array([length / 2, height / 2]), width, 0.0)[0]


def _star(radii: list[float]) -> np.ndarray:
    """A star-shaped polygon (always simple): one vertex per radius, evenly turned."""
    turns = np.linspace(0, 2 * np.pi, len(radii), endpoint=False)
    return np.stack([np.cos(turns), np.sin(turns)], axis=1) * np.array(radii)[:, None]


stars = st.lists(st.floats(0.4, 1.0), min_size=3, max_size=9).map(_star)


@SLIPPY
@given(
    part=stars,
    offset=st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
    turn=st.floats(0, 2 * np.pi),
    scale=st.floats(1e-3, 1e3),
    start=st.integers(0, 8),
    reverse=st.booleans(),
)
def test_exact_answers_do_not_depend_on_placement_size_or_vertex_order(
    part: np.ndarray, offset: tuple, turn: float, scale: float, start: int, reverse: bool
):
    """At zero uncertainty every candidate's verdict is geometry alone: the same multiset of
    Q for the part moved anywhere, turned, scaled, started at another vertex or reversed."""
    width = 0.5 * float(np.ptp(part, axis=0).max())
    base, _ = _quality(part, width, n=1)
    c, s = math.cos(turn), math.sin(turn)
    moved = part @ np.array([[c, s], [-s, c]]) * scale + np.array(offset)
    moved = np.roll(moved, start % len(moved), axis=0)
    if reverse:
        moved = moved[::-1]
    other, _ = _quality(moved, width * scale, n=1)
    assert np.array_equal(np.sort(base), np.sort(other))


@pytest.mark.parametrize("name", ["tape_dispenser", "L_bracket", "tol_rectangle"])
def test_answers_under_uncertainty_do_not_depend_on_placement_or_size(name: str):
    """With tolerances, the perturbations are drawn in the part's own frame: moving, turning
    or scaling the part (stds scaled with it) gives the same Q for every candidate."""
    part, center = _part(name)
    width = 0.25 * float(np.ptp(part, axis=0).max())
    std = 0.03 * analysis.max_radius(part, center)
    base, _ = _quality(part, width, std, 2 * std, center=center, n=60)
    assert ((base > 0) & (base < 1)).any()  # uncertain enough to matter
    turn = math.radians(37)
    rotation = np.array([[math.cos(turn), math.sin(turn)], [-math.sin(turn), math.cos(turn)]])
    for factor, shift, spin in (
        (1.0, 1e5, np.eye(2)),
        (1.0, 0.0, rotation),
        (7.5, -3.0, np.eye(2)),
    ):
        moved = part @ spin * factor + shift
        com = center @ spin * factor + shift
        other, _ = _quality(moved, width * factor, std * factor, 2 * std * factor, center=com, n=60)
        assert np.allclose(base, other, rtol=0, atol=1e-9), (factor, shift)


@SLIPPY
@given(part=stars, std=st.floats(0.0, 0.05))
def test_frictionless_jaws_never_grasp(part: np.ndarray, std: float):
    quality, _ = _quality(part, 0.5, std, std, friction=0.0, n=10)
    assert not quality.any()


@pytest.mark.parametrize("name", ["tol_rectangle", "tape_dispenser", "plug"])
def test_best_q_does_not_rise_with_the_tolerances(name: str):
    """Q* at growing vertex and centre-of-mass stds (as fractions of the part's radius),
    the plain mean over 300 perturbations: never above the previous by more than three
    standard errors of Monte Carlo noise."""
    part, center = _part(name)
    radius = analysis.max_radius(part, center)
    width = 0.25 * float(np.ptp(part, axis=0).max())
    n = 300
    best = []
    for fraction in (0.0, 0.01, 0.03, 0.1, 0.2):
        quality, _ = _quality(
            part, width, fraction * radius, fraction * radius, center=center, n=n, seed=3
        )
        best.append(float(quality.max()))
    assert best[0] == 1.0 and best[-1] < 0.9
    for before, after in itertools.pairwise(best):
        noise = 3 * math.sqrt(max(before * (1 - before), 0.01) / n)
        assert after <= before + noise, best


@pytest.mark.parametrize("name", ["tape_dispenser", "tol_convex_vertex", "Z_bracket"])
def test_the_analysis_never_credits_a_grasp_the_simulation_drops(name: str):
    """Every grasp the analysis credits, on the nominal part and on perturbed ones, also
    closes in the quasi-static pymunk simulation started at its first contact."""
    part, center = _part(name)
    part, center = part - center, np.zeros(2)
    radius = analysis.max_radius(part, center)
    diameter = float(np.max(np.linalg.norm(part[:, None] - part[None], axis=2)))
    width = 0.25 * diameter
    grasps = analysis.candidates(part, 0.0, 1.5, ANGLES)
    vertices, centers, _ = analysis.perturb(
        part, center, 0.04 * radius, 0.08 * radius, np.arange(2), 11
    )
    credited = 0
    for shape, com in [(part, center), *zip(vertices, centers, strict=True)]:
        if not LinearRing(shape).is_simple:
            continue
        ok = analysis.success(grasps, shape, com, width, 0.7)
        for i in np.flatnonzero(ok):
            d = grasps.directions[i]
            u = np.array([-d[1], d[0]])
            a = float(grasps.points[i] @ u)
            low = a if grasps.angles[i] >= 0 else a - width
            pose = PoseGrasp(
                (float(d[0]), float(d[1])), low + width / 2 - float(u @ com), width, 0.1 * diameter
            )
            assert simulate(shape, com, pose, np.zeros(1), np.zeros(1), 0.7)[0], (
                i,
                grasps.angles[i],
            )
            credited += 1
    assert credited >= 10  # the check had something to check


def test_slip_lifts_the_edges_near_the_centre_of_mass_of_part_d():
    """Section 3.5 on Part D: the edges close to the centre of mass have a narrow zero-slip
    region that a perturbed centre of mass moves away from; conservative slip lifts them
    (the paper: 43.6 -> 94.2), while the far vertical edges do well without slip (90.3)."""
    part, center = _part("fig3_8_part_D_like")
    radius = analysis.max_radius(part, center)
    width = 0.25 * float(np.max(np.linalg.norm(part[:, None] - part[None], axis=2)))
    runs = {
        model: _quality(
            part,
            width,
            0.05 * radius,
            0.15 * radius,
            center=center,
            push_model=model,
            density=7.5,
            seed=0,
        )
        for model in analysis.PUSH_MODELS
    }
    slip, grasps = runs["conservative_slip"]
    zero, _ = runs["zero_slip"]
    long_edges = np.abs(grasps.directions[:, 1]) > 0.9  # approaching the horizontal edges
    # Zero slip only: the best grasp is on a far (vertical) edge; the near ones do poorly.
    assert zero[~long_edges].max() > zero[long_edges].max() + 0.1
    assert zero[long_edges].max() < 0.5
    # With conservative slip the near edges become the best, by far.
    assert slip[long_edges].max() > 0.75
    assert slip[long_edges].max() > slip[~long_edges].max() + 0.2
    assert np.all(slip >= zero - 1e-12)  # slip only adds ways to succeed


def test_part_b_scores_its_slanted_edges_low_and_closes_its_base_against_the_apex():
    """Section 3.5 on Part B (Figure 3.10): edges alpha and beta, mostly outside the inverse
    friction cone from the centre of mass and at a large angle to gamma, score low; pushes
    on gamma fail friction closure on them but close against the convex vertex tau."""
    part, center = _part("fig3_10_part_B_like")
    data = json.loads((PARTS / "fig3_10_part_B_like.json").read_text())["edges"]
    radius = analysis.max_radius(part, center)
    width = 0.25 * float(np.max(np.linalg.norm(part[:, None] - part[None], axis=2)))
    for name in ("alpha", "beta"):  # more than half of each edge outside the cone
        a, b = part[data[name]], part[(data[name] + 1) % len(part)]
        t = (b - a) / np.linalg.norm(b - a)
        r, foot = float((center - a) @ np.array([-t[1], t[0]])), float((center - a) @ t)
        covered = min(np.linalg.norm(b - a), foot + 0.7 * r) - max(0.0, foot - 0.7 * r)
        assert covered < 0.5 * np.linalg.norm(b - a)
    quality, grasps = _quality(
        part, width, 0.05 * radius, 0.15 * radius, center=center, density=7.5, seed=0
    )
    best = {name: quality[grasps.edges == edge].max() for name, edge in data.items()}
    assert best["gamma"] > 0.7 and best["alpha"] < 0.3 and best["beta"] < 0.3, best
    # The best grasp on gamma: its second jaw meets tau, the apex.
    on_gamma = np.flatnonzero(grasps.edges == data["gamma"])
    pick = grasps.subset(np.array([on_gamma[np.argmax(quality[on_gamma])]]))
    local = part - center  # the frame _quality's candidates are in
    _, second = analysis.jaw_faces(pick, local, width)
    tau = local[np.argmax(local[:, 1])]
    (x0, y0), (x1, y1) = second[0]
    assert abs(y0 - tau[1]) < 1e-9 and abs(y1 - tau[1]) < 1e-9
    assert min(x0, x1) <= tau[0] <= max(x0, x1)


def test_whisker_diagram_geometry():
    """A whisker per candidate; the best grasp's jaws outside the part and touching it; the
    same picture as SVG and PNG."""
    part, center = _part("tape_dispenser")
    part, center = part - center, np.zeros(2)
    width = 0.25 * float(np.ptp(part, axis=0).max())
    quality, grasps = _quality(part, width, 0.02, 0.02, center=center, n=20)
    _, modes = analysis.success(grasps, part, center, width, 0.7, detail=True)
    picture = diagram(part, center, grasps, quality, width, modes)
    assert len(picture.whiskers) == len(grasps)
    svg = whisker_svg(picture)
    assert svg.count('class="whisker"') == len(grasps) and svg.count('class="jaw"') == 2
    outline = ShapelyPolygon(picture.outline)
    for jaw in picture.jaws:
        shape = ShapelyPolygon(jaw)
        assert shape.intersection(outline).area < 1.0  # pixels: outside the part ...
        assert shape.distance(outline) < 0.5  # ... and touching it
    from PIL import Image

    png = whisker_png(picture)
    import io

    image = Image.open(io.BytesIO(png))
    assert image.format == "PNG" and image.size == (picture.width, picture.height)
