"""The planner's read-only mirror of the env_server's environment, and the pipes it sends there.

The env_server owns the environment; the planner holds a copy of the state it last published
(obstacles and registered pipes, tables built with the env_server's settings) and changes it only
by applying those states (`sync`, through `changes.apply_change`, the one add/modify/remove
dispatch), by applying the pipe updates the env_server answered it accepted, version by version,
before their state comes (`advance`), or by placing its own routed pipes ahead of the env_server
(`hold_pipe`), which it then sends as updates (`pipe_updates`) and waits for. So the mirror is
never more than its own sent updates ahead of what the env_server holds.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import trimesh

from slpr_env_server.changes import Change, apply_change
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import own_ids, pipe_id
from slpr_env_server.scene import ObstacleSpec

MESH_MATCH_MM = 1e-6  # vertices closer than this count as the same mesh (m <-> mm round trips)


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

    def without(self, ids: Collection[str]) -> EnvironmentChange:
        """This change less the given ids (the pipes of a layout being routed: placing them is the
        layout, not a design change its routes must react to)."""
        return EnvironmentChange(self.version, [i for i in self.changed_ids if i not in ids],
                                 {k: m for k, m in self.previous_meshes.items() if k not in ids},
                                 {k: p for k, p in self.previous_pipes.items() if k not in ids})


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


class EnvironmentMirror:
    """The env_server's last published state, plus this planner's pipes not yet confirmed.

    register_pipes False: the planner holds and sends no pipes (every task routed alone).
    """

    def __init__(self, environment: EngineEnvironment, *, register_pipes: bool = True) -> None:
        self.environment = environment
        self.register_pipes = register_pipes
        self.version = 0  # the env_server's version this mirror matches
        self.server_pipes: dict[str, np.ndarray] = {}  # the centreline the env_server holds (or was sent) per pipe id
        self.confirmed: dict[str, np.ndarray] = {}  # the centreline per pipe id of the last published state
        self.sent: dict[str, np.ndarray] = {}  # the centreline this planner last sent per pipe id
        self.reserved: set[str] = set()  # the tasks whose port straights the last published state reserves

    def adopt_cell_size(self, cell_size: float | None) -> bool:
        """Build tables as the env_server does (mm; None = each table's cell is its diameter).
        A different setting rebuilds the mirror from the scene; the next sync refills it. True if rebuilt."""
        if cell_size == self.environment.cell_size:
            return False
        self.environment = EngineEnvironment.from_scene(self.environment.scene, cell_size=cell_size)
        return True

    def sync(self, obstacles: dict[str, tuple[trimesh.Trimesh, bool]], version: int,
             pipes: dict[str, tuple[np.ndarray, float]] | None = None,
             reserved: Collection[str] = ()) -> EnvironmentChange:
        """Make the environment hold exactly `obstacles` (id -> (mesh mm, attractive)), registered
        `pipes` (id -> (centreline mm, diameter mm)) and the port straights of the `reserved` scene
        tasks, as one published state. (The env_server reserves them once, at its start: they are
        no design change to react to.)"""
        env = self.environment
        pipes = pipes or {}
        change = EnvironmentChange(version=version)
        env.release_port_straights([t for t in env.reserved_tasks() if t not in reserved])
        env.reserve_port_straights([task for task in env.scene.tasks if task.id in reserved])

        def apply(operation: str, key: str, **geometry) -> None:
            apply_change(env, Change(operation, key, **geometry))
            change.changed_ids.append(key)

        for key, (centerline, diameter) in pipes.items():
            if key not in env.pipe_ids():
                apply("ADD", key, pipe=(centerline, diameter))
            elif not _same_pipe(env.pipe(key), centerline, diameter):
                change.previous_pipes[key] = (env.pipe(key).centerline, env.pipe(key).diameter)
                apply("MODIFY", key, pipe=(centerline, diameter))
        for key in env.pipe_ids():
            if key not in pipes:
                change.previous_pipes[key] = (env.pipe(key).centerline, env.pipe(key).diameter)
                apply("REMOVE", key)
        for obstacle_id in env.obstacle_ids():
            if obstacle_id not in obstacles:
                change.previous_meshes[obstacle_id] = env.obstacle_mesh(obstacle_id)
                apply("REMOVE", obstacle_id)
        for obstacle_id, (mesh, attractive) in obstacles.items():
            spec = ObstacleSpec.from_trimesh(obstacle_id, mesh, attractive=attractive)
            if obstacle_id not in env.obstacle_ids():
                apply("ADD", obstacle_id, obstacle=spec)
            elif not (_same_mesh(env.obstacle_mesh(obstacle_id), mesh)
                      and env.obstacle(obstacle_id).attractive == attractive):
                change.previous_meshes[obstacle_id] = env.obstacle_mesh(obstacle_id)
                apply("MODIFY", obstacle_id, obstacle=spec)
        self.server_pipes = {key: centerline for key, (centerline, _) in pipes.items()}
        self.confirmed = dict(self.server_pipes)
        self.version = version
        self.reserved = set(reserved)
        return change

    def reserves_own_straights(self) -> bool:
        """Whether the environment reserves port straights that the env_server does not (a goal's
        rip-up holds those of its planner's other goals, `layout.make_room`): its tables then
        differ from the env_server's on purpose."""
        return set(self.environment.reserved_tasks()) != self.reserved

    def pipe_updates(self, task_ids) -> list[PipeUpdate]:
        """What the env_server must apply to hold the pipes of `task_ids` as the mirror holds them.

        A pipe is sent only when the mirror's differs both from what the env_server holds and from
        what this planner last sent, and removed only when this planner registered it: a pipe of
        this planner's task that another planner sent is never fought over, so two planners never
        update each other in a loop. Each update counts as sent once returned.
        """
        if not self.register_pipes:
            return []
        updates = []
        held = set(self.environment.pipe_ids())
        for task_id in task_ids:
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

    def advance(self, version: int, change: Change, *, own: bool) -> EnvironmentChange:
        """The env_server accepted the pipe `change` as `version`, the one after this mirror's (its
        answer and the update say so before its state comes): make the mirror that state. Another
        planner's pipe is applied here as the env_server applied it; this planner's own the mirror
        holds already. The state, when it comes, changes nothing."""
        if version != self.version + 1:
            raise ValueError(f"version {version} does not follow the mirror's {self.version}")
        env, result = self.environment, EnvironmentChange(version=version)
        held = env.pipe(change.id) if change.id in env.pipe_ids() else None
        if not own and not (held is None and change.pipe is None):
            if held is None:
                apply_change(env, Change("ADD", change.id, pipe=change.pipe))
            elif change.pipe is None or not _same_pipe(held, *change.pipe):
                result.previous_pipes[change.id] = (held.centerline, held.diameter)
                apply_change(env, Change("REMOVE" if change.pipe is None else "MODIFY", change.id, pipe=change.pipe))
            if result.previous_pipes or held is None:
                result.changed_ids.append(change.id)
        for pipes in [self.confirmed] if own else [self.confirmed, self.server_pipes]:
            if change.pipe is None:
                pipes.pop(change.id, None)
            else:
                pipes[change.id] = change.pipe[0]
        self.version = version
        return result

    def adopt_pipe(self, task_id: str) -> None:
        """task_id's pipe, registered by another planner, is this planner's from now on: count the
        env_server's as sent by this planner, so that moving or dropping it is sent."""
        key = pipe_id(task_id)
        if key in self.server_pipes:
            self.sent[key] = self.server_pipes[key]

    def release_pipe(self, task_id: str) -> None:
        """task_id's pipe is another planner's from now on: never send it again."""
        self.sent.pop(pipe_id(task_id), None)

    def refused(self, task_id: str) -> None:
        """The env_server refused this planner's last update of task_id's pipe: it holds what it
        held before (the next state says so too)."""
        key = pipe_id(task_id)
        self.sent.pop(key, None)
        if key in self.confirmed:
            self.server_pipes[key] = self.confirmed[key]
        else:
            self.server_pipes.pop(key, None)

    def hold_pipe(self, task_id: str, centerline: np.ndarray | None, diameter: float = 0.0) -> None:
        """Make the mirror hold task_id's pipe (centreline (N,3) mm, diameter mm), or none for None."""
        if not self.register_pipes:
            return
        key = pipe_id(task_id)
        held = key in self.environment.pipe_ids()
        if centerline is None:
            if held:
                self.environment.remove_pipe(key)
        elif not held:
            self.environment.add_pipe(key, centerline, diameter)
        elif not _same_pipe(self.environment.pipe(key), centerline, diameter):
            self.environment.modify_pipe(key, centerline, diameter)

    @contextmanager
    def without_own_pipe(self, task_id: str) -> Iterator[None]:
        """A task's own registered pipe and reserved port straights are not obstacles to itself: lift
        them while planning or judging."""
        with self.environment.lifted(own_ids(task_id)):
            yield
