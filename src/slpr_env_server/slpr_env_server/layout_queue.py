"""The layout queue: which planner holds which task when several planners route one layout.

Plain Python, owned by the env_server (the one owner of the layout): a planner claims the next task
no planner holds, in the routing order it asks with, and may take over tasks held by others to rip
up and re-route their pipes. Every task has at most one holder, so no two planners route, register
or publish the same task. The queue lives as long as the env_server process (it is not journaled:
a restarted layout is routed again, restoring the planners' saved routes). A planner that leaves
the graph loses its tasks (`release`): they are claimed again by the others, their registered
pipes staying where they are until a new holder moves them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field


@dataclass
class Claim:
    """A claim's answer: the task handed out ("" when none is left or when taking), the tasks taken
    over, how many of the asked-for tasks no planner holds yet, and why nothing was handed out."""

    task_id: str = ""
    taken: list[str] = field(default_factory=list)
    remaining: int = 0
    message: str = ""


class LayoutQueue:
    """Holders of the tasks of one scene (task ids -> planner names)."""

    def __init__(self, task_ids: Iterable[str]) -> None:
        self.task_ids = list(task_ids)
        self.holders: dict[str, str] = {}

    def holder(self, task_id: str) -> str | None:
        return self.holders.get(task_id)

    def claim(self, planner: str, order: Sequence[str], take: Sequence[str] = ()) -> Claim:
        """Hand `planner` the first task of `order` no planner holds, or (take non-empty) make it the
        holder of every task in `take`. Unknown task ids hand out nothing, and say so."""
        unknown = [t for t in [*order, *take] if t not in self.task_ids]
        if not planner or unknown:
            why = "no planner name" if not planner else f"no task {', '.join(map(repr, unknown))} in the scene"
            return Claim(remaining=self._remaining(order), message=why)
        if take:
            for task_id in take:
                self.holders[task_id] = planner
            return Claim(taken=list(take), remaining=self._remaining(order))
        task_id = next((t for t in order if t not in self.holders), "")
        if task_id:
            self.holders[task_id] = planner
        return Claim(task_id=task_id, remaining=self._remaining(order))

    def release(self, planner: str) -> list[str]:
        """The tasks `planner` held, now held by nobody (it left the graph)."""
        released = [task_id for task_id, holder in self.holders.items() if holder == planner]
        for task_id in released:
            del self.holders[task_id]
        return released

    def _remaining(self, order: Sequence[str]) -> int:
        return sum(t not in self.holders for t in order)
