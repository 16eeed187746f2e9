"""A length no valid route of a task can undercut: the yardstick every method's length is divided by.

`length_lower_bound(environment, task)` is the larger of
- the straight distance |P_s - P_t| between the two ports (exact: every centreline joins them), and
- a geodesic bound: the shortest path from P_s to P_t through the cells of a Cartesian grid where
  a valid route could pass, divided by the grid metric's worst stretch, minus the snapping of the
  ports to cell centres.

Why the geodesic part never overestimates:
- A valid route's 5 mm arc-length samples all lie outside the repulsive zones (evaluation.py), so
  every point of its centreline is within `SAMPLE_REACH_MM` (half a sample step) of a free point
  and within `SAMPLE_REACH_MM + h sqrt(3) / 2` (= R) of the centre of the grid cell it passes.
  A cell is kept open unless *no* point within R of its centre can be free ("certainly blocked"):
  the boundary rules are tested with every clearance enlarged by R (they are 1-Lipschitz, see
  layout_space.py), obstacle and pipe zones with every table cell the R-ball around the centre
  may touch (a cylindrical index box), and a table cell whose centre lies in a boundary zone
  counts as obstacle-free because its obstacle flag cannot be read apart. The centreline
  therefore stays inside the open cells.
- Graph edges join open cells along the primitive steps of a 5x5x5 stencil without testing the
  cells in between (which only shortens paths). Such a path is at most `STENCIL_STRETCH` times
  longer than the straight segment it follows (measured in free space, test_lower_bound.py), so
  D / STENCIL_STRETCH minus the two port-to-cell-centre distances is below the route's length.
- The grid covers only the ellipsoid |x - P_s| + |x - P_t| <= L, which holds every path shorter
  than L; L grows until the shortest path found is shorter than L, so the restriction is exact.

Deviation from the issue: the issue adds the two port stubs (2 diameters each) to a geodesic
between P_1 and P_{t-2}. The clamped cubic does not pass through P_1 or P_{t-2} (they are control
points): where a port's neighbour lies off to the side the curve turns before reaching P_1, so
"stubs + geodesic(P_1, P_{t-2})" can exceed a valid route's length. The bound here runs from port
to port instead; both agree when the ports face each other along a free line.
Returns inf when no open path joins the ports (no route can exist).
"""
from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from slpr_env_server.layout_space import BoundaryDistances, ShiftedDistances

SAMPLE_REACH_MM = 2.5           # half the 5 mm evaluation step
MIN_CELL_MM = 5.0               # finest grid used
MAX_NODES = 300_000             # grid cells per search (sets the cell size of long tasks)
STENCIL_STRETCH = 1.0494        # worst ratio of 5x5x5 stencil path length to Euclidean distance
FIRST_ELLIPSE = 1.25            # L = FIRST_ELLIPSE * |P_s - P_t| + 4 cells, then x GROWTH
GROWTH = 1.6


def stencil_steps() -> np.ndarray:
    """(49, 3) int: one of each +/- pair of the primitive offsets in a 5x5x5 neighbourhood."""
    steps = [o for o in itertools.product(range(-2, 3), repeat=3)
             if o > (0, 0, 0) and math.gcd(*map(abs, o)) == 1]
    return np.array(steps)


