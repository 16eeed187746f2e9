"""NURBS centrelines: port tangency, continuity, rational evaluation, arc length, open routes."""
from types import SimpleNamespace

import numpy as np
import pytest
from geomdl import NURBS

from slpr_planner.nurbs import NurbsCurve, OpenRoute, basis_matrix, clamped_uniform_knots
from slpr_planner.ports import STUB_POINTS, port_control_points, route_curve

TASK = SimpleNamespace(
    id="t", diameter=19.0,
    start=SimpleNamespace(point=(500.0, 0.0, 100.0), direction=(1.0, 0.0, 0.0)),
    target=SimpleNamespace(point=(0.0, 520.0, 600.0), direction=(0.0, 1.0, 0.0)))
FREE = np.array([[620.0, 80.0, 250.0], [450.0, 400.0, 380.0], [150.0, 600.0, 500.0]])
FREE_W = np.array([1.3, 0.7, 2.0])


@pytest.fixture
def curve() -> NurbsCurve:
    return route_curve(TASK, FREE, FREE_W)


def test_port_stubs_give_an_exact_straight_on_each_port_axis(curve):
    start, end = port_control_points(TASK)
    assert start.shape == end.shape == (STUB_POINTS, 3)
    np.testing.assert_allclose(start[0], TASK.start.point)
    np.testing.assert_allclose(end[-1], TASK.target.point)
    # every stub point on the port axis, evenly spaced
    np.testing.assert_allclose(np.cross(start - start[0], TASK.start.direction), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(np.linalg.norm(start - start[0], axis=1), 2), 0.0, atol=1e-9)
    # the centreline stays on the axis for exactly two diameters (38 mm), then leaves it
    s = np.linspace(0.0, 60.0, 601)
    points = curve.evaluate(curve.arc_length_parameters(s))
    off_axis = np.linalg.norm(np.cross(points - start[0], TASK.start.direction), axis=1)
    assert off_axis[s <= 38.0].max() < 1e-9
    assert off_axis[s >= 40.0].min() > 1e-4
    np.testing.assert_allclose(curve.curvature(curve.arc_length_parameters(s[s <= 37.9])), 0.0, atol=1e-9)
    longer, _ = port_control_points(TASK, straight_mm=60.0)
    assert np.linalg.norm(longer[-1] - longer[0]) > np.linalg.norm(start[-1] - start[0])


def test_route_is_tangent_to_both_ports_with_zero_end_curvature(curve):
    ends = curve.evaluate([0.0, 1.0])
    np.testing.assert_allclose(ends, [TASK.start.point, TASK.target.point], atol=1e-9)
    tangents = curve.derivative([0.0, 1.0])
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    np.testing.assert_allclose(tangents[0], TASK.start.direction, atol=1e-12)
    np.testing.assert_allclose(tangents[1], -np.asarray(TASK.target.direction), atol=1e-12)
    np.testing.assert_allclose(curve.curvature([0.0, 1.0]), 0.0, atol=1e-12)


def test_route_is_c2_at_interior_knots(curve):
    eps = 1e-7
    for knot in curve.span_breaks()[1:-1]:
        for order in (0, 1, 2):
            left = curve.derivative([knot - eps], order) if order else curve.evaluate([knot - eps])
            right = curve.derivative([knot + eps], order) if order else curve.evaluate([knot + eps])
            scale = 1 + np.abs(left).max()
            assert np.abs(left - right).max() / scale < 1e-4, (knot, order)
        jump3 = np.abs(curve.derivative([knot - eps], 3) - curve.derivative([knot + eps], 3)).max()
        assert jump3 > 1e-3  # a genuine cubic join: the third derivative does jump


def test_rational_evaluation_matches_geomdl(curve):
    reference = NURBS.Curve()
    reference.degree = 3
    reference.ctrlpts = curve.control_points.tolist()
    reference.weights = curve.weights.tolist()
    reference.knotvector = curve.knots.tolist()
    u = np.linspace(0.0, 1.0, 37)
    np.testing.assert_allclose(curve.evaluate(u), reference.evaluate_list(u.tolist()), atol=1e-8)
    for value in (0.13, 0.5, 0.91):
        d = reference.derivatives(value, order=2)
        np.testing.assert_allclose(curve.derivative([value], 1)[0], d[1], rtol=1e-8, atol=1e-6)
        np.testing.assert_allclose(curve.derivative([value], 2)[0], d[2], rtol=1e-8, atol=1e-5)


def test_weights_pull_the_curve_toward_their_control_point():
    light = route_curve(TASK, FREE, [1.0, 1.0, 1.0])
    heavy = route_curve(TASK, FREE, [1.0, 5.0, 1.0])
    def closest(c):
        return np.linalg.norm(c.evaluate(np.linspace(0, 1, 2001)) - FREE[1], axis=1).min()
    assert closest(heavy) < 0.5 * closest(light)


def test_quarter_circle_as_rational_quadratic_has_exact_length_and_radius():
    r = 50.0
    arc = NurbsCurve(2, [0, 0, 0, 1, 1, 1], [[r, 0, 0], [r, r, 0], [0, r, 0]], [1, np.sqrt(0.5), 1])
    np.testing.assert_allclose(np.linalg.norm(arc.evaluate(np.linspace(0, 1, 11)), axis=1), r)
    assert arc.length() == pytest.approx(np.pi * r / 2, rel=1e-12)
    assert arc.min_bend_radius() == pytest.approx(r, rel=1e-9)


