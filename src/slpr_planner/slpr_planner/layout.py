"""Route every task of a scene as one layout: each routed pipe is an obstacle for the pipes after it.

Plain Python (no ROS), millimetres. The environment is the one place that holds the layout: each
successful route is registered there as the pipe EC `pipe:<task id>` (rule target `pipes`), so
every later route keeps the `pipes` rule's gap from it, and a task's own pipe is lifted while that
task is planned or judged. Validity is the shared judgement of every method (`route.success`, from
`evaluation.judged_route`); this module only decides the order, registers pipes and rips them up.

Routing order (`default_order`): larger diameter first, then longer port-to-port distance first.
A larger pipe needs a larger bend radius (2 D) and more room, so it has the fewest ways through the
annulus and small, flexible pipes fit around it more easily than the other way round. A long pipe
crosses much of the annulus: once the space is fragmented by other pipes its detours add up and it
is the likeliest to be cut off, whereas a short pipe between nearby ports finds a local detour. An
explicit order puts the listed tasks first, in that order, and the rest after them in the default
order. A fresh layout (`straight_tasks`) routes before the default order the tasks whose straight
tube (the port stubs joined with no free control point) is valid among the obstacles: such a task
has one shortest route and no freedom, and a pipe laid across its line first forces it into a
detour or a rip-up (on the default engine pipe-13's 1141 mm route took pipe-9's straight line, and
the layout ripped it up and routed it again), while a long pipe goes round a straight tube for a
few millimetres.

Port straights: `route_layout` first reserves every task's port straights in the environment
(`EngineEnvironment.reserve_port_straights`; the service mirrors the env_server's): each is an EC
of the `pipes` rules for every other task, in the tables and the exact check, and a task's own are
lifted with its pipe while it is planned or judged. Every route of a task runs along its
straights, so a pipe laid across one could never stay in the finished layout: on the default
engine pipe-11's short route passed through pipe-5's target straight, and the probe, rip-up and
re-routes that followed were about 100 s of a per-pipe layout. The probe keeps the other tasks'
straights: no rip-up moves them.

Quick tries: a router with one (`Router.quick_try`: the engine model's rollouts and polish without
the slow fine-tune, training alone and fallback method) plans each task quickly first. When that
fails, the probe below decides what comes next: pipes block the task (rip-up moves them, in about
a second a plan, where the slow chain would spend up to half a minute going around them), nothing
blocks it (the probe's route is taken when it holds, else the task is planned in full), or obstacles
alone do (no plan can help). A ripped-up pipe whose quick re-route fails is planned in full (it
must go around the task that took its room), and so is a task that rip-up leaves blocked, at the end.

Rip-up and re-route: a task that finds no valid route is planned once more on the environment with
every other pipe lifted (its *probe*). No valid probe: obstacles alone block it, and no rip-up can
help. Otherwise its blockers are the registered pipes the probe comes within the pipes gap plus one
cell diagonal of (`blocker_reach`: the table that guides the planners is evaluated at cell centres,
so a pipe that close can still close the probe's cells to the planner); they are removed, the task
is routed, then the blockers are re-routed around it in layout order. A pipe that still
fails is retried in the next round, up to `max_rounds`; what still fails is reported as a
`Conflict` naming the pipes that block it.

Several planners (`route_claimed`): each routes the tasks it claims from the env_server's layout
queue, one at a time, on the environment as it is then (every planner's registered pipes). A task
that finds no valid route is ripped up as above, except that its blockers may be pipes of tasks
another planner holds: `take` first hands those tasks over to this planner (the queue's owner
decides), and a blocker it cannot take stays where it is.

A goal (`make_room`): a task planned on its own that pipes block is ripped up the same way, its
blockers being the pipes of the tasks the caller holds. The goal itself is never ripped up for one
of them, and the port straights of the held tasks that the scene does not reserve (other goals)
are held for the rip-up.

After a design change, `recheck_layout` judges every route again on the new environment, in order,
and re-routes the invalid ones (rip-up as above). A pipe that moved may leave room for the pipes
that ran next to it: each pipe within `NEIGHBOUR_REACH_MM` of a moved pipe's old centreline is
planned again once, and its new route is kept only when it is valid and shorter.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from itertools import combinations
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import own_ids, pipe_id, pipes_gap, straights_id
from slpr_env_server.scene import TaskSpec
from slpr_planner.evaluation import judged_route
from slpr_planner.planners import accepts, get_planner, run_planner
from slpr_planner.ports import straight_tube
from slpr_planner.route import Route
from slpr_planner.validity import COARSE_EVERY, check_route

CENTRELINE_STEP_MM = 5.0  # registered centreline spacing: chord error 0.08 mm on a 38 mm bend
CLEARANCE_STEP_MM = 1.0  # centreline samples for pipe-to-pipe clearances (errs high by < 1 mm)
GAP_TOLERANCE_MM = 0.1  # the judgement measures against the registered 5 mm polyline, not the curve
DEFAULT_MAX_ROUNDS = 3
NEIGHBOUR_REACH_MM = 50.0  # a pipe this close (wall to wall) to a moved pipe may get shorter
SHORTER_BY_MM = 1.0  # a neighbour's new route must be at least this much shorter to replace it


class LayoutError(ValueError):
    """A layout request that cannot be honoured (an unknown or repeated task id in the order)."""


class Router(Protocol):
    """Routes one task on the environment as it is now (registered pipes included).

    quick_try: whether a quick plan (`quick=True`) can fail where a full plan would not."""

    method: str
    quick_try: bool

    def __call__(self, task: TaskSpec, environment: EngineEnvironment, *, quick: bool = False) -> Route: ...


@dataclass
class PlannerRouter:
    """A Router over the planner registry: a fresh `get_planner(method, **options)` per route; a
    quick plan turns off the method's `fallbacks` (a method without them has no quick try)."""

    method: str = "bent"
    options: dict = field(default_factory=dict)
    scenario: str | None = None

    @property
    def quick_try(self) -> bool:
        return accepts(self.method, "fallbacks") and self.options.get("fallbacks", True)

    def __call__(self, task: TaskSpec, environment: EngineEnvironment, *, quick: bool = False) -> Route:
        options = {**self.options, **({"fallbacks": False} if quick and self.quick_try else {})}
        planner = get_planner(self.method, **options)
        return run_planner(planner, task, environment, scenario=self.scenario)


