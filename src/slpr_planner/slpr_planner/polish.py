"""Route polishing (beyond the paper), shared by every method that places NURBS control points.

A searched route (RL, B-spline RRT*, QPSO, an OMPL path's fit, the best of an engine policy's
rollouts) is not locally shortest, and its bends may be tighter than the tube can take.
Polishing minimizes, over the free control points and log weights,

    length + violation_penalty x (table violation samples) + bend_penalty x (bend excess)

(bend excess: `rewards.bend_excess`, the arc where curvature passes 1 / (bend_margin x the
bend-radius rule), weighted by how far; rounded at the kink). `RouteBatch` evaluates it for a
whole batch of candidate shapes at once: the curves by the precomputed segment bases of
``batched_env``, one table lookup for every sample of every shape, and the analytic gradient of
length and bend excess through the rational basis. The table term is piecewise constant, so no
gradient sees it. It acts as a wall instead: `_descend` takes L-BFGS directions, tries a dozen
step lengths along each in one batch and keeps the best by the whole objective, so a step into
a repulsive zone is never taken; the zone's outward direction, probed in the table at the
samples of the step that went in, gives the wall's normal, and the next directions slide along
it (gradient projection), as Powell's coordinate line searches did before (10 000 serial
evaluations, 4 s of a 20 s route of a 1.7 m pipe). The same push lets a start that breaks the
table (a shaping start) leave the zones.

Then free control points are dropped one at a time (every removal costed in one batch, the
cheapest re-polished) while the route stays within ``drop_tolerance`` of the length before the
removal, with no more table violations and no more bend excess past the rule itself: the RL
route has one control point per step (11 on a 1.6 m route with 100 mm steps), far more than the
shape needs, and every control point is a bend to make (manufacturability).

When a search gives several starts (an engine policy's arrivals, a training's clean routes),
`rank_starts` chooses among them before the polish by successive halving on the same objective:
every start descends for a slice of ``screen_ms``, the better half goes on from where it got,
until one is left. The raw lengths say little (on the default engine a 3087 mm arrival polished
to 2449 mm and a 2042 mm one to 1799 mm: another way round), a few ms of descent say much more.
Each start's shortcut is screened beside it: the start with the run of control points cut out
that the objective likes best, of those whose cut shortens the control polygon most
(``shortcuts``), when it lowers the objective by _SHORTCUT_GAIN at least. A rollout that
overshoots its target port and loops back to it is a local minimum no descent leaves: pipe-11's
best arrival (2710 mm) polished to 1704 mm, its shortcut (1294 mm as cut) to 1236 mm, BIT*'s
length (1232 mm).

`tighten_route` takes a judged route on from there: the table's zones are bounds, up to a cell
diagonal inside the true ones, so a polished route keeps 19-31 mm of wall clearance where the
gap is 5 mm; against the table's estimated zones (its slack interpolated between cell centres)
the descent comes within a few mm of the gap, and the gate judges the result again.
`rescue_route` does the same for a polish that failed by a few mm (beside a neighbour the bounds
left no room to bend open), before a plan gives up.

`validity.check_route` (through ``evaluation.judged_route``) is the gate, and at 5-20 ms per
route the dearest part, so only the end result is judged; when it fails, the route before the
last removal, and so on back to the first polished shape and that shape pulled back halfway and a
quarter of the way towards the start; then the start itself. A valid route beats an invalid one,
then the shorter wins, so a route that broke only the bend rule comes out valid when any judged
shape is. ``budget_ms`` bounds the search (shortening, then dropping), in work counted by `_Clock`
(not wall time: a seed gives the same route on every run, loaded or not); the gate comes on top:
one exact check when the end result is valid, at most ``_LATE_CHECKS`` plus the start's after
the budget when it is not. Each shape's own rules (ports, bend radius, port straights:
`validity.check_shape`, a few ms, which the judgement then reuses) are checked before its
judgement, and a shape that breaks one is turned down unjudged; the failure a gate returns is
judged in full. In a failed quick plan on the default engine 70 of 96 judgements had broken the
bend rule alone (new-1 of the service benchmark, alternated: 1.79-1.98 -> 1.35-1.70 s a plan, and
1.43-1.49 -> 1.35-1.52 s in a second comparison).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slpr_planner.evaluation import judged_route
from slpr_planner.ports import PORT_POINTS, STUB_POINTS, port_control_points, route_curve
from slpr_planner.rl.batched_env import segment_basis
from slpr_planner.rl.config import EnvConfig, PolishConfig
from slpr_planner.route import Route
from slpr_planner.validity import check_shape

_SAMPLES_PER_SEGMENT = 32
_POSITION_UNIT_MM = 100.0  # optimizer variables are positions / 100 mm and log weights
_STEPS = 2.0 ** -np.arange(-1, 11)  # line-search step lengths, relative to the L-BFGS step
_FIRST_STEP = 0.2  # largest displacement (variable units, 20 mm) of a steepest-descent step
_MAX_STEP = 1.0  # and of an L-BFGS step (100 mm): a poor curvature model can ask for metres
_MEMORY = 8  # L-BFGS correction pairs
_WALLS = 4  # wall normals the descent slides along at once
_STALLS = 3  # line searches in a row without progress before the compass search
_PATIENCE, _CONVERGED_MM = 5, 0.01  # done when 5 moves gained less than this together
_COMPASS_STEPS = (0.08, 0.02, 0.005)  # compass search mesh sizes (8 mm, 2 mm, 0.5 mm)
# a start's cut is screened beside it when it lowers the objective by this share at least (a
# quarter of the cuts found on the default engine's tasks were within 1%: the start's own shape)
_SHORTCUT_GAIN = 0.05
_LATE_CHECKS = 3  # exact checks the gate may make after the budget (the first is one of them)
RESCUE_SHORTFALL_MM = 7.0  # a failed polish short of its rules by more is not rescued (`rescue_route`)
# shares of budget_ms by when the shortening and the point dropping end (the final polish after
# the last removal has the rest): a shorter route is cheaper to polish, so drops come early
_SHORTEN_SHARE, _DROP_SHARE = 0.25, 0.85
# `_Clock`'s costs (ms on the reference machine): a batch evaluation's call, and per shape in it,
# per free point of the shape and per gradient; a judgement (exact check) and a shape check alone
_CALL_MS, _SHAPE_MS, _SHAPE_POINT_MS, _GRADIENT_MS = 0.85, 0.04, 0.017, 1.0
_JUDGE_MS, _SHAPE_CHECK_MS = 8.0, 2.0
_TINY = 1e-9
_ROUNDING = 0.02  # of kappa R - 1: where the bend penalty turns from quadratic to linear
# `_outward`: the 26 grid directions, probed at growing radii
_PROBE_DIRECTIONS = np.array([d for d in np.ndindex(3, 3, 3) if d != (1, 1, 1)], float) - 1.0
_PROBE_DIRECTIONS /= np.linalg.norm(_PROBE_DIRECTIONS, axis=1, keepdims=True)
_PROBE_RADII_MM = (4.0, 8.0, 16.0, 32.0)
_PUSHED_SAMPLES = 256  # violating samples probed per batch at most
# A sample counts as a violation when the table calls any point within this of it one (`_violations`):
# the table is exact at a point for the casing, nacelle and ends; the curve between two samples
# can bulge past one by up to kappa Delta l^2 / 8 (0.1 mm for a 38 mm bend between 5 mm samples),
# and the shortest route hugs them, so the exact check would find it there.
_BOUNDARY_MARGIN_MM = 0.25


@dataclass
class PolishResult:
    """route: the judged polished route (the raw one if polishing did not help);
    raw_length_mm: the length before polishing; improved: whether the polished route is used;
    evaluations: route shapes the objective evaluated."""

    route: Route
    free_points: np.ndarray
    free_weights: np.ndarray
    raw_length_mm: float
    improved: bool
    evaluations: int


@dataclass
class Evaluation:
    """The objective of a batch of B shapes: value = length + penalties (B,); length mm (B,),
    violations: table violation samples (B,), excess: bend excess mm (B,) past the aimed radius
    (bend_margin x the rule), rule_excess: past the rule itself; gradient (B, 4k) of length +
    bend penalty + the wall push in the optimizer's variables, or None; wall_gradient (B, 4k):
    the wall push alone (`RouteBatch._violations`), or None."""

    value: np.ndarray
    length: np.ndarray
    violations: np.ndarray
    excess: np.ndarray
    rule_excess: np.ndarray
    gradient: np.ndarray | None
    wall_gradient: np.ndarray | None


class RouteBatch:
    """The polish objective of closed routes with k free points, for many shapes at once.

    A shape is x = [free points / 100 mm (3k), log weights (k)]; the port stubs are fixed.
    """

    def __init__(self, table, stubs: tuple[np.ndarray, np.ndarray], k: int, sample_mm: float,
                 rule_radius_mm: float, config: PolishConfig, log_w_range: tuple[float, float],
                 estimate: bool = False) -> None:
        self.table, self.k, self.sample_mm, self.rule_radius_mm = table, k, sample_mm, rule_radius_mm
        self.estimate = estimate  # the table's estimated zones, not its bounds (`tighten_route`)
        # aim a little above the rule: the penalty's dense samples see a bend's peak less sharply
        # than the validity check's 1 mm samples do
        self.radius_mm = config.bend_margin * rule_radius_mm
        self.config, self.log_w_range = config, log_w_range
        n = k + PORT_POINTS
        self.segments = n - 3
        self.basis = np.stack([segment_basis(min(j, 3), min(n - 4 - j, 3), _SAMPLES_PER_SEGMENT)
                               for j in range(self.segments)])  # (S, K, 4)
        self.index = np.arange(self.segments)[:, None] + np.arange(4)  # (S, 4)
        # a segment's first sample is the previous one's last: keep it once, so every chord has
        # length and every inner sample sees its bend
        flat = np.arange(self.segments * _SAMPLES_PER_SEGMENT).reshape(self.segments, -1)
        self.keep = np.concatenate([flat[0], flat[1:, 1:].ravel()])
        self.points = np.vstack([stubs[0], np.zeros((k, 3)), stubs[1]])
        self.free = slice(STUB_POINTS, STUB_POINTS + k)

    def pack(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        return np.concatenate([np.reshape(points, -1) / _POSITION_UNIT_MM, np.log(weights)])

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Free points (..., k, 3) mm and weights (..., k) of shapes x (..., 4k)."""
        k = self.k
        points = x[..., :3 * k].reshape(*x.shape[:-1], k, 3) * _POSITION_UNIT_MM
        return points, np.exp(np.clip(x[..., 3 * k:], *self.log_w_range))

    def evaluate(self, x: np.ndarray, gradient: bool = False) -> Evaluation:
        """The objective of shapes x (B, 4k), with the gradient when asked."""
        b = len(x)
        free_points, free_weights = self.unpack(x)
        points = np.repeat(self.points[None], b, axis=0)
        points[:, self.free] = free_points
        weights = np.ones((b, self.k + PORT_POINTS))
        weights[:, self.free] = free_weights
        control = points[:, self.index]  # (B, S, 4, 3)
        nw = self.basis[None] * weights[:, self.index][:, :, None, :]  # (B, S, K, 4)
        denominator = nw.sum(axis=3)  # (B, S, K)
        rational = nw / denominator[..., None]
        full = np.einsum("bskm,bsmc->bskc", rational, control)  # (B, S, K, 3)
        dense = full.reshape(b, -1, 3)[:, self.keep]
        chords = np.diff(dense, axis=1)
        chord_length = _norm(chords)
        length = chord_length.sum(axis=1)
        excess, rule_excess, excess_grad = self._bend_excess(chords, chord_length, gradient)
        violations, wall = self._violations(dense, chord_length, length, gradient)
        config = self.config
        value = length + config.violation_penalty_mm * violations + config.bend_penalty * excess
        grad = wall_grad = None
        if gradient:
            def pull_back(dense_grad):
                return self._pull_back(dense_grad, full, control, denominator, rational, free_weights)

            tangent = chords / np.maximum(chord_length, _TINY)[..., None]
            dense_grad = config.bend_penalty * excess_grad
            dense_grad[:, :-1] -= tangent
            dense_grad[:, 1:] += tangent
            wall_grad = pull_back(wall) if violations.any() else np.zeros_like(x)
            grad = pull_back(dense_grad) + wall_grad
        return Evaluation(value, length, violations, excess, rule_excess, grad, wall_grad)

    def _violations(self, dense: np.ndarray, chord_length: np.ndarray, length: np.ndarray,
                    gradient: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Table violations (within _BOUNDARY_MARGIN_MM) of each curve's samples at arc length 0, Delta l,
        2 Delta l, ... and its end, (B,), and, when gradient, the wall push by the dense points
        (B, M, 3): each violating sample pulled out of the zone (`_outward`) with
        ``violation_penalty_mm`` per sample spacing. The count has no gradient; the push is
        what lets a step leave a zone, and its direction what lets the descent slide along one.
        (Samples a fixed Delta l apart, not L / ceil(L / Delta l) as the evaluation's: a shorter
        curve then moves its samples a little, not all of them at once whenever ceil steps,
        which stopped the descent at lengths of whole multiples of Delta l.)"""
        b, m = dense.shape[:2]
        intervals = np.maximum(np.ceil(length / self.sample_mm - 1e-9), 1).astype(np.int64)
        steps = np.arange(intervals.max() + 1)
        wanted = steps[None] <= intervals[:, None]  # (B, C + 1)
        s = np.minimum(steps[None] * self.sample_mm, length[:, None])
        cum = np.concatenate([np.zeros((b, 1)), np.cumsum(chord_length, axis=1)], axis=1)
        # one searchsorted over every curve: shift each curve's arc lengths past the previous one's
        offset = (np.arange(b) * (length.max() + 1.0))[:, None]
        at = np.searchsorted((cum + offset).ravel(), (s + offset).ravel(), side="right") - 1
        at = np.clip(at.reshape(b, -1) - np.arange(b)[:, None] * m, 0, m - 2)
        start = np.take_along_axis(cum, at, axis=1)
        span = np.take_along_axis(chord_length, at, axis=1)
        t = np.clip((s - start) / np.maximum(span, _TINY), 0.0, 1.0)[..., None]
        curve = np.arange(b)[:, None]
        samples = dense[curve, at] * (1.0 - t) + dense[curve, at + 1] * t
        violated = self.table.violations(samples[wanted], margin=_BOUNDARY_MARGIN_MM,
                                         estimate=self.estimate)
        rows, where = (index[violated] for index in np.nonzero(wanted))
        counts = np.bincount(rows, minlength=b).astype(float)
        if not gradient:
            return counts, None
        wall = np.zeros_like(dense)
        if not len(rows):
            return counts, wall
        # a shape deep in the zones (a far line-search step) has thousands: probe a spread of them
        spread = np.linspace(0, len(rows) - 1, min(len(rows), _PUSHED_SAMPLES)).astype(np.int64)
        rows, where = rows[spread], where[spread]
        push = -self.config.violation_penalty_mm / self.sample_mm * counts.sum() / len(rows) * _outward(
            self.table, samples[rows, where], self.estimate)
        chord, share = at[rows, where], t[rows, where]
        np.add.at(wall, (rows, chord), (1.0 - share) * push)
        np.add.at(wall, (rows, chord + 1), share * push)
        return counts, wall

    def _bend_excess(self, chords: np.ndarray, chord_length: np.ndarray, gradient: bool
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Bend excess of each curve (B,) mm past the aimed radius (rounded) and past the rule
        (`rewards.bend_excess`), and the gradient of the first by the dense points (from the
        chords (B, M - 1, 3)).

        kappa = 2 |a x b| / (|a| |b| |a + b|) at each inner point (a, b: the chords beside it),
        excess = sum h(max(kappa R - 1, 0)) (|a| + |b|) / 2, h quadratic below _ROUNDING and
        the identity (less _ROUNDING / 2) above it.
        """
        a, b = chords[:, :-1], chords[:, 1:]
        la, lb = chord_length[:, :-1], chord_length[:, 1:]
        c = a + b
        normal = _cross(a, b)
        lc, ln = _norm(c), _norm(normal)
        kappa = 2.0 * ln / np.maximum(la * lb * lc, 1e-12)
        arc = 0.5 * (la + lb)
        over = np.maximum(kappa * self.radius_mm - 1.0, 0.0)
        # rounded at the kink (Huber): a descent does not zig-zag about the aimed radius
        slope = np.minimum(over / _ROUNDING, 1.0)
        rounded = np.where(over < _ROUNDING, 0.5 * over * slope, over - 0.5 * _ROUNDING)
        excess = (rounded * arc).sum(axis=1)
        rule_excess = (np.maximum(kappa * self.rule_radius_mm - 1.0, 0.0) * arc).sum(axis=1)
        if not gradient:
            return excess, rule_excess, None
        # only where the bend is too sharp (kappa > 0 there, so no length below is 0)
        sharp = np.nonzero(over > 0)
        a, b, c, normal = a[sharp], b[sharp], c[sharp], normal[sharp]
        la, lb, lc, ln = (v[sharp][:, None] for v in (la, lb, lc, ln))
        kappa, arc, rounded, slope = (v[sharp][:, None] for v in (kappa, arc, rounded, slope))
        n_hat = normal / ln
        # d kappa = kappa (d|a x b| / |a x b| - d|a| / |a| - d|b| / |b| - d|a + b| / |a + b|)
        c_term = c / lc ** 2
        dk_da = kappa * (_cross(b, n_hat) / ln - a / la ** 2 - c_term)
        dk_db = kappa * (_cross(n_hat, a) / ln - b / lb ** 2 - c_term)
        scale = self.radius_mm * arc * slope
        d_a = scale * dk_da + 0.5 * rounded * a / la
        d_b = scale * dk_db + 0.5 * rounded * b / lb
        grad = np.zeros((len(chords), chords.shape[1] + 1, 3))
        rows, inner = sharp
        np.add.at(grad, (rows, inner), -d_a)
        np.add.at(grad, (rows, inner + 1), d_a - d_b)
        np.add.at(grad, (rows, inner + 2), d_b)
        return excess, rule_excess, grad

    def _pull_back(self, dense_grad: np.ndarray, full: np.ndarray, control: np.ndarray,
                   denominator: np.ndarray, rational: np.ndarray, free_weights: np.ndarray
                   ) -> np.ndarray:
        """Gradient by the optimizer's variables (B, 4k) from the gradient by the dense points.

        A dense point is C = sum_j R_j P_j with R_j = N_j w_j / sum N w, so dC/dP_j = R_j and
        dC/dw_j = N_j (P_j - C) / sum N w.
        """
        b = len(dense_grad)
        g_full = np.zeros((b, self.segments * _SAMPLES_PER_SEGMENT, 3))
        g_full[:, self.keep] = dense_grad
        g_full = g_full.reshape(full.shape)
        by_point = np.einsum("bskm,bskc->bsmc", rational, g_full)  # (B, S, 4, 3)
        along = np.einsum("bsmc,bskc->bskm", control, g_full) - np.einsum(
            "bskc,bskc->bsk", full, g_full)[..., None]
        by_weight = np.einsum("skm,bskm->bsm", self.basis, along / denominator[..., None])
        n = self.k + PORT_POINTS
        g_points, g_weights = np.zeros((b, n, 3)), np.zeros((b, n))
        for m in range(4):  # control point s + m of segment s
            g_points[:, m:m + self.segments] += by_point[:, :, m]
            g_weights[:, m:m + self.segments] += by_weight[:, :, m]
        log_w = np.log(free_weights)
        inside = (log_w > self.log_w_range[0]) & (log_w < self.log_w_range[1])
        return np.concatenate([g_points[:, self.free].reshape(b, -1) * _POSITION_UNIT_MM,
                               g_weights[:, self.free] * free_weights * inside], axis=1)


def _outward(table, points: np.ndarray, estimate: bool = False) -> np.ndarray:
    """Unit directions (V, 3) out of the table's repulsive zones at points (V, 3) inside them:
    the mean of the 26 grid directions free at the smallest probe radius where any is free
    (0 where none is within 32 mm)."""
    probes = (points[:, None, None] + np.multiply.outer(np.array(_PROBE_RADII_MM), _PROBE_DIRECTIONS)[None])
    free = ~table.violations(probes.reshape(-1, 3), estimate=estimate).reshape(probes.shape[:3])  # (V, R, 26)
    nearest = np.argmax(free.any(axis=2), axis=1)  # first radius with a free probe (0 if none)
    chosen = free[np.arange(len(points)), nearest]  # (V, 26)
    direction = chosen.astype(float) @ _PROBE_DIRECTIONS
    return direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), _TINY)


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...c,...c->...", v, v))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross's generality costs more than the arithmetic here)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