def _boundary_clear(table, points: np.ndarray) -> np.ndarray:
    """(N,) bool: inside the layout space and outside every boundary rule's repulsive zone."""
    distances = BoundaryDistances(table.layout, points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    return distances.inside & ~table.rules.boundary_field(distances)[1]


def _obstacle_free_cells(table) -> np.ndarray:
    """Flat bool per table cell: outside every obstacle/pipe zone, or undecidable.

    The obstacle flag is what `table.violations` says at a point of the cell clear of the
    boundary zones: the centre, else a corner of the cell pulled 1 % toward the centre. A cell
    with no such probe counts as free (the conservative choice, see the module doc).
    """
    centres = table.cell_centers()
    free = ~table.violations(centres)
    unknown = np.flatnonzero(~_boundary_clear(table, centres))
    free[unknown] = True
    zrt = np.column_stack([centres[unknown, 2], np.hypot(centres[unknown, 0], centres[unknown, 1]),
                           np.arctan2(centres[unknown, 1], centres[unknown, 0])])
    reach = 0.495 * np.array([table.cell_size, table.cell_size, table.theta_step])
    for corner in itertools.product((-1.0, 1.0), repeat=3):
        z, rho, theta = (zrt + reach * np.array(corner)).T
        probe = np.column_stack([rho * np.cos(theta), rho * np.sin(theta), z])
        clear = _boundary_clear(table, probe)
        free[unknown[clear]] = ~table.violations(probe[clear])
        unknown, zrt = unknown[~clear], zrt[~clear]
    return free


def open_cells(table, points: np.ndarray, reach: float, free: np.ndarray | None = None
               ) -> np.ndarray:
    """(N,) bool: could a point within reach mm of points (N, 3) be outside every repulsive zone?

    free: `_obstacle_free_cells(table)` when already computed.
    """
    z, rho = points[:, 2], np.hypot(points[:, 0], points[:, 1])
    enlarged = ShiftedDistances(BoundaryDistances(table.layout, z, rho), reach)  # the best within reach
    _, boundary = table.rules.boundary_field(enlarged)
    keep = enlarged.inside & ~boundary
    points, z, rho = points[keep], z[keep], rho[keep]  # the rest is blocked whatever the ECs

    theta = np.mod(np.arctan2(points[:, 1], points[:, 0]), 2 * np.pi)
    n_z, n_rho, n_theta = table.shape
    s = table.cell_size
    spread = np.where(rho > reach, np.arcsin(np.minimum(reach / np.maximum(rho, 1e-9), 1.0)),
                      np.pi)
    boxes = []
    for centre, origin, step, count in ((z, table.z_min, s, n_z), (rho, table.rho_min, s, n_rho)):
        lo = np.clip(np.floor((centre - reach - origin) / step), 0, count - 1).astype(np.int64)
        hi = np.clip(np.floor((centre + reach - origin) / step), 0, count - 1).astype(np.int64)
        boxes.append((lo, hi))
    t_lo = np.floor((theta - spread) / table.theta_step).astype(np.int64)
    t_hi = np.minimum(np.floor((theta + spread) / table.theta_step).astype(np.int64),
                      t_lo + n_theta - 1)
    boxes.append((t_lo, t_hi))
    widths = [int((hi - lo).max(initial=0)) + 1 for lo, hi in boxes]
    free = _obstacle_free_cells(table) if free is None else free
    any_free = np.zeros(len(points), dtype=bool)
    for jz, jr, jt in itertools.product(*(range(w) for w in widths)):
        iz = np.minimum(boxes[0][0] + jz, boxes[0][1])
        ir = np.minimum(boxes[1][0] + jr, boxes[1][1])
        it = np.mod(np.minimum(boxes[2][0] + jt, boxes[2][1]), n_theta)
        any_free |= free[(iz * n_rho + ir) * n_theta + it]
    keep[keep] = any_free
    return keep


def ellipsoid_grid(a, b, length: float, layout, max_nodes: int) -> tuple[np.ndarray, float]:
    """Cell centres (nx, ny, nz, 3) over the box of the ellipsoid |x-a|+|x-b| <= length (clipped
    to the layout space's box) and the cell size h (mm)."""
    focal = np.linalg.norm(b - a)
    axis = (b - a) / max(focal, 1e-9)
    major = length / 2
    minor = math.sqrt(max(major ** 2 - (focal / 2) ** 2, 0.0))
    half = np.sqrt(major ** 2 * axis ** 2 + minor ** 2 * (1 - axis ** 2))
    middle = (a + b) / 2
    lo = np.maximum(middle - half, [-layout.rho_max, -layout.rho_max, layout.z_min])
    hi = np.minimum(middle + half, [layout.rho_max, layout.rho_max, layout.z_max])
    volume = 4 / 3 * math.pi * major * minor ** 2
    h = max(MIN_CELL_MM, (min(volume, np.prod(hi - lo)) / max_nodes) ** (1 / 3))
    axes = [np.arange(l + h / 2, u, h) if u - l > h else np.array([(l + u) / 2])
            for l, u in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1), h


def grid_graph(is_node: np.ndarray, h: float, steps: np.ndarray):
    """The undirected graph (CSR, weights in mm) joining the nodes (is_node (nx, ny, nz) bool, in
    row-major order) of a grid of cell size h along each of the integer steps (S, 3)."""
    shape = is_node.shape
    index = np.full(shape, -1, dtype=np.int64)
    index[is_node] = np.arange(int(is_node.sum()))
    rows, cols, weights = [], [], []
    for step in steps:
        src = tuple(slice(max(0, -d), n - max(0, d)) for d, n in zip(step, shape))
        dst = tuple(slice(max(0, d), n - max(0, -d)) for d, n in zip(step, shape))
        i, j = index[src].ravel(), index[dst].ravel()
        keep = (i >= 0) & (j >= 0)
        rows.append(i[keep])
        cols.append(j[keep])
        weights.append(np.full(int(keep.sum()), h * float(np.linalg.norm(step))))
    n = int(is_node.sum())
    return coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()


def _shortest(grid: np.ndarray, is_node: np.ndarray, h: float, a, b
              ) -> tuple[float, float]:
    """(graph distance between the nodes nearest a and b, the two snapping distances summed)."""
    centres = grid[is_node]
    if len(centres) < 2:
        return math.inf, 0.0
    graph = grid_graph(is_node, h, stencil_steps())
    ends = [int(np.argmin(np.linalg.norm(centres - p, axis=1))) for p in (a, b)]
    snap = sum(float(np.linalg.norm(centres[e] - p)) for e, p in zip(ends, (a, b)))
    distance = dijkstra(graph, directed=False, indices=ends[0])[ends[1]]
    return float(distance), snap


def geodesic_bound(table, a: np.ndarray, b: np.ndarray, max_nodes: int = MAX_NODES) -> float:
    """Lower bound (mm) on the length of any valid centreline from a to b (see module doc)."""
    layout = table.layout
    focal = float(np.linalg.norm(b - a))
    length = FIRST_ELLIPSE * focal + 4 * MIN_CELL_MM
    free = _obstacle_free_cells(table)
    while True:
        grid, h = ellipsoid_grid(a, b, length, layout, max_nodes)
        points = grid.reshape(-1, 3)
        margin = h * math.sqrt(3)
        inside = (np.linalg.norm(points - a, axis=1) + np.linalg.norm(points - b, axis=1)
                  <= length + margin)
        reach = SAMPLE_REACH_MM + h * math.sqrt(3) / 2
        is_node = np.zeros(len(points), dtype=bool)
        is_node[inside] = open_cells(table, points[inside], reach, free)
        distance, snap = _shortest(grid, is_node.reshape(grid.shape[:3]), h, a, b)
        if distance <= length:
            return max(distance / STENCIL_STRETCH - snap, 0.0)
        covers_layout = length > 2 * (layout.rho_max * 2 + (layout.z_max - layout.z_min))
        if covers_layout:
            return math.inf
        length *= GROWTH


def length_lower_bound(environment, task) -> float:
    """Lower bound in mm on the length of every valid route of task (a TaskSpec) on environment."""
    a = np.asarray(task.start.point, dtype=float)
    b = np.asarray(task.target.point, dtype=float)
    straight = float(np.linalg.norm(b - a))
    return max(straight, geodesic_bound(environment.table(task.diameter), a, b))
