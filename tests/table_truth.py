"""What a table's verdicts must never contradict: the rules on the ECs' own distance models and
the boundary's analytic field, point by point (no cells)."""
from __future__ import annotations

import numpy as np


def truly_violated(table, environment, points: np.ndarray) -> np.ndarray:
    """(N,) bool: the point lies outside the layout space, in a boundary rule's zone, or closer
    to an EC than a repulsive rule allows (by the EC's distance less its model's error)."""
    points = np.asarray(points, dtype=float)
    _, inside, _, boundary = table._lookup(points)
    slack = np.full(len(points), np.inf)
    for component in environment.components():
        slack = np.minimum(slack, table.rules.component_slack(component, component.distance(points))
                           - component.distance_error)
    return ~inside | boundary | (slack < 0.0)
