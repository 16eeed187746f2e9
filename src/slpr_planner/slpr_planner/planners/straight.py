"""`straight`: the port-tangent cubic with no free control points, a check route.

It shows what the shortest conceivable free-form route looks like and exercises the evaluation;
when it violates a rule or the exact check the result has success false and says why.
"""
from __future__ import annotations

from slpr_planner.evaluation import judged_route
from slpr_planner.planners.base import register_planner
from slpr_planner.ports import straight_tube
from slpr_planner.route import Route


class StraightPlanner:
    name = "straight"

    def __init__(self, seed: int | None = None) -> None:
        """seed is accepted for a uniform CLI and unused: the method is deterministic."""

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        route = judged_route(environment, task, straight_tube(task, environment), self.name)
        if not route.success:
            route.message = f"the straight port-tangent route is not valid: {route.message}"
        return route


register_planner("straight", StraightPlanner)
