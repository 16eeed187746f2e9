"""The grid path (slpr_planner/grid_path.py): a clean, short way round on the table, and the
second start an slpr plan polishes. Real scenes, real tables, the shared validity check."""

from pathlib import Path

import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner import grid_path as grid_path_module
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


def test_the_grid_start_follows_the_path_with_a_point_every_spacing(small, monkeypatch):
    monkeypatch.setattr(grid_path_module, "START_SPACING_MM", 40.0)  # the small scene's path is short
    task = small.scene.task("around-block")
    a, b = stub_entry(task, small.manufacturing(task).port_straight_mm)
    path = grid_path(small.table(task.diameter), a, b)
    free = grid_start(small, task)
    on_path = [point for point in free if _distance_to(path, point) < 1e-9]  # not the lead points
    assert len(on_path) > len(path) - 2  # the corners and points in between
    assert np.linalg.norm(np.diff(np.vstack([a, *on_path, b]), axis=0), axis=1).max() <= 40.0 + 1e-9
    for vertex in path[1:-1]:  # every corner of the path is a control point
        assert np.linalg.norm(np.array(on_path) - vertex, axis=1).min() < 1e-9


def _distance_to(polyline: np.ndarray, point: np.ndarray) -> float:
    a, b = polyline[:-1], polyline[1:]
    t = np.clip(np.einsum("ij,ij->i", point - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * (b - a) - point, axis=1).min())


def test_no_grid_path_into_a_sealed_cage(small):
    task = small.scene.task("walled-in")
    a, b = stub_entry(task, small.manufacturing(task).port_straight_mm)
    assert grid_path(small.table(task.diameter), a, b) is None
    assert grid_start(small, task) is None


def test_an_slpr_plan_keeps_the_grid_routes_when_shorter(small):
    """Trained for a handful of episodes, the policy's own routes are poor; the grid start
    polished beside them gives the valid route, judged by the one check. (Not tightened: the
    tightening takes either to within 0.2 mm of the other, round the block at its true gap.)"""
    task = small.scene.task("around-block")
    untightened = {"polish.tighten_ms": 0.0}
    alone = run_planner(get_planner("slpr", episodes=64, grid_start=False, line_start=False, seed=3,
                                   overrides=untightened), task, small)
    both = run_planner(get_planner("slpr", episodes=64, line_start=False, seed=3, overrides=untightened), task, small)
    assert both.success and check_route(small, task, both.curve).valid
    assert not alone.success or both.metrics.length < alone.metrics.length
