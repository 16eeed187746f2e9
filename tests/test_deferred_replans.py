"""A goal goes before optional re-plans (RoutingService.carry_out's interrupt, `deferred`):
a re-check's "could be shorter" plans wait while a goal does, and run afterwards. Real scene,
real mirror syncs, the bent planner."""
from pathlib import Path

import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.routing_service import RoutingService

TWO_PIPES = Path(__file__).resolve().parent / "scenes" / "two-pipes.yaml"


def _state(environment: EngineEnvironment) -> dict:
    return {key: (environment.obstacle_mesh(key), environment.obstacle(key).attractive)
            for key in environment.obstacle_ids()}


def test_a_waiting_goal_defers_the_plans_that_could_only_shorten_a_valid_route():
    scene = load_scene(TWO_PIPES)
    service = RoutingService(EngineEnvironment.from_scene(scene), method="bent")
    obstacles = _state(service.environment)
    axial = np.column_stack([np.full(37, 375.0), np.zeros(37), np.linspace(20.0, 380.0, 37)])  # another planner's pipe
    service.sync(obstacles, 1, {"pipe:axial": (axial, 19.0)})
    service.route_layout([scene.task("crossing")])
    around = service.routes["crossing"]
    assert around.success and around.metrics.length > 341.0  # the straight run is 340 mm

    change = service.sync(obstacles, 2, {})  # the other pipe is gone: crossing could be shorter
    decisions = service.decide(change)
    assert decisions["crossing"].still_valid and decisions["crossing"].action != "kept"
    assert service.carry_out(decisions, interrupt=lambda: True) == []
    assert service.routes["crossing"].curve is around.curve  # deferred, not planned
    assert [d.task_id for d in service.deferred] == ["crossing"]

    planned, problems = service.carry_out_deferred()
    assert planned == ["crossing"] and problems == [] and service.deferred == []
    assert service.routes["crossing"].metrics.length == pytest.approx(340.0, abs=1e-6)
