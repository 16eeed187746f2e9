"""What a change means for one remembered route: keep it, or plan it again, and why.

A route that the re-check on the new environment judged invalid is re-routed; a valid route is
planned once more only when the change could make it shorter (an obstacle or another task's pipe
whose old geometry ran within `influence_mm` of it was removed or modified), and the new plan
replaces it only when valid and SHORTER_BY_MM shorter (the router's rule, `layout.SHORTER_BY_MM`).
A task whose last plan failed is planned again after any change: the change may have opened a way.
"""

from __future__ import annotations

from dataclasses import dataclass

from scipy.spatial import cKDTree

from slpr_env_server.pipes import task_of_pipe
from slpr_planner.exact_check import mesh_signed_distance
from slpr_planner.mirror import EnvironmentChange
from slpr_planner.route import Route

SAMPLE_STEP_MM = 5.0


@dataclass
class RerouteDecision:
    """What to do with one remembered route after a change, and why (for the log)."""

    task_id: str
    action: str  # "kept" or "fine-tuned"
    reason: str
    still_valid: bool  # the current route passed the re-check (a fine-tune must then beat it)


@dataclass(frozen=True)
class ReroutePolicy:
    influence_mm: float = 100.0

    def near(self, task_id: str, route: Route, change: EnvironmentChange, diameter: float) -> list[str]:
        """Ids of the removed/replaced obstacles and other pipes whose old geometry ran within reach of route."""
        samples = route.curve.sample_by_arc_length(SAMPLE_STEP_MM)
        reach = self.influence_mm + diameter / 2
        near = [i for i, mesh in change.previous_meshes.items()
                if float(mesh_signed_distance(samples, mesh.vertices, mesh.faces).min()) < reach]
        for key, (centerline, pipe_diameter) in change.previous_pipes.items():
            if task_of_pipe(key) == task_id:
                continue  # its own old pipe frees nothing for it
            if float(cKDTree(centerline).query(samples)[0].min()) - pipe_diameter / 2 < reach:
                near.append(key)
        return near

    def decide(self, task_id: str, route: Route | None, rejudged: Route | None, change: EnvironmentChange,
               diameter: float) -> RerouteDecision:
        """The decision for a task whose remembered valid route is `route` (None: its last plan failed),
        judged again on the new environment as `rejudged`."""
        if route is None:
            return (RerouteDecision(task_id, "fine-tuned", "its last plan failed", False) if change
                    else RerouteDecision(task_id, "kept", "no valid route; nothing changed", False))
        if not rejudged.success:
            return RerouteDecision(task_id, "fine-tuned", f"now invalid: {rejudged.message}", False)
        near = self.near(task_id, route, change, diameter)
        if near:
            return RerouteDecision(task_id, "fine-tuned", f"could be shorter: {', '.join(near)} changed within "
                                                          f"{self.influence_mm:.0f} mm", True)
        return RerouteDecision(task_id, "kept", "still valid", True)
