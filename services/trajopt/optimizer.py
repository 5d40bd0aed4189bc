"""Trajectory optimisation by sequential convex optimisation, after TrajOpt (Schulman et al.,
IJRR 2014).

The variables are the waypoints q_1 .. q_{T-1} (q_0 is the start; with a joint goal, q_{T-1}
is fixed too). The cost is the sum of squared joint steps. Collisions enter as hinge penalties
max(0, m - sd) on the signed distance of every checked pair near contact, at each waypoint
and at points between waypoints (q_t + s (q_{t+1} - q_t)), where m is the safety margin but at
least MIN_AIM (a path that only grazes cannot be proven; the status still measures the margin
asked for); a pose goal enters as the l1 norm of the pose error. Both are made exact by the
l1 penalty method: each convex subproblem linearises sd (through the witness points'
Jacobians) and the pose error, adds a box trust region, and is solved as a sparse QP by Clarabel
(holding only the terms the box can make nonzero);
a step is accepted when the true merit improves by at least a quarter of what the model
promised (the box then grows), else the box shrinks. When the steps stop paying, the penalty
grows tenfold until every penalty is satisfied.

Nothing is called collision-free until it is proven: ``Scene.check_segment`` certifies each
straight segment by subdivision with a bound on how far the links can move, on the convex
pieces of the links and, for a segment they cannot prove, on the raw meshes. The start and
goal are in collision only if their raw meshes are. A segment the proof rejects gets
swept-volume terms (the hull of each link over quarter-segments, TrajOpt's continuous cost)
and point terms where contact was found, and the optimisation resumes.
Initialisations: the straight line, then paths through the best corners of the box that
start and goal span (some joints first, the others after), then one out through the clearest
place near the start and in through the clearest near the goal, then paths through seeded random
via-points (the later ones the best of several candidates), each tried only if the ones
before it failed; "best" is the least total penetration at a few points, then the most
clearance (``Planner._score``). An attempt whose path is still more than HOPELESS_DEPTH short of
the aim after its first penalty round waits until the other initial paths have been tried,
then goes on where it stopped.

A plan ends with one status word (STATUSES) and a detail naming the closest pair. The time
limit is checked between SQP iterations, between initialisations and inside the proof, which
counts a segment it had no time to finish as unproven: at the limit the best attempt so far
comes back as ``timed_out`` unless it is already proven and at the goal.
"""

from __future__ import annotations

import math
import time
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass

import clarabel
import numpy as np
import pinocchio as pin
import scipy.sparse as sp
from collision import Distances, Scene

__all__ = ["STATUSES", "Goal", "PlanResult", "Planner"]

# Constants of the SQP, TrajOpt's defaults where it has them.
INITIAL_TRUST = 0.1  # rad (or m) per joint
MIN_TRUST = 1e-4
TRUST_SHRINK = 0.1
# TrajOpt grows the box 1.5x: after a shrink (0.1x) that takes six good steps to undo, and on
# the hard bench 3x made the plans 19% faster in all (1.5, 2, 3, 4 tried).
TRUST_EXPAND = 3.0
IMPROVE_RATIO = 0.25
MIN_APPROX_IMPROVE = 1e-4
MIN_APPROX_IMPROVE_FRAC = 1e-3
INITIAL_PENALTY = 10.0
PENALTY_GROWTH = 10.0
MAX_PENALTY_GROWTHS = 4
CONSTRAINT_TOLERANCE = 1e-4
MAX_ITERATIONS = 60  # convex subproblems per initialisation; a plan: x (1 + VIA_POINT_TRIES)
NEAR_BUFFER = 0.05  # m: pairs within margin + this are linearised
MIN_AIM = 0.01  # m: the clearance the penalties aim for when the safety margin is smaller
GOAL_TOLERANCE = 1e-3  # m and rad
CORNER_TRIES = 2  # paths through a corner of the start-goal box, after the straight line
CORNER_CANDIDATES = 64  # corners scored (all of them for up to 6 joints)
# Via-point paths at most, each made only if every path before it failed: on the hard bench
# the last of the UR5's window problems to be solved took 12 to 20 initial paths, and a plan
# that fails meets the default 10 s limit before this many.
VIA_POINT_TRIES = 30
VIA_POINT_CANDIDATES = 24  # random via points scored for each of the later initialisations
SWEEP_PIECES = 4  # swept-volume terms per segment that failed a proof
HOPELESS_DEPTH = 0.1  # m short of the aim after the first penalty round: the attempt waits
STALL_FRACTION = 0.8  # grow the penalty only while each growth cuts the violation by 20%
QP_TOLERANCE = 1e-7  # Clarabel's gap and feasibility tolerances (its defaults are 1e-8)


def _qp_settings() -> clarabel.DefaultSettings:
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = QP_TOLERANCE
    settings.max_iter = 100
    return settings


