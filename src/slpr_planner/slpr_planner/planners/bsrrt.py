"""`bsrrt`: B-spline RRT* (Feng, Hu, Zhao and Feng, "Smooth path planning under maximum curvature
constraints for autonomous underwater vehicles based on rapidly-exploring random tree star with
B-spline curves", EAAI 133, 2024), adapted as in Section 5.3 of the SLPR paper: cubic instead of
quadratic B-splines, in 3D, on the potential table.

The tree's nodes are control points. The fixed P_s and P_0 sit above the root P_1; a node's
branch [P_s, P_0, P_1, q_1, ..., q_m] is the control polygon of a start-clamped uniform cubic
(nurbs.OpenRoute), and adding q_m adds one spline segment that depends on q_{m-3..m} only. So:
- cost(node) = cost(parent) + length of the node's own segment (sampled polyline,
  `SEGMENT_SAMPLES` parameter samples; exact to well under 0.1 %);
- a candidate is valid when its segment's samples are outside every repulsive zone
  (table.violations): only the newly affected segment is checked;
- parent reselection: the new node takes the near node giving the cheapest valid segment;
  rewiring: a near node x moves under the new node when that makes x cheaper, keeps its
  children and grandchildren no dearer (their segments change too) and all three levels valid;
- expanded candidate strategy: each steered point comes with `candidates` - 1 random
  alternatives within half a step; the candidate with the least cost-to-come plus distance
  to P_{t-2} wins; goal bias: with probability `goal_bias` the sample is P_{t-2};
- goal connection: a node within `connect_steps` steps of P_{t-2} closes the route with
  P_{t-2}, P_{t-1}, P_t (the three closing segments, batched_env.segment_basis), kept when the
  closing is valid. The cheapest closed route whose shared judgement succeeds is returned.
Deviations: samples are drawn in a focus region of the layout space (the ports' z range and the
shorter arc between them, widened by a quarter of their distance plus two steps) instead of the
whole annulus; the step is |P_1 - P_{t-2}| / 6 clipped to [2 diameters, 120 mm] unless given.
"""
from __future__ import annotations

import time

import numpy as np

from slpr_planner.evaluation import judged_route
from slpr_planner.planners.base import (NoValidRouteFound, PlannerTimedOut, PlanningCancelled,
                                        register_planner)
from slpr_planner.ports import STUB_POINTS, port_control_points, route_curve
from slpr_planner.rl.batched_env import segment_basis
from slpr_planner.route import Route

SEGMENT_SAMPLES = 32
MAX_STEP_MM = 120.0  # with SEGMENT_SAMPLES, keeps validity samples <= ~4 mm apart
ROOT = STUB_POINTS - 1  # nodes 0..ROOT are the start stub (ports.py); the root is its last point