@dataclass
class LayoutProgress:
    """One routing step: task `index` of `total` (its place in the order, 1-based).
    stage: layout, probe (planned with the other pipes lifted), rip-up, re-route, recheck,
    shorter or full (planned in full after rip-up left it blocked); route is None when the step
    starts and the result when it ends."""

    index: int
    total: int
    task: str
    stage: str
    route: Route | None = None


ProgressCallback = Callable[[LayoutProgress], None]


@dataclass
class PipePair:
    """Two routed pipes (task ids) and their wall-to-wall clearance (mm)."""

    first: str
    second: str
    clearance: float


@dataclass
class Conflict:
    """A task left without a valid route; blocking: task ids of the pipes its probe clashes with
    (empty: obstacles alone block it)."""

    task: str
    blocking: list[str]
    message: str


@dataclass
class TaskVerdict:
    """A task's outcome in the layout. time_s: wall time of all its planning (probes included);
    closest pipe: the nearest other routed pipe on the final centrelines, wall to wall (mm)."""

    task: str
    success: bool
    message: str
    failed_rules: list[str]
    length: float | None
    attempts: int
    time_s: float
    closest_pipe: str | None = None
    closest_pipe_clearance: float | None = None


@dataclass
class LayoutResult:
    """A routed layout. routes and verdicts follow `order`; pipe_gap is the scene's `pipes` gap
    (mm); rounds: rip-up rounds used; wall_s: total wall time (s)."""

    scene: str
    method: str
    order: list[str]
    routes: dict[str, Route]
    verdicts: list[TaskVerdict]
    closest_pair: PipePair | None
    pipe_gap: float
    rounds: int
    conflicts: list[Conflict]
    wall_s: float

    @property
    def success(self) -> bool:
        """Every route valid, and no two centrelines measurably closer than the pipes gap."""
        gap_held = (self.closest_pair is None
                    or self.closest_pair.clearance >= self.pipe_gap - GAP_TOLERANCE_MM)
        return gap_held and all(v.success for v in self.verdicts)

    def to_dict(self) -> dict:
        """layout.json: everything but the routes (each goes to its own route JSON)."""
        return {"scene": self.scene, "method": self.method, "success": self.success,
                "order": self.order, "verdicts": [asdict(v) for v in self.verdicts],
                "closest_pair": None if self.closest_pair is None else asdict(self.closest_pair),
                "pipe_gap": self.pipe_gap, "rounds": self.rounds,
                "conflicts": [asdict(c) for c in self.conflicts], "wall_s": self.wall_s}


    def report(self) -> str:
        """The layout as a table a person reads: per task its verdict, length, tightest bend,
        closest other pipe, attempts and time; then the closest pair, conflicts and a summary."""
        lines = [f"{'task':<12} {'D mm':>5} {'verdict':<8} {'length mm':>9} {'bend/D':>6} "
                 f"{'closest pipe (mm)':<24} {'attempts':>8} {'time s':>6}"]
        for v in self.verdicts:
            route = self.routes.get(v.task)
            metrics = route.metrics if route is not None else None
            bend = metrics.min_bend_radius_d if metrics else None
            closest = "-" if v.closest_pipe is None else f"{v.closest_pipe} {v.closest_pipe_clearance:.1f}"
            diameter = f"{route.diameter:5.1f}" if route is not None else "    -"
            lines.append(f"{v.task:<12} {diameter} {'valid' if v.success else 'FAILED':<8} "
                         f"{'-' if v.length is None else f'{v.length:.1f}':>9} "
                         f"{'-' if bend is None else f'{bend:.2f}':>6} {closest:<24} {v.attempts:>8} "
                         f"{v.time_s:>6.1f}" + ("" if v.success else f"  {', '.join(v.failed_rules) or v.message}"))
        if self.closest_pair is not None:
            pair = self.closest_pair
            lines.append(f"closest pipes: {pair.first} and {pair.second}, {pair.clearance:.1f} mm wall to "
                         f"wall (pipes gap {self.pipe_gap:.1f} mm)")
        lines += [f"conflict: {c.task}: {c.message}" for c in self.conflicts]
        lines.append(f"{sum(v.success for v in self.verdicts)}/{len(self.verdicts)} valid, {self.rounds} "
                     f"rip-up rounds, {self.wall_s:.1f} s, layout {'valid' if self.success else 'NOT valid'}")
        return "\n".join(lines)


