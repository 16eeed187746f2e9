"""The one judgement every method's route gets, so comparisons between methods are fair.

Validity is `validity.check_route`'s alone: every rule measured on the real geometry (gaps to
obstacle meshes, boundaries and other pipes; bend radius; port straights). The table figures
(mean potential and violation points of the Δl = 5 mm arc-length samples) are reported beside
it, as the guide the learning methods optimise, but never decide success.
"""
from __future__ import annotations

import math

import numpy as np

from slpr_planner.nurbs import NurbsCurve
from slpr_planner.ports import PORT_POINTS
from slpr_planner.route import Route, RouteMetrics
from slpr_planner.validity import Shape, Verdict, check_route

SAMPLE_STEP_MM = 5.0


def _assess(environment, task, curve, free_control_points, time_s, raw_length, shape: Shape | None = None
            ) -> tuple[RouteMetrics, Verdict]:
    table = environment.table(task.diameter)
    potentials, violated = table.sample(curve.sample_by_arc_length(SAMPLE_STEP_MM))
    violations = int(np.count_nonzero(violated))
    verdict = check_route(environment, task, curve, shape)
    free = max(len(curve.control_points) - PORT_POINTS, 0) if free_control_points is None \
        else free_control_points
    radius = verdict.min_bend_radius
    metrics = RouteMetrics(
        length=curve.length(), mean_potential=float(np.mean(potentials)),
        violation_points=violations, control_points=int(free),
        min_bend_radius=radius, min_clearance=verdict.min_clearance,
        time_s=float(time_s), raw_length=raw_length, table_verdict=violations == 0,
        exact_verdict=verdict.valid,
        min_bend_radius_d=None if math.isinf(radius) else radius / task.diameter,
        start_straight=verdict.start_straight, target_straight=verdict.target_straight,
        closest_pipe=verdict.closest_pipe, closest_pipe_clearance=verdict.closest_pipe_clearance,
        failed_rules=verdict.failed_rules)
    return metrics, verdict


def evaluate_route(environment, task, curve: NurbsCurve, *, free_control_points: int | None = None,
                   time_s: float = 0.0, raw_length: float | None = None) -> RouteMetrics:
    """Metrics of a centreline for a task (free control points default: all but the port stubs)."""
    return _assess(environment, task, curve, free_control_points, time_s, raw_length)[0]


def judged_route(environment, task, curve: NurbsCurve, method: str, *,
                 scenario: str | None = None, free_control_points: int | None = None,
                 time_s: float = 0.0, raw_length: float | None = None, shape: Shape | None = None) -> Route:
    """The route JSON record for a centreline: metrics, success (valid by `check_route`) and,
    when not, every broken rule with where and by how much (shape: `validity.check_shape` of this
    curve, when the caller measured it already)."""
    metrics, verdict = _assess(environment, task, curve, free_control_points, time_s, raw_length, shape)
    return Route(task=task.id, method=method, scene=environment.scene.name, scenario=scenario,
                 diameter=task.diameter, success=verdict.valid, message=verdict.describe(),
                 curve=curve, metrics=metrics, violations=verdict.violations)
