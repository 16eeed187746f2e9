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

Fitness (minimised), from the route evaluated at `CURVE_SAMPLES` parameter values at once for
the whole swarm (one basis matrix, nurbs.basis_matrix):

    length_mm + penalty_weight * violating_length_mm / 5 - potential_weight * mean_potential

length_mm is the sampled polyline length; violating_length_mm the summed length of polyline
pieces with an end in a repulsive zone (table.violations), so the middle term counts repulsive
5 mm samples; mean_potential is the length-weighted mean of table.query. Defaults:
penalty_weight 50 mm per sample, potential_weight 10 mm.

Initialisation: one particle exactly on the straight line P_1 -> P_{t-2}, most along it with
Gaussian noise of `noise` x the annulus thickness, `arc_particles` along the shorter arc at the
layout space's mean radius (z linear) with the same noise. The best particle is judged by the
shared evaluation; deviations from the paper: the fitness above (the paper does not give one).
"""
from __future__ import annotations

import time

import numpy as np

from slpr_planner.evaluation import judged_route
from slpr_planner.nurbs import basis_matrix, clamped_uniform_knots
from slpr_planner.planners.base import (NoValidRouteFound, PlannerTimedOut, PlanningCancelled,
                                        check_ports, register_planner)
from slpr_planner.ports import port_control_points, route_curve
from slpr_planner.route import Route

CURVE_SAMPLES = 400
WEIGHT_RANGE = (0.2, 5.0)
SAMPLE_STEP_MM = 5.0


class RouteFitness:
    """Fitness of a whole swarm at once; see the module docstring for the formula."""

    def __init__(self, task, table, control_points: int, penalty_weight: float,
                 potential_weight: float) -> None:
        self.start3, self.end3 = port_control_points(task)
        n = control_points + 6
        self.basis = basis_matrix(clamped_uniform_knots(n), 3, np.linspace(0.0, 1.0, CURVE_SAMPLES))
        self.table = table
        self.penalty_weight, self.potential_weight = penalty_weight, potential_weight

    def curves(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """(S, CURVE_SAMPLES, 3) route samples for free points (S, k, 3) and weights (S, k)."""
        s = len(points)
        full = np.concatenate([np.broadcast_to(self.start3, (s, 3, 3)), points,
                               np.broadcast_to(self.end3, (s, 3, 3))], axis=1)
        w = np.concatenate([np.ones((s, 3)), weights, np.ones((s, 3))], axis=1)
        numerator = np.einsum("kn,snd->skd", self.basis, full * w[..., None])
        return numerator / (w @ self.basis.T)[..., None]

    def __call__(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """(S,) fitness in mm."""
        samples = self.curves(points, weights)
        pieces = np.linalg.norm(np.diff(samples, axis=1), axis=2)          # (S, K-1)
        flat = samples.reshape(-1, 3)
        bad = self.table.violations(flat).reshape(samples.shape[:2])
        potential = self.table.query(flat).reshape(samples.shape[:2])
        length = pieces.sum(axis=1)
        violating = (pieces * (bad[:, :-1] | bad[:, 1:])).sum(axis=1) / SAMPLE_STEP_MM
        mean_potential = (pieces * (potential[:, :-1] + potential[:, 1:]) / 2).sum(axis=1) / \
            np.maximum(length, 1e-9)
        return length + self.penalty_weight * violating - self.potential_weight * mean_potential


def initial_swarm(task, layout, swarm: int, control_points: int, arc_particles: int,
                  noise: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points (S, k, 3) along the straight line and the shorter arc, and weights (S, k)."""
    start3, end3 = port_control_points(task)
    a, b = start3[2], end3[0]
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
    penalty_weight (mm per repulsive 5 mm sample), potential_weight (mm), arc_particles,
    noise (fraction of the annulus thickness), seed."""

    name = "qpso"

    def __init__(self, swarm: int = 30, iterations: int = 1000, control_points: int = 10,
                 budget_s: float = 30.0, penalty_weight: float = 50.0,
                 potential_weight: float = 10.0, arc_particles: int = 4, noise: float = 0.1,
                 seed: int = 0) -> None:
        self.swarm, self.iterations, self.control_points = swarm, iterations, control_points
        self.budget_s, self.penalty_weight, self.potential_weight = budget_s, penalty_weight, \
            potential_weight
        self.arc_particles, self.noise, self.seed = arc_particles, noise, seed

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        started = time.perf_counter()
        check_ports(task, environment)
        rng = np.random.default_rng(self.seed)
        layout = environment.layout
        fitness = RouteFitness(task, environment.table(task.diameter), self.control_points,
                               self.penalty_weight, self.potential_weight)
        x, w = initial_swarm(task, layout, self.swarm, self.control_points, self.arc_particles,
                             self.noise, rng)
        lo = np.array([-layout.rho_max, -layout.rho_max, layout.z_min])
        hi = np.array([layout.rho_max, layout.rho_max, layout.z_max])
        best_x, best_w, best_f = x.copy(), w.copy(), fitness(x, w)
        done = 0
        for done in range(1, self.iterations + 1):
            if cancel_checker():
                raise PlanningCancelled(f"routing of {task.id} cancelled")
            if time.perf_counter() - started > self.budget_s:
                break
            g = int(np.argmin(best_f))
            beta = 1.0 - 0.5 * (done - 1) / max(self.iterations - 1, 1)
            x = self._move(x, best_x, best_x[g], beta, rng)
            w = self._move(w, best_w, best_w[g], beta, rng)
            x, w = np.clip(x, lo, hi), np.clip(w, *WEIGHT_RANGE)
            f = fitness(x, w)
            better = f < best_f
            best_x[better], best_w[better], best_f[better] = x[better], w[better], f[better]
            if progress is not None and done % 50 == 0:
                progress(f"iteration {done}/{self.iterations}, best fitness "
                         f"{best_f.min():.1f}", done / self.iterations)
        g = int(np.argmin(best_f))
        curve = route_curve(task, best_x[g], best_w[g])
        route = judged_route(environment, task, curve, self.name,
                             free_control_points=self.control_points,
                             time_s=time.perf_counter() - started)
        if route.success:
            return route
        if done < self.iterations:
            raise PlannerTimedOut(f"the {self.budget_s:.0f} s budget ran out after {done} "
                                  f"iterations; the best particle: {route.message}")
        raise NoValidRouteFound(f"after {self.iterations} iterations the best particle is "
                                f"not valid: {route.message}")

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
