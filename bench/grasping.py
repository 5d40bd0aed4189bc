"""Grasping figures, through a real gateway and workers of ``example/Grasping``.

    python bench/grasping.py [--only parts,push,elimination,speedup,pose] [--workers 2]

- parts: Q* and runtime for every part of ``datasets/parts/brackets`` under the paper's three
  configurations, C1 (d_C 0, rho 1.5, 5 angles), C2 (0.03, 7.5, 9), C3 (0.09, 20, 15), with
  N = 100 perturbations, vertex std 0.2 r and centre-of-mass std 0.7 r (r the part's maximum
  radius; d_C in units of r too), gripper width 25% of the diameter, mu 0.7; one worker.
  Whisker diagrams of C2 go to bench/whiskers/ (SVG and PNG).
- push: Q* per part with zero-slip pushes only and with conservative slip (the paper's push
  model), at the settings of its Figure 3.8 (d_C 0, rho 1.5, 5 angles), at the default
  tolerances and at 0.05r / 0.15r; per edge group for the Part-D-like part, beside the
  paper's figures for Part D.
- elimination: the paper's study (d_C 0.06, rho 6, 5 angles, N = 70): for every part and 20
  seeds, one set of 70 against the schedule [2, 3, 5, 60] with R = 0.7, on the same
  perturbations: evaluations saved and Q*_adaptive / Q*, at the default tolerances and at
  tighter ones (0.05r / 0.15r), with both weightings; and the two runs' picks judged afresh
  on 500 perturbations neither saw (the real quality given up, apart from selection noise).
- speedup: C3 on every part with the perturbations split over 1 and over ``--workers``
  workers (``bench/grasping_scaling.py`` measures the curve for any number).
- pose: 10,000 simulated poses of one grasp on the tape-dispenser-like part over the
  workers, and the 10 x 10 sweep of position std (0.055d..1.11d) and orientation std
  (5..60 degrees), 100 samples each, as bench/grasping_pose_sweep.svg (Figure 3.23).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import Polygon as ShapelyPolygon

import brass
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster

ROOT = Path(__file__).resolve().parent.parent
PARTS = ROOT / "datasets" / "parts" / "brackets"
sys.path.insert(0, str(ROOT / "services" / "grasping"))
import analysis  # noqa: E402

CONFIGS = {"C1": (0.0, 1.5, 5), "C2": (0.03, 7.5, 9), "C3": (0.09, 20.0, 15)}
SHAPE = {"vertex_std": 0.2, "com_std": 0.7, "relative": True, "friction": 0.7}
TOLERANCES = {"0.2r/0.7r": (0.2, 0.7), "0.05r/0.15r": (0.05, 0.15)}


def parts() -> dict[str, dict[str, Any]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(PARTS.glob("*.json"))}


def config(name: str) -> dict[str, Any]:
    filter_distance, density, angles = CONFIGS[name]
    return {
        "filter_distance": filter_distance,
        "density": density,
        "approach_angles": list(np.linspace(-15, 15, angles)),
    }


def part_args(part: dict[str, Any]) -> dict[str, Any]:
    args = {"polygon": part["polygon"]}
    if "center_of_mass" in part:
        args["center_of_mass"] = part["center_of_mass"]
    return args


def bench_parts(proxy: Any) -> None:
    out = ROOT / "bench" / "whiskers"
    out.mkdir(exist_ok=True)
    print("\n## Q* and runtime per part (one worker, N = 100)")
    print("| part | C1 Q* | C1 s | C2 Q* | C2 s | C3 Q* | C3 s |")
    print("|---|---|---|---|---|---|---|")
    times: dict[str, list[float]] = {c: [] for c in CONFIGS}
    for name, part in parts().items():
        row = [name]
        for c in CONFIGS:
            began = time.perf_counter()
            result = proxy.analyzeShapeUncertainty(
                **part_args(part), **SHAPE, **config(c), perturbations=[100]
            )
            elapsed = time.perf_counter() - began
            times[c].append(elapsed)
            row += [f"{result.best['quality']:.3f}", f"{elapsed:.2f}"]
        picture = {**part_args(part), **SHAPE, **config("C2"), "perturbations": [100]}
        (out / f"{name}.svg").write_text(proxy.whiskerDiagram(**picture))
        (out / f"{name}.png").write_bytes(proxy.whiskerImage(**picture))
        print("| " + " | ".join(row) + " |", flush=True)
    for c, values in times.items():
        print(f"{c}: mean {np.mean(values):.3f} s, max {np.max(values):.3f} s per part")


def bench_push(proxy: Any) -> None:
    print("\n## Q* by push model (d_C 0, rho 1.5, 5 angles, N = 100, density-weighted)")
    print(
        "| part | 0.2r/0.7r zero slip | 0.2r/0.7r conservative slip "
        "| 0.05r/0.15r zero slip | 0.05r/0.15r conservative slip |"
    )
    print("|---|---|---|---|---|")
    fig38 = {"filter_distance": 0.0, "density": 1.5, "approach_angles": [-15, -7.5, 0, 7.5, 15]}
    for name, part in parts().items():
        row = [name]
        for vertex, com in TOLERANCES.values():
            for model in ("zero_slip", "conservative_slip"):
                result = proxy.analyzeShapeUncertainty(
                    **part_args(part),
                    **{**SHAPE, "vertex_std": vertex, "com_std": com},
                    **fig38,
                    push_model=model,
                    perturbations=[100],
                )
                row.append(f"{result.best['quality']:.3f}")
        print("| " + " | ".join(row) + " |", flush=True)
    part = parts()["fig3_8_part_D_like"]
    print(
        "\nPart-D-like, best Q per edge group (the paper's Part D: horizontal edges 0.436 "
        "zero slip, 0.942 with slip; vertical left edge 0.903 zero slip)"
    )
    print("| tolerances | push model | horizontal edges | vertical edges |")
    print("|---|---|---|---|")
    for label, (vertex, com) in TOLERANCES.items():
        for model in ("zero_slip", "conservative_slip"):
            best = best_by_edge(proxy, part, vertex, com, {**fig38, "push_model": model})
            print(
                f"| {label} | {model} | {max(best[0], best[2]):.3f} "
                f"| {max(best[1], best[3]):.3f} |",
                flush=True,
            )
    part = parts()["fig3_10_part_B_like"]
    names = part["edges"]
    print("\nPart-B-like, best Q per edge (the paper: alpha and beta very low, gamma high)")
    print("| tolerances | rho | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    for label, (vertex, com) in TOLERANCES.items():
        for density in (1.5, 7.5):
            best = best_by_edge(proxy, part, vertex, com, {**fig38, "density": density})
            cells = " | ".join(f"{best[edge]:.3f}" for edge in names.values())
            print(f"| {label} | {density} | {cells} |", flush=True)


def best_by_edge(
    proxy: Any, part: dict[str, Any], vertex: float, com: float, settings: dict[str, Any]
) -> dict[int, float]:
    """The best Q among each filtered edge's candidates."""
    result = proxy.analyzeShapeUncertainty(
        **part_args(part),
        **{**SHAPE, "vertex_std": vertex, "com_std": com},
        **settings,
        perturbations=[100],
    )
    quality = np.asarray(result.grasps["quality"])
    edges = np.asarray(result.grasps["edges"])
    return {int(e): float(quality[edges == e].max()) for e in np.unique(edges)}


