"""Route polishing (beyond the paper): shorten the chosen route's free control points and weights.

The RL route is feasible but not locally shortest (the policy stops improving once it arrives
cleanly). Polishing minimizes length + penalty x (table violation samples) over the free control
points and weights with Powell's derivative-free method: the table potential is piecewise
constant, so gradients through it carry no information, and the few dozen variables of a route
(4 per free point) suit Powell. Each evaluation samples the closed curve with the precomputed
segment bases of ``batched_env`` (no scipy BSpline per call). The exact check of
``slpr_planner.evaluation`` is the final gate: a polished route it rejects is pulled back
towards the raw route (halfway, then a quarter) and the raw route is kept if none passes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from slpr_planner.evaluation import judged_route
from slpr_planner.ports import port_control_points, route_curve
from slpr_planner.rl.batched_env import segment_basis
from slpr_planner.rl.config import EnvConfig, PolishConfig
from slpr_planner.route import Route

_SAMPLES_PER_SEGMENT = 32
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

    def length_and_samples(self, points: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray]:
        """Chord-length arc length (mm) and samples every <= Delta l, both ends included."""
        dense = self.dense(points, weights)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        total = cum[-1]
        count = max(int(np.ceil(total / self.sample_mm - 1e-9)), 1)
        s = np.linspace(0.0, total, count + 1)
        samples = np.column_stack([np.interp(s, cum, dense[:, k]) for k in range(3)])
        return float(total), samples


def polish_route(environment, task, free_points: np.ndarray, free_weights: np.ndarray,
                 config: PolishConfig = PolishConfig(), env_config: EnvConfig = EnvConfig()
                 ) -> PolishResult:
    """Shorten a clean route (free points (k, 3) mm, weights (k,)) under the table's rules."""
    free_points = np.asarray(free_points, float)
    free_weights = np.asarray(free_weights, float)
    raw = judged_route(environment, task, route_curve(task, free_points, free_weights), "slpr",
                       free_control_points=len(free_points))
    raw_length = raw.metrics.length
    raw.metrics.raw_length = raw_length
    k = len(free_points)
    if not config.enabled or k == 0:
        return PolishResult(raw, free_points, free_weights, raw_length, False, 0)
    table = environment.table(task.diameter)
    start3, end3 = port_control_points(task)
    sampler = ClosedRouteSampler(k + 6, env_config.sample_mm)
    w_min, w_max = env_config.weight_range
    log_w_range = (np.log(w_min), np.log(w_max))

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = x[:3 * k].reshape(k, 3) * _POSITION_UNIT_MM
        weights = np.exp(np.clip(x[3 * k:], *log_w_range))
        return points, weights

    def objective(x: np.ndarray) -> float:
        points, weights = unpack(x)
        length, samples = sampler.length_and_samples(
            np.vstack([start3, points, end3]), np.concatenate([np.ones(3), weights, np.ones(3)]))
        return length + config.violation_penalty_mm * np.count_nonzero(table.violations(samples))

    x0 = np.concatenate([free_points.ravel() / _POSITION_UNIT_MM, np.log(free_weights)])
    start_value = objective(x0)
    result = minimize(objective, x0, method="Powell",
                      options={"maxfev": config.max_evaluations, "xtol": 1e-3, "ftol": 1e-6})
    if not result.fun < start_value - 1e-6:
        return PolishResult(raw, free_points, free_weights, raw_length, False, int(result.nfev))
    for t in (1.0, 0.5, 0.25):
        points, weights = unpack(x0 + t * (result.x - x0))
        route = judged_route(environment, task, route_curve(task, points, weights), "slpr",
                             free_control_points=k, raw_length=raw_length)
        if route.success and route.metrics.length < raw_length:
            return PolishResult(route, points, weights, raw_length, True, int(result.nfev))
    return PolishResult(raw, free_points, free_weights, raw_length, False, int(result.nfev))
