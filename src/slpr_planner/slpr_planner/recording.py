"""Rerun logging of routes: the pipe as a tube and its 5 mm samples coloured by potential.

Entities: routes/<task>/<method>/tube (LineStrips3D, radius = pipe radius, mm) and
routes/<task>/<method>/samples (Points3D, blue = low potential / attractive, red = high).
"""
from __future__ import annotations

import numpy as np
import rerun as rr

from slpr_planner.evaluation import SAMPLE_STEP_MM
from slpr_planner.route import Route

_LOW, _HIGH = np.array([40, 90, 230]), np.array([230, 40, 40])


def potential_colors(potentials: np.ndarray) -> np.ndarray:
    """RGB uint8 (N, 3) on a blue-red ramp over the range of the given potentials."""
    span = np.ptp(potentials)
    t = np.zeros_like(potentials) if span == 0 else (potentials - potentials.min()) / span
    return (_LOW + t[:, None] * (_HIGH - _LOW)).astype(np.uint8)


def log_route(rec: rr.RecordingStream, route: Route, environment) -> None:
    """Log one route (nothing when it has no curve)."""
    if route.curve is None:
        return
    base = f"routes/{route.task}/{route.method}"
    samples = route.curve.sample_by_arc_length(SAMPLE_STEP_MM)
    potentials = environment.table(route.diameter).query(samples)
    color = [60, 200, 90] if route.success else [230, 60, 60]
    rec.log(f"{base}/tube", rr.LineStrips3D([samples], radii=[route.diameter / 2], colors=[color],
                                            labels=[f"{route.task} {route.method}"]))
    rec.log(f"{base}/samples", rr.Points3D(samples, colors=potential_colors(potentials),
                                           radii=route.diameter / 8))
