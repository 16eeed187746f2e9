"""Port-tangent control points (Section 3.1): the six fixed points every route starts and ends with.

P_0 and P_1 lie one and two pipe diameters from the start port along its direction; P_{t-1} and
P_{t-2} one and two diameters from the target along its outward direction. With a clamped cubic
and these collinear triples the curve leaves the start along the start direction, arrives
against the target's outward direction, and has zero curvature at both ports.
"""
from __future__ import annotations

import numpy as np

from slpr_planner.nurbs import NurbsCurve, OpenRoute

PORT_POINTS = 6  # P_s, P_0, P_1 and P_{t-2}, P_{t-1}, P_t: not chosen by any method


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def port_control_points(task) -> tuple[np.ndarray, np.ndarray]:
    """([P_s, P_0, P_1], [P_{t-2}, P_{t-1}, P_t]), each (3, 3) mm, for a TaskSpec-like task."""
    steps = np.array([0.0, 1.0, 2.0])[:, None] * task.diameter
    start = np.asarray(task.start.point, dtype=float) + steps * _unit(task.start.direction)
    target = np.asarray(task.target.point, dtype=float) + steps * _unit(task.target.direction)
    return start, target[::-1].copy()


def route_curve(task, free_points=None, free_weights=None, degree: int = 3) -> NurbsCurve:
    """The closed port-tangent NURBS over [P_s, P_0, P_1, free..., P_{t-2}, P_{t-1}, P_t].

    free_points (k, 3) mm (k may be 0), free_weights (k,) (default 1); port weights are 1.
    """
    start3, end3 = port_control_points(task)
    route = OpenRoute(start3, degree)
    free = np.zeros((0, 3)) if free_points is None else np.asarray(free_points, dtype=float)
    weights = np.ones(len(free)) if free_weights is None else np.asarray(free_weights, float)
    for point, weight in zip(free.reshape(-1, 3), weights):
        route.append(point, weight)
    return route.close(end3)