class _Clock:
    """The polish's budget, counted in work instead of wall time: each evaluation and judgement
    costs what it takes on the reference machine (2 cores; ``_CALL_MS`` and the rest, fitted to
    the default engine's polishes), so a seed gives the same route on every run, loaded or not
    (wall-clock budgets made a goal's route differ run to run: new-7 of the service benchmark
    540-975 mm, and later goals' moves with it). A slower machine takes longer to the same route."""

    def __init__(self, budget_ms: float) -> None:
        self.budget_ms = budget_ms
        self.spent_ms = 0.0
        self.evaluations = 0

    def at(self, share: float) -> float:
        """The work (reference ms) by which this share of the budget is spent."""
        return share * self.budget_ms

    def evaluate(self, batch: RouteBatch, x: np.ndarray, gradient: bool = False) -> Evaluation:
        self.evaluations += len(x)
        self.spent_ms += _CALL_MS + len(x) * (_SHAPE_MS + _SHAPE_POINT_MS * batch.k + gradient * _GRADIENT_MS)
        return batch.evaluate(x, gradient)

    def judged(self, route: Route) -> None:
        """A judgement made: an exact check, or only the shape's (`_Polisher.judge`)."""
        self.spent_ms += _SHAPE_CHECK_MS if route.metrics is None else _JUDGE_MS


