"""The planner node's brain, without ROS: route tasks as one layout, keep their models, re-route on change.

`RoutingService` composes three small parts: the environment mirror (`mirror.EnvironmentMirror`:
the env_server's published state plus this planner's pipes), the route store
(`route_store.RouteStore`: each task's route and model on disk) and the re-route policy
(`reroute_policy.ReroutePolicy`: what a change means for a route); it does the routing. Initial
routing is one layout (`slpr_planner.layout`: documented order, each valid route registered as pipe
`pipe:<task>` before the next is planned, rip-up and re-route when a task finds no valid route). The mirror holds this planner's pipes first; the node
sends them to the env_server (`pipe_updates`) and waits until its state holds them, so the mirror
is never more than one confirmed update ahead of what the env_server published.

On every environment change each route is judged again (obstacles and the other pipes,
evaluation.judged_route): the invalid ones are re-routed in layout order with rip-up
(layout.recheck_layout), and a route that the change could shorten (an obstacle or another pipe
near it removed or modified) is planned once more and replaced only when valid and shorter. A
route is only ever kept as a success after that judgement passed on the current environment.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import trimesh

from slpr_env_server.changes import Change
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import pipe_id
from slpr_env_server.scene import TaskSpec
from slpr_env_server.table_cache import default_directory
from slpr_planner.error_codes import ErrorCode, PlannerConfigError
from slpr_planner.evaluation import judged_route
from slpr_planner.layout import (CENTRELINE_STEP_MM, SHORTER_BY_MM, LayoutProgress, LayoutResult, make_room,
                                 recheck_layout, route_claimed, route_layout, routing_order,
                                 straight_tasks)
from slpr_planner.mirror import EnvironmentChange, EnvironmentMirror, PipeUpdate
from slpr_planner.planners import accepts, get_planner, run_planner
from slpr_planner.reroute_policy import RerouteDecision, ReroutePolicy
from slpr_planner.rl.engine_model import TABLES_DIR
from slpr_planner.route import Route
from slpr_planner.route_store import RouteStore

EARLY_ROOM_MAX_ADDED = 0.15  # an early move for a goal is kept when the moved pipes grow by at most this share
# an early move refused for that growth alone is known to work: the goal's own slow chain then gets
# this long to find a way that moves nothing (it never had on the service benchmark: 24-28 s each
# time, then the same move), before the move is made: the wider search alone, since the first
# search is the quick plan's, which found nothing (`searched`; 1.55 s for new-9 of the service
# benchmark), and the fine-tune after it (about 11 s) could not finish in such a cut
GROWN_CHAIN_S = 2.0
KEPT_STAGES = ("layout", "rip-up", "re-route", "recheck", "full")  # layout steps whose valid route becomes the task's


@dataclass
class _ServiceRouter:
    """layout.Router over this service: a saved route restored when still valid, a saved model fine-tuned;
    a quick plan turns off the method's fallbacks and the service's fallback method."""

    service: RoutingService
    method: str

    @property
    def quick_try(self) -> bool:
        return accepts(self.method, "fallbacks") or self.service.fallback_method is not None

    def __call__(self, task: TaskSpec, environment: EngineEnvironment, *, quick: bool = False) -> Route:
        try:
            return self.service._plan_in_layout(task, quick=quick)
        except Exception as error:  # one planner's crash fails its task, not the whole layout
            return Route(task=task.id, method=self.service.methods.get(task.id, self.method),
                         scene=environment.scene.name, diameter=task.diameter, success=False,
                         message=f"internal error: {type(error).__name__}: {error}", error_code="INTERNAL")


class RoutingService:
    """Routes tasks as one layout on a mirrored environment and re-routes them when it changes.

    register_pipes False: every task is routed alone and no pipe is held (the behaviour before
    layouts, for comparisons). move_pipes_for_goals False: a goal that this planner's pipes block
    fails instead of moving them.
    """

    def __init__(self, environment: EngineEnvironment, *, method: str = "slpr", model_dir: Path | None = None,
                 episodes: int | None = None, finetune_episodes: int = 100, seed: int = 0,
                 influence_mm: float = 100.0, recording=None, register_pipes: bool = True,
                 order: list[str] | None = None, method_options: dict[str, dict] | None = None,
                 fallback_method: str | None = None, move_pipes_for_goals: bool = True) -> None:
        self.mirror = EnvironmentMirror(environment, register_pipes=register_pipes)
        self.store = RouteStore(model_dir)
        self.policy = ReroutePolicy(influence_mm)
        self.recording = recording  # a rerun RecordingStream for the training curves, or None
        self.method = method
        self.method_options = dict(method_options or {})  # method -> its settings (ROS `<method>.<option>`)
        # tried when a task's own method finds no valid route; the route then names it as its method
        self.fallback_method = fallback_method or None
        self.move_pipes_for_goals = move_pipes_for_goals  # a blocked goal's early move and last resort (`_make_room`)
        self.episodes = episodes
        self.finetune_episodes = finetune_episodes
        self.seed = seed
        self.order = list(order or [])  # tasks routed first, in this order; the rest in layout.default_order
        self.straight: list[str] = []  # then the tasks whose straight tube was valid when their layout began
        self.room_for: set[str] = set()  # goals that pipes were moved for and that are not known tasks
        self.routes: dict[str, Route] = {}  # the valid route of each task that has one
        self.results: dict[str, Route] = {}  # the last outcome of each task: its valid route, or why it has none
        self.tasks: dict[str, TaskSpec] = {}
        self.restored: set[str] = set()
        self.methods: dict[str, str] = {}  # the method each task was last planned with
        self.deferred: list[RerouteDecision] = []  # optional "shorter" re-plans a goal went before (`carry_out`)
        self._stage = "layout"  # the layout step being planned (from its progress report)
        # other planners take this layout's tasks (the node's layout queue): they have the other cores,
        # so no method gets a forked helper process (slpr's parallel_starts)
        self.cores_shared = False

    # ----- the environment mirror ---------------------------------------------------------
    @property
    def environment(self) -> EngineEnvironment:
        return self.mirror.environment

    @property
    def version(self) -> int:
        """The env_server's version the mirror matches."""
        return self.mirror.version

    @property
    def register_pipes(self) -> bool:
        return self.mirror.register_pipes

    def adopt_cell_size(self, cell_size: float | None) -> bool:
        """Build tables as the env_server does (EnvironmentMirror.adopt_cell_size)."""
        return self.mirror.adopt_cell_size(cell_size)

    def table_caches(self) -> list[Path]:
        """Where the mirror's tables may be cached: each engine model's tables (`slpr pretrain`
        writes them) and the user's table cache, which the env_server fills at its start."""
        models = [Path(options["engine_model"]) / TABLES_DIR for options in self.method_options.values()
                  if options.get("engine_model")]
        return models + [directory for directory in [default_directory()] if directory is not None]

    def load_cached_tables(self, diameters: Collection[float]) -> int:
        """Load the mirror's tables of these diameters (mm) from a cache that holds them for its
        current state (`table_caches`) instead of building them; how many were loaded. A planner's
        first table check built both of the default engine's tables (0.55 s of CPU in every planner
        process's start-up) before its first plan loaded the engine model's."""
        return sum(self.environment.load_tables(directory, diameters) for directory in self.table_caches())

    def sync(self, obstacles: dict[str, tuple[trimesh.Trimesh, bool]], version: int,
             pipes: dict[str, tuple[np.ndarray, float]] | None = None,
             reserved: Collection[str] = ()) -> EnvironmentChange:
        """Apply a published state to the mirror (EnvironmentMirror.sync)."""
        return self.mirror.sync(obstacles, version, pipes, reserved)

    def pipe_updates(self) -> list[PipeUpdate]:
        """What the env_server must apply to hold the known tasks' pipes as the mirror does, and
        the pipe of a goal that pipes are moved for (`_make_room`): sent before the moved pipes are
        re-routed round it, or the env_server's next state drops it from the mirror and they are
        re-routed through it (the default engine's pipe-11 was then refused, 8.4 mm into pipe-3).
        A pipe sent for a goal that failed is removed again."""
        return self.mirror.pipe_updates([*self.tasks, *(self.room_for - set(self.tasks))])

    def hold_pipe(self, task_id: str) -> None:
        """Make the mirror hold task_id's valid route as its pipe (or no pipe when it has none)."""
        route = self.routes.get(task_id)
        if route is None:
            self.mirror.hold_pipe(task_id, None)
        else:
            self.mirror.hold_pipe(task_id, route.curve.sample_by_arc_length(CENTRELINE_STEP_MM), route.diameter)

    # ----- routing ------------------------------------------------------------------------
    def task_dir(self, task_id: str) -> Path | None:
        return self.store.task_dir(task_id)

    def layout_order(self) -> list[str]:
        """The known tasks in routing order (`order` first, then the straight tasks of the last
        `start_order`, then layout.default_order)."""
        tasks = list(self.tasks.values())
        return routing_order(tasks, self._first(self.tasks))

    def start_order(self, tasks: list[TaskSpec]) -> list[str]:
        """The order a fresh layout of `tasks` is routed in: `order` first, then the tasks whose
        straight tube is valid on the environment now (layout.straight_tasks), then the default."""
        self.straight = straight_tasks(self.environment, tasks)
        return routing_order(tasks, self._first({task.id for task in tasks}))

    def _first(self, known: Collection[str]) -> list[str]:
        listed = [t for t in self.order if t in known]
        return listed + [t for t in self.straight if t in known and t not in listed]

    def _plan(self, task: TaskSpec, method: str, *, episodes: int | None = None, from_model: Path | None = None,
              save_model: bool = True, progress: Callable | None = None, training_progress: Callable | None = None,
              cancel_checker: Callable[[], bool] = lambda: False, budget_s: float | None = None,
              quick: bool = False, searched: bool = False) -> Route:
        """One plan of `task` with its own pipe lifted (every other pipe is an obstacle); not remembered.

        The method gets its configured settings plus each of this service's that it takes (seed,
        episodes, recording, training feedback, the model to start from and where to save it, no
        fallbacks when quick, when searched that its quick plan found nothing on this very
        environment, and no helper process when other planners share the cores): no method is
        special-cased."""
        task_dir = self.task_dir(task.id)
        offered = {"seed": self.seed, "recording": self.recording, "training_progress": training_progress,
                   "fallbacks": False if quick else None, "searched": True if searched else None,
                   "parallel_starts": False if self.cores_shared else None,
                   "episodes": episodes if episodes is not None else self.episodes,
                   "from_model": None if from_model is None else str(from_model),
                   "save_model": str(task_dir) if task_dir is not None and save_model else None}
        options = dict(self.method_options.get(method, {}))
        options.update({k: v for k, v in offered.items() if v is not None and accepts(method, k)})
        try:
            planner = get_planner(method, **options)
        except PlannerConfigError as error:  # unknown method or bad settings: the caller's mistake
            return Route(task=task.id, method=method, scene=self.environment.scene.name, diameter=task.diameter,
                         success=False, message=f"{type(error).__name__}: {error}", error_code=error.code.name)
        with self.mirror.without_own_pipe(task.id):
            return run_planner(planner, task, self.environment, cancel_checker=cancel_checker, progress=progress,
                               budget_s=budget_s)

    def route(self, task: TaskSpec, *, method: str | None = None, episodes: int | None = None,
              fresh_start: bool = False, progress: Callable | None = None,
              training_progress: Callable | None = None,
              cancel_checker: Callable[[], bool] = lambda: False, budget_s: float | None = None,
              layout_progress: Callable[[LayoutProgress], None] | None = None) -> Route:
        """Plan `task` now (a goal, within budget_s seconds when given), keeping clear of every other
        pipe. A task with a saved model is fine-tuned from it (`episodes`, default finetune_episodes)
        unless fresh_start; a fine-tune that fails (not cancelled, not out of time) trains anew. A successful route is remembered and saved with its model (the node
        then sends its pipe: `hold_pipe`, `pipe_updates`); a failed one changes nothing: the task
        keeps its valid route, and a task not known before is not remembered.

        When all of that finds no valid route and this planner's own pipes block the task, they
        are moved (`_make_room`: the layout's rip-up, reported step by step to layout_progress).
        With an engine model the quick plan comes first, and when own pipes block it they are moved
        at once with quick plans, kept only when they grow by at most EARLY_ROOM_MAX_ADDED in all:
        a moved pipe can come out much longer (pipe-11 of the default engine 1975 mm, not 1295, for
        a 548 mm pipe), and such a move waits for the slow chain, cut to GROWN_CHAIN_S, and is
        made as it was planned when that finds nothing (`_adopt_move`; planned again in full if the
        mirror changed meanwhile). When the early move could not route the pipes (own pipes
        block the task, and a quick plan failed), the move with full plans comes next, before the
        task's own slow chain (the wider search, the fine-tune, training it alone), which goes on
        only when that fails too: measured on the service benchmark, new-1's chain took 48 s and
        failed, then the move took 5 s.

        progress(message, fraction) as for every planner; training_progress(TrainingProgress)
        after each training update (methods that take it: the action feedback). The route's
        `metrics.time_s` is the goal's whole planning time (`_goal_timed`).
        """
        method = method or self.method
        goal_started = time.perf_counter()
        early, grown = "not tried", None  # the early move's outcome and its refused move (`_make_room`)
        searched_at = None  # the mirror version on which the quick plan found nothing valid
        probes: dict = {}  # the goal's valid probes, for a later move of the goal (layout.make_room)
        if self._moves_early(task, method):
            route = self._plan(task, method, quick=True, progress=progress, cancel_checker=cancel_checker,
                               budget_s=budget_s)
            if not route.success and not cancel_checker():
                searched_at = self.mirror.version if route.code != ErrorCode.TIMED_OUT else None
                route, early, grown = self._make_room(task, route, layout_progress, probes,
                                                      max_added=EARLY_ROOM_MAX_ADDED)
            if early == "unroutable" and not cancel_checker():
                route, _, _ = self._make_room(task, route, layout_progress, probes, blocked=True)
            if route.success:
                route = _goal_timed(route, goal_started)
                self.methods[task.id] = method
                self._remember(task, route, keep_valid=True)
                return route
        # a move refused for growth alone waits for the wider search only (a quick plan): a fine-tune
        # cannot finish in GROWN_CHAIN_S, and starting one (torch, the agent) overran it by 1-2 s
        grown_chain = early == "grown"
        chain_s = budget_s if not grown_chain else min(GROWN_CHAIN_S, budget_s or GROWN_CHAIN_S)
        fine_tune = not fresh_start and self._can_fine_tune(task.id, method)
        started = time.perf_counter()
        version = self.mirror.version
        route = self._plan(task, method, episodes=(episodes or self.finetune_episodes) if fine_tune else episodes,
                           from_model=self.task_dir(task.id) if fine_tune else None, progress=progress,
                           training_progress=training_progress, cancel_checker=cancel_checker, budget_s=chain_s,
                           searched=searched_at == version, quick=grown_chain)
        if fine_tune and not route.success and route.code not in (ErrorCode.CANCELLED, ErrorCode.TIMED_OUT):
            left = None if chain_s is None else chain_s - (time.perf_counter() - started)
            route = self._plan(task, method, episodes=episodes, progress=progress, training_progress=training_progress,
                               cancel_checker=cancel_checker, budget_s=left)
        if self._falls_back(route, method):
            left = None if chain_s is None else chain_s - (time.perf_counter() - started)
            method = self.fallback_method
            route = self._plan(task, method, progress=progress, cancel_checker=cancel_checker, budget_s=left)
        out_of_time = budget_s is not None and time.perf_counter() - goal_started >= budget_s
        if not route.success and method == self.method and not cancel_checker() and not out_of_time \
                and early != "unroutable":  # that one was moved in full already
            if early == "grown" and self.mirror.version == version:
                route = self._adopt_move(task, grown)
            else:
                route, _, _ = self._make_room(task, route, layout_progress, probes, blocked=early == "grown")
        route = _goal_timed(route, goal_started)
        if route.success:
            self.methods[task.id] = method
            self._remember(task, route, keep_valid=True)
        return route

    def _moves_early(self, task: TaskSpec, method: str) -> bool:
        """Whether a goal tries its quick plan first and, when own pipes block it, moves them at
        once (`_make_room` with max_added): with an engine model, whose quick plan is its search
        (about 0.6 s), so a goal that the early move cannot route pays little for the try."""
        return (method == self.method and self.move_pipes_for_goals and self.register_pipes
                and task.id not in self.routes and bool(self.method_options.get(method, {}).get("engine_model")))

    def _make_room(self, task: TaskSpec, failed: Route,
                   progress: Callable[[LayoutProgress], None] | None, probes: dict,
                   max_added: float | None = None, blocked: bool = False
                   ) -> tuple[Route, str, LayoutResult | None]:
        """A goal's task (holding no valid route) whose failure names a rule broken against a pipe
        of this planner's other tasks (a second search is spent only where pipes are in the way;
        blocked: an earlier probe found them in the way): when they block it, rip them up and
        re-route them around it (layout.make_room). Kept only when the task and every moved task
        come out valid; otherwise each moved task takes its old route back and the goal stays
        `failed` (pipes are not moved for nothing, nor lose a route). max_added: the early move
        (`_moves_early`): quick plans only, and kept only when the moved pipes together come out at
        most this share longer than they were. -> (the route, what came of it: "not tried" (nothing
        blocks, or moves are off), "moved", "unroutable" (a plan of the move failed) or "grown"
        (every plan valid, the move refused for the moved pipes' growth), and the refused move
        when grown (`_adopt_move` makes it later)). probes: the goal's valid probes so far
        (layout.make_room's)."""
        held = {task_id: self.tasks[task_id] for task_id in self.routes if task_id != task.id}
        # The early move's probe is one quick plan, so it asks the probe itself whether pipes block
        # (a failure may name only the rule its best attempt broke: pipe-11's a bend radius); the
        # last resort's probe may be a full plan, spent only where the failure names a pipe.
        if not (self.move_pipes_for_goals and self.register_pipes) or task.id in self.routes \
                or (max_added is None and not blocked and not _broken_against(failed, held)):
            return failed, "not tried", None
        before = dict(self.routes)
        self.room_for.add(task.id)  # its pipe goes to the env_server with the moved ones (pipe_updates)
        result = make_room(self.environment, self._router(), task, failed, held=held, routes=self.routes,
                           order=self._first({*held, task.id}),
                           progress=self._tracked(progress), quick_only=max_added is not None, probes=probes)
        if result is None:
            return failed, "not tried", None
        moved = [task_id for task_id in result.order if task_id != task.id]
        valid = routed = all(result.routes[task_id].success for task_id in [task.id, *moved])
        if valid and max_added is not None:
            old = sum(before[task_id].metrics.length for task_id in moved)
            valid = sum(result.routes[task_id].metrics.length for task_id in moved) <= (1.0 + max_added) * old
        if valid:
            for task_id in moved:
                self._remember(self.tasks[task_id], result.routes[task_id], keep_valid=False)
            return result.routes[task.id], "moved", None
        for task_id in moved:  # put back what was there
            self._remember(self.tasks[task_id], before[task_id], keep_valid=False)
            self.hold_pipe(task_id)
        self.mirror.hold_pipe(task.id, None)
        self.store.forget(task.id)
        return (failed, "grown", result) if routed else (failed, "unroutable", None)

    def _adopt_move(self, task: TaskSpec, move: LayoutResult) -> Route:
        """Make the early move that was refused for the moved pipes' growth (`_make_room`), now that
        the goal's slow chain found no way without it, as it was planned and judged: the mirror is
        still the version it was planned on (the caller checks). Planning it again with full plans
        gives the same routes, since every quick plan of it was valid (5 s for the service
        benchmark's new-9). -> the goal's route."""
        for task_id in move.order:
            if task_id != task.id:
                self._remember(self.tasks[task_id], move.routes[task_id], keep_valid=False)
                self.hold_pipe(task_id)
        self.room_for.add(task.id)
        return move.routes[task.id]

    def _falls_back(self, route: Route, method: str) -> bool:
        """Whether to try the fallback method: the task's own found no valid route (not cancelled,
        not out of time, not a refused goal)."""
        return (self.fallback_method is not None and method != self.fallback_method and not route.success
                and route.code in (ErrorCode.NO_VALID_ROUTE, ErrorCode.RULE_VIOLATED))

    def _can_fine_tune(self, task_id: str, method: str) -> bool:
        return accepts(method, "from_model") and self.has_model(task_id)

    def route_layout(self, tasks: list[TaskSpec], progress: Callable[[LayoutProgress], None] | None = None
                     ) -> LayoutResult | None:
        """Route `tasks` as one layout (layout.route_layout) in routing order; a task with a saved route
        that is still valid keeps it. None when pipes are not registered: each task is routed alone."""
        for task in tasks:
            self.tasks[task.id] = task
        order = self.start_order(tasks)
        if not self.register_pipes:
            for task_id in order:
                self._remember(self.tasks[task_id], self._plan_in_layout(self.tasks[task_id]), keep_valid=False)
            return None
        result = route_layout(self.environment, self._router(), tasks=tasks, order=order,
                              progress=self._tracked(progress),
                              reserve_straights=False)  # the env_server's reservations, mirrored
        for task_id in result.order:
            self._remember(self.tasks[task_id], result.routes[task_id], keep_valid=False)
        return result

    def route_claimed(self, task: TaskSpec, *, others: dict[str, TaskSpec], take: Callable[[list[str]], list[str]],
                      progress: Callable[[LayoutProgress], None] | None = None) -> LayoutResult:
        """Route one task claimed from the env_server's layout queue (layout.route_claimed) among the
        tasks this planner holds; others: the layout's tasks other planners hold, which
        take(task ids) -> granted ids hands over for a rip-up (their pipes become this planner's)."""
        held = {task_id: spec for task_id, spec in self.tasks.items() if task_id != task.id}
        self.tasks[task.id] = task

        def taken(task_ids: list[str]) -> list[str]:
            granted = take(task_ids)
            for task_id in granted:
                self.tasks[task_id] = others[task_id]
                self.mirror.adopt_pipe(task_id)
            return granted

        all_ids = {*held, task.id, *others}
        result = route_claimed(self.environment, self._router(), task, held=held,
                               routes={t: r for t, r in self.results.items() if t in held}, others=others,
                               take=taken, order=self._first(all_ids),
                               progress=self._tracked(progress))
        for task_id in result.order:
            self._remember(self.tasks[task_id], result.routes[task_id], keep_valid=False)
        return result

    def advance(self, version: int, change: Change, *, own: bool) -> EnvironmentChange:
        """The env_server accepted the pipe change as the next version (EnvironmentMirror.advance)."""
        return self.mirror.advance(version, change, own=own)

    def release(self, task_id: str) -> None:
        """Forget a task another planner took over: its route, its outcome, its pipe (never sent again)."""
        for held in (self.tasks, self.routes, self.results, self.methods):
            held.pop(task_id, None)
        self.restored.discard(task_id)
        self.mirror.release_pipe(task_id)

    def refused(self, task_id: str) -> None:
        """The env_server refused task_id's pipe (EnvironmentMirror.refused); its route must be planned again."""
        self.mirror.refused(task_id)

    def _router(self) -> _ServiceRouter:
        return _ServiceRouter(self, self.method)

    def _tracked(self, progress: Callable[[LayoutProgress], None] | None) -> Callable[[LayoutProgress], None]:
        """The layout's progress reports, noting the step being planned (a probe saves no model)."""
        def step(report: LayoutProgress) -> None:
            if report.route is None:
                self._stage = report.stage
            if progress is not None:
                progress(report)
        return step

    def _plan_in_layout(self, task: TaskSpec, *, quick: bool = False) -> Route:
        """A layout step's plan of task (layout.Router); quick: neither training anew after a failed
        fine-tune nor the fallback method (the layout probes for blocking pipes first)."""
        restored = self._restorable(task) if self._stage == "layout" else None
        if restored is not None:
            return restored
        method = self.methods.get(task.id, self.method)
        fine_tune = self._can_fine_tune(task.id, method)
        kept = self._stage in KEPT_STAGES
        route = self._plan(task, method, episodes=self.finetune_episodes if fine_tune else None,
                           from_model=self.task_dir(task.id) if fine_tune else None, save_model=kept, quick=quick)
        if fine_tune and not route.success and not quick:  # the old policy cannot adapt: train anew
            route = self._plan(task, method, save_model=kept)  # (a probe too, or rip-up would never start)
        if self._falls_back(route, method) and not quick:
            route = self._plan(task, self.fallback_method, save_model=kept)
        if kept and route.success:
            self.store.save(task, route)  # on disk at once: a planner stopped mid-layout restores it
        return route

    def _remember(self, task: TaskSpec, route: Route, *, keep_valid: bool) -> None:
        """Record a task's outcome; a valid route is saved. keep_valid: a failed plan leaves the task's
        valid route (a failed goal); else the task has no route any more (the layout judged it)."""
        self.tasks[task.id] = task
        if route.success:
            self.routes[task.id] = route
            self.results[task.id] = route
            self.store.save(task, route)
        elif not keep_valid or task.id not in self.routes:
            self.routes.pop(task.id, None)
            self.restored.discard(task.id)
            self.results[task.id] = route

    def saved_tasks(self) -> tuple[list[TaskSpec], list[str]]:
        """The tasks of this scene with a route saved in model_dir (a restarted planner restores them
        whatever its parameters), and one sentence per saved task that could not be read."""
        return self.store.saved_tasks(self.environment.scene.name)

    def has_model(self, task_id: str) -> bool:
        return self.store.has_model(task_id)

    def _restorable(self, task: TaskSpec) -> Route | None:
        """After a restart: the saved route, judged on the environment as it is now, when still valid."""
        saved = None if task.id in self.routes else self.store.load(task.id)
        if saved is None:
            return None
        self.methods[task.id] = saved.method
        rejudged = self._judge(task, saved)
        if not rejudged.success:
            return None
        self.restored.add(task.id)
        return rejudged

    def is_restored(self, task_id: str) -> bool:
        """Whether the remembered route of task_id came from disk rather than from a plan this run."""
        return task_id in self.restored

    # ----- judging and reacting to change -------------------------------------------------
    def _judge(self, task: TaskSpec, route: Route) -> Route:
        metrics = route.metrics
        with self.mirror.without_own_pipe(task.id):
            judged = judged_route(self.environment, task, route.curve, route.method, scenario=route.scenario,
                                  free_control_points=metrics.control_points if metrics else None,
                                  time_s=metrics.time_s if metrics else 0.0,
                                  raw_length=metrics.raw_length if metrics else None)
        judged.extras = route.extras
        return judged

    def decide(self, change: EnvironmentChange, interrupt: Callable[[], bool] | None = None
               ) -> dict[str, RerouteDecision] | None:
        """For each known task, in routing order: keep its route, or plan it again, and why
        (reroute_policy). A still-valid route takes the figures of the new environment. None when
        `interrupt` says, before a task is judged, that the environment changed meanwhile: the
        judgement would be of an environment that no longer is."""
        decisions = {}
        for task_id in self.layout_order():
            if interrupt is not None and interrupt():
                return None
            route, task = self.routes.get(task_id), self.tasks[task_id]
            rejudged = None if route is None else self._judge(task, route)
            decision = self.policy.decide(task_id, route, rejudged, change, task.diameter)
            if rejudged is not None:
                self.results[task_id] = rejudged  # what is published should a re-route not finish
                if rejudged.success:
                    self.routes[task_id] = rejudged  # same curve, figures for the new environment
            decisions[task_id] = decision
        return decisions

    def carry_out(self, decisions: dict[str, RerouteDecision],
                  progress: Callable[[LayoutProgress], None] | None = None,
                  interrupt: Callable[[], bool] | None = None) -> list[str]:
        """Act on `decide`'s verdicts: the invalid and unrouted tasks re-routed in order with rip-up
        (layout.recheck_layout, which judges every route once more and lets the neighbours of a pipe
        it moved get shorter); then each route the change could shorten planned once more, unless
        `interrupt` says a goal waits: those plans are optional, and what is left of them goes to
        `deferred` (`carry_out_deferred`). Returns what went wrong on the way (a planner's crash),
        one sentence per task."""
        self.deferred = []  # these decisions judge every task anew
        if self.register_pipes:
            before = {task_id: route.curve for task_id, route in self.routes.items()}
            order = self.layout_order()
            # A failed task is planned again only when the change may have opened a way.
            tasks = [self.tasks[t] for t in order if t in self.routes or decisions[t].action != "kept"]
            try:
                result = recheck_layout(self.environment, self._router(), dict(self.routes), tasks=tasks,
                                        order=[t.id for t in tasks], progress=self._tracked(progress),
                                        interrupt=interrupt,
                                        judged=[t for t, d in decisions.items() if d.still_valid])
            except Exception:  # a planner crashed: an invalid route must not stay a success
                for decision in decisions.values():
                    if not decision.still_valid and self.routes.pop(decision.task_id, None) is not None:
                        self.hold_pipe(decision.task_id)
                raise
            for task_id in result.order:
                self._remember(self.tasks[task_id], result.routes[task_id], keep_valid=False)
            shorter = [d for d in decisions.values() if d.still_valid and d.action != "kept"
                       and d.task_id in self.routes and self.routes[d.task_id].curve is before.get(d.task_id)]
        else:
            shorter = [d for d in decisions.values() if d.action != "kept"]
        return self._replan(shorter, progress, interrupt if self.register_pipes else None)  # valid ones only

    def carry_out_deferred(self, progress: Callable[[LayoutProgress], None] | None = None,
                           interrupt: Callable[[], bool] | None = None) -> tuple[list[str], list[str]]:
        """The deferred "shorter" re-plans (until `interrupt` again); -> (the tasks planned, problems)."""
        decisions, self.deferred = self.deferred, []
        decisions = [d for d in decisions if d.task_id in self.routes]  # a goal's failure may have dropped one
        problems = self._replan(decisions, progress, interrupt)
        planned = [d.task_id for d in decisions if d not in self.deferred]
        return planned, problems

    def _replan(self, decisions: list[RerouteDecision], progress: Callable[[LayoutProgress], None] | None,
                interrupt: Callable[[], bool] | None) -> list[str]:
        """`reroute` each decision in turn; the ones left when `interrupt` says so go to `deferred`
        (give an interrupt only for decisions that keep a valid route: an invalid one must not
        wait). -> problems, one sentence each."""
        problems = []
        step = self._tracked(progress)
        for index, decision in enumerate(decisions, start=1):
            if interrupt is not None and interrupt():
                self.deferred = decisions[index - 1:]
                break
            # One plan at a time: the node registers each moved pipe before the next is planned, so
            # every registration holds against the pipes registered before it.
            step(LayoutProgress(index, len(decisions), decision.task_id, "shorter"))
            try:
                self.reroute(decision)
            except Exception as error:  # one planner's crash must not skip the other routes
                if not decision.still_valid:
                    task = self.tasks[decision.task_id]
                    self._remember(task, Route(task=task.id, method=self.methods.get(task.id, self.method),
                                               scene=self.environment.scene.name, diameter=task.diameter,
                                               success=False, message=f"internal error: {type(error).__name__}: "
                                                                      f"{error}", error_code="INTERNAL"),
                                   keep_valid=False)
                    self.hold_pipe(task.id)
                problems.append(f"{decision.task_id}: re-routing failed: {type(error).__name__}: {error}")
        return problems

    def reroute(self, decision: RerouteDecision, progress: Callable | None = None) -> Route:
        """Carry out one decision; a new plan that is not SHORTER_BY_MM shorter than a still-valid
        route keeps the old one (so pipes that free each other settle)."""
        task = self.tasks[decision.task_id]
        current = self.routes.get(decision.task_id)
        if decision.action == "kept":
            return current
        still_valid = current if decision.still_valid else None
        method = self.methods.get(task.id, self.method)
        fine_tune = self._can_fine_tune(task.id, method)
        route = self._plan(task, method, episodes=self.finetune_episodes if fine_tune else None,
                           from_model=self.task_dir(task.id) if fine_tune else None, progress=progress)
        if still_valid is not None and (not route.success
                                        or route.metrics.length >= still_valid.metrics.length - SHORTER_BY_MM):
            return still_valid
        self._remember(task, route, keep_valid=False)
        self.hold_pipe(task.id)
        return route


def _broken_against(route: Route, task_ids: Collection[str]) -> bool:
    """Whether a failed route breaks a rule against the pipe of one of task_ids (its violations,
    an occupied port straight's among them)."""
    keys = {pipe_id(task_id) for task_id in task_ids}
    return not keys.isdisjoint(violation.detail for violation in route.violations)


def _goal_timed(route: Route, started: float) -> Route:
    """The goal's route with `metrics.time_s` its whole planning time since `started`: every plan the
    goal made (the quick plan, probes, the pipes moved to make room, the slow chain), not only the
    one that found the route. A goal whose quick plan failed and whose probe route was adopted used
    to report the probe's 1.0 s for 4.2 s of planning (new-6 of the service benchmark)."""
    if route.metrics is None:
        return route
    return replace(route, metrics=replace(route.metrics, time_s=time.perf_counter() - started))
