"""``example/Grasping``: push grasps of 2-D polygonal parts under shape uncertainty (Kehoe's
conservative analysis, analysis.py) and pose uncertainty (quasi-static simulation,
simulation.py), with the Monte Carlo samples fanned out over the service's own workers."""

from __future__ import annotations

import math
from typing import Any

import analysis
import numpy as np
from analysis import Candidates
from fanout import run_jobs
from inputs import (
    MAX_CANDIDATES,
    MAX_SAMPLES,
    POSE_BATCH,
    WEIGHTINGS,
    Grasp,
    Grasps,
    PoseGraspRecord,
    check_seed,
    diameter_of,
    non_negative,
    one_of,
    part,
    shape_inputs,
)
from simulation import PoseGrasp, simulate
from whiskers import Diagram, diagram, whisker_png, whisker_svg

from brass import (
    Array,
    Bool,
    Bytes,
    Float,
    Int,
    List,
    Optional,
    Polygon,
    Service,
    String,
    input,
    output,
)
from brass.errors import InputError


class Grasping(Service):
    """Parallel-jaw push grasps of extruded polygonal parts seen from above. Polygons are N x 2
    vertices in part units (either orientation; not self-intersecting); angles are degrees."""

    @shape_inputs
    @output(
        Grasps,
        "grasps",
        doc="every candidate as columns (row i: candidate i) with its Q (an eliminated "
        "one's over the sets it saw)",
    )
    @output(Grasp, "best", doc="the candidate with the highest Q")
    @output(Int, "evaluations", doc="grasp-perturbation evaluations done (eta)")
    @output(Int, "perturbations_used", doc="perturbations that entered Q")
    @output(Polygon, "filtered", doc="the filtered polygon the candidates come from")
    def analyzeShapeUncertainty(self, **inputs: Any) -> dict[str, Any]:
        """Algorithm 2 then Algorithm 1: candidates on the filtered polygon, Q(g) a lower bound
        on the probability of force closure under the vertex and centre-of-mass tolerances."""
        result, _, _ = self._shape(**inputs)
        return {
            k: result[k]
            for k in ("grasps", "best", "evaluations", "perturbations_used", "filtered")
        }

    @shape_inputs
    @output(String, "svg", doc="an SVG picture")
    def whiskerDiagram(self, **inputs: Any) -> str:
        """The part with every candidate as a whisker along its approach line, length
        proportional to Q and coloured by its push mode on the nominal part; the best
        labelled, with its two jaws where they first touch the part (Figures 3.9 and 3.10)."""
        return whisker_svg(self._diagram(**inputs))

    @shape_inputs
    @output(Bytes, "png", doc="a PNG picture")
    def whiskerImage(self, **inputs: Any) -> bytes:
        """``whiskerDiagram``'s picture as a PNG."""
        return whisker_png(self._diagram(**inputs))

    def _diagram(self, **inputs: Any) -> Diagram:
        result, grasps, width = self._shape(**inputs)
        points, center = result["points"], result["center"]
        _, modes = analysis.success(
            grasps, points, center, width, inputs["friction"], inputs["push_model"], detail=True
        )
        return diagram(points, center, grasps, result["quality"], width, modes)

    def _shape(
        self,
        polygon: np.ndarray,
        center_of_mass: np.ndarray | None,
        vertex_std: float,
        vertex_stds: np.ndarray | None,
        com_std: float,
        relative: bool,
        gripper_width: float | None,
        friction: float,
        filter_distance: float,
        density: float,
        approach_angles: np.ndarray | None,
        perturbations: list[int],
        elimination: float,
        weighting: str,
        push_model: str,
        seed: int,
        workers: int,
        spare: int,
    ) -> tuple[dict[str, Any], Candidates, float]:
        check_seed(seed)
        points, center, order = part(polygon, center_of_mass)
        # The analysis runs in the centre of mass's frame: a part far from the origin is
        # analysed exactly as the same part at it.
        shift, points, center = center, points - center, np.zeros(2)
        radius = analysis.max_radius(points, center)
        diameter = diameter_of(points)
        stds: float | np.ndarray = non_negative(vertex_std, "vertex_std")
        if vertex_stds is not None:
            if len(vertex_stds) != len(polygon):
                raise InputError("vertex_stds", f"needs one per vertex ({len(polygon)})")
            if not (np.isfinite(vertex_stds).all() and (vertex_stds >= 0).all()):
                raise InputError("vertex_stds", "must be non-negative numbers")
            stds = np.asarray(vertex_stds, dtype=float)[order]
        com_std = non_negative(com_std, "com_std")
        friction = non_negative(friction, "friction")
        filter_distance = non_negative(filter_distance, "filter_distance")
        if relative:
            stds, com_std, filter_distance = (
                stds * radius,
                com_std * radius,
                filter_distance * radius,
            )
        if gripper_width is None:
            width = 0.25 * diameter
        elif not (gripper_width > 0 and math.isfinite(gripper_width)):
            raise InputError("gripper_width", "must be positive")
        else:
            width = gripper_width * (diameter if relative else 1.0)
        if not 0 < density <= 1000:
            raise InputError("density", "must be in (0, 1000]")
        angles = np.radians([-15, -7.5, 0, 7.5, 15] if approach_angles is None else approach_angles)
        if len(angles) == 0 or np.any(np.abs(angles) >= np.pi / 2):
            raise InputError("approach_angles", "give at least one angle, each within (-90, 90)")
        if not perturbations or any(n <= 0 for n in perturbations):
            raise InputError("perturbations", "a non-empty list of positive counts")
        if sum(perturbations) > MAX_SAMPLES:
            raise InputError("perturbations", f"at most {MAX_SAMPLES} in all")
        if not 0 <= elimination < 1:
            raise InputError("elimination", "must be in [0, 1)")
        one_of(weighting, WEIGHTINGS, "weighting")
        one_of(push_model, analysis.PUSH_MODELS, "push_model")
        if not 1 <= workers <= 256:
            raise InputError("workers", "must be in [1, 256]")
        if not 0 <= spare <= 256:
            raise InputError("spare", "must be in [0, 256]")
        try:
            grasps = analysis.candidates(points, filter_distance, density, angles, MAX_CANDIDATES)
        except ValueError as exc:
            raise InputError(*exc.args) from None
        common = {
            "polygon": points,
            "center_of_mass": center,
            "vertex_std": np.broadcast_to(np.asarray(stds, dtype=float), (len(points),)).copy(),
            "com_std": com_std,
            "gripper_width": width,
            "friction": friction,
            "weighting": weighting,
            "push_model": push_model,
            "seed": seed,
        }
        evaluate = self._fanned_evaluator(common, workers, spare)
        quality, evaluations, alive, used = analysis.analyze(
            grasps, list(perturbations), elimination, evaluate, seed
        )
        surviving = np.zeros(len(grasps), dtype=bool)
        surviving[alive] = True
        # The best of the candidates that saw every perturbation (an eliminated one's Q is
        # over the sets it saw).
        best = int(alive[np.argmax(quality[alive])])
        columns = {
            "points": grasps.points + shift,
            "edges": grasps.edges.astype(np.int64),
            "angles": np.degrees(grasps.angles),
            "quality": quality,
            "eliminated": ~surviving,
        }
        chosen = {
            "point": grasps.points[best] + shift,
            "edge": int(grasps.edges[best]),
            "angle": float(np.degrees(grasps.angles[best])),
            "quality": float(quality[best]),
            "eliminated": False,
        }
        result = {
            "grasps": columns,
            "best": chosen,
            "evaluations": int(evaluations),
            "perturbations_used": int(used),
            "filtered": grasps.filtered + shift,
            # for whiskerDiagram
            "points": points,
            "center": center,
            "quality": quality,
        }
        return result, grasps, width

    def _fanned_evaluator(
        self, common: dict[str, Any], workers: int, spare: int
    ) -> analysis.Evaluator:
        """Each perturbation set's chunks, grouped into ``workers`` jobs (plus ``spare``
        copies of them, hedging slow workers), run by ``fanout.run_jobs``."""

        def evaluate(grasps: Candidates, start: int, count: int) -> tuple[np.ndarray, float, int]:
            chunks = analysis.chunks(start, count)
            groups = [
                list(range(j, len(chunks), workers)) for j in range(min(workers, len(chunks)))
            ]
            # Spare jobs repeat the groups (round robin): whichever copy of a group comes
            # back first gives its result, the same either way.
            jobs = [self._job(common, grasps, [chunks[j] for j in group]) for group in groups]
            copies = list(range(len(groups))) + [j % len(groups) for j in range(spare)]
            results = run_jobs(
                self.service_ref,
                "evaluatePerturbations",
                [jobs[c] for c in copies],
                lambda job: self.evaluatePerturbations(**job),
                copies=copies,
            )
            keys = groups
            # Sum chunk by chunk in chunk order: the same floating-point sums however the
            # chunks were spread (and the same as analysis.local_evaluator's).
            rows: dict[int, tuple[np.ndarray, float, int]] = {}
            for job, result in results.items():
                wins_rows = np.asarray(result["wins"]).reshape(len(keys[job]), len(grasps))
                for row, key in enumerate(keys[job]):
                    size = int(jobs[job]["chunk_sizes"][row])
                    rows[key] = (wins_rows[row], float(result["weights"][row]), size)
            wins, total, used = np.zeros(len(grasps)), 0.0, 0
            for key in sorted(rows):
                chunk_wins, weight, size = rows[key]
                wins += chunk_wins
                total += weight
                used += size
            return wins, total, used

        return evaluate

    @staticmethod
    def _job(
        common: dict[str, Any], grasps: Candidates, chunks: list[tuple[int, int]]
    ) -> dict[str, Any]:
        return {
            **common,
            "points": grasps.points,
            "directions": grasps.directions,
            "angles": grasps.angles,
            "chunk_starts": np.array([first for first, _ in chunks], dtype=np.int64),
            "chunk_sizes": np.array([size for _, size in chunks], dtype=np.int64),
        }

    @input(Polygon, "polygon")
    @input(Float[2], "center_of_mass")
    @input(Float[...], "vertex_std", doc="one std per vertex")
    @input(Float, "com_std")
    @input(Float, "gripper_width")
    @input(Float, "friction")
    @input(String, "weighting")
    @input(String, "push_model")
    @input(Int, "seed")
    @input(Float[None, 2], "points", doc="candidates' nominal contact points")
    @input(Float[None, 2], "directions", doc="candidates' approach directions")
    @input(Float[...], "angles", doc="candidates' approach angles (radians)")
    @input(Array("int64", (None,)), "chunk_starts", doc="first perturbation of each chunk")
    @input(Array("int64", (None,)), "chunk_sizes", doc="perturbations per chunk")
    @output(Float[None, None], "wins", doc="per chunk, weighted successes per candidate")
    @output(Float[...], "weights", doc="per chunk, the total weight of its perturbations")
    def evaluatePerturbations(
        self,
        polygon: np.ndarray,
        center_of_mass: np.ndarray,
        vertex_std: np.ndarray,
        com_std: float,
        gripper_width: float,
        friction: float,
        weighting: str,
        push_model: str,
        seed: int,
        points: np.ndarray,
        directions: np.ndarray,
        angles: np.ndarray,
        chunk_starts: np.ndarray,
        chunk_sizes: np.ndarray,
    ) -> dict[str, Any]:
        """A share of a perturbation set (the fan-out's sub-call): chunks of perturbations,
        each drawn from its own seed sequence, against the given candidates."""
        one_of(push_model, analysis.PUSH_MODELS, "push_model")
        grasps = Candidates(points, directions, angles, np.zeros(len(angles), dtype=int), polygon)
        wins = np.zeros((len(chunk_sizes), len(angles)))
        weights = np.zeros(len(chunk_sizes))
        for row, (first, size) in enumerate(zip(chunk_starts, chunk_sizes, strict=True)):
            wins[row], weights[row] = analysis.evaluate_chunk(
                polygon,
                center_of_mass,
                grasps,
                vertex_std,
                com_std,
                gripper_width,
                friction,
                int(first),
                int(size),
                seed,
                weighting,
                push_model,
            )
        return {"wins": wins, "weights": weights}

    # --- pose uncertainty -------------------------------------------------------------

    @input(Polygon, "polygon")
    @input(Float[2], "approach_direction", doc="the first jaw's approach, part frame")
    @input(Optional[Float[2]], "center_of_mass", default=None)
    @input(
        Float,
        "offset",
        doc="the jaws' centre line, left of the centre of mass along the approach",
        default=0.0,
    )
    @input(Optional[Float], "gripper_width", doc="default: 25% of the diameter", default=None)
    @input(
        Optional[Float],
        "opening",
        doc="second jaw's start beyond the part (default 10% of the diameter)",
        default=None,
    )
    @input(Float, "position_std", doc="perpendicular to the closing axis", default=0.0)
    @input(Float, "orientation_std", doc="degrees", default=0.0)
    @input(Int, "samples", default=100)
    @input(Float, "friction", default=0.7)
    @input(Int, "seed", default=0)
    @input(Bool, "outcomes", doc="also return each sample and its outcome", default=False)
    @input(Int, "workers", doc="jobs spread over workers", default=1)
    @input(Int, "iterations", doc="pymunk solver iterations", default=20)
    @output(Float, "quality", doc="density-weighted mean of successes, in [0, 1]")
    @output(Float, "success_rate", doc="plain fraction of successes")
    @output(Optional[Float[None, 3]], "samples", doc="lateral, rotation (deg), success")
    def analyzePoseUncertainty(
        self,
        polygon: np.ndarray,
        approach_direction: np.ndarray,
        center_of_mass: np.ndarray | None,
        offset: float,
        gripper_width: float | None,
        opening: float | None,
        position_std: float,
        orientation_std: float,
        samples: int,
        friction: float,
        seed: int,
        outcomes: bool,
        workers: int,
        iterations: int,
    ) -> dict[str, Any]:
        """Quality of one pre-grasp under Gaussian pose uncertainty, by quasi-static
        simulation of each sampled pose (section 3.8)."""
        check_seed(seed)
        points, center, _ = part(polygon, center_of_mass)
        grasp = self._pose_grasp(points, approach_direction, offset, gripper_width, opening)
        position_std = non_negative(position_std, "position_std")
        orientation_std = non_negative(orientation_std, "orientation_std")
        friction = non_negative(friction, "friction")
        if not 1 <= samples <= MAX_SAMPLES:
            raise InputError("samples", f"must be in [1, {MAX_SAMPLES}]")
        if not 1 <= workers <= 256:
            raise InputError("workers", "must be in [1, 256]")
        if not 1 <= iterations <= 200:
            raise InputError("iterations", "must be in [1, 200]")
        rng = np.random.default_rng(seed)
        z = rng.standard_normal((samples, 2))
        lateral = z[:, 0] * position_std
        rotation = z[:, 1] * math.radians(orientation_std)
        success = self._simulate_all(
            points, center, grasp, lateral, rotation, friction, workers, iterations
        )
        # Density weights of the samples (only the uncertain directions count).
        used = np.array([position_std > 0, orientation_std > 0])
        weights = np.exp(-0.5 * (z**2 * used).sum(axis=1))
        quality = float(np.clip((weights * success).sum() / weights.sum(), 0.0, 1.0))
        table = None
        if outcomes:
            table = np.column_stack([lateral, np.degrees(rotation), success.astype(float)])
        return {"quality": quality, "success_rate": float(success.mean()), "samples": table}

    def _pose_grasp(
        self,
        points: np.ndarray,
        direction: np.ndarray,
        offset: float,
        gripper_width: float | None,
        opening: float | None,
    ) -> PoseGrasp:
        diameter = diameter_of(points)
        norm = float(np.linalg.norm(direction))
        if not (norm > 0 and math.isfinite(norm)):
            raise InputError("approach_direction", "must be a non-zero vector")
        width = 0.25 * diameter if gripper_width is None else gripper_width
        if not (width > 0 and math.isfinite(width)):
            raise InputError("gripper_width", "must be positive")
        gap = 0.1 * diameter if opening is None else opening
        if not (gap >= 0 and math.isfinite(gap)):
            raise InputError("opening", "must be non-negative")
        if not math.isfinite(offset):
            raise InputError("offset", "must be finite")
        return PoseGrasp(
            (float(direction[0] / norm), float(direction[1] / norm)), offset, width, gap
        )

    def _simulate_all(
        self,
        points: np.ndarray,
        center: np.ndarray,
        grasp: PoseGrasp,
        lateral: np.ndarray,
        rotation: np.ndarray,
        friction: float,
        workers: int,
        iterations: int,
    ) -> np.ndarray:
        batches = [slice(i, i + POSE_BATCH) for i in range(0, len(lateral), POSE_BATCH)]
        groups = [batches[j::workers] for j in range(min(workers, len(batches)))]
        common = {
            "polygon": points,
            "center_of_mass": center,
            "approach_direction": grasp.direction,
            "offset": grasp.offset,
            "gripper_width": grasp.width,
            "opening": grasp.opening,
            "friction": friction,
            "iterations": iterations,
        }
        rows = [np.concatenate([np.arange(len(lateral))[b] for b in group]) for group in groups]
        jobs = [{**common, "lateral": lateral[r], "rotation": rotation[r]} for r in rows]
        results = run_jobs(
            self.service_ref, "simulatePoses", jobs, lambda job: self.simulatePoses(**job)
        )
        success = np.zeros(len(lateral), dtype=bool)
        for j, result in results.items():
            success[rows[j]] = np.asarray(result, dtype=bool)
        return success

    @input(Polygon, "polygon")
    @input(Float[2], "center_of_mass")
    @input(Float[2], "approach_direction")
    @input(Float, "offset")
    @input(Float, "gripper_width")
    @input(Float, "opening")
    @input(Float, "friction")
    @input(Int, "iterations")
    @input(Float[...], "lateral", doc="each sample's shift perpendicular to the closing axis")
    @input(Float[...], "rotation", doc="each sample's rotation, radians")
    @output(Array("bool", (None,)), "success")
    def simulatePoses(
        self,
        polygon: np.ndarray,
        center_of_mass: np.ndarray,
        approach_direction: np.ndarray,
        offset: float,
        gripper_width: float,
        opening: float,
        friction: float,
        iterations: int,
        lateral: np.ndarray,
        rotation: np.ndarray,
    ) -> np.ndarray:
        """A share of the pose samples (the fan-out's sub-call), in batches of 100 per
        pymunk space."""
        grasp = PoseGrasp(tuple(approach_direction), offset, gripper_width, opening)  # type: ignore[arg-type]
        out = np.zeros(len(lateral), dtype=bool)
        for start in range(0, len(lateral), POSE_BATCH):
            batch = slice(start, start + POSE_BATCH)
            out[batch] = simulate(
                polygon,
                center_of_mass,
                grasp,
                lateral[batch],
                rotation[batch],
                friction,
                iterations,
            )
        return out

    @input(Polygon, "polygon", doc="the part in its own frame")
    @input(
        Float[3], "pose", doc="x, y, theta (degrees) of the part in the world", default=[0, 0, 0]
    )
    @input(Float[2], "pose_std", doc="position std, orientation std (degrees)", default=[0, 0])
    @input(Int, "count", doc="how many grasps to return", default=5)
    @input(Int, "samples", doc="simulated poses per candidate", default=50)
    @input(Optional[Float], "gripper_width", default=None)
    @input(Float, "friction", default=0.7)
    @input(Float, "density", doc="candidate points per mean edge length", default=2.0)
    @input(Int, "seed", default=0)
    @input(Int, "workers", default=1)
    @output(List[PoseGraspRecord], "grasps", doc="best first; direction and point in the world")
    def planGrasps(
        self,
        polygon: np.ndarray,
        pose: np.ndarray,
        pose_std: np.ndarray,
        count: int,
        samples: int,
        gripper_width: float | None,
        friction: float,
        density: float,
        seed: int,
        workers: int,
    ) -> list[dict[str, Any]]:
        """``count`` grasps for the part at ``pose``, each with its probability of force
        closure under the pose uncertainty (the original example/Grasping's interface):
        candidates square to the edges, each scored by simulation."""
        check_seed(seed)
        points, center, _ = part(polygon, None)
        if not 1 <= count <= 1000:
            raise InputError("count", "must be in [1, 1000]")
        if not 1 <= samples <= 10000:
            raise InputError("samples", "must be in [1, 10000]")
        if np.any(np.asarray(pose_std) < 0):
            raise InputError("pose_std", "must be non-negative")
        if not 0 < density <= 50:
            raise InputError("density", "must be in (0, 50]")
        diameter = diameter_of(points)
        width = 0.25 * diameter if gripper_width is None else gripper_width
        try:
            grasps = analysis.candidates(points, 0.0, density, np.array([0.0]), MAX_CANDIDATES)
        except ValueError as exc:
            raise InputError(*exc.args) from None
        u = np.stack([-grasps.directions[:, 1], grasps.directions[:, 0]], axis=1)
        # The jaw lies left of the approach line through the point: its centre w/2 further.
        offsets = np.einsum("ij,ij->i", grasps.points - center, u) + width / 2
        qualities = []
        for i in range(len(grasps)):
            scored = self.analyzePoseUncertainty(
                polygon=points,
                center_of_mass=center,
                approach_direction=grasps.directions[i],
                offset=float(offsets[i]),
                gripper_width=width,
                opening=None,
                position_std=float(pose_std[0]),
                orientation_std=float(pose_std[1]),
                samples=samples,
                friction=friction,
                seed=seed + i,
                outcomes=False,
                workers=workers,
                iterations=20,
            )
            qualities.append(scored["quality"])
        order = np.argsort(-np.array(qualities), kind="stable")[:count]
        theta = math.radians(float(pose[2]))
        rotation = np.array(
            [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]
        )
        return [
            {
                "direction": rotation @ grasps.directions[i],
                "point": rotation @ grasps.points[i] + np.asarray(pose[:2]),
                "offset": float(offsets[i]),
                "quality": float(qualities[i]),
            }
            for i in order
        ]
