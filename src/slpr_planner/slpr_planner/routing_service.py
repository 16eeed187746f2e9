"""The planner node's brain, without ROS: route tasks as one layout, keep their models, re-route on change.

`RoutingService` owns a local `EngineEnvironment` that mirrors the env_server's state (obstacles
and registered pipes, built with the env_server's table settings), the routes it has published and
one model directory per task. Initial routing is one layout (`slpr_planner.layout`: documented
order, each valid route registered as pipe `pipe:<task>` before the next is planned, rip-up and
re-route when a task finds no valid route). The mirror holds this planner's pipes first; the node
sends them to the env_server (`pipe_updates`) and waits until its state holds them, so the mirror
is never more than one confirmed update ahead of what the env_server published.

On every environment change each route is judged again (obstacles and the other pipes,
evaluation.judged_route): the invalid ones are re-routed in layout order with rip-up
(layout.recheck_layout), and a route that the change could shorten (an obstacle or another pipe
near it removed or modified) is planned once more and replaced only when valid and shorter. A
route is only ever kept as a success after that judgement passed on the current environment.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import pipe_id, task_of_pipe
from slpr_env_server.scene import ObstacleSpec, TaskSpec
from slpr_planner.evaluation import judged_route
from slpr_planner.exact_check import mesh_signed_distance
from slpr_planner.layout import (CENTRELINE_STEP_MM, SHORTER_BY_MM, LayoutProgress, LayoutResult, recheck_layout,
                                 route_layout, routing_order)
from slpr_planner.error_codes import PlannerConfigError
from slpr_planner.planners import accepts, get_planner, run_planner
from slpr_planner.route import Route, RouteFileError

ROUTE_FILE = "route.json"
TASK_FILE = "task.json"
MESH_MATCH_MM = 1e-6  # vertices closer than this count as the same mesh (m <-> mm round trips)
KEPT_STAGES = ("layout", "rip-up", "re-route", "recheck")  # layout steps whose valid route becomes the task's


@dataclass
class EnvironmentChange:
    """What synchronisations changed: ids, and the geometry removed or replaced (for 'could shorten')."""

    version: int
    changed_ids: list[str] = field(default_factory=list)
    previous_meshes: dict[str, trimesh.Trimesh] = field(default_factory=dict)
    previous_pipes: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)  # centreline mm, diameter mm

    def __bool__(self) -> bool:
        return bool(self.changed_ids)

    def merge(self, later: EnvironmentChange) -> EnvironmentChange:
        """This change followed by `later`: the geometry before the first of them is what was removed."""
        merged = EnvironmentChange(later.version, self.changed_ids + [i for i in later.changed_ids
                                                                       if i not in self.changed_ids],
                                   dict(self.previous_meshes), dict(self.previous_pipes))
        for key, mesh in later.previous_meshes.items():
            merged.previous_meshes.setdefault(key, mesh)
        for key, pipe in later.previous_pipes.items():
            merged.previous_pipes.setdefault(key, pipe)
        return merged


@dataclass
class RerouteDecision:
    """What to do with one remembered route after a change, and why (for the log)."""

    task_id: str
    action: str  # "kept" or "fine-tuned"
    reason: str
    still_valid: bool  # the current route passed the re-check (a fine-tune must then beat it)


@dataclass
class PipeUpdate:
    """One change the env_server must apply so that it holds this planner's pipes as the mirror does."""

    operation: str  # ADD, MODIFY or REMOVE
    pipe_id: str
    centerline: np.ndarray | None = None  # (N,3) mm; None for REMOVE
    diameter: float = 0.0  # mm


