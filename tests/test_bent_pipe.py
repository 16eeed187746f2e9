"""Constant-curvature pipes: exact arcs, port tangency, bend radius, bend table, the bent method."""
from pathlib import Path

import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.bent_pipe import BendGeometryError, bend_points_from_curve, bend_table, \
    bent_curve
from slpr_planner.planners import PlannerConfigError, get_planner, run_planner
from slpr_planner.planners.bent import NEAR_PENALTY, CellGraph

REPO = Path(__file__).resolve().parents[1]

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


def test_a_straight_polyline_is_a_straight_tube():
    curve = bent_curve(np.array([[0, 0, 0], [0, 0, 50.0], [0, 0, 300.0]]), 38.0)
    assert curve.length() == pytest.approx(300.0, rel=1e-12)
    assert curve.min_bend_radius() == np.inf
    np.testing.assert_allclose(curve.evaluate([0.0, 0.5, 1.0]),
                               [[0, 0, 0], [0, 0, 150], [0, 0, 300]], atol=1e-9)


def test_knots_end_exactly_at_one_for_any_leg_lengths():
    # regression: breaks were cumsum / np.sum, whose pairwise rounding could put the last
    # break a bit above 1.0, before the closing knot 1.0 ("knot vector must be non-decreasing")
    rng = np.random.default_rng(7)
    for _ in range(200):
        steps = rng.normal(size=(int(rng.integers(2, 9)), 3))
        steps *= rng.uniform(150.0, 400.0, (len(steps), 1)) / np.linalg.norm(steps, axis=1,
                                                                               keepdims=True)
        vertices = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
        try:
            curve = bent_curve(vertices, 20.0)
        except BendGeometryError:  # a random fold-back or an overlap of bends: a user error
            continue
        assert np.all(np.diff(curve.knots) >= 0) and curve.knots[-1] == 1.0


@pytest.fixture(scope="module")
def small_environment():
    return EngineEnvironment.from_scene(load_scene(REPO / "configs" / "scenes" / "test-small.yaml"))


@pytest.fixture(scope="module")
def default_environment():
    return EngineEnvironment.from_scene(load_scene(REPO / "configs" / "scenes" /
                                                   "engine-default.yaml"))


