"""Constant-curvature pipes: exact arcs, port tangency, bend radius, bend table, the bent method."""
import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.bent_pipe import BendGeometryError, bend_points_from_curve, bend_table, \
    bent_curve
from slpr_planner.planners import get_planner, run_planner

SQUARE = np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [100, 100, 100.0]])

SCENE = """
name: bend-box
units: mm
layout: {z: [0.0, 600.0], casing: [400.0], nacelle: [700.0]}
obstacles:
  - {id: wall, box: {center: [550.0, 0.0, 300.0], size: [200.0, 160.0, 40.0]}}
rules:
  - {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 2.0}
tasks:
  - id: over-the-wall
    diameter: 19.0
    start: {point: [550.0, 0.0, 150.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [550.0, 0.0, 450.0], direction: [0.0, 0.0, 1.0]}
"""


def test_bends_are_exact_arcs_of_the_given_radius_joined_tangentially():
    curve = bent_curve(SQUARE, 20.0)
    assert curve.degree == 2
    assert curve.min_bend_radius() == pytest.approx(20.0, rel=1e-9)
    assert curve.length() == pytest.approx(80 + 60 + 80 + 2 * (np.pi * 20 / 2), rel=1e-12)
    u = np.linspace(0, 1, 4001)
    kappa = curve.curvature(u)
    assert set(np.round(kappa[kappa > 1e-9], 9)) == {0.05}
    # G1 at every joint: unit tangents agree on both sides of each (double) knot
    for knot in curve.span_breaks()[1:-1]:
        t = curve.derivative([knot - 1e-9, knot + 1e-9])
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        np.testing.assert_allclose(t[0], t[1], atol=1e-6)
    ends = curve.derivative([0.0, 1.0])
    np.testing.assert_allclose(ends / np.linalg.norm(ends, axis=1, keepdims=True),
                               [[1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_bend_table_gives_feed_rotation_and_angle():
    bends, last_feed = bend_table(SQUARE, 20.0)
    assert [(b.feed_mm, b.rotation_deg, b.angle_deg) for b in bends] == [
        pytest.approx((80.0, 0.0, 90.0)), pytest.approx((60.0, 90.0, 90.0))]
    assert last_feed == pytest.approx(80.0)
    vertices, radius = bend_points_from_curve(bent_curve(SQUARE, 20.0))
    np.testing.assert_allclose(vertices, SQUARE, atol=1e-9)
    assert radius == pytest.approx(20.0)


def test_bend_points_too_close_for_the_radius_are_rejected():
    with pytest.raises(BendGeometryError, match="too short"):
        bent_curve(SQUARE, 60.0)


def test_bent_method_routes_around_an_obstacle_tangent_to_both_ports(tmp_path):
    path = tmp_path / "scene.yaml"
    path.write_text(SCENE)
    environment = EngineEnvironment.from_scene(load_scene(path))
    task = environment.scene.task("over-the-wall")
    route = run_planner(get_planner("bent"), task, environment)
    assert route.success, route.message
    m = route.metrics
    assert m.violation_points == 0 and m.min_clearance >= 0
    assert m.min_bend_radius == pytest.approx(2 * task.diameter, rel=1e-6)
    assert m.length > 300.0 and m.control_points == len(route.extras["bend_table"]) >= 2
    curve = route.curve
    ends = curve.evaluate([0.0, 1.0])
    np.testing.assert_allclose(ends, [task.start.point, task.target.point], atol=1e-9)
    tangents = curve.derivative([0.0, 1.0])
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    np.testing.assert_allclose(tangents, [[0, 0, 1], [0, 0, -1]], atol=1e-9)
