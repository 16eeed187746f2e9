"""The common evaluation: table figures, the exact mesh check, and the success verdict."""
import json

import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.evaluation import evaluate_route, judged_route
from slpr_planner.validity import check_route
from slpr_planner.nurbs import NurbsCurve
from slpr_planner.ports import route_curve
from slpr_planner.route import Route, RouteFileError

CELL = 40.0
# A 3 mm ball at a corner shared by 8 table cells (z = 6 s, rho = rho_min + 2 s, theta = 0):
# every cell centre is > 30 mm from it, so the table sees free space where the pipe hits it.
SCENE = """
name: grazing
units: mm
layout: {z: [0.0, 600.0], casing: [400.0], nacelle: [700.0]}
obstacles:
  - {id: pebble, sphere: {center: [480.0, 0.0, 240.0], radius: 3.0}}
  - {id: block, box: {center: [0.0, 560.0, 300.0], size: [80.0, 80.0, 80.0]}}
rules:
  - {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 0.0}
  - {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 0.0}
tasks:
  - id: through-pebble
    diameter: 19.0
    start: {point: [480.0, 0.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [480.0, 0.0, 400.0], direction: [0.0, 0.0, -1.0]}
  - id: clear
    diameter: 19.0
    start: {point: [-480.0, 0.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [-480.0, 0.0, 400.0], direction: [0.0, 0.0, -1.0]}
  - id: through-block
    diameter: 19.0
    start: {point: [0.0, 560.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [0.0, 560.0, 500.0], direction: [0.0, 0.0, -1.0]}
"""


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "grazing.yaml"
    path.write_text(SCENE)
    return path


@pytest.fixture(scope="module")
def environment(scene_path):
    return EngineEnvironment.from_scene(load_scene(scene_path), cell_size=CELL)


def test_a_route_that_grazes_an_obstacle_between_cells_fails_on_table_and_geometry(environment):
    task = environment.scene.task("through-pebble")
    curve = route_curve(task)
    metrics = evaluate_route(environment, task, curve)
    # every cell centre is > 30 mm from the pebble, yet the conservative table flags the samples
    # near it (a centre's slack covers less than their offset from it): two cells' samples at
    # most, 5 mm apart, one more where a sample lies on a cell face (it falls in either cell)
    assert 0 < metrics.violation_points <= 2 * CELL / 5 + 1 and not metrics.table_verdict
    assert metrics.min_clearance == pytest.approx(-3.0 - 9.5, abs=0.05)
    assert not metrics.exact_verdict
    route = judged_route(environment, task, curve, "straight")
    assert not route.success
    assert "obstacle pebble" in route.message and "(480.0, 0.0, 240.0)" in route.message


def test_a_clear_straight_route_has_the_expected_figures(environment):
    task = environment.scene.task("clear")
    route = judged_route(environment, task, route_curve(task), "straight")
    assert route.success and route.message == ""
    m = route.metrics
    assert m.length == pytest.approx(300.0, rel=1e-9)
    assert (m.violation_points, m.control_points, m.mean_potential) == (0, 0, 0.0)
    assert m.min_bend_radius == np.inf
    # nearest surface: the casing at rho 400, axis at rho 480
    assert m.min_clearance == pytest.approx(80.0 - 9.5, abs=1e-6)
    assert json.loads(route.to_json())["metrics"]["min_bend_radius"] is None


def test_violations_are_counted_and_make_the_route_fail(environment):
    task = environment.scene.task("through-block")
    route = judged_route(environment, task, route_curve(task), "straight")
    assert not route.success
    # the block spans z 260..340: the pipe hits it for z in 250.5..349.5 (about 20 samples);
    # the 40 mm table cells quantize that zone to whole cells (at most one more cell each side)
    assert 20 <= route.metrics.violation_points <= 20 + 2 * CELL / 5
    assert "clearance (obstacle block)" in route.message and "clearance" in route.metrics.failed_rules


def test_a_curve_that_misses_a_port_is_not_a_success(environment):
    task = environment.scene.task("clear")
    shifted = route_curve(task)
    off = NurbsCurve(3, shifted.knots, shifted.control_points + [0.0, 5.0, 0.0], shifted.weights)
    ports = [v for v in check_route(environment, task, off).violations if v.rule == "ports"]
    assert "does not reach the start port" in ports[0].detail
    crooked = route_curve(task, [[-480.0, 60.0, 250.0]])
    assert "ports" not in check_route(environment, task, crooked).failed_rules
    bent_in = NurbsCurve(1, [0, 0, 1, 1], [[-480.0, 0, 100.0], [-440.0, 0, 400.0]], [1, 1])
    assert "ports" in check_route(environment, task, bent_in).failed_rules
    assert not judged_route(environment, task, off, "x").success


def test_route_json_round_trip_and_clear_errors(environment, tmp_path):
    task = environment.scene.task("clear")
    route = judged_route(environment, task, route_curve(task, [[-470.0, 30.0, 250.0]], [1.4]),
                         "straight")
    path = tmp_path / "route.json"
    route.to_json(path)
    data = json.loads(path.read_text())
    assert set(data) == {"task", "method", "scene", "scenario", "success", "message",
                         "diameter", "curve", "metrics", "violations", "error_code"}
    assert len(data["curve"]["knots"]) == len(data["curve"]["control_points"]) + 3 + 1
    back = Route.from_json(path)
    np.testing.assert_allclose(back.curve.evaluate([0.3, 0.7]), route.curve.evaluate([0.3, 0.7]))
    assert back.metrics == route.metrics
    data["curve"]["knots"] = data["curve"]["knots"][:-1]
    path.write_text(json.dumps(data))
    with pytest.raises(RouteFileError, match="route.json: curve: knot vector must have"):
        Route.from_json(path)
    path.write_text("{not json")
    with pytest.raises(RouteFileError, match="not valid JSON"):
        Route.from_json(path)
    failed = Route(task="t", method="slpr", scene="s", diameter=19.0, success=False,
                   message="target not reached within 30 steps")
    failed.to_json(path)
    assert Route.from_json(path).curve is None
