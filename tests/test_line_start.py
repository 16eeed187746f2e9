"""The line start (slpr_planner/nurbs_fit.line_start): the third start an slpr plan polishes, the
straight line between the port stubs. Real scenes, real tables, the shared validity check."""

import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.grid_path import grid_start
from slpr_planner.nurbs_fit import LINE_POINTS, lead_points, line_start
from slpr_planner.planners.slpr import SlprPlanner
from slpr_planner.polish import polish_route, shortfall, tighten_route
from slpr_planner.ports import stub_entry
from slpr_planner.rl.config import PolishConfig
from slpr_planner.validity import check_route

COUNTED = PolishConfig(budget_ms=60_000.0, max_evaluations=400)  # bounded by its evaluations, not the budget


@pytest.fixture(scope="module")
def engine(default_scene_path) -> EngineEnvironment:
    return EngineEnvironment.from_scene(load_scene(default_scene_path))


def test_the_line_start_runs_straight_between_the_lead_points(engine):
    task = engine.scene.task("pipe-13")
    first, _, last = lead_points(engine, task, np.zeros((0, 3)))
    free = line_start(engine, task)
    assert len(free) == len(first) + LINE_POINTS + len(last)
    assert np.allclose(free[0], first[0]) and np.allclose(free[-1], last[0])
    steps = np.diff(free[len(first) - 1:len(free) - len(last) + 1], axis=0)
    assert np.allclose(steps, steps[0])  # evenly on one line from lead to lead


def test_the_line_start_finds_the_way_round_the_grid_path_misses(engine):
    """pipe-13's straight line runs through the harness clamp; polished, that start goes round it
    on a way the grid of certainly-free cells does not take (BIT*'s length, 1142-1147 mm)."""
    task = engine.scene.task("pipe-13")
    table = engine.table(task.diameter)
    assert table.violations(line_start(engine, task)).any()  # the start itself breaks the table
    line = polish_route(engine, task, line_start(engine, task), None, COUNTED).route
    grid = polish_route(engine, task, grid_start(engine, task), None, COUNTED).route
    assert line.success and check_route(engine, task, line.curve).valid
    assert grid.success
    assert line.metrics.length < grid.metrics.length - 20.0
    a, b = stub_entry(task, engine.manufacturing(task).port_straight_mm)
    assert line.metrics.length < 1.2 * (np.linalg.norm(b - a) + 2 * engine.manufacturing(task).port_straight_mm)


def test_the_line_starts_polish_a_fraction_of_a_mm_short_is_rescued_beside_the_valid_grid_route(engine):
    """With the default budgets (counted: the same on every machine) pipe-13's line start polishes
    to a shorter route than the grid start's that misses the bend radius by a fraction of a mm;
    the plan rescues it past the table's bounds instead of keeping the longer valid route."""
    task = engine.scene.task("pipe-13")
    planner = SlprPlanner()
    config, env_config = planner.config.polish, planner.config.env
    line = polish_route(engine, task, line_start(engine, task), None, config, env_config)
    grid = polish_route(engine, task, grid_start(engine, task), None, config, env_config).route
    assert grid.success and not line.route.success, line.route.message
    assert line.route.metrics.length < grid.metrics.length and shortfall(line.route) < 1.0
    chosen = planner._rescued(engine, task, grid, [line])
    assert chosen.success and check_route(engine, task, chosen.curve).valid
    assert chosen.metrics.length < tighten_route(engine, task, grid, config, env_config).metrics.length - 20.0
    # polished in this process after the grid start (no forked child), the line start must beat
    # it, and its failure comes back decided by the shape check alone, unjudged: rescued the same
    beside = polish_route(engine, task, line_start(engine, task), None, config, env_config,
                          shorter_than=grid.metrics.length)
    assert beside.route.metrics is None and not beside.route.success
    assert planner._rescued(engine, task, grid, [beside]).metrics.length == chosen.metrics.length
