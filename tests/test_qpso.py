"""qpso (quantum-behaved PSO): batched fitness, a valid route on an easy task, clean failure."""
import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.planners import get_planner, run_planner
from slpr_planner.planners.qpso import QpsoPlanner, RouteFitness, initial_swarm
from slpr_planner.ports import route_curve


@pytest.fixture(scope="module")
def environment(repo):
    return EngineEnvironment.from_scene(load_scene(repo / "configs/scenes/test-small.yaml"))


def test_batched_curves_match_the_route_curve(environment):
    task = environment.scene.task("around-block")
    table = environment.table(task.diameter)
    points, weights = initial_swarm(task, environment.layout, 5, 10, 2, 0.1,
                                    np.random.default_rng(0))
    fitness = RouteFitness(task, table, 10, 50.0, 10.0)
    samples = fitness.curves(points, weights)
    for i in range(5):
        curve = route_curve(task, points[i], weights[i])
        np.testing.assert_allclose(samples[i], curve.evaluate(np.linspace(0, 1, len(samples[i]))),
                                   atol=1e-8)
    # the straight particle has no repulsive samples: its fitness is length - 10 x potential
    straight = route_curve(task, points[:1][0], weights[0])
    assert fitness(points[:1], weights[:1])[0] > straight.length() - 10.0  # potentials <= 1


def test_finds_a_valid_route_on_a_free_task(environment):
    route = run_planner(get_planner("qpso", iterations=100, seed=0),
                        environment.scene.task("free-short"), environment)
    assert route.success, route.message
    assert route.metrics.control_points == 10
    assert route.metrics.length < 310.0


def test_walled_in_target_fails_cleanly(environment):
    route = run_planner(QpsoPlanner(iterations=50, seed=0), environment.scene.task("walled-in"),
                        environment)
    assert not route.success and route.curve is None
    assert route.message.startswith("NoValidRouteFound")
