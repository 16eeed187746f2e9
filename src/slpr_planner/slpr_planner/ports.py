"""Port stubs (Section 3.1, extended): the fixed control points every route starts and ends with.

The paper fixes P_0 and P_1 one and two diameters along each port's direction, which makes the
curve tangent to the port but bends it at once. A tube shop needs a real straight at each end
(for the fitting and the bender's clamp: the `port-straight` rule), so each end has four
collinear control points on the port axis, at 0, c, 2c and 3c. With a clamped uniform cubic, the
first span depends on exactly these four (all on the axis), so the centreline is straight over
that whole span, which ends at C(u_1) = P_1/4 + 7 P_2/12 + P_3/6 = 23c/12 from the port: c is
chosen so that this is the port straight length. Curvature then starts at zero (C2 continuity),
as free-bending machines need. Needs at least 7 control points in all (8 are fixed).
"""
from __future__ import annotations

import numpy as np

from slpr_planner.nurbs import NurbsCurve, OpenRoute

STUB_POINTS = 4  # fixed control points on each port's axis
PORT_POINTS = 2 * STUB_POINTS  # not chosen by any method
DEFAULT_STRAIGHT_D = 2.0  # port straight in diameters when none is given (the scene default)
STRAIGHT_PER_SPACING = 23.0 / 12.0  # first-span length / stub spacing c (module docstring)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def stub_spacing(straight_mm: float) -> float:
    """The spacing c (mm) of the stub control points that gives a straight of straight_mm."""
    return float(straight_mm) / STRAIGHT_PER_SPACING


def port_control_points(task, straight_mm: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(start stub [P_s, ...], end stub [..., P_t]), each (STUB_POINTS, 3) mm, for a TaskSpec-like
    task; straight_mm: the port straight (default 2 diameters; planners pass the scene rule's,
    `EngineEnvironment.manufacturing(task).port_straight_mm`)."""
    if straight_mm is None:
        straight_mm = DEFAULT_STRAIGHT_D * task.diameter
    steps = np.arange(STUB_POINTS, dtype=float)[:, None] * stub_spacing(straight_mm)
    start = np.asarray(task.start.point, dtype=float) + steps * _unit(task.start.direction)
    target = np.asarray(task.target.point, dtype=float) + steps * _unit(task.target.direction)
    return start, target[::-1].copy()


def stub_entry(task, straight_mm: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(last start stub point, first end stub point), (3,) mm each: where a method's own search
    begins and ends (the paper's P_1 and P_{t-2})."""
    start, end = port_control_points(task, straight_mm)
    return start[-1], end[0]


def route_curve(task, free_points=None, free_weights=None, degree: int = 3,
                straight_mm: float | None = None) -> NurbsCurve:
    """The closed port-tangent NURBS over [start stub, free..., end stub].

    free_points (k, 3) mm (k may be 0), free_weights (k,) (default 1); port weights are 1.
    """
    start, end = port_control_points(task, straight_mm)
    route = OpenRoute(start, degree)
    free = np.zeros((0, 3)) if free_points is None else np.asarray(free_points, dtype=float)
    weights = np.ones(len(free)) if free_weights is None else np.asarray(free_weights, float)
    for point, weight in zip(free.reshape(-1, 3), weights):
        route.append(point, weight)
    return route.close(end)


def straight_tube(task, environment) -> NurbsCurve:
    """The port stubs joined with no free control point, with the scene's port straight: the
    `straight` method's route, a straight line when the ports face each other."""
    return route_curve(task, straight_mm=environment.manufacturing(task).port_straight_mm)
