"""Route polishing (beyond the paper), shared by every method that places NURBS control points.

A searched route (RL, B-spline RRT*, QPSO, an OMPL path's fit) is not locally shortest, and its
bends may be tighter than the tube can take. Polishing is a constrained optimisation over the
free control points and weights: minimize length + penalty x (table violation samples) +
penalty x (bend excess, `rewards.bend_excess`: the arc where curvature exceeds 1 / the
bend-radius rule, weighted by how far) with Powell's derivative-free method: the table potential is piecewise
constant, so gradients through it carry no information, and the few dozen variables of a route
(4 per free point) suit Powell. Each evaluation samples the closed curve with the precomputed
segment bases of ``batched_env`` (no scipy BSpline per call). `validity.check_route` (through
``evaluation.judged_route``) is the gate: a polished route it rejects is pulled back towards
the start (halfway, then a quarter); a valid route beats an invalid one, then the shorter wins,
so a route that broke only the bend rule comes out valid when any tried shape is.

Then free control points are dropped one at a time (cheapest removal first) while the route stays
valid by the exact check and within ``drop_tolerance`` of its length: the RL route has one control
point per step (11 on a 1.6 m route with 100 mm steps), far more than the shape needs, and every
control point is a bend to make (manufacturability). On pipe-1 of the default scene: 11 -> 2
points and 3% shorter than polishing alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from slpr_planner.evaluation import judged_route
from slpr_planner.ports import PORT_POINTS, STUB_POINTS, port_control_points, route_curve
from slpr_planner.rl import rewards
from slpr_planner.rl.batched_env import segment_basis
from slpr_planner.rl.config import EnvConfig, PolishConfig
from slpr_planner.route import Route

_SAMPLES_PER_SEGMENT = 32
_ONE = np.zeros(1, dtype=np.int64)  # one curve, owned by episode 0 of rewards.bend_excess
_POSITION_UNIT_MM = 100.0  # optimizer variables are positions / 100 mm and log weights


@dataclass
class PolishResult:
    """route: the judged polished route (the raw one if polishing did not help);
    raw_length_mm: the length before polishing; improved: whether the polished route is used."""

    route: Route
    free_points: np.ndarray
    free_weights: np.ndarray
    raw_length_mm: float
    improved: bool
    evaluations: int


class ClosedRouteSampler:
    """Fast length and Delta l samples of closed routes with a fixed number of control points."""

    def __init__(self, n_points: int, sample_mm: float) -> None:
        segments = n_points - 3
        self.basis = np.stack([segment_basis(min(j, 3), min(n_points - 4 - j, 3),
                                             _SAMPLES_PER_SEGMENT) for j in range(segments)])
        self.index = np.arange(segments)[:, None] + np.arange(4)  # (S, 4)
        self.sample_mm = sample_mm

    def dense(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Dense curve points (S * K, 3) of the closed route over points (n, 3), weights (n,)."""
        bw = self.basis * weights[self.index][:, None, :]
        return (np.matmul(bw, points[self.index]) / bw.sum(axis=2, keepdims=True)).reshape(-1, 3)

    def length_and_samples(self, points: np.ndarray, weights: np.ndarray
                           ) -> tuple[float, np.ndarray, np.ndarray]:
        """Chord-length arc length (mm), samples every <= Delta l (both ends included) and the
        dense curve points they come from."""
        dense = self.dense(points, weights)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        total = cum[-1]
        count = max(int(np.ceil(total / self.sample_mm - 1e-9)), 1)
        s = np.linspace(0.0, total, count + 1)
        samples = np.column_stack([np.interp(s, cum, dense[:, k]) for k in range(3)])
        return float(total), samples, dense


def polish_route(environment, task, free_points: np.ndarray, free_weights: np.ndarray | None = None,
                 config: PolishConfig = PolishConfig(), env_config: EnvConfig = EnvConfig(),
                 method: str = "slpr") -> PolishResult:
    """Shorten a route (free points (k, 3) mm, weights (k,), default 1) under the rules, making
    it valid where it broke only the bend rule, then drop free control points while it stays
    valid (``config.drop_points``)."""
    free_points = np.asarray(free_points, float).reshape(-1, 3)
    free_weights = np.ones(len(free_points)) if free_weights is None else np.asarray(free_weights, float)
    shortener = _Shortener(environment, task, config, env_config, method)
    raw = shortener.judge(free_points, free_weights, None)
    raw_length = raw.metrics.length
    raw.metrics.raw_length = raw_length
    if not config.enabled or len(free_points) == 0:
        return PolishResult(raw, free_points, free_weights, raw_length, False, 0)
    best = _shorten(shortener, raw, free_points, free_weights, raw_length, config.max_evaluations)
    evaluations, dropped = best.evaluations, False
    while config.drop_points and len(best.free_points) > 1:
        fewer = _drop_one(shortener, best, raw_length, config)
        if fewer is None:
            break
        best, dropped, evaluations = fewer, True, evaluations + fewer.evaluations
    if dropped:  # a point dropped as is left the others where they were: polish once more
        best = _shorten(shortener, best.route, best.free_points, best.free_weights, raw_length,
                        config.max_evaluations)
        evaluations += best.evaluations
    best.evaluations = evaluations
    best.improved = best.route is not raw
    return best


