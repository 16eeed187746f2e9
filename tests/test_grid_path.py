"""The grid path (slpr_planner/grid_path.py): a clean, short way round on the table, and the
second start an slpr plan polishes. Real scenes, real tables, the shared validity check."""

from pathlib import Path

import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.grid_path import _clean, grid_path, grid_start
from slpr_planner.planners import get_planner, run_planner
from slpr_planner.ports import stub_entry
from slpr_planner.validity import check_route
from table_truth import truly_violated

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"


@pytest.fixture(scope="module")
def small() -> EngineEnvironment:
    return EngineEnvironment.from_scene(load_scene(SCENES / "test-small.yaml"))


def test_the_grid_path_goes_round_the_block_on_truly_clean_segments(small):
    task = small.scene.task("around-block")
    table = small.table(task.diameter)
    a, b = stub_entry(task, small.manufacturing(task).port_straight_mm)
    assert not _clean(table, a, b[None])[0]  # the straight line runs through the block's zone
    path = grid_path(table, a, b)
    assert np.allclose(path[0], a) and np.allclose(path[-1], b)
    for p, q in zip(path[:-1], path[1:]):
        samples = p + np.linspace(0.0, 1.0, 400)[:, None] * (q - p)
        assert not truly_violated(table, small, samples).any()
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    assert np.linalg.norm(b - a) < length < 1.3 * np.linalg.norm(b - a)  # round the block, not far
    assert 2 <= len(path) <= 6  # string-pulled: a few corners, not the grid's steps


def test_no_grid_path_into_a_sealed_cage(small):
    task = small.scene.task("walled-in")
    a, b = stub_entry(task, small.manufacturing(task).port_straight_mm)
    assert grid_path(small.table(task.diameter), a, b) is None
    assert grid_start(small, task) is None


def test_an_slpr_plan_keeps_the_grid_routes_when_shorter(small):
    """Trained for a handful of episodes, the policy's own routes are poor; the grid start
    polished beside them gives the valid route, judged by the one check."""
    task = small.scene.task("around-block")
    alone = run_planner(get_planner("slpr", episodes=64, grid_start=False, seed=3), task, small)
    both = run_planner(get_planner("slpr", episodes=64, seed=3), task, small)
    assert both.success and check_route(small, task, both.curve).valid
    assert not alone.success or both.metrics.length < alone.metrics.length