def default_order(tasks: Sequence[TaskSpec]) -> list[str]:
    """Task ids, larger diameter first, then longer port-to-port distance (ties: scene order)."""
    def key(task: TaskSpec) -> tuple[float, float]:
        distance = np.linalg.norm(np.subtract(task.target.point, task.start.point))
        return -task.diameter, -float(distance)

    return [task.id for task in sorted(tasks, key=key)]


def straight_tasks(environment: EngineEnvironment, tasks: Sequence[TaskSpec]) -> list[str]:
    """The tasks (ids, in the default order) whose straight tube is valid on environment with no
    pipe of these tasks registered: routed first by a fresh layout (module docs)."""
    with environment.lifted([pipe_id(task.id) for task in tasks]):
        straight = {task.id for task in tasks if check_route(environment, task, straight_tube(task, environment)).valid}
    return [task_id for task_id in default_order(tasks) if task_id in straight]


def routing_order(tasks: Sequence[TaskSpec], order: Sequence[str] | None = None) -> list[str]:
    """The listed task ids first, in the given order, then the others in the default order."""
    known = {task.id for task in tasks}
    listed = list(order or [])
    for task_id in listed:
        if task_id not in known:
            raise LayoutError(f"no task {task_id!r} to order; known: {', '.join(sorted(known))}")
    if len(set(listed)) != len(listed):
        raise LayoutError(f"the order names a task twice: {', '.join(listed)}")
    return listed + [t for t in default_order(tasks) if t not in listed]


def pipe_gap(environment: EngineEnvironment) -> float:
    """The gap (mm) the scene's repulsive `pipes` rules ask between pipe walls (0 without one)."""
    return pipes_gap(environment.scene.rules)


def blocker_reach(environment: EngineEnvironment, diameter: float) -> float:
    """Wall-to-wall distance (mm) within which a pipe may block a route of diameter mm on the
    potential table: the pipes gap plus the diagonal of the table's widest cell (a point is up to
    half a diagonal from its cell centre, and a conservative zone is widened by another half)."""
    cell = environment.table(diameter).cell_size
    layout = environment.layout
    widest_arc = cell * layout.rho_max / layout.rho_min
    return pipe_gap(environment) + float(np.sqrt(2.0 * cell * cell + widest_arc * widest_arc))


def closest_pairs(routes: dict[str, Route]) -> dict[tuple[str, str], float]:
    """Wall-to-wall clearance (mm) of every pair of routed pipes, from 1 mm centreline samples
    (`axis_clearances`)."""
    return axis_clearances({task: (route.curve.sample_by_arc_length(CLEARANCE_STEP_MM), route.diameter)
                            for task, route in routes.items() if route.success and route.curve is not None})


