"""The grasp analysis of Kehoe's chapter 3 as plain Python: known answers on simple parts."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import analysis
from analysis import Candidates

RECTANGLE = np.array([[0, 0], [2, 0], [2, 1], [0, 1]], dtype=float)


def _one(point: tuple[float, float], direction: tuple[float, float], angle: float = 0.0):
    return Candidates(
        np.array([point], float),
        np.array([direction], float),
        np.array([angle]),
        np.array([0]),
        RECTANGLE,
    )


def test_rectangle_with_tiny_uncertainty_and_square_jaws_has_q_near_one():
    grasps = analysis.candidates(RECTANGLE, 0.0, 1.5, np.radians(np.linspace(-15, 15, 5)))
    center = RECTANGLE.mean(axis=0)
    evaluate = analysis.local_evaluator(RECTANGLE, center, 1e-3, 1e-3, 1.0, 0.7, seed=0)
    quality, evaluations, _, _ = analysis.analyze(grasps, [100], 0.0, evaluate, seed=0)
    assert evaluations == 100 * len(grasps)
    best = int(np.argmax(quality))
    assert quality[best] >= 0.99
    # Pushing square onto a long edge with the jaw over the centre of mass succeeds ...
    square_long = (np.isin(grasps.edges, [0, 2])) & (grasps.angles == 0)
    assert quality[square_long].max() >= 0.99
    # ... and with the jaw beside it (x in [0, 0.5]; the centre of mass is at x = 1) fails.
    beside = np.flatnonzero(
        np.all(np.isclose(grasps.points, [0.5, 0.0]), axis=1) & (grasps.angles == 0)
    )
    assert len(beside) == 1 and quality[beside[0]] == 0


def test_a_push_that_turns_the_part_away_from_the_jaw_fails():
    # The left end of the bottom edge is a little lower: the jaw's left corner touches first.
    part = RECTANGLE.copy()
    part[0, 1] = -0.01
    grasp = _one((1.5, 0.0), (0.0, 1.0))  # jaw over x in [0.5, 1.5]
    # The centre of mass to the right of the touching corner: the part turns onto the jaw.
    assert analysis.success(grasp, part, np.array([1.0, 0.5]), 1.0, 0.7)[0]
    # To its left: the part turns away from the jaw (Figure 3.4).
    assert not analysis.success(grasp, part, np.array([0.3, 0.5]), 1.0, 0.7)[0]


def test_opposite_edge_steeper_than_the_friction_cone_fails_friction_closure():
    # The top edge rises 1.2 over 2 (31 degrees): inside a cone of atan(0.9) = 42 degrees,
    # outside one of atan(0.3) = 17 degrees.
    part = np.array([[0, 0], [2, 0], [2, 1.5], [0, 0.3]], dtype=float)
    grasp = _one((1.5, 0.0), (0.0, 1.0))
    center = np.array([1.0, 0.5])
    assert analysis.success(grasp, part, center, 1.0, 0.9)[0]
    assert not analysis.success(grasp, part, center, 1.0, 0.3)[0]


def test_convex_vertex_closure():
    # A pentagon whose top is a vertex above the jaw's contact segment.
    part = np.array([[0, 0], [2, 0], [2, 0.6], [1.0, 1.2], [0, 0.6]], dtype=float)
    grasp = _one((1.4, 0.0), (0.0, 1.0))  # jaw over x in [0.4, 1.4]
    assert analysis.success(grasp, part, np.array([1.0, 0.4]), 0.99, 0.1)[0]


def test_frictionless_jaws_never_close():
    """mu = 0: two parallel frictionless jaws resist no force along them, whatever touches."""
    vertex = np.array([[0, 0], [2, 0], [2, 0.6], [1.0, 1.2], [0, 0.6]], dtype=float)
    grasp = _one((1.4, 0.0), (0.0, 1.0))
    assert not analysis.success(grasp, vertex, np.array([1.0, 0.4]), 0.99, 0.0)[0]
    grasps = analysis.candidates(RECTANGLE, 0.0, 1.5, np.radians([0.0]))
    center = RECTANGLE.mean(axis=0)
    assert analysis.success(grasps, RECTANGLE, center, 1.0, 0.7).any()
    assert not analysis.success(grasps, RECTANGLE, center, 1.0, 0.0).any()


def test_adaptive_elimination_saves_evaluations():
    grasps = analysis.candidates(RECTANGLE, 0.0, 4, np.radians(np.linspace(-15, 15, 5)))
    center = RECTANGLE.mean(axis=0)
    evaluate = analysis.local_evaluator(RECTANGLE, center, 0.02, 0.05, 1.0, 0.7, seed=1)
    _, evaluations, alive, used = analysis.analyze(grasps, [19, 81], 0.9, evaluate, seed=1)
    assert used == 100
    keep = math.ceil(0.1 * len(grasps))
    assert len(alive) == keep
    assert evaluations == 19 * len(grasps) + 81 * keep


def test_density_weighting_and_the_plain_mean_differ_but_agree_on_certain_grasps():
    grasps = analysis.candidates(RECTANGLE, 0.0, 1.5, np.radians([0.0]))
    center = RECTANGLE.mean(axis=0)
    runs = {
        weighting: analysis.analyze(
            grasps,
            [60],
            0.0,
            analysis.local_evaluator(RECTANGLE, center, 0.05, 0.1, 1.0, 0.7, 2, weighting),
            seed=2,
        )[0]
        for weighting in ("density", "mean")
    }
    assert np.all((runs["density"] >= 0) & (runs["density"] <= 1))
    certain = (runs["mean"] == 1) | (runs["mean"] == 0)
    assert certain.any() and not certain.all()
    assert np.allclose(runs["density"][certain], runs["mean"][certain])
    assert not np.allclose(runs["density"][~certain], runs["mean"][~certain])


def test_polygon_filter_removes_a_small_notch():
    notched = np.array(
        [[0, 0], [0.9, 0], [1.0, 0.02], [1.1, 0], [2, 0], [2, 1], [0, 1]], dtype=float
    )
    assert len(analysis.filter_polygon(notched, 0.0)) == 7
    assert len(analysis.filter_polygon(notched, 0.05)) == 4
    collinear = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [0, 1]], dtype=float)
    assert len(analysis.filter_polygon(collinear, 0.0)) == 4


@pytest.mark.parametrize(
    ("polygon", "reason"),
    [
        ([[0, 0], [1, 1], [1, 0], [0, 1]], "intersects itself"),
        ([[0, 0], [1, 1]], "at least 3"),
        ([[0, 0], [1, 0], [2, 0]], "no area"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], "repeated"),
    ],
)
def test_bad_polygons_are_refused_with_a_reason(polygon: list, reason: str):
    with pytest.raises(ValueError) as caught:
        analysis.validate_polygon(np.array(polygon, dtype=float))
    field, message = caught.value.args
    assert field == "polygon" and reason in message


def test_clockwise_polygons_are_turned_counter_clockwise():
    turned = analysis.validate_polygon(RECTANGLE[::-1])
    assert np.array_equal(turned, RECTANGLE[::-1][::-1])


def test_near_edge_tolerance_matters_more_on_the_rectangle():
    # Section 3.5's protocol: the best grasp on the tested edge with small tolerances, then
    # that grasp with the near-edge vertices' std raised eightfold, or the others'; the
    # centre of mass at each perturbed part's centroid.
    part = np.array([[0, 0], [4, 0], [4, 2], [0, 2]], dtype=float)
    center = part.mean(axis=0)
    radius = analysis.max_radius(part, center)
    width = 0.25 * float(np.hypot(4, 2))
    grasps = analysis.candidates(part, 0.0, 4, np.radians(np.linspace(-15, 15, 5)))
    on_edge = grasps.subset(np.flatnonzero(grasps.edges == 0))
    base = 0.03 * radius
    small = analysis.local_evaluator(part, center, base, None, width, 0.7, 0, "mean")
    quality, *_ = analysis.analyze(on_edge, [100], 0.0, small, 0)
    best = on_edge.subset(np.array([int(np.argmax(quality))]))
    near = np.array([True, True, False, False])
    raised = {}
    for name, which in (("near", near), ("others", ~near)):
        stds = np.where(which, 8 * base, base)
        evaluate = analysis.local_evaluator(part, center, stds, None, width, 0.7, 1, "mean")
        raised[name] = analysis.analyze(best, [200], 0.0, evaluate, 1)[0][0]
    assert raised["near"] < raised["others"] < quality.max()


def test_perturbations_are_the_same_whatever_the_schedule():
    grasps = analysis.candidates(RECTANGLE, 0.0, 2, np.radians([-10.0, 0.0, 10.0]))
    center = RECTANGLE.mean(axis=0)
    evaluate = analysis.local_evaluator(RECTANGLE, center, 0.05, 0.1, 1.0, 0.7, 5)
    whole = analysis.analyze(grasps, [100], 0.0, evaluate, 5)[0]
    split = analysis.analyze(grasps, [25, 75], 0.0, evaluate, 5)[0]
    assert np.allclose(whole, split, rtol=1e-12, atol=1e-12)
    other_seed = analysis.local_evaluator(RECTANGLE, center, 0.05, 0.1, 1.0, 0.7, 6)
    assert not np.allclose(whole, analysis.analyze(grasps, [100], 0.0, other_seed, 6)[0])


def test_slip_closure_credits_a_corner_that_slides_onto_a_flat_edge():
    # The second jaw's corner first meets a steep edge (59 degrees, outside the cone of
    # mu = 0.7); it slides down to the vertex (2.6, 1.5), where the flat edge beside it
    # closes with the first jaw, shifted 0.1 along.
    part = np.array([[0, 0], [4, 0], [4, 1.5], [2.6, 1.5], [2.0, 2.5], [0, 2.5]], dtype=float)
    grasp = _one((3.5, 0.0), (0.0, 1.0))  # jaws over x in [2.5, 3.5]
    center = np.array([3.05, 0.7])
    assert analysis.success(grasp, part, center, 1.0, 0.7)[0]
    # Make the edge beside the vertex steep as well: no closure anywhere.
    steep = part.copy()
    steep[2] = [4, 0.3]
    assert not analysis.success(grasp, steep, center, 1.0, 0.7)[0]


def test_elimination_keeps_an_exact_share():
    """R = 0.1 of 50 candidates keeps 45: (1 - 0.1) * 50 is 45.000000000000007 in floating
    point, whose ceiling kept one candidate too many."""
    grasps = analysis.candidates(RECTANGLE, 0.0, 2.5, np.radians([-15, -7.5, 0, 7.5, 15]))
    assert len(grasps) == 50

    def evaluate(subset, start, count):
        return np.arange(len(subset), dtype=float), float(count), count

    _, _, alive, _ = analysis.analyze(grasps, [1, 1], 0.1, evaluate, seed=0)
    assert len(alive) == 45
