"""The one judgement every method's route gets, so comparisons between methods are fair.

Table figures come from the potential table at Δl = 5 mm arc-length samples; the exact verdict
from `exact_check` (1 mm samples against the true meshes). A route succeeds when it closes at
both ports (position and tangent), has zero violation points and the exact check finds no
interference (clearance >= 0; the rule gaps are the table's business).
"""
from __future__ import annotations

import numpy as np

from slpr_planner.exact_check import Clearance, min_clearance
from slpr_planner.nurbs import NurbsCurve
from slpr_planner.ports import PORT_POINTS
from slpr_planner.route import Route, RouteMetrics

SAMPLE_STEP_MM = 5.0
PORT_TOLERANCE_MM = 1e-3
PORT_TOLERANCE_DEG = 0.1


def port_mismatch(task, curve: NurbsCurve) -> str:
    """Empty when the curve starts/ends at the ports along their directions, else why not."""
    u0, u1 = curve.domain
    ends = curve.evaluate([u0, u1])
    tangents = curve.derivative([u0, u1])
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-300)
    expected = [(task.start, np.asarray(task.start.direction, float), "start"),
                (task.target, -np.asarray(task.target.direction, float), "target")]
    for (port, direction, name), end, tangent in zip(expected, ends, tangents):
        gap = np.linalg.norm(end - np.asarray(port.point, float))
        if gap > PORT_TOLERANCE_MM:
            return f"route does not reach the {name} port ({gap:.3f} mm away)"
        angle = np.degrees(np.arccos(np.clip(tangent @ (direction / np.linalg.norm(direction)),
                                             -1.0, 1.0)))
        if angle > PORT_TOLERANCE_DEG:
            return f"route is not tangent to the {name} port direction ({angle:.2f} deg off)"
    return ""


def _assess(environment, task, curve, free_control_points, time_s, raw_length
            ) -> tuple[RouteMetrics, Clearance]:
    table = environment.table(task.diameter)
    samples = curve.sample_by_arc_length(SAMPLE_STEP_MM)
    potentials, violated = table.sample(samples)
    violations = int(np.count_nonzero(violated))
    clearance = min_clearance(environment, curve, task.diameter)
    free = max(len(curve.control_points) - PORT_POINTS, 0) if free_control_points is None \
        else free_control_points
    metrics = RouteMetrics(
        length=curve.length(), mean_potential=float(np.mean(potentials)),
        violation_points=violations, control_points=int(free),
        min_bend_radius=curve.min_bend_radius(), min_clearance=clearance.min_clearance,
        time_s=float(time_s), raw_length=raw_length, table_verdict=violations == 0,
        exact_verdict=clearance.min_clearance >= 0.0)
    return metrics, clearance


def evaluate_route(environment, task, curve: NurbsCurve, *, free_control_points: int | None = None,
                   time_s: float = 0.0, raw_length: float | None = None) -> RouteMetrics:
    """Metrics of a centreline for a task (free control points default: all but the six ports)."""
    return _assess(environment, task, curve, free_control_points, time_s, raw_length)[0]


def judged_route(environment, task, curve: NurbsCurve, method: str, *,
                 scenario: str | None = None, free_control_points: int | None = None,
                 time_s: float = 0.0, raw_length: float | None = None) -> Route:
    """The route JSON record for a centreline: metrics, success and a message saying why not."""
    metrics, clearance = _assess(environment, task, curve, free_control_points, time_s,
                                 raw_length)
    problems = [port_mismatch(task, curve)]
    if metrics.violation_points:
        problems.append(f"{metrics.violation_points} sample points violate layout rules")
    if not metrics.exact_verdict:
        problems.append(clearance.describe())
    message = "; ".join(p for p in problems if p)
    return Route(task=task.id, method=method, scene=environment.scene.name, scenario=scenario,
                 diameter=task.diameter, success=not message, message=message, curve=curve,
                 metrics=metrics)
