"""``example/Grasping`` through a real gateway and two workers: shape and pose uncertainty, the
fan-out over the service's own workers, diagrams, the parts dataset, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import brass
from brass import codecs
from tests.conftest import ROOT, Cluster

GRASPING = ROOT / "services" / "grasping" / "service.py"
PARTS = ROOT / "datasets" / "parts"
RECTANGLE = [[0, 0], [4, 0], [4, 2], [0, 2]]


@pytest.fixture(scope="module")
def grasping(cluster: Cluster) -> str:
    service = cluster.load(GRASPING)
    cluster.worker(service)
    cluster.worker(service)
    return service


def _proxy(cluster: Cluster, service: str) -> brass.ServiceProxy:
    return brass.connect(f"{cluster.url}/services/{service}")


def test_shape_uncertainty_on_a_rectangle(cluster: Cluster, grasping: str):
    result = _proxy(cluster, grasping).analyzeShapeUncertainty(
        RECTANGLE, vertex_std=0.001, com_std=0.001, gripper_width=2.0, perturbations=[50]
    )
    assert result.best["quality"] >= 0.99
    assert result.evaluations == 50 * len(result.grasps["quality"])
    assert result.perturbations_used == 50
    assert set(result.grasps["edges"]) == {0, 1, 2, 3}
    assert result.grasps["points"].shape == (len(result.grasps["quality"]), 2)
    assert not result.grasps["eliminated"].any()


def test_fan_out_gives_the_same_answer_as_one_worker(cluster: Cluster, grasping: str):
    proxy = _proxy(cluster, grasping)
    args = {
        "polygon": json.loads((PARTS / "brackets" / "L_bracket.json").read_text())["polygon"],
        "vertex_std": 0.03,
        "com_std": 0.1,
        "relative": True,
        "density": 4.0,
        "perturbations": [30, 30],
        "elimination": 0.5,
    }
    alone = proxy.analyzeShapeUncertainty(**args, workers=1)
    spread = proxy.analyzeShapeUncertainty(**args, workers=2)
    assert np.array_equal(alone.grasps["quality"], spread.grasps["quality"])
    assert alone.evaluations == spread.evaluations
    # Spare jobs hedge slow workers: copies of jobs, the first back counts, and the answer
    # is the one without them, every time.
    for _ in range(2):
        spare = proxy.analyzeShapeUncertainty(**args, workers=2, spare=2)
        assert np.array_equal(spare.grasps["quality"], alone.grasps["quality"])
        assert spare.perturbations_used == alone.perturbations_used == 60


def test_pose_uncertainty_is_deterministic_and_fans_out(cluster: Cluster, grasping: str):
    proxy = _proxy(cluster, grasping)
    part = json.loads((PARTS / "brackets" / "tape_dispenser.json").read_text())["polygon"]
    args = {
        "polygon": part,
        "approach_direction": [0.0, 1.0],
        "position_std": 0.8,
        "orientation_std": 30.0,
        "samples": 300,
        "seed": 4,
        "outcomes": True,
    }
    one = proxy.analyzePoseUncertainty(**args, workers=1)
    two = proxy.analyzePoseUncertainty(**args, workers=2)
    assert 0 < one.quality < 1
    assert one.quality == two.quality
    assert np.array_equal(one.samples, two.samples)
    assert one.samples.shape == (300, 3)
    certain = proxy.analyzePoseUncertainty(RECTANGLE, [0.0, 1.0], samples=20)
    assert certain.quality == 1.0


def test_plan_grasps_and_whiskers(cluster: Cluster, grasping: str):
    proxy = _proxy(cluster, grasping)
    grasps = proxy.planGrasps(
        RECTANGLE, pose=[1.0, 2.0, 90.0], pose_std=[0.1, 5.0], count=3, samples=20
    )
    assert len(grasps) == 3
    qualities = [g["quality"] for g in grasps]
    assert qualities == sorted(qualities, reverse=True) and qualities[0] > 0.5
    svg = proxy.whiskerDiagram(RECTANGLE, vertex_std=0.01, perturbations=[20])
    assert svg.startswith("<svg") and "Q* =" in svg and svg.rstrip().endswith("</svg>")
    png = proxy.whiskerImage(RECTANGLE, vertex_std=0.01, perturbations=[20])
    assert png.startswith(b"\x89PNG\r\n")


def test_parts_dataset_recipe(cluster: Cluster):
    subprocess.run(
        [sys.executable, str(PARTS / "recipe.py"), "--url", cluster.url],
        env=cluster.client_env,
        check=True,
        capture_output=True,
    )
    info = brass.connect_to_dataset("parts/brackets", url=cluster.url).info()
    assert info["latest"] >= 1
    root = cluster.data_dir / "datasets" / "parts" / "brackets" / "versions" / str(info["latest"])
    names = sorted(p.stem for p in root.glob("*.json"))
    assert len(names) == 18 and "tape_dispenser" in names and "tol_rectangle" in names


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"polygon": [[0, 0], [1, 1], [1, 0], [0, 1]]}, "polygon"),
        ({"polygon": [[0, 0], [1, 1]]}, "polygon"),
        ({"polygon": RECTANGLE, "vertex_std": -0.1}, "vertex_std"),
        ({"polygon": RECTANGLE, "com_std": -1}, "com_std"),
        ({"polygon": RECTANGLE, "friction": -0.5}, "friction"),
        ({"polygon": RECTANGLE, "elimination": 1.0}, "elimination"),
        ({"polygon": RECTANGLE, "perturbations": []}, "perturbations"),
        ({"polygon": RECTANGLE, "vertex_stds": [0.1, 0.1]}, "vertex_stds"),
        ({"polygon": RECTANGLE, "weighting": "max"}, "weighting"),
        ({"polygon": RECTANGLE, "push_model": "any_slip"}, "push_model"),
        ({"polygon": RECTANGLE, "seed": -1}, "seed"),
        ({"polygon": RECTANGLE, "center_of_mass": [9, 9]}, "center_of_mass"),
        # Too many candidates: refused before they are made (1,000 vertices x 1,000 each).
        (
            {
                "polygon": [[np.cos(t), np.sin(t)] for t in np.linspace(0, 6.28, 1000)],
                "density": 1000,
            },
            "density",
        ),
        # 10,000 vertices: refused before any work that grows with their square.
        (
            {"polygon": [[np.cos(t), np.sin(t)] for t in np.linspace(0, 6.28, 10_000)]},
            "polygon",
        ),
    ],
)
def test_bad_input_is_a_400_naming_the_field(
    cluster: Cluster, grasping: str, body: dict, field: str
):
    response = cluster.post(grasping, "analyzeShapeUncertainty", body)
    assert response.status_code == 400, response.text
    error = codecs.decode(response.content, codecs.JSON)["error"]
    assert error["field"] == field


def test_vertices_are_told_apart_relative_to_the_parts_size(cluster: Cluster, grasping: str):
    small = np.array(RECTANGLE, dtype=float) * 0.1
    far = (small + 1e5).tolist()  # np.allclose's relative tolerance merged two of its vertices
    near = cluster.post(grasping, "analyzeShapeUncertainty", {"polygon": small.tolist()})
    moved = cluster.post(grasping, "analyzeShapeUncertainty", {"polygon": far})
    assert moved.status_code == 200, moved.text
    a, b = near.json(), moved.json()
    assert len(b["filtered"]) == len(a["filtered"]) == len(RECTANGLE)
    assert np.allclose(a["grasps"]["quality"], b["grasps"]["quality"])


def test_bad_pose_input_is_a_400(cluster: Cluster, grasping: str):
    body = {"polygon": RECTANGLE, "approach_direction": [0, 0]}
    response = cluster.post(grasping, "analyzePoseUncertainty", body)
    assert response.status_code == 400
    assert response.json()["error"]["field"] == "approach_direction"
    body = {"polygon": RECTANGLE, "approach_direction": [0, 1], "orientation_std": -5}
    response = cluster.post(grasping, "analyzePoseUncertainty", body)
    assert response.status_code == 400
    assert response.json()["error"]["field"] == "orientation_std"