class SegmentOracle:
    """Batched cubic segments: samples, polyline lengths and validity on the potential table."""

    def __init__(self, table) -> None:
        self.table = table

    def evaluate(self, controls: np.ndarray, start_keys: np.ndarray, end_keys=None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """controls (C, 4, 3), start_keys (C,) ints in 0..3, end_keys (C,) or None (open end)
        -> (lengths (C,) mm, valid (C,) bool)."""
        samples = np.empty((len(controls), SEGMENT_SAMPLES, 3))
        ends = [None] * len(controls) if end_keys is None else list(end_keys)
        for key in set(zip(np.asarray(start_keys).tolist(), ends)):
            rows = np.flatnonzero((np.asarray(start_keys) == key[0]) &
                                  np.array([e == key[1] for e in ends]))
            basis = segment_basis(key[0], key[1], SEGMENT_SAMPLES)
            samples[rows] = np.einsum("kj,cjd->ckd", basis, controls[rows])
        lengths = np.linalg.norm(np.diff(samples, axis=1), axis=2).sum(axis=1)
        bad = self.table.violations(samples.reshape(-1, 3)).reshape(len(controls), -1)
        return lengths, ~bad.any(axis=1)


class Tree:
    """Control-point tree with the start stub's points chained above the root (indices 0..ROOT)."""

    def __init__(self, start_stub: np.ndarray, capacity: int) -> None:
        self.points = np.zeros((capacity + STUB_POINTS, 3))
        self.points[:STUB_POINTS] = start_stub
        self.parent = np.full(capacity + STUB_POINTS, -1, dtype=np.int64)
        self.parent[1:STUB_POINTS] = np.arange(STUB_POINTS - 1)
        self.depth = np.zeros(capacity + STUB_POINTS, dtype=np.int64)  # free points on the branch
        self.cost = np.zeros(capacity + STUB_POINTS)
        self.segment = np.zeros(capacity + STUB_POINTS)
        self.children: list[list[int]] = [[i + 1] for i in range(STUB_POINTS - 1)] + [[]]
        self.size = STUB_POINTS

    def add(self, point, parent: int, segment: float) -> int:
        i = self.size
        self.points[i], self.parent[i], self.segment[i] = point, parent, segment
        self.depth[i] = self.depth[parent] + 1
        self.cost[i] = self.cost[parent] + segment
        self.children[parent].append(i)
        self.children.append([])
        self.size += 1
        return i

    def last_points(self, node: int, count: int) -> np.ndarray:
        """The last `count` control points of node's branch, oldest first, (count, 3)."""
        chain = [node]
        while len(chain) < count:
            chain.append(int(self.parent[chain[-1]]))
        return self.points[chain[::-1]]

    def branch(self, node: int) -> np.ndarray:
        """Free control points q_1..q_m of node's branch, (m, 3)."""
        chain = []
        while node != ROOT:
            chain.append(node)
            node = int(self.parent[node])
        return self.points[chain[::-1]]

    def ancestors(self, node: int) -> set[int]:
        out = set()
        while node >= 0:
            out.add(node)
            node = int(self.parent[node])
        return out

    def reparent(self, node: int, parent: int, segments: dict[int, float]) -> None:
        """Move node under parent; segments: new own-segment lengths of the changed nodes."""
        self.children[int(self.parent[node])].remove(node)
        self.children[parent].append(node)
        self.parent[node] = parent
        for i, length in segments.items():
            self.segment[i] = length
        stack = [node]
        while stack:
            i = stack.pop()
            self.depth[i] = self.depth[self.parent[i]] + 1
            self.cost[i] = self.cost[self.parent[i]] + self.segment[i]
            stack.extend(self.children[i])


def start_key(depth) -> np.ndarray:
    """segment_basis start key of the segment whose last control point is at depth m (>= 1):
    that segment starts at control point m + STUB_POINTS - 4."""
    return np.minimum(np.asarray(depth) + STUB_POINTS - 4, 3)


class BsrrtPlanner:
    """Options: budget_s (30 s wall clock), iterations (20000), step_mm (None: automatic),
    candidates (6), goal_bias (0.1), near (12 nearest nodes for reselection and rewiring),
    connect_steps (3), seed."""

    name = "bsrrt"

    def __init__(self, budget_s: float = 30.0, iterations: int = 20000,
                 step_mm: float | None = None, candidates: int = 6, goal_bias: float = 0.1,
                 near: int = 12, connect_steps: float = 3.0, seed: int = 0) -> None:
        self.budget_s, self.iterations, self.step_mm = budget_s, iterations, step_mm
        self.candidates, self.goal_bias, self.near = candidates, goal_bias, near
        self.connect_steps, self.seed = connect_steps, seed

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        started = time.perf_counter()
        rng = np.random.default_rng(self.seed)
        straight = environment.manufacturing(task).port_straight_mm
        start_stub, end_stub = port_control_points(task, straight)
        goal = end_stub[0]
        oracle = SegmentOracle(environment.table(task.diameter))
        distance = float(np.linalg.norm(goal - start_stub[-1]))
        step = self.step_mm or float(np.clip(distance / 6, 2 * task.diameter, MAX_STEP_MM))
        sampler = FocusSampler(environment.layout, start_stub[-1], goal, distance / 4 + 2 * step)
        tree = Tree(start_stub, self.iterations)
        closings: dict[int, float] = {}
        shortest = float(np.linalg.norm(np.asarray(task.target.point, float) -
                                        np.asarray(task.start.point, float)))

        def try_close(nodes: list[int]) -> None:
            controls, keys, ends, owners = [], [], [], []
            for node in nodes:
                chain = np.vstack([tree.last_points(node, 3), end_stub])
                m = int(tree.depth[node])
                for k in range(STUB_POINTS):  # one closing segment per end stub point
                    controls.append(chain[k:k + 4])
                    keys.append(int(start_key(m + k + 1)))
                    ends.append(STUB_POINTS - 1 - k)
                    owners.append(node)
            lengths, valid = oracle.evaluate(np.array(controls), np.array(keys), np.minimum(ends, 3))
            n = STUB_POINTS
            for i, node in enumerate(nodes):
                if valid[n * i:n * i + n].all():
                    closings[node] = float(lengths[n * i:n * i + n].sum())

        try_close([ROOT])
        done = 0
        timed_out = False
        for done in range(1, self.iterations + 1):
            if self._good_enough(tree, closings, shortest):
                break
            if time.perf_counter() - started > self.budget_s:
                timed_out = True
                break
            if cancel_checker():
                raise PlanningCancelled(f"routing of {task.id} cancelled")
            target = goal if rng.random() < self.goal_bias else sampler.sample(rng)
            node = self._extend(tree, oracle, target, goal, step, rng)
            if node is None:
                continue
            if self._rewire(tree, oracle, node) and closings:
                stale = list(closings)  # a rewired branch may end in a closing node
                closings.clear()
                try_close(stale)
            if np.linalg.norm(tree.points[node] - goal) <= self.connect_steps * step:
                try_close([node])
            if progress is not None and done % 100 == 0:
                best = min((tree.cost[n] + c for n, c in closings.items()), default=np.inf)
                progress(f"iteration {done}, {tree.size - STUB_POINTS} nodes, best {best:.0f} mm",
                         min(done / self.iterations,
                             (time.perf_counter() - started) / self.budget_s))
        return self._best_route(task, environment, tree, closings, timed_out, done)

    @staticmethod
    def _good_enough(tree, closings, shortest: float) -> bool:
        """A closed route as short as the straight port-to-port distance cannot be improved."""
        return any(tree.cost[n] + c <= shortest * (1 + 1e-3) for n, c in closings.items())

    def _extend(self, tree: Tree, oracle: SegmentOracle, target, goal, step: float, rng
                ) -> int | None:
        """Steer toward target from the nearest node, pick the best valid (candidate, parent)."""
        nodes = np.arange(ROOT, tree.size)
        gaps = np.linalg.norm(tree.points[nodes] - target, axis=1)
        nearest = nodes[int(np.argmin(gaps))]
        direction = target - tree.points[nearest]
        length = np.linalg.norm(direction)
        if length < 1e-6:
            return None
        steered = tree.points[nearest] + direction * min(step, length) / length
        offsets = rng.normal(size=(self.candidates - 1, 3))
        offsets *= (0.5 * step * rng.random((self.candidates - 1, 1)) ** (1 / 3) /
                    np.linalg.norm(offsets, axis=1, keepdims=True))
        candidates = np.vstack([steered, steered + offsets])
        near = nodes[np.argsort(np.linalg.norm(tree.points[nodes] - steered, axis=1))[:self.near]]
        pairs_c = np.repeat(np.arange(len(candidates)), len(near))
        pairs_p = np.tile(near, len(candidates))
        controls = np.stack([np.vstack([tree.last_points(int(p), 3), candidates[c]])
                             for c, p in zip(pairs_c, pairs_p)])
        lengths, valid = oracle.evaluate(controls, start_key(tree.depth[pairs_p] + 1))
        if not valid.any():
            return None
        come = tree.cost[pairs_p] + lengths
        score = np.where(valid, come + np.linalg.norm(candidates[pairs_c] - goal, axis=1), np.inf)
        best = int(np.argmin(score))
        return tree.add(candidates[pairs_c[best]], int(pairs_p[best]), float(lengths[best]))

    def _rewire(self, tree: Tree, oracle: SegmentOracle, new: int) -> bool:
        """Move near nodes under the new node where that is cheaper and stays valid; any moved?"""
        nodes = np.arange(ROOT + 1, tree.size - 1)
        moved = False
        gaps = np.linalg.norm(tree.points[nodes] - tree.points[new], axis=1)
        blocked = tree.ancestors(new)
        for x in nodes[np.argsort(gaps)[:self.near]]:
            x = int(x)
            if x in blocked or tree.parent[x] == new:
                continue
            affected = [x] + tree.children[x] + [g for c in tree.children[x]
                                                 for g in tree.children[c]]
            # the branch as it would be: [..., parent^2(new), parent(new), new, x, child, grandchild]
            head = tree.last_points(new, 3)
            controls, keys = [], []
            for i in affected:
                path = [i]
                while path[-1] != x:
                    path.append(int(tree.parent[path[-1]]))
                chain = np.vstack([head, tree.points[path[::-1]]])
                controls.append(chain[-4:])
                keys.append(int(start_key(int(tree.depth[new]) + len(path))))
            lengths, valid = oracle.evaluate(np.array(controls), np.array(keys))
            if not valid.all():
                continue
            new_cost = {new: tree.cost[new]}
            for i, length in zip(affected, lengths):  # parents come before their children
                new_cost[i] = new_cost[new if i == x else int(tree.parent[i])] + length
            if new_cost[x] >= tree.cost[x] - 1e-9 or \
                    any(new_cost[i] > tree.cost[i] + 1e-9 for i in affected):
                continue
            tree.reparent(x, new, dict(zip(affected, lengths.tolist())))
            moved = True
        return moved

    def _best_route(self, task, environment, tree, closings, timed_out, done) -> Route:
        ranked = sorted(closings, key=lambda n: tree.cost[n] + closings[n])
        straight = environment.manufacturing(task).port_straight_mm
        message = ""
        for node in ranked[:5]:
            route = judged_route(environment, task, route_curve(task, tree.branch(node), straight_mm=straight),
                                 self.name)
            if route.success:
                return route
            message = route.message
        tail = f"; the best closed route: {message}" if message else ""
        if timed_out:
            raise PlannerTimedOut(f"the {self.budget_s:.0f} s budget ran out after {done} "
                                  f"iterations ({tree.size - STUB_POINTS} nodes) without a valid "
                                  f"route{tail}")
        raise NoValidRouteFound(f"{done} iterations ({tree.size - STUB_POINTS} nodes) found no valid "
                                f"route{tail}")


class FocusSampler:
    """Uniform samples of the layout space within the ports' z range and the shorter arc
    between them, both widened by margin mm."""

    def __init__(self, layout, a: np.ndarray, b: np.ndarray, margin: float) -> None:
        self.layout = layout
        self.z = (max(layout.z_min, min(a[2], b[2]) - margin),
                  min(layout.z_max, max(a[2], b[2]) + margin))
        ta, tb = np.arctan2(a[1], a[0]), np.arctan2(b[1], b[0])
        turn = np.angle(np.exp(1j * (tb - ta)))
        widen = margin / layout.rho_min
        if abs(turn) + 2 * widen >= 2 * np.pi:
            self.theta = (-np.pi, np.pi)
        else:
            self.theta = (min(ta, ta + turn) - widen, max(ta, ta + turn) + widen)

    def sample(self, rng) -> np.ndarray:
        z = rng.uniform(*self.z)
        inner, outer = self.layout.casing_radius(z), self.layout.nacelle_radius(z)
        rho = np.sqrt(rng.uniform(inner ** 2, outer ** 2))  # uniform over the annulus area
        theta = rng.uniform(*self.theta)
        return np.array([rho * np.cos(theta), rho * np.sin(theta), z])


register_planner("bsrrt", BsrrtPlanner)
