"""Rerun logging of routes: the pipe as a tube in its task's colour, trouble marked in red.

Entities (mm): routes/<task>/<method>/tube (LineStrips3D, radius = pipe radius, the task's colour
from ``slpr_env_server.recording.pipe_color`` unless ``color`` is given), .../violations (Points3D,
red: each broken rule's worst place, as `validity.check_route` found it; cleared when there are none; a failed search without a curve clears all three) and .../closest (Points3D, red: the axis sample with the smallest
clearance to an obstacle or the layout boundary, its clearance in the label, shown on selection).
The task id is labelled once per task, at its start port (``log_scene``), not on the tube.
"""
from __future__ import annotations

import numpy as np
import rerun as rr

from slpr_env_server.recording import VIOLATION_COLOR, pipe_color
from slpr_planner.evaluation import SAMPLE_STEP_MM
from slpr_planner.exact_check import axis_clearance
from slpr_planner.route import Route


def log_route(rec: rr.RecordingStream, route: Route, environment,
              color: tuple[int, int, int] | None = None) -> None:
    """Log one route at the recording's current time; a route without a curve (a failed search)
    clears what an earlier route of its task and method left."""
    base = f"routes/{route.task}/{route.method}"
    if route.curve is None:
        rec.log(base, rr.Clear(recursive=True))
        return
    samples = route.curve.sample_by_arc_length(SAMPLE_STEP_MM)
    if color is None:
        color = pipe_color([task.id for task in environment.scene.tasks], route.task)
    rec.log(f"{base}/tube", rr.LineStrips3D([samples], radii=[route.diameter / 2], colors=[color]))
    # the broken rules' worst places, as `validity.check_route` found them (not the table's
    # samples: the table is a conservative guide, and a pipe's own registered centreline is in it)
    bad = np.reshape([v.point for v in route.violations], (-1, 3))
    if len(bad):
        rec.log(f"{base}/violations", rr.Points3D(bad, radii=0.6 * route.diameter, colors=[VIOLATION_COLOR]))
    else:
        rec.log(f"{base}/violations", rr.Clear(recursive=False))
    # 5 mm samples, not the exact check's 1 mm: a marker, logged on every publication.
    closest = axis_clearance(environment, samples, route.diameter)
    rec.log(f"{base}/closest", rr.Points3D(
        [closest.location], radii=0.3 * route.diameter, colors=[VIOLATION_COLOR], show_labels=False,
        labels=[f"{route.task}: {closest.min_clearance:.1f} mm clearance to {closest.nearest}"]))
