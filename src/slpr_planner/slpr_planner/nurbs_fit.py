"""Fit a port-tangent cubic NURBS to a collision-free polyline with few free control points.

Sampling planners (OMPL, any method that returns a piecewise-linear path from P_1 to P_{t-2})
need their path turned into the route every method is judged by: the clamped cubic over
[start stub, free..., end stub] of ``ports.route_curve``. The fit has three steps:

1. Control points = the polyline's interior vertices (weights 1): the curve follows the path but
   cuts its corners.
2. Repair: while the curve fails (table violations, or the exact check), insert the midpoint of
   the control-polygon leg nearest to each failing stretch. A cubic B-spline converges to its control polygon under
   refinement, and the polygon is the planner's validated path, so the curve is pulled back
   into free space where it cut a corner into a repulsive zone.
3. Reduce: greedily drop the control point whose removal gives the shortest still-valid route,
   until no removal keeps it valid ("as few control points as keep it valid").
4. Shape: when every gap holds but a bend is tighter than the bend-radius rule, the shared
   polish (``slpr_planner.polish``) bends it open under the validity gate, from the fewest
   points of step 3 back through the larger sets until one passes. Before step 2 a lead control
   point is put on each port's axis beyond its stub (`lead_points`), so the curve can leave the
   straight over a bend the tube can take.

Validity while fitting is the judgement's (`validity.check_route`, the real geometry); the
result is judged with ``evaluation.judged_route``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from slpr_planner.evaluation import judged_route
from slpr_planner.ports import stub_entry, route_curve
from slpr_planner.polish import polish_route
from slpr_planner.rl.config import PolishConfig
from slpr_planner.route import Route
from slpr_planner.validity import check_route

LEAD_RADII = 1.5  # a lead control point this many bend radii beyond each port stub
LINE_POINTS = 4  # inner points of the line start (2 made pipe-13 1136 mm, 4 1132 mm; new-19-0 945 / 906 mm)


@dataclass
class FitResult:
    """route: the judged route; free_points (k, 3) mm of it; fitted_from: polyline vertices."""

    route: Route
    free_points: np.ndarray
    fitted_from: int


def route_faults(environment, task, free_points: np.ndarray) -> np.ndarray:
    """Where the route over free_points (k, 3) breaks a gap on the real geometry, (F, 3) mm: the
    worst point of each gap rule `check_route` finds broken; empty (0, 3) when every gap holds.
    Not the table's samples: its conservative zones would flag corners that clear the meshes.
    The bend and straight rules are not faults to repair here: refining the polygon only
    sharpens its bends (the shaping polish meets them)."""
    curve = route_curve(task, free_points, straight_mm=environment.manufacturing(task).port_straight_mm)
    rules = environment.manufacturing(task)
    shape_rules = {rules.bend_radius_rule, rules.port_straight_rule, "ports"}
    faults = [v.point for v in check_route(environment, task, curve).violations if v.rule not in shape_rules]
    return np.array(faults, float).reshape(-1, 3)


def _route_length(task, free_points: np.ndarray, straight_mm: float | None) -> float:
    return route_curve(task, free_points, straight_mm=straight_mm).length()


def _nearest_legs(polygon: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Index i of the leg polygon[i]-polygon[i+1] nearest to each of points (S, 3)."""
    a, b = polygon[:-1], polygon[1:]
    ab = b - a
    t = np.einsum("sld,ld->sl", points[:, None] - a, ab) / np.maximum((ab * ab).sum(1), 1e-12)
    foot = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.argmin(np.linalg.norm(points[:, None] - foot, axis=2), axis=1)


def repair(environment, task, free_points: np.ndarray, max_rounds: int = 8) -> np.ndarray | None:
    """Insert leg midpoints where the route fails (``route_faults``); None if still invalid."""
    entry, exit_ = stub_entry(task, environment.manufacturing(task).port_straight_mm)
    free = np.asarray(free_points, float).reshape(-1, 3)
    for _ in range(max_rounds):
        faults = route_faults(environment, task, free)
        if not len(faults):
            return free
        # Polygon from P_1 to P_{t-2}: the planner's path; legs 0..k between them.
        polygon = np.vstack([entry, free, exit_])
        legs = np.unique(_nearest_legs(polygon, faults))
        midpoints = 0.5 * (polygon[legs] + polygon[legs + 1])
        # Leg i lies between polygon[i] and polygon[i+1] = free[i]: insert at free index i.
        free = np.insert(free, legs, midpoints, axis=0)
    return None