def _pair_by_pair_edges(graph: CellGraph) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, lengths) of the cell graph built the obvious way: every cell with each of its
    13 forward neighbours (theta periodic), kept when both are free, the centre distance by
    np.linalg.norm, times NEAR_PENALTY when either is near an obstacle."""
    shape = graph.blocked.shape
    iz, ir, it = np.unravel_index(np.arange(graph.blocked.size), shape)
    free, near = ~graph.blocked.ravel(), graph.near.ravel()
    rows, cols = [], []
    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)][14:]
    for dz, dr, dt in offsets:
        jz, jr, jt = iz + dz, ir + dr, (it + dt) % shape[2]
        inside = (jz >= 0) & (jz < shape[0]) & (jr >= 0) & (jr < shape[1])
        i = np.flatnonzero(inside)
        j = np.ravel_multi_index((jz[inside], jr[inside], jt[inside]), shape)
        keep = free[i] & free[j]
        rows.append(i[keep])
        cols.append(j[keep])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    length = np.linalg.norm(graph.centers[rows] - graph.centers[cols], axis=1)
    return rows, cols, length * np.where(near[rows] | near[cols], NEAR_PENALTY, 1.0)


@pytest.mark.parametrize("scene, diameter", [("test-small.yaml", 19.0),
                                             ("engine-default.yaml", 27.0)])
def test_the_cell_graph_is_the_pair_by_pair_graph_bit_for_bit(scene, diameter):
    from scipy.sparse import coo_matrix

    environment = EngineEnvironment.from_scene(load_scene(REPO / "configs" / "scenes" / scene))
    table = environment.table(diameter)
    task = environment.scene.tasks[0]
    graph = CellGraph(table, [task.start.stub(diameter)[-1], task.target.stub(diameter)[-1]])
    assert graph.near.any() and graph.blocked.any()
    rows, cols, length = _pair_by_pair_edges(graph)
    expected = coo_matrix((length, (rows, cols)), shape=graph.graph.shape).tocsr()
    for name in ("indptr", "indices", "data"):
        np.testing.assert_array_equal(getattr(graph.graph, name), getattr(expected, name))


def test_the_bounded_shortest_path_is_the_shortest_path(default_environment):
    # shortest_path searches within 1.5x, then 3x the straight distance, then unbounded: from a
    # cell to the one opposite it across the casing (about pi/2 the straight distance, so past the
    # first bound) and to nearby cells, its path costs what Dijkstra over the whole grid finds
    from scipy.sparse.csgraph import dijkstra

    table = default_environment.table(19.0)
    graph = CellGraph(table, [])
    centers, free = graph.centers, np.flatnonzero(~graph.blocked.ravel())
    index = {tuple(c): i for i, c in enumerate(centers)}
    rho = np.hypot(centers[free, 0], centers[free, 1])
    source = free[np.argmin(rho + np.abs(centers[free, 2] - np.median(centers[free, 2])))]  # by the casing
    x, y, z = centers[source]
    opposite = graph.nearest_free(np.array([-x, -y, z]))
    rng = np.random.default_rng(0)
    near = free[np.argsort(np.linalg.norm(centers[free] - centers[source], axis=1))[1:400]]
    goals = [opposite, *rng.choice(near, 3, replace=False)]
    distances = dijkstra(graph.graph, directed=False, indices=source)
    assert distances[opposite] > 1.5 * np.linalg.norm(centers[opposite] - centers[source])
    for goal in goals:
        cells = [index[tuple(c)] for c in graph.shortest_path(centers[source], centers[goal])]
        assert cells[0] == source and cells[-1] == goal
        cost = sum(max(graph.graph[a, b], graph.graph[b, a]) for a, b in zip(cells, cells[1:]))
        assert cost == pytest.approx(distances[goal], rel=1e-12)


def _assert_bent_and_port_tangent(route, task, radius: float) -> None:
    assert route.success, route.message
    assert route.metrics.violation_points == 0 and route.metrics.exact_verdict
    assert route.metrics.min_bend_radius >= radius * (1 - 1e-6)
    curve = route.curve
    np.testing.assert_allclose(curve.evaluate([0.0, 1.0]), [task.start.point, task.target.point],
                               atol=1e-9)
    tangents = curve.derivative([0.0, 1.0])
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    np.testing.assert_allclose(tangents, [task.start.direction, -np.asarray(task.target.direction)],
                               atol=1e-9)


@pytest.mark.parametrize("task_id", ["free-short", "around-block"])
def test_bent_method_on_the_small_scene(small_environment, task_id):
    # regression: both crashed with "knot vector must be non-decreasing"
    task = small_environment.scene.task(task_id)
    route = run_planner(get_planner("bent"), task, small_environment)
    _assert_bent_and_port_tangent(route, task, 2 * task.diameter)
    assert route.extras["bend_radius_mm"] == 2 * task.diameter
    if task_id == "free-short":  # ports face each other: one straight tube, no bends
        assert route.extras["bend_table"] == [] and route.metrics.length == pytest.approx(300.0)


@pytest.mark.parametrize("task_id", ["pipe-9", "pipe-13"])
def test_bent_method_joins_short_legs_on_the_default_scene(default_environment, task_id):
    # pipe-9: an 11 mm jog between two nearly parallel legs fits bends of the default 2 D radius
    # (merged onto the port ray or passing next to an obstacle, as judged) with the 2 D port
    # straights and 1 D between bends of the manufacturing rules
    task = default_environment.scene.task(task_id)
    route = run_planner(get_planner("bent"), task, default_environment)
    _assert_bent_and_port_tangent(route, task, 2 * task.diameter)
    rules = default_environment.manufacturing(task)
    assert min(route.metrics.start_straight, route.metrics.target_straight) >= rules.port_straight_mm
    assert all(b.feed_mm >= rules.bend_spacing_mm - 1e-6 for b in route.extras["bend_table"][1:])


def test_a_bent_pipe_that_cannot_meet_the_rules_fails_naming_them(small_environment):
    # a 10 D (190 mm) bend radius cannot turn round the block in a 150 mm annulus
    task = small_environment.scene.task("around-block").model_copy(update={"min_bend_radius_d": 10.0})
    route = run_planner(get_planner("bent"), task, small_environment)
    assert not route.success and route.curve is None
    assert "bend-radius (radius 190.0 mm)" in route.message and "port-straight" in route.message


def test_smaller_dies_are_tried_down_to_the_minimum_radius(small_environment):
    assert get_planner("bent").radii(19.0, 28.5) == pytest.approx([38.0, 34.53, 31.37, 28.5], abs=0.01)
    assert get_planner("bent").radii(19.0, 38.0) == [38.0]  # never below the bend-radius rule
    assert get_planner("bent", bend_radius=60.0, min_bend_radius=60.0).radii(19.0, 38.0) == [60.0]
    task = small_environment.scene.task("around-block")
    route = run_planner(get_planner("bent", bend_radius=200.0), task, small_environment)
    assert route.success and route.extras["bend_radius_mm"] < 200.0
    _assert_bent_and_port_tangent(route, task, route.extras["bend_radius_mm"])
    only = run_planner(get_planner("bent", bend_radius=200.0, min_bend_radius=200.0), task,
                       small_environment)
    assert not only.success and only.curve is None
    assert only.message.startswith("NoValidRouteFound: no bent pipe meets the rules bend-radius (radius 200.0 mm)")
    with pytest.raises(PlannerConfigError, match="bend_radius must be > 0 mm"):
        get_planner("bent", bend_radius=0.0)


def test_an_occupied_port_is_reported_before_searching(tmp_path):
    path = tmp_path / "scene.yaml"
    path.write_text(SCENE.replace("point: [550.0, 0.0, 150.0]", "point: [550.0, 0.0, 240.0]"))
    environment = EngineEnvironment.from_scene(load_scene(path))
    route = run_planner(get_planner("bent"), environment.scene.task("over-the-wall"), environment)
    assert not route.success and route.message.startswith("StartOccupied: the start port")
    assert route.violations and all(v.describe() in route.message for v in route.violations)  # on the route too
