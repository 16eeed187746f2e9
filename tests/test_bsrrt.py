"""bsrrt (B-spline RRT*): a valid route on easy and obstacle tasks, clean failure when walled in."""
import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.planners import get_planner, run_planner
from slpr_planner.planners.bsrrt import ROOT, BsrrtPlanner, SegmentOracle, Tree, start_key
from slpr_planner.ports import PORT_POINTS, STUB_POINTS, port_control_points, route_curve


@pytest.fixture(scope="module")
def environment(repo):
    return EngineEnvironment.from_scene(load_scene(repo / "configs/scenes/test-small.yaml"))


def test_node_costs_are_the_lengths_of_the_open_spline_segments(environment):
    task = environment.scene.task("around-block")
    start3, end3 = port_control_points(task)
    tree = Tree(start3, 10)
    oracle = SegmentOracle(environment.table(task.diameter))
    free = start3[-1] + np.array([[20.0, 0, 40], [60, 10, 90], [40, -20, 150], [0, 0, 200]])
    node = ROOT
    for depth, q in enumerate(free, start=1):
        controls = np.vstack([tree.last_points(node, 3), q])[None]
        length, _ = oracle.evaluate(controls, np.array([start_key(depth)]))
        node = tree.add(q, node, float(length[0]))
    closed = route_curve(task, free)
    spans = len(free) + PORT_POINTS - 3  # the tree's costs start after the fixed start straight
    first = STUB_POINTS - 3
    open_length = closed.length(first / spans, (first + len(free)) / spans)
    assert tree.cost[node] == pytest.approx(open_length, rel=1e-3)
    np.testing.assert_allclose(tree.branch(node), free)


def test_finds_the_straight_route_at_once_on_a_free_task(environment):
    route = run_planner(get_planner("bsrrt", seed=0), environment.scene.task("free-short"),
                        environment)
    assert route.success, route.message
    assert route.metrics.length == pytest.approx(300.0, abs=1e-6)


def test_routes_around_the_block_with_a_fixed_seed(environment):
    task = environment.scene.task("around-block")
    route = run_planner(BsrrtPlanner(iterations=300, seed=0), task, environment)
    assert route.success, route.message
    assert route.metrics.violation_points == 0
    assert route.metrics.control_points >= 1
    again = run_planner(BsrrtPlanner(iterations=300, seed=0), task, environment)
    assert again.metrics.length == pytest.approx(route.metrics.length, rel=1e-12)


def test_walled_in_target_fails_cleanly(environment):
    task = environment.scene.task("walled-in")
    route = run_planner(BsrrtPlanner(iterations=200, seed=0), task, environment)
    assert not route.success and route.curve is None
    assert route.message.startswith("NoValidRouteFound")
    timed = run_planner(BsrrtPlanner(budget_s=0.5, seed=0), task, environment)
    assert not timed.success and timed.message.startswith("PlannerTimedOut")
