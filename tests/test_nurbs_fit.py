"""Fitting a port-tangent cubic NURBS to a collision-free polyline (slpr_planner.nurbs_fit)."""
from pathlib import Path

import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.nurbs_fit import fit_route, reduce, repair, route_faults
from slpr_planner.ports import port_control_points

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"


@pytest.fixture(scope="module")
def setup():
    scene = load_scene(SCENE)
    environment = EngineEnvironment.from_scene(scene)
    task = scene.task("around-block")
    return environment, task, environment.table(task.diameter)


def _detour(task) -> np.ndarray:
    """A polyline from P_1 to P_{t-2} around the block (theta = 90 deg, |x| <= 40 mm) by +x."""
    start3, end3 = port_control_points(task)
    p1, goal = start3[-1], end3[0]
    return np.array([p1, [90.0, 350.0, 130.0], [90.0, 350.0, 270.0], goal])


def test_fit_of_a_detour_is_valid_and_keeps_few_control_points(setup):
    environment, task, table = setup
    polyline = _detour(task)
    assert len(route_faults(environment, task, np.zeros((0, 3))))  # the straight route hits the block
    fit = fit_route(environment, task, polyline, "test")
    assert fit is not None and fit.route.success, fit and fit.route.message
    assert fit.route.method == "test"
    assert 1 <= fit.route.metrics.control_points == len(fit.free_points) <= 4


def test_repair_inserts_points_until_the_curve_is_clean(setup):
    environment, task, table = setup
    free = _detour(task)[1:-1]
    repaired = repair(environment, task, free)
    assert repaired is not None and not len(route_faults(environment, task, repaired))
    assert len(repaired) >= len(free)


def test_reduce_only_keeps_valid_sets_in_shrinking_order(setup):
    environment, task, table = setup
    free = repair(environment, task, _detour(task)[1:-1])
    history = reduce(task, free, lambda f: not len(route_faults(environment, task, f)))
    assert [len(h) for h in history] == list(range(len(free), len(free) - len(history), -1))
    assert all(not len(route_faults(environment, task, h)) for h in history)


def test_a_polyline_through_the_block_cannot_be_fitted(setup):
    environment, task, _ = setup
    start3, end3 = port_control_points(task)
    through = np.array([start3[2], [0.0, 360.0, 200.0], end3[0]])
    assert fit_route(environment, task, through, "test") is None
