"""`qpso`: quantum-behaved particle swarm optimisation of a NURBS route (Sun, Feng and Xu,
"Particle swarm optimization with particles having quantum behavior", CEC 2004), the heuristic
baseline of Section 5.3 of the SLPR paper.

A particle is the free part of a route: `control_points` (10) control points (x, y, z) mm and
their weights, between the fixed port points (ports.route_curve). Each iteration moves every
coordinate d of particle i to

    x = phi p_i + (1 - phi) g  +/-  beta |m - x| ln(1 / u),      phi, u ~ U(0, 1)

with p_i the particle's best, g the swarm's best, m the mean of all p_i (mean-best position) and
the contraction-expansion coefficient beta falling linearly from 1.0 to 0.5. Points are clipped to
the layout space's bounding box, weights to `WEIGHT_RANGE`.

Each particle gets two figures, from the route evaluated at `CURVE_SAMPLES` parameter values at
once for the whole swarm (one basis matrix, nurbs.basis_matrix):

    violation_mm = length of the polyline pieces with an end in a repulsive zone
                   + 5 mm x the judgement's 5 mm arc-length samples in one (table.violations)
                   + the bend excess past the bend-radius rule (rewards.bend_excess, mm)
    objective_mm = length_mm - potential_weight * mean_potential

0 violation_mm means feasible. The dense samples (about 1 mm apart) grade the violation; the
arc-length samples (RouteFitness.stations) are those evaluation.judged_route checks, so a
feasible particle is one the judgement's table check accepts. length_mm is the sampled polyline
length, mean_potential the length-weighted mean of table.query (potential_weight 10 mm by
default: a small pull toward attractive surfaces).

Constraint handling: Deb's feasibility rules (K. Deb, "An efficient constraint handling method
for genetic algorithms", Comput. Methods Appl. Mech. Engrg. 186, 2000) decide the personal and
global bests: a feasible particle beats an infeasible one, of two infeasible ones the smaller
violation_mm wins, of two feasible ones the smaller objective_mm wins (equal violations also fall
back to the objective). This replaces a penalty term, whose weight against length decides
whether the swarm settles on a slightly invalid shortcut; under the rules the global best is the
best feasible particle seen as soon as there is one, and stays feasible.

Initialisation: one particle exactly on the straight line P_1 -> P_{t-2}, most along it with
Gaussian noise of `noise` x the annulus thickness, `arc_particles` along the shorter arc at the
layout space's mean radius (z linear) with the same noise.

Result: the shared judgement (`validity.check_route`) is the final gate. The
feasible personal bests, best first (at most `CANDIDATES`), are judged at the end and the first
that passes is returned. The table's cells are a pipe diameter wide, so a converged swarm can
hug a zone's edge where it leaves an obstacle's corner uncovered and every candidate fails the
exact check; hence every `judge_every` iterations a new feasible global best is judged too, and
the best one that passed is returned when no final candidate does. Then the shared polish
(`slpr_planner.polish`) shortens it and holds the bend rule. Deviations from the paper: the
figures, rules, judgements and the polish above (the paper gives no fitness).
"""
from __future__ import annotations

import time

import numpy as np

from slpr_planner.evaluation import SAMPLE_STEP_MM, judged_route
from slpr_planner.nurbs import basis_matrix, clamped_uniform_knots
from slpr_planner.planners.base import (NoValidRouteFound, PlannerTimedOut, PlanningCancelled,
                                        register_planner)
from slpr_planner.ports import PORT_POINTS, STUB_POINTS, port_control_points, route_curve, stub_entry
from slpr_planner.polish import polish_route
from slpr_planner.rl import rewards
from slpr_planner.rl.config import PolishConfig
from slpr_planner.route import Route

CURVE_SAMPLES = 401   # odd: the stations halve the samples for a length estimate
WEIGHT_RANGE = (0.2, 5.0)
CANDIDATES = 5   # feasible personal bests judged at the end, best first