def axis_clearances(axes: dict[str, tuple[np.ndarray, float]]) -> dict[tuple[str, str], float]:
    """Wall-to-wall clearance (mm) of every pair of pipes, each given as centreline samples (N, 3)
    and diameter, mm; pairs in the order given. Every COARSE_EVERY-th sample first bounds a pair's
    least distance from above, and the search for the others stops beyond it (the same minimum;
    113 -> 77 ms for the default layout)."""
    trees = {task: cKDTree(points) for task, (points, _) in axes.items()}
    clearances = {}
    for a, b in combinations(axes, 2):
        (points, diameter_a), (_, diameter_b) = axes[a], axes[b]
        bound = float(trees[b].query(points[::COARSE_EVERY])[0].min())
        axis_distance, _ = trees[b].query(points, distance_upper_bound=bound * (1.0 + 1e-9) + 1e-9)
        clearances[(a, b)] = float(axis_distance.min() - 0.5 * (diameter_a + diameter_b))
    return clearances


def route_layout(environment: EngineEnvironment, router: Router, *,
                 tasks: Sequence[TaskSpec] | None = None, order: Sequence[str] | None = None,
                 max_rounds: int = DEFAULT_MAX_ROUNDS, progress: ProgressCallback | None = None,
                 reserve_straights: bool = True) -> LayoutResult:
    """Route tasks (default: all of the scene's) as one layout and register each valid route as
    a pipe in environment. Pipes of these tasks already registered are replaced. Order: `order`,
    then the straight tasks, then the default (module docs). reserve_straights: reserve every
    task's port straights in environment first (module docs); False leaves the environment's
    reservations as they are."""
    started = time.perf_counter()
    tasks = list(environment.scene.tasks if tasks is None else tasks)
    if reserve_straights:
        environment.reserve_port_straights(tasks)
    listed = list(order or [])  # the service's start order lists every task: nothing left to judge
    with environment.lifted([pipe_id(task.id) for task in tasks]):  # none of this layout's pipes in the way
        first = listed + straight_tasks(environment, [task for task in tasks if task.id not in listed])
    layout = _Layout(environment, router, tasks, routing_order(tasks, first), progress)
    for task_id in layout.order:  # a fresh layout: no stale pipe of these tasks in the way
        layout.register(task_id, None)
    failed = [task_id for task_id in layout.order if not layout.route(task_id, "layout")]
    rounds = layout.rip_up(failed, max_rounds)
    return layout.result(rounds, time.perf_counter() - started)


def route_claimed(environment: EngineEnvironment, router: Router, task: TaskSpec, *,
                  held: Mapping[str, TaskSpec], routes: Mapping[str, Route], others: Mapping[str, TaskSpec],
                  take: Callable[[list[str]], list[str]], order: Sequence[str] | None = None,
                  max_rounds: int = DEFAULT_MAX_ROUNDS, progress: ProgressCallback | None = None) -> LayoutResult:
    """One task of a layout that several planners route: plan `task` (claimed from the layout queue)
    on the environment as it is now and register its route; when it finds none, rip up the pipes its
    probe clashes with, whoever holds them (`take(task ids)` makes this planner the holder of those
    of `others` and returns the ones it may now move). held / routes: the other tasks this planner
    holds and their last outcomes; others: the layout's tasks other planners hold; order: routing
    order of the whole layout. The result covers the tasks planned in this call."""
    started = time.perf_counter()
    mine = [*held.values(), task]
    layout = _Layout(environment, router, mine, routing_order([*mine, *others.values()], order), progress,
                     others=others, take=take)
    layout.routes = {task_id: route for task_id, route in routes.items() if task_id in layout.tasks}
    rounds = 0 if layout.route(task.id, "layout") else layout.rip_up([task.id], max_rounds)
    return layout.result(rounds, time.perf_counter() - started, planned_only=True)


