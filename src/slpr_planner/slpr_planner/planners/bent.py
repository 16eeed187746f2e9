"""`bent`: a constant-curvature pipe (Table 2 of the paper) from a shortest path on free cells.

1. Shortest path from P_1 to P_{t-2} over the potential table's cells (26-neighbour graph,
   theta periodic, Dijkstra by scipy.sparse.csgraph, within growing bounds: `SEARCH_LIMITS`):
   cells in a repulsive zone are excluded, cells next to one cost `NEAR_PENALTY` times their
   length, which keeps the path a cell away from obstacles so the bends (which cut corners)
   keep clear.
2. String pulling: from each kept vertex jump to the furthest path vertex in line of sight
   (segment samples free of violations and of near-obstacle cells).
3. Bend points [P_s, P_1, kept..., P_{t-2}, P_t], made bendable (`make_bendable`): a port
   stub is lengthened along its port ray until the straight before its bend meets the
   `port-straight` rule, two bends closer than the `bend-spacing` rule's straight are merged
   where their outer legs meet.
4. The bent pipe (bent_pipe.bent_curve) is judged by the common evaluation. When step 3 fails
   or the pipe is judged invalid, step 3 is redone letting new legs pass next to obstacles,
   then with smaller bend radii down to the `bend-radius` rule's (`BentPlanner`).
"""
from __future__ import annotations

from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from slpr_planner.bent_pipe import BendGeometryError, bend_table, bent_curve, feed_lengths, \
    simplify_vertices
from slpr_planner.evaluation import judged_route
from slpr_planner.planners.base import NoValidRouteFound, PlannerConfigError, PlanningCancelled, \
    register_planner
from slpr_planner.ports import port_control_points
from slpr_planner.route import Route

NEAR_PENALTY = 4.0
PORT_FREEDOM_CELLS = 2.5  # cells around P_1 / P_{t-2} where near-obstacle cells are allowed
LEG_STRETCH = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0)  # stub lengths tried, x current
PREFERRED_RADIUS_D = 2.0  # default die radius, x pipe diameter
RADIUS_RATIO = 0.875  # each smaller die tried is at least this fraction of the previous one
SEARCH_LIMITS = (1.5, 3.0)  # shortest-path search bounds, x straight distance (then none)
WHOLE_GRAPH_SHARE = 0.25  # a bound's cells above this share of the grid: the whole graph is built