def reduce(task, free_points: np.ndarray, valid: Callable[[np.ndarray], bool],
           straight_mm: float | None = None) -> list[np.ndarray]:
    """Greedy removal: the sequence of ever smaller valid control sets, first = free_points."""
    history = [free_points]
    free = free_points
    while len(free):
        options = [np.delete(free, i, axis=0) for i in range(len(free))]
        lengths = np.array([_route_length(task, f, straight_mm) for f in options])
        chosen = None
        for i in np.argsort(lengths):  # shortest first: the first valid one is the best removal
            if valid(options[i]):
                chosen = options[i]
                break
        if chosen is None:
            break
        free = chosen
        history.append(free)
    return history


def lead_points(environment, task, inner: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start lead, inner, end lead): a control point on each port's axis `LEAD_RADII` bend
    radii beyond its stub (halved until the table calls it free, dropped if never), so the
    curve turns off the port straight over a bend the tube can take instead of at its end."""
    rules = environment.manufacturing(task)
    table = environment.table(task.diameter)
    entry, exit_ = stub_entry(task, rules.port_straight_mm)
    leads = []
    for point, port, sign in ((entry, task.start, 1.0), (exit_, task.target, 1.0)):
        direction = np.asarray(port.direction, float)
        direction = sign * direction / np.linalg.norm(direction)
        length = LEAD_RADII * rules.min_bend_radius_mm
        lead = np.zeros((0, 3))
        while length >= task.diameter and rules.min_bend_radius_mm > 0.0:
            candidate = point + length * direction
            if not table.violations(candidate[None])[0]:
                lead = candidate[None]
                break
            length /= 2
        leads.append(lead)
    return leads[0], np.asarray(inner, float).reshape(-1, 3), leads[1]


def line_start(environment, task, inner: int = LINE_POINTS) -> np.ndarray:
    """Free control points (k, 3) mm for the polish: the lead points beyond the port stubs
    (`lead_points`) with `inner` points evenly on the straight line between them (between the stub
    ends where a lead is dropped). The line may run through an obstacle: the polish pushes it out to
    whichever side is shorter, a way round that the learned proposal and the grid path (which
    keeps to certainly-free cells) may both miss."""
    entry, exit_ = stub_entry(task, environment.manufacturing(task).port_straight_mm)
    first, _, last = lead_points(environment, task, np.zeros((0, 3)))
    p = first[0] if len(first) else entry
    q = last[0] if len(last) else exit_
    return np.vstack([first, p + (q - p) * (np.arange(1, inner + 1) / (inner + 1))[:, None], last])


def fit_route(environment, task, polyline: np.ndarray, method: str) -> FitResult | None:
    """The judged route fitted to polyline (m, 3) mm from P_1 to P_{t-2}; None if no valid fit.

    polyline's first and last vertices are P_1 and P_{t-2} (the planner's start and goal); they
    are port control points already, so the interior vertices are the initial free points.
    """
    polyline = np.asarray(polyline, float).reshape(-1, 3)
    free = repair(environment, task, np.vstack([*lead_points(environment, task, polyline[1:-1])]))
    if free is None:
        return None
    straight = environment.manufacturing(task).port_straight_mm
    history = reduce(task, free, lambda f: not len(route_faults(environment, task, f)), straight)
    # every set in the history keeps every gap; the fewest points that can also be shaped to the
    # bend rule win (fewer points bend more sharply, so walk back to more of them)
    for free in history[::-1]:
        route = judged_route(environment, task, route_curve(task, free, straight_mm=straight), method,
                             free_control_points=len(free))
        if not route.success:
            polished = polish_route(environment, task, free, config=PolishConfig(drop_points=False),
                                    method=method)
            route, free = polished.route, polished.free_points
        if route.success:
            return FitResult(route, free, len(polyline))
    return None
