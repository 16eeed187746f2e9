"""The shortest way round on a grid of certainly-free cells: a polish start beside the learned one.

A learned (or trained) proposal places control points step by step; when every good way round
starts with a detour its samples rarely take, its arrivals all go another way, and no polish
leaves the way round it starts in. Measured on the default engine (22 new tasks, engine model):
pipe-7's every arrival went round an accessory's far side (649 mm; BIT* 595 mm), new-19-3's the
long way (1932 mm; per-pipe training 1786 mm). This start, polished on its own, made 602 mm and
1751 mm; the grid takes 30-70 ms, then one polish.

The grid is the length bound's (`lower_bound.ellipsoid_grid`: Cartesian cells over the ellipsoid
|x - P_1| + |x - P_{t-2}| <= L), but its nodes are the cells the table calls clean within their
half diagonal (`PotentialTable.violations` with that margin), so every segment between
26-neighbours is clean by the rules (each of its points is within that of an end). Dijkstra joins
the nodes nearest P_1 and P_{t-2} that a clean segment reaches; the path is string-pulled (each
vertex to the farthest later one a clean segment reaches). L grows until a path is found, a few
times at most. The polish start is the path's inner vertices, a point at least every
START_SPACING_MM, with a lead point beyond each port stub (`nurbs_fit.lead_points`): the grid knows nothing of the bend radius, and the polish bends
the start open under the validity gate. The table guides; the gate judges.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.sparse.csgraph import dijkstra

from slpr_planner.lower_bound import GROWTH, ellipsoid_grid, grid_graph
from slpr_planner.nurbs_fit import lead_points
from slpr_planner.ports import stub_entry

GRID_NODES = 60_000  # cells per search (sets the cell size: 10-40 mm on the default engine)
FIRST_ELLIPSE, FIRST_MARGIN_MM = 1.6, 100.0  # L = 1.6 |P_1 - P_{t-2}| + 100 mm, then x GROWTH
GROWTHS = 3  # ellipse growths before giving up (the search then offers no start)
SEGMENT_STEP_MM = 2.0  # samples along a segment the table checks (each within half of it)
END_CANDIDATES = 30  # nodes nearest each end tried for a clean segment to it
# the start gets a control point at least this often along the pulled path (a corner-only start
# left the polish too few points: pipe-13 1187-1199 mm, pipe-12 1492 mm or invalid; with 300 mm
# 1180 mm and 1461 mm; with 150 mm pipe-13 1191-1200 mm)
START_SPACING_MM = 300.0
_NEIGHBOURS = np.array([step for step in itertools.product((-1, 0, 1), repeat=3) if step > (0, 0, 0)])


def grid_path(table, a: np.ndarray, b: np.ndarray, max_nodes: int = GRID_NODES) -> np.ndarray | None:
    """A polyline (m, 3) mm from a to b, every segment clean by the rules (but where no clean
    segment joins an end to the grid), short (see the module doc); None when no path is found
    within GROWTHS growths of the ellipse."""
    length = FIRST_ELLIPSE * float(np.linalg.norm(b - a)) + FIRST_MARGIN_MM
    for _ in range(GROWTHS + 1):
        grid, h = ellipsoid_grid(a, b, length, table.layout, max_nodes)
        points = grid.reshape(-1, 3)
        inside = np.linalg.norm(points - a, axis=1) + np.linalg.norm(points - b, axis=1) <= length
        is_node = np.zeros(len(points), dtype=bool)
        is_node[inside] = ~table.violations(points[inside], margin=h * math.sqrt(3) / 2)
        centres = points[is_node]
        if len(centres) >= 2:
            graph = grid_graph(is_node.reshape(grid.shape[:3]), h, _NEIGHBOURS)
            ends = [_end_node(table, centres, p) for p in (a, b)]
            distance, previous = dijkstra(graph, directed=False, indices=ends[0], return_predecessors=True)
            if np.isfinite(distance[ends[1]]):
                nodes = [ends[1]]
                while nodes[-1] != ends[0]:
                    nodes.append(int(previous[nodes[-1]]))
                return _pulled(table, np.vstack([a, centres[nodes[::-1]], b]))
        length *= GROWTH
    return None


def grid_start(environment, task) -> np.ndarray | None:
    """Free control points (k, 3) mm for the polish: the grid path's inner vertices between a lead
    point beyond each port stub; None when the grid has no path."""
    a, b = stub_entry(task, environment.manufacturing(task).port_straight_mm)
    path = grid_path(environment.table(task.diameter), a, b)
    if path is None:
        return None
    return np.vstack(lead_points(environment, task, _spaced(path, START_SPACING_MM)[1:-1]))


def _spaced(polyline: np.ndarray, spacing: float) -> np.ndarray:
    """The polyline with points inserted evenly so that no segment is longer than spacing."""
    points = [polyline[:1]]
    for p, q in zip(polyline[:-1], polyline[1:]):
        n = max(1, math.ceil(float(np.linalg.norm(q - p)) / spacing))
        points.append(p + (q - p) * (np.arange(1, n + 1)[:, None] / n))
    return np.vstack(points)


def _clean(table, p: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(T,) bool: the segment from p to each of targets (T, 3) is clean by the rules: the table
    calls its samples, SEGMENT_STEP_MM apart, clean within half of that."""
    counts = np.maximum(np.ceil(np.linalg.norm(targets - p, axis=1) / SEGMENT_STEP_MM), 1).astype(np.int64)
    segment = np.repeat(np.arange(len(targets)), counts + 1)
    t = np.concatenate([np.linspace(0.0, 1.0, n + 1) for n in counts])
    violated = table.violations(p + t[:, None] * (targets[segment] - p), margin=0.5 * SEGMENT_STEP_MM)
    return np.bincount(segment, weights=violated, minlength=len(targets)) == 0


def _end_node(table, centres: np.ndarray, p: np.ndarray) -> int:
    """The node nearest p that a clean segment joins to p (the nearest, if none does)."""
    nearest = np.argsort(np.linalg.norm(centres - p, axis=1))[:END_CANDIDATES]
    clean = _clean(table, p, centres[nearest])
    return int(nearest[np.argmax(clean)] if clean.any() else nearest[0])


def _pulled(table, polyline: np.ndarray) -> np.ndarray:
    """The polyline with each vertex joined to the farthest later one a clean segment reaches."""
    kept, i = [0], 0
    while i < len(polyline) - 1:
        later = np.arange(i + 1, len(polyline))
        clean = _clean(table, polyline[i], polyline[later])
        clean[0] = True  # the next vertex: the path's own (clean) segment
        i = int(later[np.flatnonzero(clean)[-1]])
        kept.append(i)
    return polyline[kept]
