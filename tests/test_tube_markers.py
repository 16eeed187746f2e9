"""The planner's tube markers (slpr_planner/messages.TubeMarkers): one MarkerArray of every route,
each tube built once per route. Real routes of a real scene."""

from pathlib import Path

import numpy as np
from builtin_interfaces.msg import Time

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.messages import MM_PER_M, TubeMarkers
from slpr_planner.planners import get_planner, run_planner

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"


def test_each_tube_is_built_once_per_route_and_follows_the_order_and_stamp():
    small = EngineEnvironment.from_scene(load_scene(SCENES / "test-small.yaml"))
    first, second = (run_planner(get_planner("bent"), task, small) for task in small.scene.tasks[:2])
    tubes = TubeMarkers()
    shown = tubes.message([first, second], "engine", Time(sec=1))
    assert [m.ns for m in shown.markers] == [first.task, second.task] and [m.id for m in shown.markers] == [0, 1]
    start = shown.markers[0].points[0]
    assert np.allclose([start.x, start.y, start.z], first.curve.evaluate(0.0) / MM_PER_M)

    again = run_planner(get_planner("bent"), small.scene.tasks[1], small)  # the second task routed anew
    shown_again = tubes.message([again, first], "engine", Time(sec=2))
    assert shown_again.markers[1] is shown.markers[0]  # the same route: its tube is reused
    assert shown_again.markers[0] is not shown.markers[1]  # a new route: a new tube
    assert [m.id for m in shown_again.markers] == [0, 1]
    assert all(m.header.stamp.sec == 2 for m in shown_again.markers)
    assert [m.ns for m in tubes.message([first], "engine", Time()).markers] == [first.task]