class RouteFitness:
    """Violation and objective of a whole swarm at once; see the module docstring."""

    def __init__(self, task, table, control_points: int, potential_weight: float,
                 straight_mm: float | None = None, min_bend_radius_mm: float = 0.0) -> None:
        self.start3, self.end3 = port_control_points(task, straight_mm)
        self.min_bend_radius_mm = float(min_bend_radius_mm)
        n = control_points + PORT_POINTS
        self.basis = basis_matrix(clamped_uniform_knots(n), 3, np.linspace(0.0, 1.0, CURVE_SAMPLES))
        self.table = table
        self.potential_weight = potential_weight

    def curves(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """(S, CURVE_SAMPLES, 3) route samples for free points (S, k, 3) and weights (S, k)."""
        s = len(points)
        full = np.concatenate([np.broadcast_to(self.start3, (s, STUB_POINTS, 3)), points,
                               np.broadcast_to(self.end3, (s, STUB_POINTS, 3))], axis=1)
        w = np.concatenate([np.ones((s, STUB_POINTS)), weights, np.ones((s, STUB_POINTS))], axis=1)
        numerator = self.basis @ (full * w[..., None])                   # (S, K, 3)
        return numerator / (w @ self.basis.T)[..., None]

    def __call__(self, points: np.ndarray, weights: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(violation_mm (S,), objective_mm (S,)) for free points (S, k, 3) and weights (S, k)."""
        samples = self.curves(points, weights)
        pieces = np.linalg.norm(np.diff(samples, axis=1), axis=2)          # (S, K-1)
        flat = samples.reshape(-1, 3)
        bad = self.table.violations(flat).reshape(samples.shape[:2])
        potential = self.table.query(flat).reshape(samples.shape[:2])
        length = pieces.sum(axis=1)
        stations, real = self.stations(samples, pieces)
        bad_stations = (self.table.violations(stations.reshape(-1, 3)).reshape(real.shape) &
                        real).sum(axis=1)
        violation = (pieces * (bad[:, :-1] | bad[:, 1:])).sum(axis=1) + \
            SAMPLE_STEP_MM * bad_stations
        if self.min_bend_radius_mm > 0.0:
            rows = np.arange(len(samples))
            violation = violation - rewards.bend_excess(
                samples, rows, len(samples), np.full(len(samples), self.min_bend_radius_mm))
        mean_potential = (pieces * (potential[:, :-1] + potential[:, 1:]) / 2).sum(axis=1) / \
            np.maximum(length, 1e-9)
        return violation, length - self.potential_weight * mean_potential

    @staticmethod
    def stations(samples: np.ndarray, pieces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The judgement's arc-length samples, (S, M, 3) mm, and which are real, bool (S, M).

        Route r gets ceil(L_r / SAMPLE_STEP_MM) + 1 equally spaced stations along its sampled
        polyline (samples (S, K, 3), pieces (S, K-1) mm), as NurbsCurve.sample_by_arc_length
        places them on the curve; rows are padded to M with copies of the end point.
        """
        s, k = samples.shape[:2]
        along = np.concatenate([np.zeros((s, 1)), np.cumsum(pieces, axis=1)], axis=1)  # (S, K)
        length = along[:, -1]
        # the count must be the curve's: Richardson-extrapolate the chord length (error ~ h^2)
        coarse = np.linalg.norm(np.diff(samples[:, ::2], axis=1), axis=2).sum(axis=1)
        curve_length = length + (length - coarse) / 3
        count = np.maximum(np.ceil(curve_length / SAMPLE_STEP_MM - 1e-9), 1).astype(int)
        j = np.arange(count.max() + 1)
        real = j <= count[:, None]
        target = np.minimum(j / count[:, None], 1.0) * length[:, None]                # (S, M)
        # one search over all rows at once: row r is shifted by r x (more than any length)
        shift = (length.max() + 1.0) * np.arange(s)[:, None]
        flat_along = (along + shift).ravel()
        flat_target = (target + shift).ravel()
        first = k * np.repeat(np.arange(s), len(j))
        index = np.clip(np.searchsorted(flat_along, flat_target, side="right") - 1, first,
                        first + k - 2)
        start = flat_along[index]
        t = np.clip((flat_target - start) / np.maximum(flat_along[index + 1] - start, 1e-12),
                    0.0, 1.0)
        flat = samples.reshape(-1, 3)
        before, after = np.take(flat, index, axis=0), np.take(flat, index + 1, axis=0)
        points = before + t[:, None] * (after - before)
        return points.reshape(s, len(j), 3), real


def beats(violation: np.ndarray, objective: np.ndarray, other_violation: np.ndarray,
          other_objective: np.ndarray) -> np.ndarray:
    """Bool (S,): does each first particle beat its second under Deb's feasibility rules."""
    return (violation < other_violation) | \
        ((violation == other_violation) & (objective < other_objective))


def ranking(violation: np.ndarray, objective: np.ndarray) -> np.ndarray:
    """Indices (S,) from best to worst under Deb's feasibility rules."""
    return np.lexsort((objective, violation))


def initial_swarm(task, layout, swarm: int, control_points: int, arc_particles: int,
                  noise: float, rng: np.random.Generator, straight_mm: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (S, k, 3) along the straight line and the shorter arc, and weights (S, k)."""
    a, b = stub_entry(task, straight_mm)
    f = np.arange(1, control_points + 1) / (control_points + 1)
    line = a + f[:, None] * (b - a)
    za, zb = a[2], b[2]
    ta, tb = np.arctan2(a[1], a[0]), np.arctan2(b[1], b[0])
    turn = np.angle(np.exp(1j * (tb - ta)))                    # shorter way round, (-pi, pi]
    z = za + f * (zb - za)
    rho = (layout.casing_radius(z) + layout.nacelle_radius(z)) / 2
    theta = ta + f * turn
    arc = np.column_stack([rho * np.cos(theta), rho * np.sin(theta), z])
    sigma = noise * (layout.rho_max - layout.rho_min)
    n_arc = min(arc_particles, swarm - 1)
    base = np.concatenate([np.broadcast_to(line, (swarm - n_arc, control_points, 3)),
                           np.broadcast_to(arc, (n_arc, control_points, 3))])
    points = base + rng.normal(0.0, sigma, base.shape)
    points[0] = line
    weights = np.clip(1.0 + rng.normal(0.0, 0.1, (swarm, control_points)), *WEIGHT_RANGE)
    weights[0] = 1.0
    return points, weights


class QpsoPlanner:
    """Options: swarm (30), iterations (1000), control_points (10), budget_s (30 s wall clock),
    potential_weight (mm), arc_particles, noise (fraction of the annulus thickness),
    judge_every (iterations between judgements of a new feasible global best; 0: only at the
    end), seed."""

    name = "qpso"

    def __init__(self, swarm: int = 30, iterations: int = 1000, control_points: int = 10,
                 budget_s: float = 30.0, potential_weight: float = 10.0, arc_particles: int = 4,
                 noise: float = 0.1, judge_every: int = 100, seed: int = 0) -> None:
        self.swarm, self.iterations, self.control_points = swarm, iterations, control_points
        self.budget_s, self.potential_weight = budget_s, potential_weight
        self.arc_particles, self.noise, self.seed = arc_particles, noise, seed
        self.judge_every = judge_every

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        started = time.perf_counter()
        rng = np.random.default_rng(self.seed)
        layout = environment.layout
        rules = environment.manufacturing(task)
        straight = rules.port_straight_mm
        fitness = RouteFitness(task, environment.table(task.diameter), self.control_points,
                               self.potential_weight, straight, rules.min_bend_radius_mm)
        x, w = initial_swarm(task, layout, self.swarm, self.control_points, self.arc_particles,
                             self.noise, rng, straight)
        lo = np.array([-layout.rho_max, -layout.rho_max, layout.z_min])
        hi = np.array([layout.rho_max, layout.rho_max, layout.z_max])
        best_x, best_w = x.copy(), w.copy()
        best_v, best_f = fitness(x, w)

        def judge(i: int) -> Route:
            return judged_route(environment, task, route_curve(task, best_x[i], best_w[i], straight_mm=straight),
                                self.name, free_control_points=self.control_points)

        # the best route that passed the judgement so far, and the objective last judged: the
        # table is only as fine as its cells, so the converged swarm can graze an obstacle
        # that an earlier, looser global best clears
        incumbent, incumbent_f, judged_f = None, np.inf, np.inf
        done = 0
        for done in range(1, self.iterations + 1):
            if cancel_checker():
                raise PlanningCancelled(f"routing of {task.id} cancelled")
            if time.perf_counter() - started > self.budget_s:
                break
            g = ranking(best_v, best_f)[0]
            if self.judge_every and done % self.judge_every == 0 and best_v[g] == 0.0 \
                    and best_f[g] < judged_f:
                judged_f = best_f[g]
                route = judge(g)
                if route.success:
                    incumbent, incumbent_f = route, best_f[g]
            beta = 1.0 - 0.5 * (done - 1) / max(self.iterations - 1, 1)
            x = self._move(x, best_x, best_x[g], beta, rng)
            w = self._move(w, best_w, best_w[g], beta, rng)
            x, w = np.clip(x, lo, hi), np.clip(w, *WEIGHT_RANGE)
            v, f = fitness(x, w)
            better = beats(v, f, best_v, best_f)
            best_x[better], best_w[better] = x[better], w[better]
            best_v[better], best_f[better] = v[better], f[better]
            if progress is not None and done % 50 == 0:
                g = ranking(best_v, best_f)[0]
                progress(f"iteration {done}/{self.iterations}, best: objective "
                         f"{best_f[g]:.1f} mm, violation {best_v[g]:.1f} mm",
                         done / self.iterations)
        order = ranking(best_v, best_f)
        candidates = order[(best_v[order] == 0.0) & (best_f[order] < incumbent_f)][:CANDIDATES]
        first = None
        for i in candidates:
            route = judge(i)
            if route.success:
                incumbent = route
                break
            first = first or route
        # the shared polish shapes the result to the rules and shortens it (beyond the paper):
        # the incumbent, else the best feasible particle, which may break only the bend rule
        start = None
        if incumbent is not None:
            cp, cw = incumbent.curve.control_points, incumbent.curve.weights
            start = (cp[STUB_POINTS:-STUB_POINTS], cw[STUB_POINTS:-STUB_POINTS])
        elif candidates.size:
            start = (best_x[candidates[0]], best_w[candidates[0]])
        if start is not None:
            shaped = polish_route(environment, task, *start, config=PolishConfig(drop_points=False),
                                  method=self.name).route
            if shaped.success and (incumbent is None or shaped.metrics.length < incumbent.metrics.length):
                incumbent = shaped
        if incumbent is not None:
            return incumbent
        if first is None:
            first = judge(order[0])
        what = (f"none of the {len(candidates)} best feasible particles passes the judgement, "
                f"the best: {first.message}") if len(candidates) else \
            f"no particle is feasible, the best: {first.message}"
        if done < self.iterations:
            raise PlannerTimedOut(f"the {self.budget_s:.0f} s budget ran out after {done} "
                                  f"iterations; {what}")
        raise NoValidRouteFound(f"after {self.iterations} iterations {what}")

    @staticmethod
    def _move(x: np.ndarray, best: np.ndarray, global_best: np.ndarray, beta: float,
              rng: np.random.Generator) -> np.ndarray:
        """One QPSO position update of every coordinate (Sun et al. 2004, Eq. 9-11)."""
        phi = rng.random(x.shape)
        attractor = phi * best + (1.0 - phi) * global_best
        mean_best = best.mean(axis=0)
        u = 1.0 - rng.random(x.shape)                       # (0, 1]: ln(1/u) is finite
        sign = np.where(rng.random(x.shape) < 0.5, -1.0, 1.0)
        return attractor + sign * beta * np.abs(mean_best - x) * np.log(1.0 / u)


register_planner("qpso", QpsoPlanner)