#: The paper's adaptive-elimination study (section 3.5): d_C 0.06, rho 6, 5 angles, N = 70.
ADAPTIVE = {"filter_distance": 0.06, "density": 6.0, "approach_angles": [-15, -7.5, 0, 7.5, 15]}
SCHEDULE, ELIMINATION = [2, 3, 5, 60], 0.7


def bench_elimination(proxy: Any, seeds: int = 20) -> None:
    print(
        f"\n## Adaptive elimination: schedule {SCHEDULE}, R = {ELIMINATION} against one set "
        f"of {sum(SCHEDULE)}; d_C 0.06, rho 6, 5 angles; {seeds} seeds per part"
    )
    print(
        "| tolerances (vertex/com std) | weighting | evaluations saved | Q*_adaptive / Q* "
        f"| worst | best grasp kept | picks judged on {FRESH} fresh perturbations |"
    )
    print("|---|---|---|---|---|---|---|")
    for label, (vertex, com) in TOLERANCES.items():
        for weighting in ("density", "mean"):
            saved, ratios, judged = [], [], []
            for part in parts().values():
                for seed in range(seeds):
                    common = {
                        **part_args(part),
                        **ADAPTIVE,
                        "vertex_std": vertex,
                        "com_std": com,
                        "relative": True,
                        "friction": 0.7,
                        "seed": seed,
                        "weighting": weighting,
                    }
                    full = proxy.analyzeShapeUncertainty(**common, perturbations=[sum(SCHEDULE)])
                    adaptive = proxy.analyzeShapeUncertainty(
                        **common, perturbations=SCHEDULE, elimination=ELIMINATION
                    )
                    saved.append(1 - adaptive.evaluations / full.evaluations)
                    if full.best["quality"] > 0:
                        # The same perturbations: the survivors' Q are the non-adaptive ones.
                        ratios.append(adaptive.best["quality"] / full.best["quality"])
                        judged.append(judge(part, full, adaptive, vertex, com, seed))
            kept = np.mean(np.isclose(ratios, 1.0))
            print(
                f"| {label} | {weighting} | {np.mean(saved):.1%} | {np.mean(ratios):.1%} "
                f"| {np.min(ratios):.1%} | {kept:.0%} | {np.mean(judged):.1%} |",
                flush=True,
            )


