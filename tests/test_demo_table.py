"""The main job's results table: each route's closest other pipe is that of the version's layout."""
from pathlib import Path

import pytest
from builtin_interfaces.msg import Time
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.demo import closest_other, layout_summary, pipe_clearances
from slpr_planner.layout import closest_pairs
from slpr_planner.messages import route_to_msg
from slpr_planner.planners import get_planner, run_planner

REPO = Path(__file__).resolve().parents[1]


def test_closest_pipes_come_from_the_published_layout_not_from_each_routes_judgement():
    # each task is routed alone and judged with no other pipe registered, so every message says
    # "no closest pipe"; the table measures the layout the three published routes make together
    environment = EngineEnvironment.from_scene(load_scene(REPO / "configs" / "scenes" / "test-layout.yaml"))
    routes = {task.id: run_planner(get_planner("bent"), task, environment) for task in environment.scene.tasks}
    assert all(route.success for route in routes.values())
    messages = [route_to_msg(route, 0, "engine", Time()) for route in routes.values()]
    assert all(msg.closest_pipe == "" for msg in messages)

    clearances = pipe_clearances(messages)
    expected = closest_pairs(routes)
    assert clearances.keys() == expected.keys()
    for pair, clearance in expected.items():
        assert clearances[pair] == pytest.approx(clearance, abs=1e-6)  # metres in the message, mm here
    for task in routes:
        others = {pair: gap for pair, gap in expected.items() if task in pair}
        nearest = min(others, key=others.get)
        assert closest_other(task, clearances) == (next(t for t in nearest if t != task),
                                                   pytest.approx(others[nearest], abs=1e-6))
    first, second = min(expected, key=expected.get)
    assert f"closest pipes {first} x {second} {expected[(first, second)]:.1f} mm apart" in \
        layout_summary("initial", 0, messages, 5.0)
    lone, _ = closest_other("axial", pipe_clearances(messages[:1]))
    assert lone == ""
