"""RoutePipe goals checked at the door: every field within documented bounds before any work is queued.

A goal that fails here is answered at once with its code (the node accepts it and aborts it with
the code: an action's plain rejection carries no reason) and never reaches the worker, the
mirror or the latched topics. The bounds keep what one goal can cost small and predictable:

- `method`: empty (the node's default) or a registered method name (UNKNOWN_METHOD).
- `task.id`: a ROS name part of at most MAX_TASK_ID_CHARS characters, letters, digits, `_` and
  `-`, starting with a letter (it becomes `/slpr/paths/<id>` with `-` as `_`) (BAD_GOAL).
- A goal that gives only `task.id` (diameter 0, all ports zero) routes the scene's task of that
  id (UNKNOWN_TASK when there is none).
- `task.diameter`: one of the scene's task diameters (BAD_GOAL): the env_server publishes tables
  for those only, and each new diameter would cost the planner a table of its own.
- Ports: finite, non-zero directions (BAD_GOAL); positions within PORT_MARGIN_MM of the layout
  space's bounds (START_INVALID / TARGET_INVALID), so no search starts far outside the engine.
- `episodes`: at most MAX_EPISODES (BAD_GOAL); 0 is the node's default.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

from slpr_env_server.errors import SceneError
from slpr_env_server.scene import Scene, TaskSpec
from slpr_planner.error_codes import BadGoal, GoalOccupied, StartOccupied, UnknownMethod, UnknownTask
from slpr_planner.messages import task_from_msg
from slpr_planner.planners import available_methods

MAX_TASK_ID_CHARS = 64
TASK_ID = re.compile(rf"[A-Za-z][A-Za-z0-9_-]{{0,{MAX_TASK_ID_CHARS - 1}}}")
MAX_EPISODES = 1_000_000  # PPO's curve is one row per episode: a few MB at this bound
PORT_MARGIN_MM = 100.0
DIAMETER_MATCH_MM = 1e-6  # m <-> mm round trips
SHOWN_CHARS = 40  # of a refused name in the message (a 10,000-character id is not echoed)


@dataclass(frozen=True)
class RouteGoal:
    """A goal that passed the door: the task to route (mm) and how."""

    task: TaskSpec
    method: str
    episodes: int | None  # None: the node's default
    fresh_start: bool  # train anew even when the task has a saved model


def _shown(text: str) -> str:
    return repr(text if len(text) <= SHOWN_CHARS else text[:SHOWN_CHARS] + "...")


def _id_only(task_msg) -> bool:
    values = [task_msg.diameter]
    for port in (task_msg.start, task_msg.target):
        values += [port.position.x, port.position.y, port.position.z,
                   port.direction.x, port.direction.y, port.direction.z]
    return all(v == 0.0 for v in values)


def checked_goal(goal, scene: Scene, default_method: str) -> RouteGoal:
    """The goal (a RoutePipe.Goal) resolved against the scene; raises the typed error of the first
    field out of bounds (UnknownMethod, BadGoal, UnknownTask, StartOccupied, GoalOccupied)."""
    method = goal.method or default_method
    if method not in available_methods():
        raise UnknownMethod(f"unknown method {_shown(method)}; available: {', '.join(available_methods())}")
    task_id = goal.task.id
    if not TASK_ID.fullmatch(task_id):
        raise BadGoal(f"task.id {_shown(task_id)} ({len(task_id)} characters) must be 1 to {MAX_TASK_ID_CHARS} "
                      "letters, digits, '_' or '-', starting with a letter")
    if goal.episodes > MAX_EPISODES:
        raise BadGoal(f"episodes must be at most {MAX_EPISODES}, got {goal.episodes}")
    if _id_only(goal.task):
        try:
            task = scene.task(task_id)
        except SceneError:
            raise UnknownTask(f"the goal gives only task.id {task_id!r} and scene {scene.name!r} has no such task; "
                              f"known: {', '.join(t.id for t in scene.tasks)}") from None
    else:
        try:
            task = task_from_msg(goal.task)
        except SceneError as error:
            raise BadGoal(str(error)) from None
        diameters = sorted({t.diameter for t in scene.tasks})
        if not any(abs(task.diameter - d) < DIAMETER_MATCH_MM for d in diameters):
            raise BadGoal(f"task.diameter {task.diameter:g} mm: tables exist for {diameters} mm only "
                          "(the scene's task diameters)")
        _check_port(scene, task.start.point, "start", StartOccupied)
        _check_port(scene, task.target.point, "target", GoalOccupied)
    return RouteGoal(task, method, goal.episodes or None, bool(goal.fresh_start))


def _check_port(scene: Scene, point, end: str, error: type) -> None:
    layout = scene.layout.space()
    x, y, z = point
    rho = math.hypot(x, y)
    if not (layout.z_min - PORT_MARGIN_MM <= z <= layout.z_max + PORT_MARGIN_MM
            and rho <= layout.rho_max + PORT_MARGIN_MM):
        raise error(f"the {end} port ({x:.1f}, {y:.1f}, {z:.1f}) mm lies more than {PORT_MARGIN_MM:.0f} mm outside "
                    f"the layout space (z {layout.z_min:g} to {layout.z_max:g} mm, rho up to {layout.rho_max:g} mm)")