FRESH = 500  # perturbations on which the two picks are judged afresh


def judge(
    part: dict[str, Any], full: Any, adaptive: Any, vertex: float, com: float, seed: int
) -> float:
    """The adaptive pick's success rate over the non-adaptive pick's, on FRESH perturbations
    neither run saw (plain mean): how much real quality the elimination gave up, apart from
    the noise in picking the top of many close Monte Carlo estimates."""
    points = analysis.validate_polygon(np.array(part["polygon"], dtype=float))
    centroid = ShapelyPolygon(points).centroid
    center = np.array(part.get("center_of_mass") or [centroid.x, centroid.y], dtype=float)
    radius = analysis.max_radius(points, center)
    width = 0.25 * float(np.max(np.linalg.norm(points[:, None] - points[None], axis=2)))
    grasps = analysis.candidates(
        points,
        ADAPTIVE["filter_distance"] * radius,
        ADAPTIVE["density"],
        np.radians(ADAPTIVE["approach_angles"]),
    )

    def index(best: dict[str, Any]) -> int:
        match = np.flatnonzero(
            np.all(np.isclose(grasps.points, best["point"]), axis=1)
            & np.isclose(np.degrees(grasps.angles), best["angle"])
        )
        return int(match[0])

    picks = grasps.subset(np.array([index(full.best), index(adaptive.best)]))
    evaluate = analysis.local_evaluator(
        points, center, vertex * radius, com * radius, width, 0.7, 10_000 + seed, "mean"
    )
    quality = analysis.analyze(picks, [FRESH], 0.0, evaluate, 0)[0]
    return float(quality[1] / quality[0]) if quality[0] > 0 else 1.0


def bench_speedup(proxy: Any, workers: int) -> None:
    print(f"\n## Fan-out speedup, C3, 1 vs {workers} workers")
    totals = {1: 0.0, workers: 0.0}
    for _name, part in parts().items():
        for w in (1, workers):
            began = time.perf_counter()
            proxy.analyzeShapeUncertainty(
                **part_args(part), **SHAPE, **config("C3"), perturbations=[100], workers=w
            )
            totals[w] += time.perf_counter() - began
    print(
        f"1 worker: {totals[1]:.2f} s; {workers} workers: {totals[workers]:.2f} s; "
        f"speedup {totals[1] / totals[workers]:.2f}x"
    )


