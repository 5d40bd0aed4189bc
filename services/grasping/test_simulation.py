"""The pose-uncertainty simulation (pymunk) on the test parts: known answers, determinism, and
outcomes that do not depend on the solver's iteration count."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from simulation import PoseGrasp, simulate  # noqa: E402

PARTS = HERE.parent.parent / "datasets" / "parts" / "brackets"
RECTANGLE = np.array([[0, 0], [2, 0], [2, 1], [0, 1]], dtype=float)


def _part(name: str) -> np.ndarray:
    return np.array(json.loads((PARTS / f"{name}.json").read_text())["polygon"], dtype=float)


def test_a_centred_grasp_on_a_rectangle_closes():
    grasp = PoseGrasp((0.0, 1.0), 0.0, 1.0, 0.2)  # squeeze across the short side
    out = simulate(RECTANGLE, RECTANGLE.mean(axis=0), grasp, np.zeros(3), np.zeros(3), 0.7)
    assert out.all()


def test_frictionless_jaws_do_not_close():
    grasp = PoseGrasp((0.0, 1.0), 0.0, 1.0, 0.2)
    out = simulate(RECTANGLE, RECTANGLE.mean(axis=0), grasp, np.zeros(3), np.zeros(3), 0.0)
    assert not out.any()


def test_jaws_beside_the_part_do_not_close():
    grasp = PoseGrasp((0.0, 1.0), 3.0, 1.0, 0.2)  # the jaws' span is 2.5..3.5 to the left
    out = simulate(RECTANGLE, RECTANGLE.mean(axis=0), grasp, np.zeros(2), np.zeros(2), 0.7)
    assert not out.any()


@pytest.mark.parametrize(
    "name",
    [
        "tol_rectangle",
        "tol_convex_vertex",
        "tol_complex_far_edge",
        "tol_thin_rectangle",
        "tape_dispenser",
    ],
)
def test_outcomes_do_not_flip_with_solver_iterations(name: str):
    part = _part(name)
    center = part.mean(axis=0)
    diameter = float(np.max(np.linalg.norm(part[:, None] - part[None], axis=2)))
    grasp = PoseGrasp((0.0, 1.0), 0.0, 0.25 * diameter, 0.1 * diameter)
    rng = np.random.default_rng(3)
    lateral = rng.normal(0, 0.2 * diameter, 60)
    rotation = rng.normal(0, np.radians(25), 60)
    ten = simulate(part, center, grasp, lateral, rotation, 0.7, iterations=10)
    thirty = simulate(part, center, grasp, lateral, rotation, 0.7, iterations=30)
    assert np.array_equal(ten, thirty)
    assert ten.sum() > 0  # the grasp works on some poses
    again = simulate(part, center, grasp, lateral, rotation, 0.7, iterations=10)
    assert np.array_equal(ten, again)  # deterministic
