"""Each task's route, task and model on disk, so a restarted planner restores them.

`model_dir/<task id>/` holds `route.json` (the route JSON contract), `task.json` (the task the
route is for, mm) and whatever the method saves there (slpr: `model.pt`, `model.json`). A route is
written only once it was judged valid, and at once: a planner stopped mid-layout restores it.
"""

from __future__ import annotations

import json
from pathlib import Path

from slpr_env_server.scene import TaskSpec
from slpr_planner.route import Route, RouteFileError

ROUTE_FILE = "route.json"
TASK_FILE = "task.json"


class RouteStore:
    """The saved routes under model_dir; None: nothing is saved."""

    def __init__(self, model_dir: Path | None) -> None:
        self.model_dir = None if model_dir is None else Path(model_dir)

    def task_dir(self, task_id: str) -> Path | None:
        return None if self.model_dir is None else self.model_dir / task_id

    def save(self, task: TaskSpec, route: Route) -> None:
        task_dir = self.task_dir(task.id)
        if task_dir is None:
            return
        task_dir.mkdir(parents=True, exist_ok=True)
        route.to_json(task_dir / ROUTE_FILE)
        (task_dir / TASK_FILE).write_text(json.dumps(task.model_dump(mode="json"), indent=2) + "\n")

    def forget(self, task_id: str) -> None:
        """Remove task_id's saved route and task (a route saved during a plan that was undone)."""
        task_dir = self.task_dir(task_id)
        if task_dir is not None:
            for name in (ROUTE_FILE, TASK_FILE):
                (task_dir / name).unlink(missing_ok=True)

    def load(self, task_id: str) -> Route | None:
        """The saved route of task_id with its curve, or None when there is none or it cannot be read."""
        task_dir = self.task_dir(task_id)
        if task_dir is None or not (task_dir / ROUTE_FILE).is_file():
            return None
        try:
            saved = Route.from_json(task_dir / ROUTE_FILE)
        except RouteFileError:
            return None
        return saved if saved.curve is not None else None

    def has_model(self, task_id: str) -> bool:
        task_dir = self.task_dir(task_id)
        return task_dir is not None and task_dir.is_dir() and any(task_dir.glob("*.pt"))

    def saved_tasks(self, scene_name: str) -> tuple[list[TaskSpec], list[str]]:
        """The tasks of scene `scene_name` with a saved route, and one sentence per saved task that
        could not be read."""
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
            if saved.scene == scene_name and task.id == task_file.parent.name:
                tasks.append(task)
        return tasks, problems