def bench_pose(proxy: Any, workers: int) -> None:
    part = parts()["tape_dispenser"]
    polygon = np.array(part["polygon"], dtype=float)
    diameter = float(np.max(np.linalg.norm(polygon[:, None] - polygon[None], axis=2)))
    grasp = {"polygon": part["polygon"], "approach_direction": [0.0, 1.0], "offset": 0.0}
    print(f"\n## Pose uncertainty (tape dispenser, grasp from below, {workers} workers)")
    began = time.perf_counter()
    result = proxy.analyzePoseUncertainty(
        **grasp,
        position_std=0.2 * diameter,
        orientation_std=20.0,
        samples=10_000,
        workers=workers,
        _timeout_s=600,
    )
    print(f"10,000 samples: {time.perf_counter() - began:.2f} s, quality {result.quality:.3f}")
    positions = np.linspace(0.055, 1.11, 10) * diameter
    orientations = np.linspace(5, 60, 10)
    grid = np.zeros((10, 10))
    began = time.perf_counter()
    for i, position in enumerate(positions):
        for j, orientation in enumerate(orientations):
            grid[i, j] = proxy.analyzePoseUncertainty(
                **grasp,
                position_std=float(position),
                orientation_std=float(orientation),
                samples=100,
                seed=100 * i + j,
                workers=workers,
            ).quality
    print(f"10 x 10 sweep: {time.perf_counter() - began:.1f} s")
    print("quality (rows: position std / d; columns: orientation std, degrees)")
    print("       " + " ".join(f"{o:5.0f}" for o in orientations))
    for i, position in enumerate(positions):
        print(f"{position / diameter:6.3f} " + " ".join(f"{q:5.2f}" for q in grid[i]))
    # A rise along a row (more orientation uncertainty, better quality) counts when it
    # exceeds twice the standard error of the difference of two 100-sample estimates.
    error = np.sqrt(grid * (1 - grid) / 100 + 1e-12)
    noise = 2 * np.sqrt(error[:, 1:] ** 2 + error[:, :-1] ** 2)
    rises = np.argwhere(np.diff(grid, axis=1) > noise)
    print(
        f"rises with orientation std beyond noise: {len(rises)} (row, column) pairs "
        f"{[(int(i), int(j)) for i, j in rises]}"
    )
    (ROOT / "bench" / "grasping_pose_sweep.svg").write_text(
        sweep_svg(grid, positions / diameter, orientations)
    )


def sweep_svg(grid: np.ndarray, positions: np.ndarray, orientations: np.ndarray) -> str:
    """Figure 3.23's dots: black for quality 1, white for 0."""
    cell, left, top = 40, 70, 30
    size_w, size_h = left + cell * 10 + 20, top + cell * 10 + 50
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{size_w}" height="{size_h}">',
        f'<rect width="{size_w}" height="{size_h}" fill="white"/>',
        '<text x="10" y="18" font-family="sans-serif" font-size="13">quality of one grasp '
        "under pose uncertainty (black = 1)</text>",
    ]
    for i in range(10):
        for j in range(10):
            shade = round(255 * (1 - grid[i, j]))
            cx, cy = left + cell * j + cell / 2, top + cell * (9 - i) + cell / 2
            parts.append(
                f'<circle cx="{cx}" cy="{cy}" r="15" fill="rgb({shade},{shade},{shade})" '
                'stroke="black" stroke-width="0.5"/>'
            )
        parts.append(
            f'<text x="8" y="{top + cell * (9 - i) + cell / 2 + 4}" font-family="sans-serif" '
            f'font-size="11">{positions[i]:.3f}d</text>'
        )
    for j in range(10):
        parts.append(
            f'<text x="{left + cell * j + 8}" y="{top + cell * 10 + 16}" '
            f'font-family="sans-serif" font-size="11">{orientations[j]:.0f}°</text>'
        )
    parts.append(
        f'<text x="{left + 100}" y="{top + cell * 10 + 38}" font-family="sans-serif" '
        'font-size="12">orientation std (position std up the side)</text>'
    )
    parts.append("</svg>")
    return "\n".join(parts)


@contextlib.contextmanager
def grasping_cluster(workers: int) -> Iterator[Any]:
    """A real Valkey, gateway and ``workers`` workers of example/Grasping; yields a warmed-up
    proxy, and takes it all down after."""
    tmp = Path(tempfile.mkdtemp(prefix="brass-bench-"))
    valkey = EmbeddedValkey(persist=False).start()
    cluster = LocalCluster(valkey.url, tmp / "data", call_timeout_s=900)
    try:
        service = cluster.load(ROOT / "services" / "grasping" / "service.py")
        for _ in range(workers):
            cluster.worker(service)
        proxy = brass.connect(f"{cluster.url}/services/{service}", timeout_s=900)
        proxy.analyzeShapeUncertainty([[0, 0], [1, 0], [0, 1]], perturbations=[10])  # warm up
        yield proxy
    finally:
        cluster.close()
        valkey.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", default="parts,push,elimination,speedup,pose")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=20)
    args = parser.parse_args()
    wanted = set(args.only.split(","))
    with grasping_cluster(args.workers) as proxy:
        if "parts" in wanted:
            bench_parts(proxy)
        if "push" in wanted:
            bench_push(proxy)
        if "elimination" in wanted:
            bench_elimination(proxy, args.seeds)
        if "speedup" in wanted:
            bench_speedup(proxy, args.workers)
        if "pose" in wanted:
            bench_pose(proxy, args.workers)


if __name__ == "__main__":
    main()