def test_arc_length_matches_a_dense_polyline(curve):
    dense = curve.evaluate(np.linspace(0, 1, 400_001))
    polyline = np.linalg.norm(np.diff(dense, axis=0), axis=1).sum()
    assert curve.length() == pytest.approx(polyline, rel=1e-8)


def test_sampling_at_equal_arc_length(curve):
    samples = curve.sample_by_arc_length(5.0)
    total = curve.length()
    assert len(samples) == int(np.ceil(total / 5.0)) + 1
    np.testing.assert_allclose(samples[[0, -1]], [TASK.start.point, TASK.target.point], atol=1e-9)
    # arc length between consecutive samples, measured on the curve itself
    u = curve.arc_length_parameters(np.linspace(0, total, len(samples)))
    pieces = [curve.length(a, b) for a, b in zip(u[:-1], u[1:])]
    np.testing.assert_allclose(pieces, total / (len(samples) - 1), rtol=1e-7)


def test_min_bend_radius_is_inverse_max_curvature(curve):
    kappa = curve.curvature(np.linspace(0, 1, 20001)).max()
    assert curve.min_bend_radius() == pytest.approx(1 / kappa, rel=1e-3)
    straight = route_curve(TASK)
    assert straight.length() > 0 and len(straight.control_points) == 2 * STUB_POINTS


def test_basis_matrix_evaluates_batches_of_curves(curve):
    u = np.linspace(0, 1, 50)
    basis = basis_matrix(curve.knots, 3, u)
    assert basis.shape == (50, len(curve.control_points))
    np.testing.assert_allclose(basis.sum(axis=1), 1.0)
    w = curve.weights
    batch = np.stack([curve.control_points, curve.control_points + 10.0])  # (2, n, 3)
    points = basis @ (w[:, None] * batch) / (basis @ w)[None, :, None]
    np.testing.assert_allclose(points[0], curve.evaluate(u), atol=1e-9)
    np.testing.assert_allclose(points[1], curve.evaluate(u) + 10.0, atol=1e-9)


def test_appending_moves_no_earlier_segment_and_reports_the_new_one():
    start3, end3 = port_control_points(TASK)
    route = OpenRoute(start3)
    route.append(FREE[0], FREE_W[0])
    first_span = STUB_POINTS - 3  # the stub's own spans come first
    u = np.linspace(0.0, first_span + 1.0, 41)
    first = route.curve().evaluate(u)
    assert route.last_segment() == (first_span, first_span + 1.0)
    route.append(FREE[1], FREE_W[1])
    second = route.curve()
    np.testing.assert_allclose(second.evaluate(u), first, atol=1e-12)
    assert route.last_segment() == (first_span + 1.0, first_span + 2.0)
    assert route.last_segment_length() == pytest.approx(second.length(first_span + 1.0, first_span + 2.0))
    route.append(FREE[2], FREE_W[2])
    open_curve = route.curve()
    closed = route.close(end3)
    n_open = len(route)
    # closing keeps every open segment (closed knots are the open ones scaled to [0, 1])
    spans = n_open + STUB_POINTS - 3
    u_open = np.linspace(0.0, n_open - 3, 61)
    np.testing.assert_allclose(closed.evaluate(u_open / spans), open_curve.evaluate(u_open), atol=1e-9)
    a, b = OpenRoute.closing_interval(n_open, STUB_POINTS)
    assert (a, b) == ((n_open - 3) / spans, 1.0)
    # the closed curve is exactly the port-tangent route over the same points
    np.testing.assert_allclose(closed.evaluate(u), route_curve(TASK, FREE, FREE_W).evaluate(u))


def test_clamped_knots_and_input_validation():
    np.testing.assert_allclose(clamped_uniform_knots(6), [0, 0, 0, 0, 1/3, 2/3, 1, 1, 1, 1])
    with pytest.raises(ValueError, match="n \\+ degree \\+ 1"):
        NurbsCurve(3, [0, 0, 0, 1, 1, 1], np.zeros((4, 3)), np.ones(4))
    with pytest.raises(ValueError, match="weights must be positive"):
        NurbsCurve(3, [0, 0, 0, 0, 1, 1, 1, 1], np.eye(4, 3), [1, 0, 1, 1])
    with pytest.raises(ValueError, match="missing"):
        NurbsCurve.from_dict({"degree": 3})


def test_arc_length_sampling_stays_monotone_where_the_curve_nearly_stops():
    """A clamped cubic that runs along a line and turns back on it has a speed near zero at the
    turn; the inverse of s(u) must still move forward with s and land each sample at its arc
    length (an unlimited Hermite slope there overshot its interval and clipped a sample at
    138.8 mm to the curve's start)."""
    x = [0.0, 100.0, 148.78, 41.0, 300.0, 400.0]
    points = np.column_stack([x, np.zeros(len(x)), np.zeros(len(x))])
    knots = np.array([0.0] * 4 + [1 / 3, 2 / 3] + [1.0] * 4)
    curve = NurbsCurve(3, knots, points, np.ones(len(x)))
    s = np.linspace(0.0, curve.length(), 200_001)  # 2 um apart: the turn's grid intervals are tiny
    u = curve.arc_length_parameters(s)
    assert np.all(np.diff(u) >= 0.0)
    checked = np.unique(np.concatenate([np.arange(0, len(s), 500), np.argsort(np.diff(u))[-50:]]))
    reached = np.array([curve.length(None, value) for value in u[checked]])
    np.testing.assert_allclose(reached, s[checked], atol=0.1)