def _same_mesh(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    return (a.vertices.shape == b.vertices.shape and a.faces.shape == b.faces.shape
            and bool(np.array_equal(a.faces, b.faces))
            and bool(np.allclose(a.vertices, b.vertices, atol=MESH_MATCH_MM, rtol=0.0)))


def same_centerline(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Whether two pipe centrelines (mm) are the same up to m <-> mm round trips."""
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and bool(np.allclose(a, b, atol=MESH_MATCH_MM, rtol=0.0))


def holds(pipes: dict[str, tuple[np.ndarray, float]], updates: list[PipeUpdate]) -> bool:
    """Whether a state's registered pipes (id -> (centreline mm, diameter mm)) include every update."""
    return all(u.pipe_id not in pipes if u.operation == "REMOVE"
               else u.pipe_id in pipes and same_centerline(pipes[u.pipe_id][0], u.centerline) for u in updates)


def _same_pipe(pipe, centerline: np.ndarray, diameter: float) -> bool:
    return abs(pipe.diameter - diameter) < MESH_MATCH_MM and same_centerline(pipe.centerline, np.asarray(centerline))


@dataclass
class _ServiceRouter:
    """layout.Router over this service: a saved route restored when still valid, slpr fine-tuned from its model."""

    service: RoutingService
    method: str

    def __call__(self, task: TaskSpec, environment: EngineEnvironment) -> Route:
        try:
            return self.service._plan_in_layout(task)
        except Exception as error:  # one planner's crash fails its task, not the whole layout
            return Route(task=task.id, method=self.service.methods.get(task.id, self.method),
                         scene=environment.scene.name, diameter=task.diameter, success=False,
                         message=f"internal error: {type(error).__name__}: {error}", error_code="INTERNAL")


class RoutingService:
    """Routes tasks as one layout on a mirrored environment and re-routes them when it changes.

    register_pipes False: every task is routed alone and no pipe is held (the behaviour before
    layouts, for comparisons).
    """

    def __init__(self, environment: EngineEnvironment, *, method: str = "slpr", model_dir: Path | None = None,
                 episodes: int | None = None, finetune_episodes: int = 100, seed: int = 0,
                 influence_mm: float = 100.0, recording=None, register_pipes: bool = True,
                 order: list[str] | None = None, method_options: dict[str, dict] | None = None) -> None:
        self.environment = environment
        self.recording = recording  # a rerun RecordingStream for the training curves, or None
        self.method = method
        self.method_options = dict(method_options or {})  # method -> its settings (ROS `<method>.<option>`)
        self.model_dir = None if model_dir is None else Path(model_dir)
        self.episodes = episodes
        self.finetune_episodes = finetune_episodes
        self.seed = seed
        self.influence_mm = influence_mm
        self.register_pipes = register_pipes
        self.order = list(order or [])  # tasks routed first, in this order; the rest in layout.default_order
        self.version = 0  # the env_server's version this mirror matches
        self.routes: dict[str, Route] = {}  # the valid route of each task that has one
        self.results: dict[str, Route] = {}  # the last outcome of each task: its valid route, or why it has none
        self.tasks: dict[str, TaskSpec] = {}
        self.restored: set[str] = set()
        self.methods: dict[str, str] = {}  # the method each task was last planned with
        self.server_pipes: dict[str, np.ndarray] = {}  # the centreline the env_server holds (or was sent) per pipe id
        self.sent: dict[str, np.ndarray] = {}  # the centreline this planner last sent per pipe id
        self._stage = "layout"  # the layout step being planned (from its progress report)

    # ----- the environment mirror ---------------------------------------------------------
    def adopt_cell_size(self, cell_size: float | None) -> bool:
        """Build tables as the env_server does (mm; None = each table's cell is its diameter).
        A different setting rebuilds the mirror from the scene; the next sync refills it. True if rebuilt."""
        if cell_size == self.environment.cell_size:
            return False
        self.environment = EngineEnvironment.from_scene(self.environment.scene, cell_size=cell_size)
        return True

    def sync(self, obstacles: dict[str, tuple[trimesh.Trimesh, bool]], version: int,
             pipes: dict[str, tuple[np.ndarray, float]] | None = None) -> EnvironmentChange:
        """Make the local environment hold exactly `obstacles` (id -> (mesh mm, attractive)) and
        registered `pipes` (id -> (centreline mm, diameter mm))."""
        env = self.environment
        pipes = pipes or {}
        change = EnvironmentChange(version=version)
        for key, (centerline, diameter) in pipes.items():
            if key not in env.pipe_ids():
                env.add_pipe(key, centerline, diameter)
            elif not _same_pipe(env.pipe(key), centerline, diameter):
                change.previous_pipes[key] = (env.pipe(key).centerline, env.pipe(key).diameter)
                env.modify_pipe(key, centerline, diameter)
            else:
                continue
            change.changed_ids.append(key)
        for key in env.pipe_ids():
            if key not in pipes:
                change.previous_pipes[key] = (env.pipe(key).centerline, env.pipe(key).diameter)
                env.remove_pipe(key)
                change.changed_ids.append(key)
        for obstacle_id in env.obstacle_ids():
            if obstacle_id not in obstacles:
                change.previous_meshes[obstacle_id] = env.obstacle_mesh(obstacle_id)
                env.remove_obstacle(obstacle_id)
                change.changed_ids.append(obstacle_id)
        for obstacle_id, (mesh, attractive) in obstacles.items():
            spec = ObstacleSpec.from_trimesh(obstacle_id, mesh, attractive=attractive)
            if obstacle_id not in env.obstacle_ids():
                env.add_obstacle(spec)
            elif _same_mesh(env.obstacle_mesh(obstacle_id), mesh) and env.obstacle(obstacle_id).attractive == attractive:
                continue
            else:
                change.previous_meshes[obstacle_id] = env.obstacle_mesh(obstacle_id)
                env.modify_obstacle(spec)
            change.changed_ids.append(obstacle_id)
        self.server_pipes = {key: centerline for key, (centerline, _) in pipes.items()}
        self.version = version
        return change

    def pipe_updates(self) -> list[PipeUpdate]:
        """What the env_server must apply to hold this planner's pipes as the mirror holds them.

        A pipe is sent only when the mirror's differs both from what the env_server holds and from
        what this planner last sent, and removed only when this planner registered it: a pipe of
        this planner's task that another planner sent is never fought over, so two planners never
        update each other in a loop. Each update counts as sent once returned.
        """
        if not self.register_pipes:
            return []
        updates = []
        held = set(self.environment.pipe_ids())
        for task_id in self.tasks:
            key = pipe_id(task_id)
            server, sent = self.server_pipes.get(key), self.sent.get(key)
            if key in held:
                centerline = self.environment.pipe(key).centerline
                if not (same_centerline(server, centerline) or same_centerline(sent, centerline)):
                    updates.append(PipeUpdate("ADD" if server is None else "MODIFY", key, centerline,
                                              self.environment.pipe(key).diameter))
                    self.sent[key] = self.server_pipes[key] = centerline
            elif sent is not None:
                del self.sent[key]
                if server is not None:
                    updates.append(PipeUpdate("REMOVE", key))
                    del self.server_pipes[key]
        return updates

    def hold_pipe(self, task_id: str) -> None:
        """Make the mirror hold task_id's valid route as its pipe (or no pipe when it has none)."""
        if not self.register_pipes:
            return
        key, route = pipe_id(task_id), self.routes.get(task_id)
        held = key in self.environment.pipe_ids()
        if route is None:
            if held:
                self.environment.remove_pipe(key)
            return
        centerline = route.curve.sample_by_arc_length(CENTRELINE_STEP_MM)
        if not held:
            self.environment.add_pipe(key, centerline, route.diameter)
        elif not _same_pipe(self.environment.pipe(key), centerline, route.diameter):
            self.environment.modify_pipe(key, centerline, route.diameter)

    # ----- routing ------------------------------------------------------------------------
    def task_dir(self, task_id: str) -> Path | None:
        return None if self.model_dir is None else self.model_dir / task_id

    def layout_order(self) -> list[str]:
        """The known tasks in routing order (`order` first, then layout.default_order)."""
        tasks = list(self.tasks.values())
        return routing_order(tasks, [t for t in self.order if t in self.tasks])

    def _plan(self, task: TaskSpec, method: str, *, episodes: int | None = None, from_model: Path | None = None,
              save_model: bool = True, progress: Callable | None = None, training_progress: Callable | None = None,
              cancel_checker: Callable[[], bool] = lambda: False) -> Route:
        """One plan of `task` with its own pipe lifted (every other pipe is an obstacle); not remembered.

        The method gets its configured settings plus each of this service's that it takes (seed,
        episodes, recording, training feedback, the model to start from and where to save it):
        no method is special-cased."""
        task_dir = self.task_dir(task.id)
        offered = {"seed": self.seed, "recording": self.recording, "training_progress": training_progress,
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
        with self._without_own_pipe(task.id):
            return run_planner(planner, task, self.environment, cancel_checker=cancel_checker, progress=progress)

    def route(self, task: TaskSpec, *, method: str | None = None, episodes: int | None = None,
              fresh_start: bool = False, progress: Callable | None = None,
              training_progress: Callable | None = None,
              cancel_checker: Callable[[], bool] = lambda: False) -> Route:
        """Plan `task` now (a goal), keeping clear of every other pipe. A task with a saved model is
        fine-tuned from it (`episodes`, default finetune_episodes) unless fresh_start; a fine-tune
        that fails trains anew. A successful route is remembered and saved with its model (the node
        then sends its pipe: `hold_pipe`, `pipe_updates`); a failed one changes nothing: the task
        keeps its valid route, and a task not known before is not remembered.

        progress(message, fraction) as for every planner; training_progress(TrainingProgress)
        after each training update (methods that take it: the action feedback).
        """
        method = method or self.method
        fine_tune = not fresh_start and self._can_fine_tune(task.id, method)
        route = self._plan(task, method, episodes=(episodes or self.finetune_episodes) if fine_tune else episodes,
                           from_model=self.task_dir(task.id) if fine_tune else None, progress=progress,
                           training_progress=training_progress, cancel_checker=cancel_checker)
        if fine_tune and not route.success and not cancel_checker():
            route = self._plan(task, method, episodes=episodes, progress=progress,
                               training_progress=training_progress, cancel_checker=cancel_checker)
        if route.success:
            self.methods[task.id] = method
            self._remember(task, route, keep_valid=True)
        return route

    def _can_fine_tune(self, task_id: str, method: str) -> bool:
        return accepts(method, "from_model") and self.has_model(task_id)

    def route_layout(self, tasks: list[TaskSpec], progress: Callable[[LayoutProgress], None] | None = None
                     ) -> LayoutResult | None:
        """Route `tasks` as one layout (layout.route_layout) in routing order; a task with a saved route
        that is still valid keeps it. None when pipes are not registered: each task is routed alone."""
        for task in tasks:
            self.tasks[task.id] = task
        order = [t for t in self.order if t in {task.id for task in tasks}]
        if not self.register_pipes:
            for task_id in routing_order(tasks, order):
                self._remember(self.tasks[task_id], self._plan_in_layout(self.tasks[task_id]), keep_valid=False)
            return None
        result = route_layout(self.environment, self._router(), tasks=tasks, order=order,
                              progress=self._tracked(progress))
        for task_id in result.order:
            self._remember(self.tasks[task_id], result.routes[task_id], keep_valid=False)
        return result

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

    def _plan_in_layout(self, task: TaskSpec) -> Route:
        restored = self._restorable(task) if self._stage == "layout" else None
        if restored is not None:
            return restored
        method = self.methods.get(task.id, self.method)
        fine_tune = self._can_fine_tune(task.id, method)
        kept = self._stage in KEPT_STAGES
        route = self._plan(task, method, episodes=self.finetune_episodes if fine_tune else None,
                           from_model=self.task_dir(task.id) if fine_tune else None, save_model=kept)
        if fine_tune and kept and not route.success:  # the old policy cannot adapt: train anew
            route = self._plan(task, method, save_model=True)
        if kept and route.success:
            self._save(task, route)  # on disk at once: a planner stopped mid-layout restores it
        return route

    def _remember(self, task: TaskSpec, route: Route, *, keep_valid: bool) -> None:
        """Record a task's outcome; a valid route is saved. keep_valid: a failed plan leaves the task's
        valid route (a failed goal); else the task has no route any more (the layout judged it)."""
        self.tasks[task.id] = task
        if route.success:
            self.routes[task.id] = route
            self.results[task.id] = route
            self._save(task, route)
        elif not keep_valid or task.id not in self.routes:
            self.routes.pop(task.id, None)
            self.restored.discard(task.id)
            self.results[task.id] = route

    def _save(self, task: TaskSpec, route: Route) -> None:
        task_dir = self.task_dir(task.id)
        if task_dir is None:
            return
        task_dir.mkdir(parents=True, exist_ok=True)
        route.to_json(task_dir / ROUTE_FILE)
        (task_dir / TASK_FILE).write_text(json.dumps(task.model_dump(mode="json"), indent=2) + "\n")

    def saved_tasks(self) -> tuple[list[TaskSpec], list[str]]:
        """The tasks of this scene with a route saved in model_dir (a restarted planner restores them
        whatever its parameters), and one sentence per saved task that could not be read."""
        if self.model_dir is None or not self.model_dir.is_dir():
            return [], []
        tasks, problems = [], []
        for task_file in sorted(self.model_dir.glob(f"*/{TASK_FILE}")):
            try:
                task = TaskSpec.model_validate_json(task_file.read_text())
                saved = Route.from_json(task_file.parent / ROUTE_FILE)
            except (OSError, ValueError) as error:  # RouteFileError and pydantic's errors are ValueErrors
                problems.append(f"{task_file.parent}: not restored: {error}")
                continue
            if saved.scene == self.environment.scene.name and task.id == task_file.parent.name:
                tasks.append(task)
        return tasks, problems

    def has_model(self, task_id: str) -> bool:
        task_dir = self.task_dir(task_id)
        return task_dir is not None and task_dir.is_dir() and any(task_dir.glob("*.pt"))

    def _restorable(self, task: TaskSpec) -> Route | None:
        """After a restart: the saved route, judged on the environment as it is now, when still valid."""
        task_dir = self.task_dir(task.id)
        if task.id in self.routes or task_dir is None or not (task_dir / ROUTE_FILE).is_file():
            return None
        try:
            saved = Route.from_json(task_dir / ROUTE_FILE)
        except RouteFileError:
            return None
        if saved.curve is None:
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

    # ----- multi-pipe routing -------------------------------------------------------------
    @contextmanager
    def _without_own_pipe(self, task_id: str) -> Iterator[None]:
        """A task's own registered pipe is not an obstacle to itself: lift it while planning or judging."""
        key = pipe_id(task_id)
        if key not in self.environment.pipe_ids():
            yield
            return
        pipe = self.environment.pipe(key)
        self.environment.remove_pipe(key)
        try:
            yield
        finally:
            self.environment.add_pipe(key, pipe.centerline, pipe.diameter)

    def _judge(self, task: TaskSpec, route: Route) -> Route:
        metrics = route.metrics
        with self._without_own_pipe(task.id):
            judged = judged_route(self.environment, task, route.curve, route.method, scenario=route.scenario,
                                  free_control_points=metrics.control_points if metrics else None,
                                  time_s=metrics.time_s if metrics else 0.0,
                                  raw_length=metrics.raw_length if metrics else None)
        judged.extras = route.extras
        return judged

    # ----- reacting to change -------------------------------------------------------------
    def _near(self, task_id: str, route: Route, change: EnvironmentChange, diameter: float) -> list[str]:
        """Ids of the removed/replaced obstacles and other pipes whose old geometry ran within reach of route."""
        samples = route.curve.sample_by_arc_length(5.0)
        reach = self.influence_mm + diameter / 2
        near = [i for i, mesh in change.previous_meshes.items()
                if float(mesh_signed_distance(samples, mesh.vertices, mesh.faces).min()) < reach]
        for key, (centerline, pipe_diameter) in change.previous_pipes.items():
            if task_of_pipe(key) == task_id:
                continue  # its own old pipe frees nothing for it
            if float(cKDTree(centerline).query(samples)[0].min()) - pipe_diameter / 2 < reach:
                near.append(key)
        return near

    def decide(self, change: EnvironmentChange) -> dict[str, RerouteDecision]:
        """For each known task, in routing order: keep its route, or plan it again (and why). A task
        whose last plan failed is planned again: the change may have opened a way."""
        decisions = {}
        for task_id in self.layout_order():
            route = self.routes.get(task_id)
            task = self.tasks[task_id]
            if route is None:
                decisions[task_id] = (RerouteDecision(task_id, "fine-tuned", "its last plan failed", False) if change
                                      else RerouteDecision(task_id, "kept", "no valid route; nothing changed", False))
                continue
            rejudged = self._judge(task, route)
            if not rejudged.success:
                self.results[task_id] = rejudged  # what is published should the re-route not finish
                decisions[task_id] = RerouteDecision(task_id, "fine-tuned", f"now invalid: {rejudged.message}", False)
                continue
            self.routes[task_id] = self.results[task_id] = rejudged  # same curve, figures for the new environment
            near = self._near(task_id, route, change, task.diameter)
            if near:
                decisions[task_id] = RerouteDecision(
                    task_id, "fine-tuned", f"could be shorter: {', '.join(near)} changed within "
                                           f"{self.influence_mm:.0f} mm", True)
            else:
                decisions[task_id] = RerouteDecision(task_id, "kept", "still valid", True)
        return decisions

    def carry_out(self, decisions: dict[str, RerouteDecision],
                  progress: Callable[[LayoutProgress], None] | None = None) -> list[str]:
        """Act on `decide`'s verdicts: the invalid and unrouted tasks re-routed in order with rip-up
        (layout.recheck_layout, which judges every route once more and lets the neighbours of a pipe
        it moved get shorter); then each route the change could shorten planned once more.
        Returns what went wrong on the way (a planner's crash), one sentence per task."""
        problems = []
        if self.register_pipes:
            before = {task_id: route.curve for task_id, route in self.routes.items()}
            order = self.layout_order()
            # A failed task is planned again only when the change may have opened a way.
            tasks = [self.tasks[t] for t in order if t in self.routes or decisions[t].action != "kept"]
            try:
                result = recheck_layout(self.environment, self._router(), dict(self.routes),
                                        tasks=tasks, order=[t.id for t in tasks], progress=self._tracked(progress))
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
        for decision in shorter:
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