# Clarabel, an interior-point solver: a median of 12 iterations per subproblem on a hard UR5
# cabinet plan, where OSQP's first-order steps took a median of 1,100 (up to its 4,000) at
# the large penalties; 3.5x less time per subproblem there, and more accurate steps.
_QP = _qp_settings()
_QP_SOLVED = ("Solved", "AlmostSolved")

# What a plan's status says: one word each (``PlanResult.detail`` says more).
CONVERGED = "converged"  # at the goal, proven collision-free, the margin kept everywhere
MARGIN_NOT_MET = "proven_free_margin_not_met"  # at the goal and proven free; closer than the margin
GOAL_NOT_REACHED = "goal_not_reached"  # proven free, but it ends short of the goal
NOT_PROVEN = "not_proven"  # no proof that the path is free (it may still be)
TIMED_OUT = "timed_out"  # the time limit came first; the best attempt is returned
START_IN_COLLISION = "start_in_collision"
GOAL_IN_COLLISION = "goal_in_collision"
STATUSES = (
    CONVERGED,
    MARGIN_NOT_MET,
    GOAL_NOT_REACHED,
    NOT_PROVEN,
    TIMED_OUT,
    START_IN_COLLISION,
    GOAL_IN_COLLISION,
)


@dataclass(frozen=True)
class Goal:
    """Where the path must end: joint values, or a tip pose (position only if ``pose`` has no
    orientation to match) through ``forward(q) -> 4x4`` and ``jacobian(q) -> 6 x k``."""

    joints: np.ndarray | None = None
    pose: np.ndarray | None = None
    position_only: bool = False
    forward: object = None
    jacobian: object = None
    # Where to end the initial paths for a pose goal (inverse kinematics solutions).
    candidates: tuple[np.ndarray, ...] = ()


@dataclass
class PlanResult:
    trajectory: np.ndarray
    collision_free: bool
    goal_reached: bool
    cost: float
    min_distance: float
    iterations: int
    time_s: float
    status: str  # one of STATUSES
    initialisations: int = 1
    detail: str = ""  # the closest pair and its distance, what stopped the optimisation


@dataclass
class _Terms:
    """Collision terms at one trajectory: per term, the two waypoints it depends on (the
    same one twice for a waypoint's own term), its signed distance and its gradients in
    each (zero in the second for a waypoint's term)."""

    first: np.ndarray
    second: np.ndarray
    sd: np.ndarray
    gradient_first: np.ndarray
    gradient_second: np.ndarray