def make_room(environment: EngineEnvironment, router: Router, task: TaskSpec, failed: Route, *,
              held: Mapping[str, TaskSpec], routes: Mapping[str, Route], order: Sequence[str] | None = None,
              max_rounds: int = DEFAULT_MAX_ROUNDS, progress: ProgressCallback | None = None,
              quick_only: bool = False, probes: dict[str, tuple[tuple, Route]] | None = None
              ) -> LayoutResult | None:
    """A task planned on its own (a goal) found no valid route (`failed`): when pipes of the `held`
    tasks (their `routes` registered) block it, rip them up and re-route them around it, as a
    layout does for its tasks. None when none of them blocks it (no valid probe, or the probe
    clashes with no held pipe): moving them cannot help. The result covers the tasks planned.
    quick_only: every plan a quick try (a router's), none in full (a first, cheap attempt).
    probes: the goal's valid probes of earlier moves for it, each with what it was planned on
    (`_probe_ground`); one planned on the same obstacles and port straights is taken, not planned
    again (with every pipe lifted, the pipes moved since do not matter: a goal's early move, then
    its full move, planned new-8's probe twice in 6 s on the service benchmark), and a valid probe
    planned here is added."""
    started = time.perf_counter()
    mine = [*held.values(), task]
    layout = _Layout(environment, router, mine, routing_order(mine, order), progress)
    layout.in_full = not quick_only
    # the pipes move for the goal: ripping it up for one of them undoes the move (new-9 of the
    # service benchmark and new-7, which took its room, swapped places once more, 4 s, before
    # new-7 was planned in full round it)
    layout.pinned = {task.id}
    layout.routes = {task_id: route for task_id, route in routes.items() if task_id in layout.tasks}
    layout.routes[task.id] = failed
    # The port straights of tasks that are not the scene's (other goals) are reserved nowhere: only
    # their pipes cover them, so the probe, with every pipe lifted, took them (new-8 of the service
    # benchmark ran through new-7's target straight, and new-7 could never be routed again: the
    # rip-up swapped the two for minutes and failed). Held for the rip-up, as a layout holds its
    # tasks' (`route_layout`), and released after: the env_server's reservations are the scene's.
    # Without their lead-ins: a goal's ports may face another's closer than the lead-ins need
    # (new-8's start and new-7's target, 23 mm apart, whose routes both hold the gap), and with
    # them the probe would find the goal's own straight taken.
    reserved = set(environment.reserved_tasks())
    unreserved = [t.id for t in mine if t.id not in reserved]
    environment.reserve_port_straights(mine, lead_ins=False)
    ground = _probe_ground(environment)
    earlier = (probes or {}).get(task.id)
    if earlier is not None and _same_ground(earlier[0], ground):
        layout.probes[task.id] = earlier[1]
        layout.attempts[task.id] += 1  # planned, if not in this call
    try:
        if not layout._blockers(task.id):
            return None
        rounds = layout.rip_up([task.id], max_rounds)
        return layout.result(rounds, time.perf_counter() - started, planned_only=True)
    finally:
        environment.release_port_straights(unreserved)
        if probes is not None and task.id in layout.probes and layout.probes[task.id].success:
            probes[task.id] = (ground, layout.probes[task.id])


def _probe_ground(environment: EngineEnvironment) -> tuple:
    """What a probe is planned on besides the pipes it lifts: the obstacles (each one's object: a
    changed obstacle is a new one) and the tasks whose port straights are reserved."""
    return tuple(environment.obstacle(o) for o in environment.obstacle_ids()), tuple(environment.reserved_tasks())


def _same_ground(a: tuple, b: tuple) -> bool:
    return len(a[0]) == len(b[0]) and all(x is y for x, y in zip(a[0], b[0])) and sorted(a[1]) == sorted(b[1])


def recheck_layout(environment: EngineEnvironment, router: Router, routes: dict[str, Route], *,
                   tasks: Sequence[TaskSpec] | None = None, order: Sequence[str] | None = None,
                   max_rounds: int = DEFAULT_MAX_ROUNDS, judged: Collection[str] = (),
                   progress: ProgressCallback | None = None,
                   interrupt: Callable[[], bool] | None = None) -> LayoutResult:
    """After an environment change: judge each route (task id -> Route, as route_layout left
    them, their pipes registered) again, re-route the invalid and unrouted tasks in order with
    rip-up, then give the pipes next to a moved pipe one chance to get shorter (no more chances
    once `interrupt` says something more urgent waits). judged: tasks whose routes were already
    judged valid on this environment (kept as they are: a re-routed pipe keeps the gap from every
    registered pipe, so it cannot make them invalid)."""
    started = time.perf_counter()
    tasks = list(environment.scene.tasks if tasks is None else tasks)
    layout = _Layout(environment, router, tasks, routing_order(tasks, order), progress)
    layout.routes = {task_id: route for task_id, route in routes.items() if task_id in layout.tasks}
    layout.judged = {task_id: layout.routes[task_id] for task_id in judged if task_id in layout.routes}
    failed = []
    for task_id in layout.order:
        if not layout.recheck(task_id) and not layout.route(task_id, "recheck"):
            failed.append(task_id)
    rounds = layout.rip_up(failed, max_rounds)
    layout.shorten_neighbours(interrupt)
    return layout.result(rounds, time.perf_counter() - started)