def _descend(batch: RouteBatch, clock: _Clock, x0: np.ndarray, deadline: float,
             max_evaluations: int) -> tuple[np.ndarray, float]:
    """Minimize the objective from x0 until it stops improving, deadline (the clock's work) or
    max_evaluations shapes. -> (x, value).

    L-BFGS on the smooth part, each direction tried at a dozen step lengths in one batch and
    judged by the whole objective. Where a longer step ran into a repulsive zone, the zone's
    wall normal in the variables (the wall push's gradient there) joins a small set of walls,
    and the next directions are projected along them (gradient projection): the route slides
    along an obstacle instead of stopping at it. Where that stalls too, a batched compass
    search moves single coordinates."""
    start = clock.evaluations
    here = clock.evaluate(batch, x0[None], gradient=True)
    x, value, grad, violations = x0, float(here.value[0]), here.gradient[0], here.violations[0]
    pairs: list[tuple[np.ndarray, np.ndarray]] = []
    walls = np.zeros((0, len(x0)))  # orthonormal rows: directions into the walls met
    mesh, stalls = 0, 0
    history = [value]  # after each move

    def spent() -> bool:
        return clock.spent_ms > deadline or clock.evaluations - start >= max_evaluations

    while not spent():
        direction = _along(-_two_loop(grad, pairs), walls)
        if direction @ grad >= 0.0:
            pairs, direction = [], _along(-grad, walls)
        if direction @ grad < 0.0 and stalls < _STALLS:
            scale = min(1.0, _MAX_STEP / max(np.abs(direction).max(), _TINY)) if pairs else \
                _FIRST_STEP / max(np.abs(direction).max(), _TINY)
            shapes = x + (scale * _STEPS)[:, None] * direction
            trial = clock.evaluate(batch, shapes)
            best = int(np.argmin(trial.value))
            hit = np.nonzero(trial.violations[:best] > violations)[0]
            if len(hit):  # the shortest step into a zone: its wall
                wall = clock.evaluate(batch, shapes[hit[-1]][None], gradient=True).wall_gradient[0]
                walls = _orthonormal(np.vstack([walls[-(_WALLS - 1):], wall]))
            if trial.value[best] < value - 1e-6:
                step = shapes[best] - x
                there = clock.evaluate(batch, shapes[best][None], gradient=True)
                change = there.gradient[0] - grad
                if step @ change > _TINY:
                    pairs = [*pairs[-(_MEMORY - 1):], (step, change)]
                x, value, grad = shapes[best], float(there.value[0]), there.gradient[0]
                violations, mesh, stalls = there.violations[0], 0, 0
                history.append(value)
                if _converged(history):
                    break
                continue
            stalls += 1
            if pairs or len(hit):  # a stale curvature model, or a new wall: try again
                pairs = []
                continue
        # single coordinates, both signs, at a shrinking mesh
        moved = False
        while mesh < len(_COMPASS_STEPS) and not moved and not spent():
            moves = np.concatenate([np.eye(len(x)), -np.eye(len(x))]) * _COMPASS_STEPS[mesh]
            compass = clock.evaluate(batch, x + moves)
            better = compass.value < value - 1e-6
            if better.any():
                # every improving move together often gains more than the best one alone
                tries = np.stack([x + moves[int(np.argmin(compass.value))], x + moves[better].sum(axis=0)])
                chosen = clock.evaluate(batch, tries, gradient=True)
                pick = int(np.argmin(chosen.value))
                x, value, grad = tries[pick], float(chosen.value[pick]), chosen.gradient[pick]
                violations, moved, stalls = chosen.violations[pick], True, 0
                pairs, walls = [], walls[:0]
                history.append(value)
            else:
                mesh += 1
        if not moved or _converged(history):
            break
    return x, value


