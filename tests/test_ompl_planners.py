"""The OMPL methods (RRT*, BIT*, Informed RRT*) on the small scene, small budgets."""
from pathlib import Path

import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.planners.base import get_planner, run_planner

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"
METHODS = ["ompl-rrtstar", "ompl-bitstar", "ompl-informed"]


@pytest.fixture(scope="module")
def setup():
    scene = load_scene(SCENE)
    return scene, EngineEnvironment.from_scene(scene)


@pytest.mark.parametrize("method", METHODS)
def test_routes_around_the_block(setup, method):
    scene, environment = setup
    route = run_planner(get_planner(method, budget_s=1.5, seed=3), scene.task("around-block"),
                        environment)
    assert route.success, route.message
    assert route.method == method and route.metrics.failed_rules == []
    assert route.metrics.exact_verdict and route.metrics.control_points >= 1
    assert route.metrics.min_clearance >= 5.0 and route.metrics.min_bend_radius >= 9.5
    # the straight port-to-port line is 360 mm and crosses the block
    assert 360.0 < route.metrics.length < 520.0


@pytest.mark.parametrize("method", METHODS)
def test_walled_in_target_fails_cleanly(setup, method):
    scene, environment = setup
    route = run_planner(get_planner(method, budget_s=1.0, seed=0), scene.task("walled-in"),
                        environment)
    assert not route.success and route.curve is None
    assert route.message.startswith(("PlannerTimedOut", "NoValidRouteFound")), route.message