class _Layout:
    """The working state of one layout run: routes, attempts and time per task, probes."""

    def __init__(self, environment: EngineEnvironment, router: Router, tasks: list[TaskSpec],
                 order: list[str], progress: ProgressCallback | None, *,
                 others: Mapping[str, TaskSpec] | None = None,
                 take: Callable[[list[str]], list[str]] | None = None) -> None:
        """order: routing order (of `tasks`, and of `others` when given: tasks held elsewhere, which
        become this layout's once `take` hands them over)."""
        self.environment, self.router = environment, router
        self.tasks = {task.id: task for task in tasks}
        self.layout_order = list(order)
        self.order = [task_id for task_id in order if task_id in self.tasks]
        self.others = dict(others or {})
        self.take = take
        self.progress = progress or (lambda step: None)
        self.routes: dict[str, Route] = {}
        self.attempts = dict.fromkeys(order, 0)
        self.time_s = dict.fromkeys(order, 0.0)
        self.probes: dict[str, Route] = {}  # planned with every pipe lifted: valid for the whole run
        self.moved: dict[str, np.ndarray] = {}  # first centreline (mm) of each pipe moved or removed
        self.quick_only: set[str] = set()  # failed a quick try with pipes in the way; not planned in full since
        self.judged: dict[str, Route] = {}  # valid routes `recheck` need not judge again (recheck_layout's)
        self.in_full = True  # whether a task may be planned in full when its quick try fails
        self.pinned: set[str] = set()  # tasks whose pipes no rip-up moves (make_room's goal)
        self.gap = pipe_gap(environment)

    # ----- steps ------------------------------------------------------------------------------
    def route(self, task_id: str, stage: str, *, quick: bool = True) -> bool:
        """Plan task_id with its own pipe lifted; register the route when valid, else drop its pipe.

        quick (with a router that has a quick try): when the quick plan fails, the probe decides.
        Pipes block the task: it fails here and rip-up moves them (`quick_only` remembers it for
        `plan_in_full`). Nothing blocks it: the probe's route when it holds, else a full plan.
        Obstacles alone block it: it fails."""
        own = own_ids(task_id)
        quick = (quick or not self.in_full) and self.router.quick_try
        self.quick_only.discard(task_id)
        if self._settle(task_id, self._plan(task_id, stage, own, quick=quick)) or not quick:
            return self.routes[task_id].success
        if not self._probe(task_id).success:
            return False
        if self._blockers(task_id):
            self.quick_only.add(task_id)
            return False
        return self._adopt_probe(task_id) or self._settle(task_id, self._plan(task_id, stage, own,
                                                                              quick=not self.in_full))

    def route_in_full(self, task_id: str) -> bool:
        """Plan task_id in full when its last plan was a quick try that pipes blocked: the slow chain
        may find a way around them (a ripped-up pipe's re-route, or a task rip-up could not help)."""
        return self.in_full and task_id in self.quick_only and self.route(task_id, "full", quick=False)

    def plan_in_full(self) -> None:
        """`route_in_full` each task rip-up left blocked (its blockers not movable, or out of rounds)."""
        for task_id in [t for t in self.order if t in self.quick_only]:
            self.route_in_full(task_id)

    def recheck(self, task_id: str) -> bool:
        """Judge task_id's route on the environment as it is now and register it when it holds;
        False when it must be re-routed (its pipe is then dropped)."""
        route = self.routes.get(task_id)
        if route is None or not route.success or route.curve is None:
            return False
        if self.judged.get(task_id) is route:
            self.register(task_id, route)
            return True
        with self.environment.lifted(own_ids(task_id)):
            judged = judged_route(self.environment, self.tasks[task_id], route.curve, route.method,
                                  scenario=route.scenario,
                                  free_control_points=route.metrics.control_points,
                                  time_s=route.metrics.time_s,
                                  raw_length=route.metrics.raw_length)
        judged.extras = route.extras
        self.routes[task_id] = judged
        self.register(task_id, judged if judged.success else None)
        return judged.success

    def rip_up(self, failed: list[str], max_rounds: int) -> int:
        """Rip up and re-route for the failed tasks, at most max_rounds rounds; the rounds that
        ripped up a pipe. A failed task takes its probe route first when that holds (it was planned
        with every pipe lifted, so a plan with only the blockers lifted is no shorter), and a blocker
        keeps its route when that still holds around the task's new one: a judgement (tens of ms)
        instead of a plan (about 1 s). Measured on the service benchmark: new-9's move re-planned
        new-0 and new-4 to the same length, new-8's re-planned four pipes that way."""
        rounds = 0
        pending = failed
        while pending and rounds < max_rounds:
            still: set[str] = set()
            ripped = False
            for task_id in pending:
                if self.routes[task_id].success:  # routed again as some other task's blocker
                    continue
                blockers = self._taken(self._blockers(task_id))
                if not blockers:  # no probe route, or nothing left to rip up: retrying cannot help
                    continue
                ripped = True
                for blocker in blockers:
                    self.register(blocker, None)
                    self.judged.pop(blocker, None)  # judged before the task takes its room
                if not self._adopt_probe(task_id) and not self.route(task_id, "rip-up"):
                    still.add(task_id)
                for blocker in blockers:  # around the task that took their room, unless it left them theirs
                    if not self.recheck(blocker) and not self.route(blocker, "re-route") \
                            and not self.route_in_full(blocker):
                        still.add(blocker)
            if not ripped:
                break
            rounds += 1
            pending = [task_id for task_id in self.order if task_id in still]
        self.plan_in_full()
        return rounds

    def shorten_neighbours(self, interrupt: Callable[[], bool] | None = None) -> None:
        """Plan once more each valid pipe that has not moved and runs within NEIGHBOUR_REACH_MM
        of a moved pipe's old centreline, until `interrupt`; keep the new route only when it is
        valid and at least SHORTER_BY_MM shorter."""
        moved = dict(self.moved)
        for task_id in self.order:
            route = self.routes.get(task_id)
            if task_id in moved or route is None or not route.success:
                continue
            if interrupt is not None and interrupt():
                return
            points = route.curve.sample_by_arc_length(CLEARANCE_STEP_MM)
            diameter = self.tasks[task_id].diameter
            if not any(cKDTree(old).query(points)[0].min()
                       - 0.5 * (diameter + self.tasks[other].diameter) < NEIGHBOUR_REACH_MM
                       for other, old in moved.items()):
                continue
            candidate = self._plan(task_id, "shorter", own_ids(task_id), quick=True)
            if candidate.success and candidate.metrics.length < route.metrics.length - SHORTER_BY_MM:
                self.routes[task_id] = candidate
                self.register(task_id, candidate)

    def result(self, rounds: int, wall_s: float, *, planned_only: bool = False) -> LayoutResult:
        """The layout's outcome; planned_only: of the tasks planned in this run alone."""
        order = [t for t in self.order if self.attempts[t] or not planned_only]
        routed = {t: self.routes[t] for t in order if t in self.routes}
        pairs = closest_pairs(routed)
        verdicts = [self._verdict(task_id, pairs) for task_id in order]
        conflicts = [self._conflict(v.task) for v in verdicts if not v.success]
        closest = None
        if pairs:
            (first, second), clearance = min(pairs.items(), key=lambda item: item[1])
            closest = PipePair(first, second, clearance)
        return LayoutResult(scene=self.environment.scene.name, method=self.router.method,
                            order=order, routes=routed, verdicts=verdicts,
                            closest_pair=closest, pipe_gap=self.gap, rounds=rounds,
                            conflicts=conflicts, wall_s=wall_s)

    # ----- helpers ----------------------------------------------------------------------------
    def _adopt_probe(self, task_id: str) -> bool:
        """With its blockers ripped up (or its quick plan failed while nothing blocks it), a task
        takes its probe route when that holds now (the blockers were exactly the pipes the probe
        came near; a stochastic planner may miss the way it found once): nothing is left to plan
        in full for it (`quick_only`)."""
        probe = self.probes.get(task_id)
        if probe is None or not probe.success:
            return False
        self.routes[task_id] = probe
        if not self.recheck(task_id):
            return False
        self.quick_only.discard(task_id)
        return True

    def _settle(self, task_id: str, route: Route) -> bool:
        """Make route task_id's outcome: its pipe registered when valid, else dropped."""
        self.routes[task_id] = route
        self.register(task_id, route if route.success else None)
        return route.success

    def _probe(self, task_id: str) -> Route:
        """The task planned with every pipe lifted (once per run): quick first, in full when that
        fails. The other tasks' reserved port straights stay: no rip-up moves them."""
        if task_id not in self.probes:
            lifted = [*self.environment.pipe_ids(), straights_id(task_id)]
            probe = self._plan(task_id, "probe", lifted, quick=True)
            if not probe.success and self.router.quick_try and self.in_full:
                probe = self._plan(task_id, "probe", lifted)
            self.probes[task_id] = probe
        return self.probes[task_id]

    def _plan(self, task_id: str, stage: str, lifted: list[str], *, quick: bool = False) -> Route:
        """One plan of task_id with the pipes `lifted`; quick: the router's quick try (a router
        without one plans in full)."""
        index, total = self.order.index(task_id) + 1, len(self.order)
        self.progress(LayoutProgress(index, total, task_id, stage))
        started = time.perf_counter()
        with self.environment.lifted(lifted):
            route = self.router(self.tasks[task_id], self.environment, quick=quick)
        self.attempts[task_id] += 1
        self.time_s[task_id] += time.perf_counter() - started
        self.progress(LayoutProgress(index, total, task_id, stage, route))
        return route

    def register(self, task_id: str, route: Route | None) -> None:
        """Make the environment hold task_id's pipe along route (None: hold none); a pipe that
        changes is remembered in `moved` with its first centreline."""
        key = pipe_id(task_id)
        old = self.environment.pipe(key) if key in self.environment.pipe_ids() else None
        centreline = None if route is None else route.curve.sample_by_arc_length(CENTRELINE_STEP_MM)
        if old is not None and centreline is not None and old.centerline.shape == centreline.shape \
                and np.allclose(old.centerline, centreline):
            return
        if old is not None:
            self.moved.setdefault(task_id, old.samples)
        diameter = self.tasks[task_id].diameter
        if centreline is None:
            if old is not None:
                self.environment.remove_pipe(key)
        elif old is None:
            self.environment.add_pipe(key, centreline, diameter)
        else:
            self.environment.modify_pipe(key, centreline, diameter)

    def _taken(self, blockers: list[str]) -> list[str]:
        """The blockers this layout may move: its own but the pinned, and those of `others` that
        `take` hands over."""
        blockers = [b for b in blockers if b not in self.pinned]
        foreign = [b for b in blockers if b not in self.tasks]
        granted = set(self.take(foreign)) if foreign and self.take is not None else set()
        for task_id in foreign:
            if task_id in granted:
                self.tasks[task_id] = self.others.pop(task_id)
        self.order = [t for t in self.layout_order if t in self.tasks]
        return [b for b in blockers if b in self.tasks]

    def _blockers(self, task_id: str) -> list[str]:
        """Task ids of the registered pipes the task's probe route comes within `blocker_reach`
        of, in layout order ([] when it has no valid probe)."""
        probe = self._probe(task_id)
        if not probe.success:
            return []
        diameter = self.tasks[task_id].diameter
        reach = blocker_reach(self.environment, diameter)
        points = probe.curve.sample_by_arc_length(CLEARANCE_STEP_MM)
        held = set(self.environment.pipe_ids())
        candidates = [t for t in self.layout_order if t in self.tasks or t in self.others]
        return [other for other in candidates if other != task_id and pipe_id(other) in held
                and self.environment.pipe(pipe_id(other)).distance(points).min() - diameter / 2
                < reach]

    def _conflict(self, task_id: str) -> Conflict:
        blocking = self._blockers(task_id)
        probe = self._probe(task_id)
        if not probe.success:
            message = f"no valid route even without the other pipes: {probe.message}"
        elif blocking:
            message = f"blocked by the pipes of {', '.join(blocking)}"
        else:
            message = f"a route exists without the other pipes but none was found with them: " \
                      f"{self.routes[task_id].message}"
        return Conflict(task_id, blocking, message)

    def _verdict(self, task_id: str, pairs: dict[tuple[str, str], float]) -> TaskVerdict:
        route = self.routes[task_id]
        metrics = route.metrics
        mine = {(b if a == task_id else a): c for (a, b), c in pairs.items() if task_id in (a, b)}
        closest = min(mine, key=mine.get) if mine else None
        return TaskVerdict(task=task_id, success=route.success, message=route.message,
                           failed_rules=list(metrics.failed_rules) if metrics else [],
                           length=metrics.length if metrics and route.success else None,
                           attempts=self.attempts[task_id], time_s=self.time_s[task_id],
                           closest_pipe=closest,
                           closest_pipe_clearance=None if closest is None else mine[closest])