def _converged(history: list[float]) -> bool:
    """The last _PATIENCE moves (of the objective values after each) gained < _CONVERGED_MM."""
    return len(history) > _PATIENCE and history[-1 - _PATIENCE] - history[-1] < _CONVERGED_MM


def _along(direction: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """direction without its components into the walls (orthonormal rows) it points into."""
    into = walls @ direction
    return direction - np.maximum(into, 0.0) @ walls


def _orthonormal(rows: np.ndarray) -> np.ndarray:
    """An orthonormal basis (rows) of the span of rows, dropping (near) dependent ones."""
    q, r = np.linalg.qr(rows.T)
    return q.T[np.abs(np.diag(r)) > 1e-9 * max(np.abs(r).max(), _TINY)]


def _two_loop(grad: np.ndarray, pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The L-BFGS inverse-Hessian estimate times grad (Nocedal & Wright, Algorithm 7.4)."""
    q = grad.copy()
    alphas = []
    for s, y in reversed(pairs):
        alpha = (s @ q) / (y @ s)
        q -= alpha * y
        alphas.append(alpha)
    if pairs:
        s, y = pairs[-1]
        q *= (s @ y) / (y @ y)
    for (s, y), alpha in zip(pairs, reversed(alphas)):
        q += (alpha - (y @ q) / (y @ s)) * s
    return q


class _Polisher:
    """What one polish needs: the task's table, stubs and rules, and a RouteBatch per k."""

    def __init__(self, environment, task, config: PolishConfig, env_config: EnvConfig,
                 method: str) -> None:
        self.environment, self.task, self.config, self.env_config = environment, task, config, env_config
        self.method = method
        rules = environment.manufacturing(task)
        self.rule_radius_mm = rules.min_bend_radius_mm
        self.straight_mm = rules.port_straight_mm
        self.stubs = port_control_points(task, self.straight_mm)
        self.table = environment.table(task.diameter)
        self.log_w_range = tuple(np.log(env_config.weight_range))
        self._batches: dict[tuple[int, bool], RouteBatch] = {}

    def batch(self, k: int, estimate: bool = False) -> RouteBatch:
        if (k, estimate) not in self._batches:
            self._batches[k, estimate] = RouteBatch(
                self.table, self.stubs, k, self.env_config.sample_mm, self.rule_radius_mm, self.config,
                self.log_w_range, estimate)
        return self._batches[k, estimate]

    def curve(self, points: np.ndarray, weights: np.ndarray):
        return route_curve(self.task, points, weights, straight_mm=self.straight_mm)

    def judge(self, points: np.ndarray, weights: np.ndarray, raw_length: float | None, *,
              screen: bool = False) -> Route:
        """The route judged (`judged_route`). screen: its shape is checked first
        (`validity.check_shape`, a few ms, which the judgement then reuses), and a shape that
        breaks a rule comes back as an unjudged failure (metrics None) that `_gate` judges in full
        only if it returns it: most shapes a failing gate rejects break the bend rule alone (70 of
        96 judgements of a failed plan on the default engine), and a judgement costs two to four
        times as much."""
        curve = self.curve(points, weights)
        shape = check_shape(self.environment, self.task, curve) if screen else None
        if shape is not None and shape.violations:
            return Route(task=self.task.id, method=self.method, scene=self.environment.scene.name,
                         diameter=self.task.diameter, success=False, curve=curve, violations=shape.violations,
                         message="; ".join(v.describe() for v in shape.violations))
        return judged_route(self.environment, self.task, curve, self.method,
                            free_control_points=len(points), raw_length=raw_length, shape=shape)


@dataclass
class Start:
    """A route to polish: free points (k, 3) mm and weights (k,), and the length of the route it
    came from (a screened start has descended from it already)."""

    free_points: np.ndarray
    free_weights: np.ndarray
    raw_length_mm: float


def rank_starts(environment, task, starts: list[tuple[np.ndarray, np.ndarray]],
                config: PolishConfig = PolishConfig(), env_config: EnvConfig = EnvConfig()) -> list[Start]:
    """The starts (free points, weights), most promising first: successive halving within
    ``config.screen_ms``: each round has an equal share of it, split among the starts still in;
    every one descends the polish objective from where it got, and the better half by the
    objective (length and penalties) goes on. The eliminated follow, the later-dropped first.
    A start's shortcut (`_shortcuts`) is screened beside it. screen_ms 0: the starts as given."""
    polisher = _Polisher(environment, task, config, env_config, "slpr")
    shapes = []
    for points, weights in starts:
        points = np.asarray(points, float).reshape(-1, 3)
        weights = np.ones(len(points)) if weights is None else np.asarray(weights, float)
        raw = polisher.curve(points, weights).length()
        if not len(points):  # nothing to move: its length ranks it
            shapes.append((None, (points, weights), raw))
            continue
        shapes.append((polisher.batch(len(points)), polisher.batch(len(points)).pack(points, weights), raw))
    if config.screen_ms > 0:
        moving = [shape for shape in shapes if shape[0] is not None]
        for (_, _, raw), cut in zip(moving, _shortcuts(polisher, [x for _, x, _ in moving])):
            if cut is not None:
                shapes.append((polisher.batch(len(cut) // 4), cut, raw))
    clock = _Clock(config.screen_ms)
    alive = [i for i, shape in enumerate(shapes) if shape[0] is not None]
    values = np.array([np.inf if batch else raw for batch, _, raw in shapes])
    dropped = sorted(set(range(len(shapes))) - set(alive), key=lambda i: values[i])
    rounds = max(int(np.ceil(np.log2(max(len(shapes), 1)))), 1)
    for index in range(rounds if len(shapes) > 1 and alive and config.screen_ms > 0 else 0):
        round_end = clock.at((index + 1) / rounds)
        for position, i in enumerate(alive):
            now = clock.spent_ms
            batch, x, raw = shapes[i]
            x, values[i] = _descend(batch, clock, x, now + (round_end - now) / (len(alive) - position),
                                    config.max_evaluations)
            shapes[i] = (batch, x, raw)
        alive.sort(key=lambda i: values[i])
        dropped = alive[(len(alive) + 1) // 2:] + dropped
        alive = alive[:(len(alive) + 1) // 2]
    ranked = []
    for i in alive + dropped:
        batch, x, raw = shapes[i]
        points, weights = batch.unpack(x) if batch else x
        ranked.append(Start(points, weights, raw))
    return ranked


def _shortcuts(polisher: _Polisher, shapes: list[np.ndarray]) -> list[np.ndarray | None]:
    """Each shape x (4k) with a run of its free control points cut out, when that lowers the
    objective by _SHORTCUT_GAIN at least and breaks the table no more; else None. The cuts tried
    are the ``config.shortcuts`` runs whose removal shortens the control polygon (port stub ends
    included) the most, each costed as it is: a searched route that overshoots and loops back
    lies in a local minimum of the objective that no descent leaves, but a cut does. Every
    shape's cuts with the same number of points left are costed in one batch (a batch costs
    about as much as a few shapes)."""
    n = polisher.config.shortcuts
    trials: dict[int, list[tuple[int, np.ndarray]]] = {}  # points left -> (shape index, cut shape)
    for index, x in enumerate(shapes if n > 0 else []):
        k = len(x) // 4
        if k < 2:
            continue
        trials.setdefault(k, []).append((index, x))  # the shape itself, to beat
        points = x[:3 * k].reshape(k, 3)
        ends = polisher.stubs[0][-1] / _POSITION_UNIT_MM, polisher.stubs[1][0] / _POSITION_UNIT_MM
        polygon = np.vstack([ends[0], points, ends[1]])  # in the shape's units
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polygon, axis=0), axis=1))])
        first, end = np.triu_indices(k + 1, 1)  # cut free points first..end-1 (polygon first+1..end)
        first, end = first[end - first < k], end[end - first < k]  # at least one free point stays
        saved = along[end + 1] - along[first] - np.linalg.norm(polygon[end + 1] - polygon[first], axis=1)
        for c in np.argsort(-saved)[:n]:
            cut = np.s_[first[c]:end[c]]
            trials.setdefault(k - (end[c] - first[c]), []).append(
                (index, np.concatenate([np.delete(points, cut, axis=0).ravel(), np.delete(x[3 * k:], cut)])))
    scored: dict[int, list[tuple[float, float, np.ndarray]]] = {}  # shape index -> (value, violations, shape)
    for left, group in sorted(trials.items()):
        costs = polisher.batch(left).evaluate(np.array([shape for _, shape in group]))
        for (index, shape), value, violations in zip(group, costs.value, costs.violations):
            scored.setdefault(index, []).append((float(value), float(violations), shape))
    best: list[np.ndarray | None] = [None] * len(shapes)
    for index, trial in scored.items():
        own = next(t for t in trial if t[2] is shapes[index])
        cut = min((t for t in trial if t[2] is not shapes[index]), key=lambda t: t[0], default=None)
        if cut is not None and cut[0] < (1.0 - _SHORTCUT_GAIN) * own[0] and cut[1] <= own[1]:
            best[index] = cut[2]
    return best


def polish_route(environment, task, free_points: np.ndarray, free_weights: np.ndarray | None = None,
                 config: PolishConfig = PolishConfig(), env_config: EnvConfig = EnvConfig(),
                 method: str = "slpr", raw_length_mm: float | None = None,
                 shorter_than: float | None = None) -> PolishResult:
    """Shorten a route (free points (k, 3) mm, weights (k,), default 1) under the rules, making
    it valid where it broke only the bend rule, then drop free control points while it stays
    short (``config.drop_points``); the result is judged by the exact check and never worse
    than the route given: valid first, then shorter. raw_length_mm: the length of the route a
    screened start (`rank_starts`) came from, reported as the raw length (default: this one's).
    shorter_than (mm): a route to beat; shapes (the start too) that are not shorter are not
    judged, as they could not replace it (a judgement is 5-20 ms; slpr's geometric starts
    polished beside a valid route), and with none left the result is an unjudged failure; a failure
    there is not judged in full either (only compared, it can only lose)."""
    clock = _Clock(config.budget_ms)
    free_points = np.asarray(free_points, float).reshape(-1, 3)
    free_weights = np.ones(len(free_points)) if free_weights is None else np.asarray(free_weights, float)
    polisher = _Polisher(environment, task, config, env_config, method)
    raw_length = polisher.curve(free_points, free_weights).length() if raw_length_mm is None else raw_length_mm
    if not config.enabled or len(free_points) == 0:
        raw = polisher.judge(free_points, free_weights, None)
        raw.metrics.raw_length = raw.metrics.length
        return PolishResult(raw, free_points, free_weights, raw.metrics.length, False, 0)
    batch = polisher.batch(len(free_points))
    x0 = batch.pack(free_points, free_weights)
    start_value = float(clock.evaluate(batch, x0[None]).value[0])
    x, value = _descend(batch, clock, x0, clock.at(_SHORTEN_SHARE), config.max_evaluations)
    # shapes for the gate, best first: (k, x); the ones after the first are its fallbacks
    shapes = [(len(free_points), x0 + t * (x - x0)) for t in (0.25, 0.5, 1.0)] \
        if value < start_value else []
    if config.drop_points:
        shapes += _drop_points(polisher, clock, x)
    if shorter_than is not None:
        return _gate_shorter(polisher, clock, shapes[::-1], free_points, free_weights, raw_length, shorter_than)
    return _gate(polisher, clock, shapes[::-1], free_points, free_weights, raw_length)


def tighten_route(environment, task, route: Route, config: PolishConfig = PolishConfig(),
                  env_config: EnvConfig = EnvConfig(), method: str = "slpr") -> Route:
    """A valid polished route shortened further for ``config.tighten_ms`` against the table's
    estimated zones (`PotentialTable.violations` with estimate), then judged: the tightened shape,
    else the one halfway to it; the route as given when neither is valid and shorter. The polish
    stops where the table's conservative zones begin, up to a cell diagonal plus the EC model's
    error short of the true gap (19-31 mm of wall clearance where the obstacle gap is 5 mm, on the
    default engine); the sampling planners' fits (``nurbs_fit``) are judged on the real geometry
    and get closer."""
    if not (config.enabled and config.tighten_ms > 0 and route.success and route.curve is not None):
        return route
    free_points = route.curve.control_points[STUB_POINTS:-STUB_POINTS]
    free_weights = route.curve.weights[STUB_POINTS:-STUB_POINTS]
    for tightened in _past_the_bounds(environment, task, free_points, free_weights, route.metrics.raw_length,
                                      config, env_config, method):
        if tightened.success and tightened.metrics.length < route.metrics.length:
            return tightened
    return route


def rescue_route(environment, task, failed: PolishResult, config: PolishConfig = PolishConfig(),
                 env_config: EnvConfig = EnvConfig(), method: str = "slpr") -> Route | None:
    """A failed polish's shape descended once more against the table's estimated zones, as
    `tighten_route` does, then judged: the first valid of that shape and the one halfway to it,
    else None. Where a route must pass close to a pipe or an obstacle, the bounds' extra clearance
    (19-31 mm where the gap is 5) can leave no room to bend open: on the service benchmark new-8's
    every polish broke the bend radius (26-36 mm, 38 required) beside new-7's port, and new-9's
    broke it or the gap to new-7 by a few mm; both then moved pipes (3-21 s a goal). Descended this
    way (0.1-0.17 s each), one of new-8's four failed polishes came out valid in each of three
    plans, and one of new-9's in two of three: 12 of the 16 failures (of new-8, new-9 and pipe-11)
    short by at most 6.8 mm, none of those short by 8 mm or more (most of pipe-11's, 10-36 mm:
    it needs its neighbour moved). So a failure short by more than RESCUE_SHORTFALL_MM
    (`shortfall`) is not tried. None without a curve, or with tighten_ms 0."""
    if not (config.enabled and config.tighten_ms > 0 and failed.route.curve is not None
            and shortfall(failed.route) <= RESCUE_SHORTFALL_MM):
        return None
    for rescued in _past_the_bounds(environment, task, failed.free_points, failed.free_weights,
                                    failed.raw_length_mm, config, env_config, method):
        if rescued.success:
            return rescued
    return None


def shortfall(route: Route) -> float:
    """How far (mm) a failed route misses its rules at worst: the largest shortfall of its
    violations (gap, bend radius or straight missing); inf when it names none."""
    return max((v.amount for v in route.violations), default=math.inf)


def _past_the_bounds(environment, task, free_points: np.ndarray, free_weights: np.ndarray,
                     raw_length: float | None, config: PolishConfig, env_config: EnvConfig, method: str):
    """The shape (free points, weights) descended for ``config.tighten_ms`` against the table's
    estimated zones, then the one halfway to it, each judged (lazily, in that order); nothing when
    the descent did not move it."""
    if not len(free_points):
        return
    polisher = _Polisher(environment, task, config, env_config, method)
    clock = _Clock(config.tighten_ms)
    batch = polisher.batch(len(free_points), estimate=True)
    x0 = batch.pack(free_points, free_weights)
    x, _ = _descend(batch, clock, x0, clock.at(1.0), config.max_evaluations)
    for shape in (x, 0.5 * (x0 + x)) if np.any(x != x0) else ():
        points, weights = batch.unpack(shape)
        yield polisher.judge(points, weights, raw_length, screen=True)


def _drop_points(polisher: _Polisher, clock: _Clock, x: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Remove free control points one at a time from shape x: all removals costed in one batch,
    the cheapest ``drop_tries`` re-polished; the first that is short enough (`_short_enough`)
    wins. -> the shapes after each removal, in order (the last one polished once more)."""
    config = polisher.config
    k = len(x) // 4
    deadline = clock.at(_DROP_SHARE)
    shapes: list[tuple[int, np.ndarray]] = []
    current = clock.evaluate(polisher.batch(k), x[None])
    while k > 1 and clock.spent_ms < deadline:
        keep = ~np.eye(k, dtype=bool)  # row i: every point but the i-th
        points = np.broadcast_to(x[:3 * k].reshape(k, 3), (k, k, 3))[keep].reshape(k, -1)
        log_w = np.broadcast_to(x[3 * k:], (k, k))[keep].reshape(k, -1)
        fewer = np.concatenate([points, log_w], axis=1)  # (k, 4 (k - 1))
        batch = polisher.batch(k - 1)
        costs = clock.evaluate(batch, fewer)
        found = None
        for i in np.argsort(costs.value)[:config.drop_tries]:
            if _short_enough(costs, int(i), current, config.drop_tolerance):
                found = fewer[i]  # good as it is: the polish after the last removal shapes it
                break
            if clock.spent_ms >= deadline:
                break
            # at most half the budget left: a try that cannot make it leaves room for the next
            now = clock.spent_ms
            y, _ = _descend(batch, clock, fewer[i], now + 0.5 * (deadline - now), config.drop_evaluations)
            if _short_enough(clock.evaluate(batch, y[None]), 0, current, config.drop_tolerance):
                found = y
                break
        if found is None:
            break
        x, k = found, k - 1
        current = clock.evaluate(batch, x[None])
        shapes.append((k, x))
    if shapes:  # a point dropped as it is left the others where they were: polish once more
        k, x = shapes[-1]
        shapes[-1] = (k, _descend(polisher.batch(k), clock, x, clock.at(1.0), config.max_evaluations)[0])
    return shapes


def _short_enough(trial: Evaluation, i: int, current: Evaluation, tolerance: float) -> bool:
    """Shape i of trial may replace the current one: within tolerance (relative) of its length,
    no more table violations and no more bend excess past the rule itself (the aimed margin
    is the optimizer's, the gate judges the rule)."""
    return bool(trial.length[i] <= (1.0 + tolerance) * current.length[0]
                and trial.violations[i] <= current.violations[0]
                and trial.rule_excess[i] <= current.rule_excess[0] + 1e-6)


def _gate(polisher: _Polisher, clock: _Clock, shapes: list[tuple[int, np.ndarray]],
          free_points: np.ndarray, free_weights: np.ndarray, raw_length: float, *,
          start: bool = True, full: bool = True) -> PolishResult | None:
    """Judge the shapes, best first, until one is valid and shorter than the start: while the
    budget lasts, and ``_LATE_CHECKS`` of them after it; then the start itself unless a judged
    shape is valid and shorter; the better by `_better` of everything judged. start False: the
    start is not judged; full False: a failure its shape alone decided comes back as it is
    (`_gate_shorter`: a failure there is only compared, never returned); None when nothing was."""
    best: PolishResult | None = None  # nothing to judge: the start stands
    late = 0
    for k, x in shapes:
        if clock.spent_ms > clock.at(1.0):
            if late == _LATE_CHECKS:
                break
            late += 1
        points, weights = polisher.batch(k).unpack(x)
        route = polisher.judge(points, weights, raw_length, screen=True)
        clock.judged(route)
        if best is None or _better(route, best.route):
            best = PolishResult(route, points, weights, raw_length, True, 0)
        if route.success and route.metrics.length < raw_length:
            break
    if start and (best is None or not (best.route.success and best.route.metrics.length < raw_length)):
        raw = polisher.judge(free_points, free_weights, raw_length, screen=True)
        if best is None or not _better(best.route, raw):
            best = PolishResult(raw, free_points, free_weights, raw_length, False, 0)
    if best is None:
        return None
    if full and best.route.metrics is None:  # a failure its shape alone decided: what is returned is judged in full
        best.route = polisher.judge(best.free_points, best.free_weights, raw_length)
    best.evaluations = clock.evaluations
    return best


def _gate_shorter(polisher: _Polisher, clock: _Clock, shapes: list[tuple[int, np.ndarray]],
                  free_points: np.ndarray, free_weights: np.ndarray, raw_length: float,
                  than: float) -> PolishResult:
    """`_gate` on the shapes (and the start) whose curves are shorter than `than` (mm) alone; an
    unjudged failure when none is, and a failure is not judged in full (it can only lose)."""
    def length(k: int, x: np.ndarray) -> float:
        return polisher.curve(*polisher.batch(k).unpack(x)).length()

    shorter = [(k, x) for k, x in shapes if length(k, x) < than]
    start = polisher.curve(free_points, free_weights).length() < than
    result = _gate(polisher, clock, shorter, free_points, free_weights, raw_length, start=start, full=False)
    if result is not None:
        return result
    task = polisher.task
    route = Route(task=task.id, method=polisher.method, scene=polisher.environment.scene.name,
                  diameter=task.diameter, success=False,
                  message=f"no polished shape shorter than {than:.1f} mm (not judged)")
    return PolishResult(route, free_points, free_weights, raw_length, False, clock.evaluations)


def _better(a: Route, b: Route) -> bool:
    """a is better than b: valid first, then shorter (a screened failure has no metrics yet)."""
    if a.success != b.success:
        return a.success
    return route_length(a) < route_length(b)


def route_length(route: Route) -> float:
    """A judged route's length, or its curve's for a failure only its shape decided (no metrics)."""
    return route.metrics.length if route.metrics is not None else route.curve.length()