class Planner:
    def __init__(
        self,
        scene: Scene,
        start: np.ndarray,
        goal: Goal,
        n_steps: int,
        margin: float,
        time_limit_s: float,
        seed: int,
        started: float | None = None,
    ) -> None:
        """``time_limit_s`` counts from ``started`` (``time.perf_counter()``; default: now),
        so work done before planning (inverse kinematics) counts too."""
        self.scene = scene
        self.k = scene.collision.size
        self.lower = scene.collision.lower
        self.upper = scene.collision.upper
        self.start = start
        self.goal = goal
        self.steps = n_steps
        self.margin = margin  # what the status holds the path to
        # What the penalties aim for: a path that only grazes (margin 0) cannot be proven,
        # since the proof needs clearance at the ends of each piece it checks.
        self.aim = max(margin, MIN_AIM)
        self.started = time.perf_counter() if started is None else started
        self.deadline = self.started + time_limit_s
        self.rng = np.random.default_rng(seed)
        self._clear_rng = np.random.default_rng([seed, 7])  # apart: the via points keep theirs
        self.iterations = 0
        # Attempts that ended short of a pose goal (a joint goal's last waypoint is fixed):
        # each sends the initial paths after it to the next IK solution.
        self.missed = 0
        self.tries = 0  # initial paths made
        # The running attempt's distances at the start (and a joint goal), and its last
        # distances at each place on the path (waypoint t, fraction s to the next), which
        # the next call there bounds the far pairs from.
        self._fixed: dict[int, Distances] = {}
        self._last: dict[tuple[int, float], Distances] = {}
        # Free waypoints: 1 .. T-1, or 1 .. T-2 with a joint goal.
        self.free = n_steps - 1 if goal.joints is None else n_steps - 2
        difference = sp.diags([-1.0, 1.0], [0, 1], shape=(n_steps - 1, n_steps))
        self.smooth = sp.kron(difference.T @ difference, sp.eye(self.k)).tocsc()
        free_columns = slice(self.k, self.k * (1 + self.free))
        self.smooth_free = self.smooth[free_columns, free_columns].tocsc()
        # The QP's P, upper triangle, for the steps; the slacks' columns are empty.
        self._p_steps = sp.triu(2 * self.smooth_free).tocsc()

    # --- the plan ----------------------------------------------------------------------

    def plan(self) -> PlanResult:
        began = self.started
        # In collision means on the raw meshes, never by a hull's or piece's slack.
        contact = self.scene.colliding(self.start)
        if contact is not None:
            result = self._stopped(self._straight(self._goal_guess(0)), START_IN_COLLISION, began)
            result.detail = f"{self.scene.closest_pair(contact)} in contact (raw meshes)"
            return result
        if self.goal.joints is not None:
            contact = self.scene.colliding(self.goal.joints)
            if contact is not None:
                result = self._stopped(self._straight(self.goal.joints), GOAL_IN_COLLISION, began)
                result.detail = f"{self.scene.closest_pair(contact)} in contact (raw meshes)"
                return result
        best: PlanResult | None = None
        for result in self._results(began):
            result.initialisations = self.tries
            if result.collision_free and result.goal_reached:
                return result  # proven and at the goal (the margin kept or not: its status)
            if best is None or _rank(result) > _rank(best):
                best = result
        assert best is not None
        if time.perf_counter() > self.deadline and not (best.collision_free and best.goal_reached):
            if best.status != TIMED_OUT:  # an earlier attempt, finished, was the best
                best.detail = f"best attempt: {best.status}; {best.detail}"
            best.status = TIMED_OUT
        best.time_s = time.perf_counter() - began
        best.initialisations = self.tries
        return best

    def _results(self, began: float) -> Iterator[PlanResult]:
        """Each attempt's result as it ends, until the deadline: the initial paths in order,
        except that an attempt still deep in collision after its first penalty round waits
        (``_attempt``) until every other path has been tried, then goes on; past the deadline
        what still waits is dropped once some attempt has ended (it cannot be the best)."""
        parked: list[Generator[None, None, PlanResult]] = []
        ended_any = False
        for initial in self._initialisations():
            if self.tries and time.perf_counter() > self.deadline:
                break
            self.tries += 1
            attempt = self._attempt(initial, began)
            ended = _until_paused(attempt)
            if ended is None:
                parked.append(attempt)
                continue
            if not ended.goal_reached:
                self.missed += 1  # before the next initial path is made
            ended_any = True
            yield ended
        for attempt in parked:
            if ended_any and time.perf_counter() > self.deadline:
                break
            ended = _until_paused(attempt)  # past the deadline it ends at once
            assert ended is not None  # an attempt pauses once
            ended_any = True
            yield ended

    def _stopped(self, trajectory: np.ndarray, status: str, began: float) -> PlanResult:
        distances = [self.scene.distances(q).clearance for q in trajectory]
        return PlanResult(
            trajectory,
            False,
            self._goal_error(trajectory[-1]) <= GOAL_TOLERANCE,
            self._smoothness(trajectory),
            float(min(distances)),
            0,
            time.perf_counter() - began,
            status,
        )

    def _goal_guess(self, index: int) -> np.ndarray:
        if self.goal.joints is not None:
            return self.goal.joints
        candidates = self.goal.candidates
        return candidates[index % len(candidates)] if candidates else self.start

    def _straight(self, end: np.ndarray) -> np.ndarray:
        s = np.linspace(0.0, 1.0, self.steps)[:, None]
        return (1 - s) * self.start + s * end

    def _initialisations(self) -> Iterator[np.ndarray]:
        """The straight line, then CORNER_TRIES paths through corners of the start-goal box
        (``_corners``), then a path out through the clearest place near the start and in
        through the clearest near the goal (``_clearest_near``), then paths through seeded
        random via-points (as TrajOpt's multiple initialisations); for a pose goal, each
        via-point path ends at another IK solution, and each path before them at the first
        solution no attempt has ended short of (``missed``): an attempt that could not reach
        one ends the later paths at the next.
        The later via points are the best (``_score``) of VIA_POINT_CANDIDATES random ones
        (their paths sampled coarsely). Each is made only if the paths before it failed."""
        yield self._straight(self._goal_guess(0))
        corners: dict[int, list[np.ndarray]] = {}
        for i in range(CORNER_TRIES):
            end = self._goal_guess(self.missed)
            if self.missed not in corners:  # ranked once per end (it may draw from the rng)
                corners[self.missed] = self._corners(end)
            if i < len(corners[self.missed]):
                yield self._along([self.start, corners[self.missed][i], end])
        # Out of the clutter and back in: the clearest place near the start, then near the end.
        used = self.missed  # the via-point paths go on from the solution after this one
        end = self._goal_guess(used)
        clear = [self._clearest_near(self.start), self._clearest_near(end)]
        yield self._along([self.start, *clear, end])
        for attempt in range(VIA_POINT_TRIES):
            end = self._goal_guess(used + attempt + 1)
            middle = (self.start + end) / 2
            # Within half a turn of the middle (a UR5's joints span two turns each way).
            sample_lower = np.maximum(self.lower, middle - np.pi)
            sample_upper = np.minimum(self.upper, middle + np.pi)
            if attempt < 2:
                via = np.clip(middle + self.rng.normal(0.0, 0.6, self.k), self.lower, self.upper)
            else:
                candidates = self.rng.uniform(
                    sample_lower, sample_upper, (VIA_POINT_CANDIDATES, self.k)
                )
                via = max(candidates, key=lambda v: self._coarse_score(v, end))
            yield self._through(via, end)

    def _clearest_near(self, q: np.ndarray) -> np.ndarray:
        """The clearest of VIA_POINT_CANDIDATES configurations drawn around ``q`` (normal, 0.5
        rad per joint), from a generator of its own so the via points after it stay as they were;
        clearest by ``_score``, which measures nothing past the deadline."""
        candidates = np.clip(
            q + self._clear_rng.normal(0.0, 0.5, (VIA_POINT_CANDIDATES, self.k)),
            self.lower,
            self.upper,
        )
        return max(candidates, key=lambda c: self._score([c]))

    def _through(self, via: np.ndarray, end: np.ndarray) -> np.ndarray:
        half = self.steps // 2
        s1 = np.linspace(0.0, 1.0, half + 1)[:, None]
        s2 = np.linspace(0.0, 1.0, self.steps - half)[1:, None]
        return np.vstack([(1 - s1) * self.start + s1 * via, (1 - s2) * via + s2 * end])

    def _corners(self, end: np.ndarray) -> list[np.ndarray]:
        """Corners of the joint-space box of start and ``end``: some joints move first, the
        rest after (as one turns a UR5's base before unfolding its elbow), where the straight
        line moves all at once. The best paths through them first (``_score`` at the corner
        and four points of each leg)."""
        k = self.k
        if 2**k - 2 <= CORNER_CANDIDATES:
            masks = np.array([[(i >> j) & 1 for j in range(k)] for i in range(1, 2**k - 1)])
        else:
            masks = self.rng.integers(0, 2, (CORNER_CANDIDATES, k))
            masks = masks[(masks.sum(axis=1) > 0) & (masks.sum(axis=1) < k)]  # not an end
        corners = np.where(masks.astype(bool), end, self.start)
        picks = np.linspace(0.0, 1.0, 6)[1:-1]

        def score(c: np.ndarray) -> tuple[float, float]:
            legs = ((self.start, c, picks), (c, end, [0.0, *picks]))
            return self._score([(1 - s) * a + s * b for a, b, at in legs for s in at])

        return sorted(corners, key=score, reverse=True)  # stable: ties keep their order

    def _along(self, corners: list[np.ndarray]) -> np.ndarray:
        """The polyline through ``corners`` resampled to the waypoints, evenly by joint-space
        length."""
        corners_array = np.array(corners)
        lengths = np.linalg.norm(np.diff(corners_array, axis=0), axis=1)
        at = np.concatenate([[0.0], np.cumsum(lengths)])
        wanted = np.linspace(0.0, at[-1], self.steps)
        return np.array([np.interp(wanted, at, corners_array[:, j]) for j in range(self.k)]).T

    def _coarse_score(self, via: np.ndarray, end: np.ndarray) -> tuple[float, float]:
        """``_score`` at a few points of the path through ``via``."""
        path = self._through(via, end)
        picks = np.linspace(1, self.steps - 2, 6).round().astype(int)
        return self._score(path[picks])

    def _score(self, configurations: Iterable[np.ndarray]) -> tuple[float, float]:
        """How good a start a path through ``configurations`` makes, larger is better: less
        total penetration, then more clearance. (Total penetration told the initial paths
        that came free from those that did not better than the least clearance did: over
        4 points per segment of the hard suite's later initial paths, 7 of 7 with under
        0.3 m in all came free, 6 of 41 with over 1 m.)
        Past the deadline -inf, so scoring candidates stops costing time."""
        if time.perf_counter() > self.deadline:
            return -math.inf, -math.inf
        clearances = np.array([self.scene.distances(q).clearance for q in configurations])
        return -float(np.maximum(0.0, -clearances).sum()), float(clearances.min())

    # --- one initialisation --------------------------------------------------------------

    def _attempt(self, x: np.ndarray, began: float) -> Generator[None, None, PlanResult]:
        """Optimise from the initial path ``x``; the generator's return value is the result.
        It pauses (yields) once, after the first penalty round, if the path is still more than
        HOPELESS_DEPTH short of the aim somewhere (``_depth``; a pose error does not count):
        the plan then tries its other initial paths first.
        (Over the hard bench, 35 attempts that deep went on to fail, after another 25 s in
        all; one went on to succeed, which the pause only delays.)
        An attempt depends on its initial path alone: it starts from the fresh scene's coal
        warm starts and no distances kept (``_fixed``, ``_last``); a paused one gets its own
        back."""
        self.scene.restore_warm_starts(None)
        fixed: dict[int, Distances] = {}
        last: dict[tuple[int, float], Distances] = {}
        self._fixed, self._last = fixed, last
        # Collisions are sampled at the waypoints and midway at first; segments that fail
        # the proof get swept-volume terms and samples where contact was found.
        extra: dict[int, set[float]] = {t: {0.5} for t in range(self.steps - 1)}
        swept: set[int] = set()  # segments with swept-volume terms
        last_violation = math.inf
        penalty = INITIAL_PENALTY
        trust = INITIAL_TRUST
        stopped = ""  # what ended the optimisation early, if anything
        growths = 0
        rounds = 0
        terms = self._terms(x, extra, swept)
        proof: _Proof | None = None  # of the current x
        while True:
            x, trust, stopped = self._penalty_round(x, terms, extra, swept, penalty, trust)
            proof = None
            if stopped:
                break
            terms = self._terms(x, extra, swept)
            violation = self._violation(x, terms)
            rounds += 1
            if rounds == 1 and self._depth(terms) > HOPELESS_DEPTH:
                warm = self.scene.warm_starts()
                yield  # the other initial paths first
                self.scene.restore_warm_starts(warm)
                self._fixed, self._last = fixed, last
            if violation <= CONSTRAINT_TOLERANCE:
                # The penalties hold at the sampled points: prove the segments between.
                proof = self._prove(x)
                if not proof.contacts or not proof.complete:
                    break
                # Where contact is possible, sample that place and sweep the segment.
                for t, places in proof.contacts.items():
                    extra[t].update(min(max(s, 1e-3), 1 - 1e-3) for s in places[:8])
                swept.update(proof.contacts)
                terms = self._terms(x, extra, swept)
                last_violation = math.inf
                trust = max(trust, INITIAL_TRUST)
                continue
            if growths >= MAX_PENALTY_GROWTHS or violation > STALL_FRACTION * last_violation:
                # A larger penalty no longer helps: a local minimum, for another start.
                stopped = f"penalties not satisfied (largest violation {violation:.2g} m)"
                break
            last_violation = violation
            growths += 1
            penalty *= PENALTY_GROWTH
            trust = max(trust, INITIAL_TRUST)
        if proof is None:
            proof = self._prove(x)
        if proof.contacts and proof.complete:
            proof = self._prove_raw(x, proof)
        free = proof.complete and not proof.contacts
        reached = self._goal_error(x[-1]) <= GOAL_TOLERANCE
        closest = self._closest(x)
        if not free:
            status = TIMED_OUT if not proof.complete else NOT_PROVEN
        elif not reached:
            status = GOAL_NOT_REACHED
        elif proof.clearance < self.margin - CONSTRAINT_TOLERANCE:
            status = MARGIN_NOT_MET
        else:
            status = CONVERGED
        detail = f"closest: {closest}" + (f"; {stopped}" if stopped else "")
        return PlanResult(
            x,
            free,
            reached,
            self._smoothness(x),
            proof.clearance,
            self.iterations,
            time.perf_counter() - began,
            status,
            detail=detail,
        )

    def _closest(self, x: np.ndarray) -> str:
        """The pair nearest contact over the waypoints, and how near."""
        nearest = min((self.scene.distances(q) for q in x), key=lambda d: d.clearance)
        return f"{self.scene.closest_pair(nearest)} at {nearest.clearance:.3g} m"

    def _penalty_round(
        self,
        x: np.ndarray,
        terms: _Terms,
        extra: dict[int, set[float]],
        swept: set[int],
        penalty: float,
        trust: float,
    ) -> tuple[np.ndarray, float, str]:
        """Trust-region SQP at a fixed penalty until the steps stop paying; what stopped it
        early ("" when the steps stopped paying)."""
        merit = self._merit(x, terms, penalty)
        while True:
            if time.perf_counter() > self.deadline:
                return x, trust, "time limit"
            if self.iterations >= MAX_ITERATIONS * (1 + VIA_POINT_TRIES):
                return x, trust, "iteration limit"
            self.iterations += 1
            candidate, predicted = self._subproblem(x, terms, penalty, trust)
            improvement = merit - predicted
            if improvement < MIN_APPROX_IMPROVE or improvement < MIN_APPROX_IMPROVE_FRAC * abs(
                merit
            ):
                return x, trust, ""
            new_terms = self._terms(candidate, extra, swept)
            new_merit = self._merit(candidate, new_terms, penalty)
            ratio = (merit - new_merit) / improvement
            if ratio > IMPROVE_RATIO:
                x, terms, merit = candidate, new_terms, new_merit
                trust = min(trust * TRUST_EXPAND, 1.0)
            else:
                trust *= TRUST_SHRINK
                if trust < MIN_TRUST:
                    return x, trust, ""

    # --- pieces of the SQP ----------------------------------------------------------------

    def _terms(self, x: np.ndarray, extra: dict[int, set[float]], swept: Iterable[int]) -> _Terms:
        """Linearised collision terms at every waypoint but the start, at the sampled points
        between waypoints, and of the swept volumes of the segments that failed a proof
        (``swept``)."""
        within = self.aim + NEAR_BUFFER
        k = self.k
        first, second, sds, grads_first, grads_second = [], [], [], [], []

        def add(t1: int, t2: int, sd: np.ndarray, g1: np.ndarray, g2: np.ndarray) -> None:
            if len(sd):
                first.append(np.full(len(sd), t1))
                second.append(np.full(len(sd), t2))
                sds.append(sd)
                grads_first.append(g1)
                grads_second.append(g2)

        waypoints = []
        # The swept-volume terms pick their pairs by the distances at a segment's ends:
        # measured there, not bounded, so that no more pairs are swept than need be.
        for segment in swept:
            self._last.pop((segment, 0.0), None)
            self._last.pop((segment + 1, 0.0), None)
        for t in range(self.steps):
            found = self._waypoint_distances(x, t, within)
            waypoints.append(found)
            if t:
                add(t, t, found.near_sd, found.gradient, np.zeros_like(found.gradient))
        for t, places in extra.items():
            for s in sorted(places):
                found = self._near((t, s), (1 - s) * x[t] + s * x[t + 1], within)
                add(t, t + 1, found.near_sd, (1 - s) * found.gradient, s * found.gradient)
        for t in sorted(swept):
            # Hulls of a rotating link at two ends miss the bulge of its arc: sweep the
            # segment in SWEEP_PIECES pieces, each gradient carried back to q_t and q_t+1.
            places = np.linspace(0.0, 1.0, SWEEP_PIECES + 1)
            configs = [(1 - p) * x[t] + p * x[t + 1] for p in places]
            at = [waypoints[t]]
            at += [self.scene.distances(q) for q in configs[1:-1]]
            at.append(waypoints[t + 1])
            for i in range(SWEEP_PIECES):
                sd, ga, gb = self.scene.swept(configs[i], configs[i + 1], at[i], at[i + 1], within)
                s0, s1 = places[i], places[i + 1]
                add(t, t + 1, sd, (1 - s0) * ga + (1 - s1) * gb, s0 * ga + s1 * gb)
        if not sds:
            none = np.empty(0, dtype=int)
            return _Terms(none, none, np.empty(0), np.empty((0, k)), np.empty((0, k)))
        return _Terms(
            np.concatenate(first),
            np.concatenate(second),
            np.concatenate(sds),
            np.vstack(grads_first),
            np.vstack(grads_second),
        )

    def _waypoint_distances(self, x: np.ndarray, t: int, within: float) -> Distances:
        """Distances at waypoint t (gradients below ``within`` but at the start; far pairs
        bounded, ``_near``); the fixed waypoints' measured once per attempt."""
        fixed = t == 0 or (t == self.steps - 1 and self.goal.joints is not None)
        if not fixed:
            return self._near((t, 0.0), x[t], within)
        if t not in self._fixed:
            self._fixed[t] = self.scene.distances(x[t], within if t else None)
        return self._fixed[t]

    def _near(self, place: tuple[int, float], values: np.ndarray, within: float) -> Distances:
        """``Scene.distances`` at one place on the path, the pairs that cannot have come
        within ``within`` since the last call there bounded instead of measured (``since``)."""
        found = self.scene.distances(values, within, self._last.get(place))
        self._last[place] = found
        return found

    def _smoothness(self, x: np.ndarray) -> float:
        steps = np.diff(x, axis=0)
        return float(np.sum(steps * steps))

    def _pose_error(self, q: np.ndarray) -> np.ndarray:
        goal = self.goal
        assert goal.pose is not None and callable(goal.forward)
        pose = goal.forward(q)
        error = goal.pose[:3, 3] - pose[:3, 3]
        if goal.position_only:
            return np.asarray(error)
        rotation = pin.log3(goal.pose[:3, :3] @ pose[:3, :3].T)
        return np.concatenate([error, rotation])

    def _goal_error(self, q: np.ndarray) -> float:
        if self.goal.joints is not None:
            return float(np.abs(q - self.goal.joints).max())
        return float(np.abs(self._pose_error(q)).max())

    def _merit(self, x: np.ndarray, terms: _Terms, penalty: float) -> float:
        hinge = np.maximum(0.0, self.aim - terms.sd).sum()
        merit = self._smoothness(x) + penalty * hinge
        if self.goal.joints is None:
            merit += penalty * np.abs(self._pose_error(x[-1])).sum()
        return float(merit)

    def _violation(self, x: np.ndarray, terms: _Terms) -> float:
        """The largest penalty violation the optimisation can change: the deepest collision
        term (``_depth``), or the pose error."""
        worst = self._depth(terms)
        if self.goal.joints is None:
            worst = max(worst, float(np.abs(self._pose_error(x[-1])).max()))
        return worst

    def _depth(self, terms: _Terms) -> float:
        """How far the collision terms are below the aim at worst; terms at a fixed waypoint
        alone (a joint goal nearer than the margin to something) do not count."""
        movable = ((terms.first >= 1) & (terms.first <= self.free)) | (
            (terms.second >= 1) & (terms.second <= self.free)
        )
        return float(np.maximum(0.0, self.aim - terms.sd[movable]).max(initial=0.0))

    def _subproblem(
        self, x: np.ndarray, terms: _Terms, penalty: float, trust: float
    ) -> tuple[np.ndarray, float]:
        """Solve the convexified problem in the step d of the free waypoints, with a slack
        per collision term (and two per pose-error row); returns x + d and the model merit."""
        k, free = self.k, self.free
        n_step = k * free
        every = terms  # for the model's merit
        terms = self._reachable(terms, trust)
        m = len(terms.sd)
        pose_rows = 0
        if self.goal.joints is None:
            h = self._pose_error(x[-1])
            jacobian = np.asarray(self.goal.jacobian(x[-1]))  # type: ignore[operator]
            rows = 3 if self.goal.position_only else 6
            pose_rows = rows
            # d h / d q = -J (position), -J_w (rotation error, to first order)
            dh = -jacobian[:rows]
        n = n_step + m + pose_rows
        # Objective: smoothness of x + d, plus penalty times the slacks.
        x_flat = x.reshape(-1)
        gradient_smooth = 2 * (self.smooth @ x_flat)[k : k * (1 + free)]
        steps = self._p_steps
        P = sp.csc_matrix(
            (steps.data, steps.indices, np.pad(steps.indptr, (0, m + pose_rows), mode="edge")),
            shape=(n, n),
        )
        q = np.concatenate([gradient_smooth, np.full(m + pose_rows, penalty)])

        # Constraints as rows of A z >= lower; the step's upper bounds are added at the end.
        blocks_rows, blocks_cols, blocks_vals = [], [], []
        lower_bounds = []
        row = 0
        # Step bounds: joint limits and the trust box.
        x_free = x[1 : 1 + free].reshape(-1)
        lower = np.tile(self.lower, free)
        upper = np.tile(self.upper, free)
        step_low = np.maximum(lower - x_free, -trust)
        step_high = np.minimum(upper - x_free, trust)
        blocks_rows.append(np.arange(n_step))
        blocks_cols.append(np.arange(n_step))
        blocks_vals.append(np.ones(n_step))
        lower_bounds.append(step_low)
        row += n_step
        # Slacks are non-negative.
        slack_count = m + pose_rows
        blocks_rows.append(row + np.arange(slack_count))
        blocks_cols.append(n_step + np.arange(slack_count))
        blocks_vals.append(np.ones(slack_count))
        lower_bounds.append(np.zeros(slack_count))
        row += slack_count
        # Hinges: slack_c + g_c . ((1 - s) d_first + s d_second) >= margin - sd_c.
        if m:
            term_rows = row + np.arange(m)
            for waypoint, gradient in (
                (terms.first, terms.gradient_first),
                (terms.second, terms.gradient_second),
            ):
                usable = (waypoint >= 1) & (waypoint <= free)  # the others are fixed
                cols = (waypoint[usable] - 1)[:, None] * k + np.arange(k)
                vals = gradient[usable]
                blocks_rows.append(np.repeat(term_rows[usable], k))
                blocks_cols.append(cols.reshape(-1))
                blocks_vals.append(vals.reshape(-1))
            blocks_rows.append(term_rows)
            blocks_cols.append(n_step + np.arange(m))
            blocks_vals.append(np.ones(m))
            lower_bounds.append(self.aim - terms.sd)
            row += m
        if pose_rows:
            # u >= h + dh d_T and u >= -(h + dh d_T): u - dh d_T >= h, u + dh d_T >= -h
            last = (free - 1) * k + np.arange(k)
            for sign in (-1.0, 1.0):
                rows_here = row + np.arange(pose_rows)
                blocks_rows.append(np.repeat(rows_here, k))
                blocks_cols.append(np.tile(last, pose_rows))
                blocks_vals.append((sign * dh).reshape(-1))
                blocks_rows.append(rows_here)
                blocks_cols.append(n_step + m + np.arange(pose_rows))
                blocks_vals.append(np.ones(pose_rows))
                lower_bounds.append(h if sign < 0 else -h)
                row += pose_rows
        # Clarabel's form: G z + s = h with s >= 0, i.e. -A z <= -lower and d <= step_high.
        blocks_rows.append(row + np.arange(n_step))
        blocks_cols.append(np.arange(n_step))
        blocks_vals.append(np.full(n_step, -1.0))
        G = sp.csc_matrix(
            (
                -np.concatenate(blocks_vals),
                (np.concatenate(blocks_rows), np.concatenate(blocks_cols)),
            ),
            shape=(row + n_step, n),
        )
        bounds = -np.concatenate([*lower_bounds, -step_high])
        solution = clarabel.DefaultSolver(
            P, q, G, bounds, [clarabel.NonnegativeConeT(row + n_step)], _QP
        ).solve()
        z = np.asarray(solution.x)
        if str(solution.status) not in _QP_SOLVED or not np.all(np.isfinite(z)):
            return x, self._merit(x, every, penalty)
        step = z[:n_step]
        candidate = x.copy()
        candidate[1 : 1 + free] += step.reshape(free, k)
        candidate[1 : 1 + free] = np.clip(candidate[1 : 1 + free], self.lower, self.upper)
        # The model's merit at the candidate: its smoothness plus the penalised linear terms.
        model = self._smoothness(candidate)
        if len(every.sd):
            moved = np.zeros(len(every.sd))
            for waypoint, gradient in (
                (every.first, every.gradient_first),
                (every.second, every.gradient_second),
            ):
                delta = candidate[waypoint] - x[waypoint]
                moved += np.einsum("ij,ij->i", gradient, delta)
            model += penalty * np.maximum(0.0, self.aim - every.sd - moved).sum()
        if pose_rows:
            linear = h + dh @ (candidate[-1] - x[-1])
            model += penalty * np.abs(linear).sum()
        return candidate, float(model)

    def _reachable(self, terms: _Terms, trust: float) -> _Terms:
        """The terms whose linearised hinge can be nonzero somewhere in the trust box: a
        term farther above the aim than the box can move it (``trust`` times the l1 norm of
        its gradient in the free waypoints) is zero over the whole box, and a term of fixed
        waypoints only is a constant. Leaving them out of the QP changes neither its
        solution nor the model's merit; it drops about half the slacks when the trust
        region is small."""
        free = self.free
        reach = np.zeros(len(terms.sd))
        for waypoint, gradient in (
            (terms.first, terms.gradient_first),
            (terms.second, terms.gradient_second),
        ):
            usable = (waypoint >= 1) & (waypoint <= free)
            reach += np.where(usable, np.abs(gradient).sum(axis=1), 0.0)
        keep = (reach > 0) & (terms.sd - self.aim < trust * reach)
        if keep.all():
            return terms
        return _Terms(
            terms.first[keep],
            terms.second[keep],
            terms.sd[keep],
            terms.gradient_first[keep],
            terms.gradient_second[keep],
        )

    # --- proofs -------------------------------------------------------------------------

    def _prove(self, x: np.ndarray) -> _Proof:
        """Check every segment (``Scene.check_segment``): where contact may be, and the
        smallest clearance seen. No contacts: the path is proven collision-free."""
        contacts: dict[int, list[float]] = {}
        clearances: dict[int, float] = {}
        for t in range(self.steps - 1):
            if time.perf_counter() > self.deadline:
                return _Proof(contacts, clearances, complete=False)
            free, clearances[t], places = self.scene.check_segment(
                x[t], x[t + 1], deadline=self.deadline
            )
            if not free:
                contacts[t] = places
        return _Proof(contacts, clearances, complete=time.perf_counter() <= self.deadline)

    def _prove_raw(self, x: np.ndarray, proof: _Proof) -> _Proof:
        """The segments ``proof`` could not prove, checked again on the raw meshes: a path
        that only the hulls' or pieces' slack touches is free."""
        contacts: dict[int, list[float]] = {}
        clearances = dict(proof.clearances)
        for t, places in proof.contacts.items():
            free, clearance, _ = self.scene.check_segment(
                x[t], x[t + 1], deadline=self.deadline, raw=True
            )
            if free:
                clearances[t] = clearance
            else:
                contacts[t] = places
        return _Proof(contacts, clearances, complete=time.perf_counter() <= self.deadline)


@dataclass(frozen=True)
class _Proof:
    contacts: dict[int, list[float]]  # segment -> where along it contact may be
    clearances: dict[int, float]  # segment -> the smallest clearance its check saw
    complete: bool = True  # False: the time limit came before every segment was checked

    @property
    def clearance(self) -> float:
        return min(self.clearances.values(), default=math.inf)


def _until_paused(attempt: Generator[None, None, PlanResult]) -> PlanResult | None:
    """Run ``attempt`` on until it pauses (None) or ends (its result)."""
    try:
        next(attempt)
    except StopIteration as end:
        result: PlanResult = end.value
        return result
    return None


def _rank(result: PlanResult) -> tuple[bool, bool, float]:
    return (result.collision_free, result.goal_reached, result.min_distance)
