"""The planner node's brain, without ROS: route tasks, keep their models, re-route on change.

`RoutingService` owns a local `EngineEnvironment` that mirrors the env_server's obstacle set,
the routes it has published and one model directory per task. On every environment change it
re-judges each route against the new environment: a route that now breaks a rule, or that
the change could shorten (an obstacle near it removed or modified), is fine-tuned from its saved
model; every other route is kept as it is. A route is only ever kept as a success after the
exact mesh check (evaluation.judged_route) passed on the current environment.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import PIPE_PREFIX
from slpr_env_server.scene import ObstacleSpec, TaskSpec
from slpr_planner.evaluation import judged_route
from slpr_planner.exact_check import mesh_signed_distance
from slpr_planner.planners import RoutingError, get_planner, run_planner
from slpr_planner.route import Route, RouteFileError

PIPE_SAMPLE_MM = 5.0
ROUTE_FILE = "route.json"
TASK_FILE = "task.json"
MESH_MATCH_MM = 1e-6  # vertices closer than this count as the same mesh (m <-> mm round trips)


@dataclass
class EnvironmentChange:
    """What one synchronisation changed: ids, and the geometry removed or replaced (for 'could shorten')."""

    version: int
    changed_ids: list[str] = field(default_factory=list)
    previous_meshes: dict[str, trimesh.Trimesh] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.changed_ids)


@dataclass
class RerouteDecision:
    """What to do with one remembered route after a change, and why (for the log)."""

    task_id: str
    action: str  # "kept" or "fine-tuned"
    reason: str
    still_valid: bool  # the current route passed the re-check (a fine-tune must then beat it)


def _same_mesh(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    return (a.vertices.shape == b.vertices.shape and a.faces.shape == b.faces.shape
            and bool(np.array_equal(a.faces, b.faces))
            and bool(np.allclose(a.vertices, b.vertices, atol=MESH_MATCH_MM, rtol=0.0)))


def _same_pipe(pipe, centerline: np.ndarray, diameter: float) -> bool:
    return (pipe.centerline.shape == np.shape(centerline) and abs(pipe.diameter - diameter) < MESH_MATCH_MM
            and bool(np.allclose(pipe.centerline, centerline, atol=MESH_MATCH_MM, rtol=0.0)))


class RoutingService:
    """Routes tasks on a mirrored environment and re-routes them when it changes."""

    def __init__(self, environment: EngineEnvironment, *, method: str = "slpr", model_dir: Path | None = None,
                 episodes: int | None = None, finetune_episodes: int = 100, seed: int = 0,
                 influence_mm: float = 100.0, recording=None) -> None:
        self.environment = environment
        self.recording = recording  # a rerun RecordingStream for the training curves, or None
        self.method = method
        self.model_dir = None if model_dir is None else Path(model_dir)
        self.episodes = episodes
        self.finetune_episodes = finetune_episodes
        self.seed = seed
        self.influence_mm = influence_mm
        self.version = 0  # the env_server's version this mirror matches
        self.routes: dict[str, Route] = {}
        self.tasks: dict[str, TaskSpec] = {}
        self.restored: set[str] = set()
        self.methods: dict[str, str] = {}  # the method each task was last planned with
        self.registered: dict[str, np.ndarray] = {}  # the centreline last registered per task

    # ----- the environment mirror ---------------------------------------------------------
    def sync(self, obstacles: dict[str, tuple[trimesh.Trimesh, bool]], version: int,
             pipes: dict[str, tuple[np.ndarray, float]] | None = None) -> EnvironmentChange:
        """Make the local environment hold exactly `obstacles` (id -> (mesh mm, attractive)) and
        registered `pipes` (id -> (centreline mm, diameter mm))."""
        env = self.environment
        change = EnvironmentChange(version=version)
        for pipe_id, (centerline, diameter) in (pipes or {}).items():
            if pipe_id not in env.pipe_ids():
                env.add_pipe(pipe_id, centerline, diameter)
            elif not _same_pipe(env.pipe(pipe_id), centerline, diameter):
                env.modify_pipe(pipe_id, centerline, diameter)
            else:
                continue
            change.changed_ids.append(pipe_id)
        for pipe_id in env.pipe_ids():
            if pipe_id not in (pipes or {}):
                env.remove_pipe(pipe_id)
                change.changed_ids.append(pipe_id)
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
        self.version = version
        return change

    # ----- routing ------------------------------------------------------------------------
    def task_dir(self, task_id: str) -> Path | None:
        return None if self.model_dir is None else self.model_dir / task_id

    def route(self, task: TaskSpec, *, method: str | None = None, episodes: int | None = None,
              from_model: Path | None = None, progress: Callable | None = None,
              training_progress: Callable | None = None,
              cancel_checker: Callable[[], bool] = lambda: False) -> Route:
        """Plan `task` now; a successful route is remembered (and saved with its model).

        progress(message, fraction) as for every planner; training_progress(TrainingProgress)
        after each PPO update (slpr only: the action feedback).
        """
        method = method or self.method
        options: dict = {}
        if method == "slpr":
            options = {"seed": self.seed, "recording": self.recording, "training_progress": training_progress}
            if episodes is not None or self.episodes is not None:
                options["episodes"] = episodes if episodes is not None else self.episodes
            if from_model is not None:
                options["from_model"] = str(from_model)
            task_dir = self.task_dir(task.id)
            if task_dir is not None:
                options["save_model"] = str(task_dir)
        try:
            planner = get_planner(method, **options)
        except RoutingError as error:  # unknown method or bad options: the caller's mistake
            return Route(task=task.id, method=method, scene=self.environment.scene.name, diameter=task.diameter,
                         success=False, message=f"{type(error).__name__}: {error}")
        with self._without_own_pipe(task.id):
            route = run_planner(planner, task, self.environment, cancel_checker=cancel_checker, progress=progress)
        self.tasks[task.id] = task
        self.methods[task.id] = method
        if route.success:
            self.routes[task.id] = route
            self._save(task, route)
        return route

    def _save(self, task: TaskSpec, route: Route) -> None:
        task_dir = self.task_dir(task.id)
        if task_dir is None:
            return
        task_dir.mkdir(parents=True, exist_ok=True)
        route.to_json(task_dir / ROUTE_FILE)
        (task_dir / TASK_FILE).write_text(json.dumps(task.model_dump(mode="json"), indent=2) + "\n")

    def has_model(self, task_id: str) -> bool:
        task_dir = self.task_dir(task_id)
        return task_dir is not None and task_dir.is_dir() and any(task_dir.glob("*.pt"))

    def restore(self, task: TaskSpec) -> Route | None:
        """After a restart: the saved route if it still holds, else a fine-tune of the saved model."""
        task_dir = self.task_dir(task.id)
        if task_dir is None or not (task_dir / ROUTE_FILE).is_file():
            return None
        self.restored.discard(task.id)
        try:
            saved = Route.from_json(task_dir / ROUTE_FILE)
        except RouteFileError:
            return None
        self.tasks[task.id] = task
        if saved.curve is not None:
            rejudged = self._judge(task, saved)
            if rejudged.success:
                self.routes[task.id] = rejudged
                self.restored.add(task.id)
                return rejudged
        if saved.method == "slpr" and self.has_model(task.id):
            return self.route(task, episodes=self.finetune_episodes, from_model=task_dir)
        return self.route(task, method=saved.method)

    def is_restored(self, task_id: str) -> bool:
        """Whether the remembered route of task_id came from disk rather than from a plan this run."""
        return task_id in self.restored

    # ----- multi-pipe routing -------------------------------------------------------------
    @contextmanager
    def _without_own_pipe(self, task_id: str) -> Iterator[None]:
        """A task's own registered pipe is not an obstacle to itself: lift it while planning or judging."""
        pipe_id = PIPE_PREFIX + task_id
        if pipe_id not in self.environment.pipe_ids():
            yield
            return
        pipe = self.environment.pipe(pipe_id)
        self.environment.remove_pipe(pipe_id)
        try:
            yield
        finally:
            self.environment.add_pipe(pipe_id, pipe.centerline, pipe.diameter)

    def _judge(self, task: TaskSpec, route: Route) -> Route:
        with self._without_own_pipe(task.id):
            return judged_route(self.environment, task, route.curve, route.method,
                                free_control_points=route.metrics.control_points if route.metrics else None)

    def register_pipe(self, task_id: str) -> tuple[str, bool, np.ndarray, float] | None:
        """Make task_id's route an EC locally (later pipes keep clearance from it at once);
        (pipe id, whether it is new, centreline mm, diameter mm) for the env_server update, or
        None when this planner already registered this very route (nothing to tell anyone)."""
        route = self.routes[task_id]
        pipe_id = PIPE_PREFIX + task_id
        centerline = route.curve.sample_by_arc_length(PIPE_SAMPLE_MM)
        sent = self.registered.get(task_id)
        if sent is not None and sent.shape == centerline.shape and np.allclose(sent, centerline, atol=MESH_MATCH_MM):
            return None  # compare with what this planner sent, not with the mirror: two planners never ping-pong
        self.registered[task_id] = centerline
        is_new = pipe_id not in self.environment.pipe_ids()
        if is_new:
            self.environment.add_pipe(pipe_id, centerline, route.diameter)
        elif not _same_pipe(self.environment.pipe(pipe_id), centerline, route.diameter):
            self.environment.modify_pipe(pipe_id, centerline, route.diameter)
        return pipe_id, is_new, centerline, route.diameter

    # ----- reacting to change -------------------------------------------------------------
    def _near(self, route: Route, meshes: dict[str, trimesh.Trimesh], diameter: float) -> list[str]:
        samples = route.curve.sample_by_arc_length(5.0)
        reach = self.influence_mm + diameter / 2
        return [i for i, mesh in meshes.items()
                if float(mesh_signed_distance(samples, mesh.vertices, mesh.faces).min()) < reach]

    def decide(self, change: EnvironmentChange) -> dict[str, RerouteDecision]:
        """For each known task: keep its route, or fine-tune it (and why). A task whose last plan
        failed is planned again: the change may have opened a way."""
        decisions = {}
        for task_id in self.tasks:
            if task_id not in self.routes:
                decisions[task_id] = RerouteDecision(task_id, "fine-tuned", "its last plan failed", False)
        for task_id, route in self.routes.items():
            task = self.tasks[task_id]
            rejudged = self._judge(task, route)
            if not rejudged.success:
                decisions[task_id] = RerouteDecision(task_id, "fine-tuned", f"now invalid: {rejudged.message}", False)
                continue
            self.routes[task_id] = rejudged  # same curve, figures for the new environment
            near = self._near(route, change.previous_meshes, task.diameter)
            if near:
                decisions[task_id] = RerouteDecision(
                    task_id, "fine-tuned", f"could be shorter: {', '.join(near)} changed within "
                                           f"{self.influence_mm:.0f} mm", True)
            else:
                decisions[task_id] = RerouteDecision(task_id, "kept", "still valid", True)
        return decisions

    def reroute(self, decision: RerouteDecision, progress: Callable | None = None) -> Route:
        """Carry out one decision; a fine-tune that does worse than a still-valid route keeps the old one."""
        task = self.tasks[decision.task_id]
        current = self.routes.get(decision.task_id)
        if decision.action == "kept":
            return current
        still_valid = current if decision.still_valid else None
        method = self.methods.get(task.id, self.method)
        self.routes.pop(decision.task_id, None)
        try:
            if method == "slpr" and self.has_model(task.id):
                route = self.route(task, method=method, episodes=self.finetune_episodes,
                                   from_model=self.task_dir(task.id), progress=progress)
            else:
                route = self.route(task, method=method, progress=progress)
        except Exception:
            if still_valid is not None:  # a crash in a planner must not lose a valid route
                self.routes[task.id] = still_valid
            raise
        if still_valid is not None and (not route.success or route.metrics.length >= still_valid.metrics.length):
            self.routes[task.id] = still_valid
            self._save(task, still_valid)
            return still_valid
        return route
