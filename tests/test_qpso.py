"""qpso (quantum-behaved PSO): batched fitness, Deb's feasibility rules, valid routes where the
swarm converges onto a zone's edge, clean failure."""
import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.planners import get_planner, run_planner
from slpr_planner.planners.qpso import QpsoPlanner, RouteFitness, beats, initial_swarm, ranking
from slpr_planner.ports import route_curve


@pytest.fixture(scope="module")
def environment(repo):
    return EngineEnvironment.from_scene(load_scene(repo / "configs/scenes/test-small.yaml"))


@pytest.fixture(scope="module")
def swarm(environment):
    task = environment.scene.task("around-block")
    points, weights = initial_swarm(task, environment.layout, 5, 10, 2, 0.1,
                                    np.random.default_rng(0))
    return task, points, weights, RouteFitness(task, environment.table(task.diameter), 10, 10.0)


def test_batched_curves_match_the_route_curve(swarm):
    task, points, weights, fitness = swarm
    samples = fitness.curves(points, weights)
    for i in range(5):
        curve = route_curve(task, points[i], weights[i])
        np.testing.assert_allclose(samples[i], curve.evaluate(np.linspace(0, 1, len(samples[i]))),
                                   atol=1e-8)
    # the straight particle runs through the block; its objective is length - 10 x potential
    violation, objective = fitness(points[:1], weights[:1])
    straight = route_curve(task, points[0], weights[0])
    assert violation[0] > 0.0
    assert objective[0] > straight.length() - 10.0  # potentials <= 1


def test_stations_are_the_judgements_arc_length_samples(swarm):
    task, points, _, fitness = swarm
    weights = np.random.default_rng(1).uniform(0.2, 5.0, (5, 10))   # uneven parametrisation
    samples = fitness.curves(points, weights)
    stations, real = fitness.stations(samples, np.linalg.norm(np.diff(samples, axis=1), axis=2))
    for i in range(5):
        expected = route_curve(task, points[i], weights[i]).sample_by_arc_length(5.0)
        np.testing.assert_allclose(stations[i][real[i]], expected, atol=0.1)


def test_feasibility_rules():
    violation = np.array([0.0, 0.0, 3.0, 3.0, 9.0])
    objective = np.array([500.0, 400.0, 100.0, 90.0, 10.0])
    # feasible beats infeasible however short; smaller violation first; then shorter
    assert ranking(violation, objective).tolist() == [1, 0, 3, 2, 4]
    assert beats(violation[[0, 2, 1]], objective[[0, 2, 1]],
                 violation[[2, 4, 0]], objective[[2, 4, 0]]).tolist() == [True, True, True]
    assert not beats(violation[2:3], objective[2:3], violation[:1], objective[:1])[0]


def test_finds_a_valid_route_on_a_free_task(environment):
    route = run_planner(get_planner("qpso", iterations=100, seed=0),
                        environment.scene.task("free-short"), environment)
    assert route.success, route.message
    assert route.metrics.control_points == 10
    assert route.metrics.length < 310.0


@pytest.mark.parametrize("seed", [0, 1])
def test_the_returned_route_clears_the_block(environment, seed):
    # with a length penalty the best particle clipped the block's zone by a sample or two here
    route = run_planner(QpsoPlanner(iterations=300, seed=seed),
                        environment.scene.task("around-block"), environment)
    assert route.success, route.message
    # 300 iterations under the bend rule leave a 10-point route 1.5-1.8x the 360 mm port distance
    # (it was < 420 mm before the manufacturing rules; README's notes)
    assert route.metrics.length < 700.0 and route.metrics.min_bend_radius >= 9.5


def test_a_judged_incumbent_survives_convergence_onto_the_zone_edge(environment):
    # after 1000 iterations (seed 0) the whole swarm grazes the block's corner between table
    # cells: the exact check rejects every feasible particle, so the route returned is a global
    # best judged on the way (with judge_every=0 this run ends in NoValidRouteFound)
    route = run_planner(QpsoPlanner(iterations=1000, seed=0),
                        environment.scene.task("around-block"), environment)
    assert route.success, route.message
    assert route.metrics.time_s > 0.0


def test_walled_in_target_fails_cleanly(environment):
    route = run_planner(QpsoPlanner(iterations=50, seed=0), environment.scene.task("walled-in"),
                        environment)
    assert not route.success and route.curve is None
    assert route.message.startswith("NoValidRouteFound")