def _better(a: Route, b: Route) -> bool:
    """a is better than b: valid first, then shorter."""
    if a.success != b.success:
        return a.success
    return a.metrics.length < b.metrics.length


class _Shortener:
    """Powell on length + table violation and bend penalties over free points and log weights."""

    def __init__(self, environment, task, config: PolishConfig, env_config: EnvConfig,
                 method: str) -> None:
        self.environment, self.task, self.config, self.env_config = environment, task, config, env_config
        self.method = method
        # aim a little above the rule: the penalty's dense samples see a bend's peak less sharply
        # than the validity check's 1 mm samples do
        self._radius = np.array([config.bend_margin * environment.manufacturing(task).min_bend_radius_mm])
        self.table = environment.table(task.diameter)
        self.straight_mm = environment.manufacturing(task).port_straight_mm
        self.start3, self.end3 = port_control_points(task, self.straight_mm)
        w_min, w_max = env_config.weight_range
        self.log_w_range = (np.log(w_min), np.log(w_max))
        self._samplers: dict[int, ClosedRouteSampler] = {}

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = len(x) // 4
        return x[:3 * k].reshape(k, 3) * _POSITION_UNIT_MM, np.exp(np.clip(x[3 * k:], *self.log_w_range))

    def pack(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        return np.concatenate([points.ravel() / _POSITION_UNIT_MM, np.log(weights)])

    def objective(self, x: np.ndarray) -> float:
        points, weights = self.unpack(x)
        k = len(points)
        if k not in self._samplers:
            self._samplers[k] = ClosedRouteSampler(k + PORT_POINTS, self.env_config.sample_mm)
        length, samples, dense = self._samplers[k].length_and_samples(
            np.vstack([self.start3, points, self.end3]), np.concatenate([np.ones(STUB_POINTS), weights, np.ones(STUB_POINTS)]))
        return (length + self.config.violation_penalty_mm * np.count_nonzero(self.table.violations(samples))
                - self.config.bend_penalty * rewards.bend_excess(dense[None], _ONE, 1, self._radius)[0])

    def minimize(self, x0: np.ndarray, budget: int):
        return minimize(self.objective, x0, method="Powell",
                        options={"maxfev": budget, "xtol": 1e-3, "ftol": 1e-6})

    def judge(self, points: np.ndarray, weights: np.ndarray, raw_length: float | None) -> Route:
        return judged_route(self.environment, self.task,
                            route_curve(self.task, points, weights, straight_mm=self.straight_mm),
                            self.method, free_control_points=len(points), raw_length=raw_length)


def _shorten(shortener: _Shortener, current: Route, points: np.ndarray, weights: np.ndarray,
             raw_length: float, budget: int) -> PolishResult:
    """Polish (points, weights) of the route current; keep current unless the polished route
    (or one pulled back halfway or a quarter towards it) is better: valid first, then shorter."""
    x0 = shortener.pack(points, weights)
    start_value = shortener.objective(x0)
    result = shortener.minimize(x0, budget)
    if result.fun < start_value - 1e-6:
        for t in (1.0, 0.5, 0.25):
            p, w = shortener.unpack(x0 + t * (result.x - x0))
            route = shortener.judge(p, w, raw_length)
            if _better(route, current):
                return PolishResult(route, p, w, raw_length, True, int(result.nfev))
    return PolishResult(current, points, weights, raw_length, current.metrics.length < raw_length,
                        int(result.nfev))


def _drop_one(shortener: _Shortener, best: PolishResult, raw_length: float,
              config: PolishConfig) -> PolishResult | None:
    """Try removing one free control point (the ones whose removal costs least first) and
    re-polishing; the first that passes the exact check within ``drop_tolerance`` of the current
    length wins: the route without the point as it is, else re-polished (or pulled back towards
    the route without the point). None if no point can go."""
    points, weights = best.free_points, best.free_weights
    keep = [np.delete(np.arange(len(points)), i) for i in range(len(points))]
    costs = [shortener.objective(shortener.pack(points[k], weights[k])) for k in keep]
    limit = best.route.metrics.length * (1.0 + config.drop_tolerance)
    evaluations = len(keep)
    for i in np.argsort(costs)[:config.drop_tries]:
        x0 = shortener.pack(points[keep[i]], weights[keep[i]])
        route = shortener.judge(*shortener.unpack(x0), raw_length)
        if route.success and route.metrics.length <= limit:  # valid as is: polish at the end
            return PolishResult(route, *shortener.unpack(x0), raw_length, True, evaluations)
        result = shortener.minimize(x0, config.drop_evaluations)
        evaluations += int(result.nfev)
        for t in (1.0, 0.5, 0.25):  # pulled back towards the route without the point
            p, w = shortener.unpack(x0 + t * (result.x - x0))
            route = shortener.judge(p, w, raw_length)
            if route.success and route.metrics.length <= limit:
                return PolishResult(route, p, w, raw_length, True, evaluations)
    return None