class CellGraph:
    """Free cells of a potential table as a graph; cell order is that of table.cell_centers()."""

    def __init__(self, table, free_near: list[np.ndarray]) -> None:
        self.centers = table.cell_centers()
        shape = tuple(table.shape)
        blocked = table.violations(self.centers).reshape(shape)
        near = _dilate(blocked) & ~blocked
        for point in free_near:
            near.ravel()[self._within(point, PORT_FREEDOM_CELLS * table.cell_size)] = False
        # built once for the many nearest-cell queries of `visible`; a sliding-midpoint tree
        # builds in half the time of a balanced one, with the same nearest distances (a sample
        # halfway between two centres may get the other one: either is nearest)
        self.tree = cKDTree(self.centers, balanced_tree=False, compact_nodes=False)
        self.blocked, self.near, self.table = blocked, near, table
        self.free_index = np.flatnonzero(~blocked.ravel())

    @cached_property
    def graph(self):
        """The graph of every free cell (`_edges`)."""
        return self._edges(~self.blocked)

    def _within(self, point: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the cells whose centre is within radius (mm) of point (brute force: a
        few such queries cost less than building a tree)."""
        return np.flatnonzero(np.sum((self.centers - point) ** 2, axis=1) <= radius ** 2)

    def _edges(self, free: np.ndarray):
        """CSR matrix of edge lengths (mm; x `NEAR_PENALTY` next to obstacles), one entry per
        pair of neighbouring cells that are both `free` (the grid's shape, bool; Dijkstra reads
        the matrix as undirected). Only the z and r layers that hold free cells are visited.

        Each of the 13 offsets (one of each +/- pair: the graph is undirected) pairs a block of
        the grid with the block shifted by it (theta rolled), so the free-free test, the centre
        distance and the penalty are computed on those blocks and only the kept edges are
        gathered (2-3x faster than gathering every cell pair by index, 0.1-0.2 s for the
        default scene's 19 mm table on 2 cores). The length is
        summed as np.linalg.norm sums (x, then y, then z) without its slow reduction over a
        length-3 axis, so the matrix, and every shortest path on it, is bit for bit that of a
        cell-pair-by-pair build (tests/test_bent_pipe.py checks it against one).
        """
        layers = [np.flatnonzero(free.any(axis=other)) for other in ((1, 2), (0, 2))]
        box = tuple(slice(int(kept[0]), int(kept[-1]) + 1) if kept.size else slice(0, 0) for kept in layers)
        whole = self.blocked.shape
        grids = [grid.reshape(whole)[box] for grid in
                 (np.arange(self.blocked.size), free, self.near,
                  *(np.ascontiguousarray(self.centers[:, i]) for i in range(3)))]
        shape = grids[0].shape
        rolled = {dt: [np.roll(grid, -dt, axis=2) for grid in grids] if dt else grids
                  for dt in (-1, 0, 1)}  # each theta shift once, not once per offset
        offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]
        rows, cols, costs = [], [], []
        for dz, dr, dt in offsets[14:]:
            src = (slice(max(0, -dz), shape[0] - max(0, dz)),
                   slice(max(0, -dr), shape[1] - max(0, dr)))
            dst = (slice(max(0, dz), shape[0] - max(0, -dz)),
                   slice(max(0, dr), shape[1] - max(0, -dr)))
            index, free_a, near_a, *axes_a = (grid[src] for grid in grids)
            shifted, free_b, near_b, *axes_b = (grid[dst] for grid in rolled[dt])
            keep = free_a & free_b
            rows.append(index[keep])
            cols.append(shifted[keep])
            squares = [(a[keep] - b[keep]) ** 2 for a, b in zip(axes_a, axes_b)]
            cost = np.sqrt(squares[0] + squares[1] + squares[2])
            costs.append(cost * np.where(near_a[keep] | near_b[keep], NEAR_PENALTY, 1.0))
        n = self.blocked.size
        return coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(n, n)).tocsr()

    def nearest_free(self, point: np.ndarray) -> int:
        """Index of the free cell whose centre is nearest point (on a tie, the lowest index)."""
        squares = np.sum((self.centers[self.free_index] - point) ** 2, axis=1)
        return int(self.free_index[np.argmin(squares)])

    def shortest_path(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Cell centres (K, 3) from the free cell nearest a to the one nearest b.

        Dijkstra stops at `limit` path lengths, growing from `SEARCH_LIMITS` times the straight
        distance (a lower bound: every edge costs at least its chord) to no limit: a path no
        longer than the limit is the shortest path, searched on the cells it can reach
        (`_graph_within`). On the default scene's 13 tasks 12 were found within the first bound,
        pipe-6 within the second."""
        source, goal = self.nearest_free(a), self.nearest_free(b)
        straight = float(np.linalg.norm(self.centers[goal] - self.centers[source]))
        for limit in (*(straight * factor for factor in SEARCH_LIMITS), np.inf):
            distances, predecessors = dijkstra(self._graph_within(source, goal, limit), directed=False,
                                               indices=source, return_predecessors=True, limit=limit)
            if np.isfinite(distances[goal]):
                break
        else:
            raise NoValidRouteFound("no free path of cells connects the start and target ports")
        path = [goal]
        while path[-1] != source:
            path.append(predecessors[path[-1]])
        return self.centers[path[::-1]]

    def _graph_within(self, source: int, goal: int, limit: float):
        """The graph of the free cells a path from source to goal no longer than limit (mm) can
        visit: those whose distances to both sum to at most it (an ellipsoid: every edge costs
        at least its chord), or of every free cell where they are over WHOLE_GRAPH_SHARE of the
        grid. The shortest path within the limit is the same on either. A short pipe's graph is
        a few layers of the grid: pipe-2 of the default scene found its path in 0.045 s, where
        building the whole graph takes 0.145 s."""
        if np.isinf(limit) or "graph" in self.__dict__:  # built already: it serves every bound
            return self.graph
        reach = (np.linalg.norm(self.centers - self.centers[source], axis=1)
                 + np.linalg.norm(self.centers - self.centers[goal], axis=1))
        within = (reach <= limit * (1.0 + 1e-9)).reshape(self.blocked.shape) & ~self.blocked
        if within.sum() > WHOLE_GRAPH_SHARE * within.size:
            return self.graph
        return self._edges(within)

    def visible(self, a: np.ndarray, ends: np.ndarray, keep_off_near: bool = True) -> np.ndarray:
        """For each end (K, 3): is the segment a -> end clear? (K,) bool.

        Clear means free of violations and, with keep_off_near, of near-obstacle cells too.
        """
        step = self.table.cell_size / 4
        counts = np.maximum(np.ceil(np.linalg.norm(ends - a, axis=1) / step).astype(int), 1)
        owner = np.repeat(np.arange(len(ends)), counts + 1)
        t = np.concatenate([np.linspace(0.0, 1.0, c + 1) for c in counts])
        samples = a + t[:, None] * (ends[owner] - a)
        bad = self.table.violations(samples)
        if keep_off_near:
            bad |= self.near.ravel()[self.tree.query(samples)[1]]
        return ~np.bincount(owner, weights=bad, minlength=len(ends)).astype(bool)


def _dilate(mask: np.ndarray) -> np.ndarray:
    """26-neighbour dilation by one cell; periodic along theta (axis 2), clipped elsewhere."""
    out = mask.copy()
    padded = np.pad(mask, ((1, 1), (1, 1), (0, 0)))
    for dz in (-1, 0, 1):
        for dr in (-1, 0, 1):
            shifted = padded[1 + dz:padded.shape[0] - 1 + dz, 1 + dr:padded.shape[1] - 1 + dr]
            for dt in (-1, 0, 1):
                out |= np.roll(shifted, dt, axis=2)
    return out


def string_pull(graph: CellGraph, path: np.ndarray) -> np.ndarray:
    """Few vertices of path (K, 3) joined by clear segments (first and last kept)."""
    kept, i = [0], 0
    while i < len(path) - 1:
        clear = graph.visible(path[i], path[i + 1:])
        clear[0] = True  # adjacent cells are always joined
        i = i + 1 + int(np.flatnonzero(clear).max())
        kept.append(i)
    return path[kept]


def _closest_points(p1, d1, p2, d2) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of the lines p1 + s d1 and p2 + t d2 (midpoint for parallel lines)."""
    w = p1 - p2
    a, b, c, d, e = d1 @ d1, d1 @ d2, d2 @ d2, d1 @ w, d2 @ w
    denominator = a * c - b * b
    if denominator < 1e-12 * a * c:
        middle = (p1 + p2) / 2
        return middle, middle
    return p1 + (b * e - c * d) / denominator * d1, p2 + (a * e - b * d) / denominator * d2


def _merge_candidates(vertices: np.ndarray, k: int) -> list[np.ndarray]:
    """Bend points that could replace bend points k and k+1 (best first).

    Where the neighbouring legs meet, else the middle of the short leg. A bend point next to a
    port (index 1 or m-1) stays on its port ray, in front of the port (so the pipe still leaves
    or enters along the port direction): where the legs meet, then at the stub lengths of
    `LEG_STRETCH` (the offset between two nearly parallel legs is then taken up by the long leg
    instead of a short jog).
    """
    m = len(vertices) - 1
    if k == 1 and k + 1 == m - 1:
        return []
    before, after = vertices[k] - vertices[k - 1], vertices[k + 2] - vertices[k + 1]
    on_before, on_after = _closest_points(vertices[k - 1], before, vertices[k + 1], after)
    if k == 1:
        return _on_port_ray(vertices, on_before, at_start=True)
    if k + 1 == m - 1:
        return _on_port_ray(vertices, on_after, at_start=False)
    return [(on_before + on_after) / 2, on_before, on_after, (vertices[k] + vertices[k + 1]) / 2]


def _on_port_ray(vertices: np.ndarray, meet: np.ndarray, at_start: bool) -> list[np.ndarray]:
    """Candidate bend points on the start (or target) port ray: meet (a point on the ray) if it
    is in front of the port, then the stub end moved out by each `LEG_STRETCH` factor."""
    port, stub_end = (vertices[0], vertices[1]) if at_start else (vertices[-1], vertices[-2])
    stub = stub_end - port
    stretched = [port + factor * stub for factor in LEG_STRETCH[1:]]
    return ([meet] if (meet - port) @ stub > 0 else []) + stretched


def _stretch_stub(vertices: np.ndarray, at_start: bool, radius: float, straight: float
                  ) -> np.ndarray | None:
    """Lengthen the start (or target) stub along its port ray until the straight before its
    bend is at least straight mm (or None)."""
    work = vertices if at_start else vertices[::-1]
    port, stub_end = work[0], work[1]
    direction = (stub_end - port) / np.linalg.norm(stub_end - port)
    length = np.linalg.norm(stub_end - port)
    for factor in LEG_STRETCH[1:]:
        trial = work.copy()
        trial[1] = port + factor * length * direction
        if feed_lengths(trial[:3], radius)[0] >= straight:
            return trial if at_start else trial[::-1]
    return None


def _square_turn(vertices: np.ndarray, at_start: bool) -> np.ndarray:
    """Insert a bend point after the stub so the path turns square off the port ray.

    With stub end Y, port direction d and next bend point W: Q = W - ((W - Y).d) d, so Y -> Q
    is perpendicular to the port direction and Q -> W parallel to it (two bends of 90 degrees
    instead of one that folds back).
    """
    work = vertices if at_start else vertices[::-1]
    y, w = work[1], work[2]
    d = (y - work[0]) / np.linalg.norm(y - work[0])
    q = w - ((w - y) @ d) * d
    out = np.vstack([work[:2], q, work[2:]])
    return out if at_start else out[::-1]


def spare_lengths(vertices: np.ndarray, radius: float, straight: float, spacing: float
                  ) -> np.ndarray:
    """Straight left on each leg beyond what the rules ask, (M - 1,) mm: the port legs need
    straight mm before their bend, inner legs spacing mm between two bends."""
    required = np.full(len(vertices) - 1, spacing)
    required[[0, -1]] = straight
    return feed_lengths(vertices, radius) - required


def make_bendable(vertices: np.ndarray, radius: float, graph: CellGraph,
                  keep_off_near: bool = True, straight: float = 0.0, spacing: float = 0.0
                  ) -> np.ndarray:
    """Bend points whose legs are all long enough for bends of radius (mm), with at least
    straight mm on the port legs and spacing mm between bends.

    A too-short port stub is lengthened along its port ray, or, when its bend folds back too
    far for that, the path turns square off the ray (`_square_turn`); a too-short inner leg is
    merged into one bend point where the neighbouring legs meet (`_merge_candidates`; taken only
    if its legs are less short than the leg it replaces, so a merge never folds the pipe back).
    Every new leg must be in line of sight (`CellGraph.visible` with keep_off_near);
    BendGeometryError when nothing works.
    """

    def clear(a: np.ndarray, b: np.ndarray) -> bool:
        return bool(graph.visible(a, b[None], keep_off_near)[0])

    squared: set[bool] = set()
    for _ in range(4 * len(vertices) + 4):
        vertices = simplify_vertices(vertices)
        feeds = spare_lengths(vertices, radius, straight, spacing)
        k = int(np.argmin(feeds))
        if feeds[k] >= 0:
            return vertices
        if k in (0, len(feeds) - 1):
            at_start = k == 0
            stretched = _stretch_stub(vertices, at_start, radius, straight)
            if stretched is None and at_start not in squared:
                squared.add(at_start)
                stretched = _square_turn(vertices, at_start)
                j = 1 if at_start else len(stretched) - 3
                if not clear(stretched[j], stretched[j + 1]) or \
                        not clear(stretched[j + 1], stretched[j + 2]):
                    stretched = None
            if stretched is None:
                raise BendGeometryError(f"the {'start' if at_start else 'target'} stub cannot "
                                        f"be made long enough for its first bend")
            vertices = stretched
            continue
        for point in _merge_candidates(vertices, k):
            merged = np.vstack([vertices[:k], point, vertices[k + 2:]])
            new_legs = np.linalg.norm(np.diff(merged[k - 1:k + 2], axis=0), axis=1)
            improves = new_legs.min() > 1e-9 and \
                spare_lengths(merged, radius, straight, spacing)[k - 1:k + 1].min() > feeds[k]
            if improves and clear(vertices[k - 1], point) and clear(point, vertices[k + 2]):
                vertices = merged
                break
        else:
            raise BendGeometryError(f"leg {k} is {-feeds[k]:.1f} mm too short for its bends "
                                    f"and its neighbours cannot be joined in free space")
    raise BendGeometryError("could not make every leg long enough for its bends")


class BentPlanner:
    """Constant-curvature pipe; bend radii in mm.

    bend_radius is the die radius tried first (default 2 x diameter). When no pipe of that
    radius fits, smaller dies down to min_bend_radius are tried (default: the scene's
    `bend-radius` rule, so a die the rule forbids is never tried; pass
    min_bend_radius=bend_radius to allow only one die). At each radius the bend points first keep a cell off obstacles, then may
    pass next to them (the judgement of the finished pipe decides). The radius used is in
    extras["bend_radius_mm"] and the route's min_bend_radius.
    """

    name = "bent"

    def __init__(self, bend_radius: float | None = None, min_bend_radius: float | None = None,
                 seed: int | None = None) -> None:
        """seed is accepted for a uniform CLI and unused: the method is deterministic."""
        for key, value in (("bend_radius", bend_radius), ("min_bend_radius", min_bend_radius)):
            if value is not None and not value > 0:
                raise PlannerConfigError(f"bent: {key} must be > 0 mm, got {value}")
        self.bend_radius = bend_radius
        self.min_bend_radius = min_bend_radius

    def radii(self, diameter: float, rule_radius: float) -> list[float]:
        """Die radii to try (mm): the preferred one (default the larger of 2 D and the rule's),
        then geometric steps of at most `RADIUS_RATIO` down to the smallest (default the rule's
        `bend-radius`)."""
        preferred = self.bend_radius or max(PREFERRED_RADIUS_D * diameter, rule_radius)
        smallest = min(self.min_bend_radius or rule_radius or preferred, preferred)  # rule 0: one die
        steps = int(np.ceil(np.log(smallest / preferred) / np.log(RADIUS_RATIO) - 1e-9))
        return [float(r) for r in np.geomspace(preferred, smallest, steps + 1)]

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        rules = environment.manufacturing(task)
        start_stub, end_stub = port_control_points(task, rules.port_straight_mm)
        entry, exit_ = start_stub[-1], end_stub[0]
        table = environment.table(task.diameter)
        if progress:
            progress("building the cell graph", 0.0)
        graph = CellGraph(table, [entry, exit_])
        if cancel_checker():
            raise PlanningCancelled("cancelled before the shortest-path search")
        if progress:
            progress("shortest path on free cells", 0.4)
        path = graph.shortest_path(entry, exit_)
        inner = string_pull(graph, np.vstack([entry, path, exit_]))[1:-1]
        if len(inner) == 0:
            inner = ((entry + exit_) / 2)[None]
        polyline = np.vstack([start_stub[0], entry, inner, exit_, end_stub[-1]])
        return self._bend(polyline, graph, task, environment, rules, cancel_checker, progress)

    def _bend(self, polyline: np.ndarray, graph: CellGraph, task, environment, rules,
              cancel_checker, progress) -> Route:
        """The first valid bent pipe along polyline (M, 3) over the radii and visibility modes;
        else the judged pipe of the preferred radius, or NoValidRouteFound if none could bend."""
        radii = self.radii(task.diameter, rules.min_bend_radius_mm)
        first_judged, failures = None, {}  # radius -> why its last try failed
        for radius in radii:
            for keep_off_near in (True, False):
                if cancel_checker():
                    raise PlanningCancelled("cancelled while fitting bends")
                if progress:
                    progress(f"fitting bends of radius {radius:.1f} mm", 0.7)
                try:
                    vertices = make_bendable(polyline, radius, graph, keep_off_near,
                                             rules.port_straight_mm, rules.bend_spacing_mm)
                    curve = bent_curve(vertices, radius)
                except BendGeometryError as exc:
                    failures[radius] = str(exc)
                    continue
                bends, _ = bend_table(vertices, radius)
                route = judged_route(environment, task, curve, self.name,
                                     free_control_points=len(bends))
                route.extras.update(bend_table=bends, bend_radius_mm=radius)
                if route.success:
                    return route
                failures[radius] = route.message
                first_judged = first_judged or route
        tried = f"{radii[0]:.1f} mm" if len(radii) == 1 else \
            f"{radii[0]:.1f} mm down to {radii[-1]:.1f} mm"
        ends = dict.fromkeys([radii[0], radii[-1]])  # the preferred and the smallest radius
        why = "; ".join(f"at {r:.1f} mm: {failures[r]}" for r in ends)
        if first_judged is None:
            raise NoValidRouteFound(
                f"no bent pipe meets the rules {rules.bend_radius_rule} (radius {tried}), "
                f"{rules.port_straight_rule} ({rules.port_straight_mm:.0f} mm) and "
                f"{rules.bend_spacing_rule} ({rules.bend_spacing_mm:.0f} mm) along the path ({why})")
        first_judged.message = f"no bent pipe of bend radius {tried} is valid ({why})"
        return first_judged


register_planner("bent", BentPlanner)
