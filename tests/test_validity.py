"""The one validity function: every declared rule on the real geometry, each failure located."""
import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import scene_from_dict
import yaml

from slpr_planner.evaluation import judged_route
from slpr_planner.nurbs import NurbsCurve, clamped_uniform_knots
from slpr_planner.ports import route_curve
from slpr_planner.validity import check_route, check_shape

SCENE = """
name: rules
units: mm
layout: {z: [0.0, 600.0], casing: [400.0], nacelle: [700.0]}
obstacles:
  - {id: box, box: {center: [0.0, 560.0, 300.0], size: [40.0, 40.0, 40.0]}}
rules:
  - {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 2.0}
  - {name: pipe-spacing, target: pipes, kind: repulsive, gain: -1.0, gap: 5.0}
tasks:
  - id: beside-box
    diameter: 19.0
    start: {point: [32.5, 560.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [32.5, 560.0, 500.0], direction: [0.0, 0.0, -1.0]}
  - id: near-box
    diameter: 19.0
    start: {point: [-39.5, 560.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [-39.5, 560.0, 500.0], direction: [0.0, 0.0, -1.0]}
  - id: free
    diameter: 19.0
    start: {point: [-480.0, 0.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [-480.0, 0.0, 500.0], direction: [0.0, 0.0, -1.0]}
  - id: across
    diameter: 19.0
    start: {point: [-480.0, -150.0, 300.0], direction: [0.0, 1.0, 0.0]}
    target: {point: [-480.0, 150.0, 300.0], direction: [0.0, -1.0, 0.0]}
"""


@pytest.fixture()
def environment(tmp_path):
    scene = scene_from_dict(yaml.safe_load(SCENE), tmp_path / "rules.yaml")
    return EngineEnvironment.from_scene(scene)


def test_the_gap_is_measured_on_the_mesh_and_the_table_never_decides(environment):
    task = environment.scene.task("beside-box")  # axis 32.5 mm from the box centre: wall 3 mm off its face
    route = judged_route(environment, task, route_curve(task), "straight")
    assert not route.success and route.metrics.failed_rules == ["clearance"]
    (violation,) = route.violations
    assert violation.rule == "clearance" and violation.detail == "obstacle box"
    assert violation.amount == pytest.approx(2.0, abs=1e-6)
    assert 280.0 - 1.0 <= violation.point[2] <= 320.0 + 1.0  # beside the box's face
    assert violation.arc_length == pytest.approx(violation.point[2] - 100.0, abs=1.0)
    # 10 mm off the other face: valid on the mesh, although the conservative table flags samples
    near = environment.scene.task("near-box")
    route = judged_route(environment, near, route_curve(near), "straight")
    assert route.success and route.metrics.min_clearance == pytest.approx(10.0, abs=1e-6)
    assert route.metrics.violation_points > 0 and not route.metrics.table_verdict


def test_a_kinked_curve_fails_the_bend_rule_at_the_kink(environment):
    task = environment.scene.task("free")
    kinked = route_curve(task, [[-480.0, 100.0, 200.0], [-480.0, -100.0, 300.0]])  # a sharp zigzag
    verdict = check_route(environment, task, kinked)
    assert "bend-radius" in verdict.failed_rules
    bend = next(v for v in verdict.violations if v.rule == "bend-radius")
    assert verdict.min_bend_radius < 38.0 and bend.amount == pytest.approx(38.0 - verdict.min_bend_radius)
    kappa = kinked.curvature(kinked.arc_length_parameters(np.array([bend.arc_length])))[0]
    assert kappa == pytest.approx(1.0 / verdict.min_bend_radius, rel=1e-6)  # located at the tightest point
    gentle = route_curve(task, [[-440.0, 0.0, 300.0]])  # a 40 mm offset over 400 mm: R 77 mm
    assert check_route(environment, task, gentle).valid


def test_short_port_straights_fail_the_port_straight_rule(environment):
    task = environment.scene.task("free")
    # the paper's stub: P_0, P_1 one and two diameters out, then a free point off the axis
    start, end = np.array([-480.0, 0, 100]), np.array([-480.0, 0, 500])
    points = np.array([start, start + [0, 0, 19], start + [0, 0, 38], [-470.0, 0, 300],
                       end - [0, 0, 38], end - [0, 0, 19], end])
    curve = NurbsCurve(3, clamped_uniform_knots(len(points)), points, np.ones(len(points)))
    verdict = check_route(environment, task, curve)
    assert "port-straight" in verdict.failed_rules
    assert verdict.start_straight < 38.0 and verdict.target_straight < 38.0
    assert check_route(environment, task, route_curve(task, [[-470.0, 0, 300]])).start_straight >= 38.0


def test_the_shape_rules_alone_are_check_routes_own(environment):
    """check_shape (the polish gate's screen) finds exactly the ports, bend and straight
    violations check_route finds, and nothing for a shape that only a clearance breaks."""
    free, beside = environment.scene.task("free"), environment.scene.task("beside-box")
    start, end = np.array([-480.0, 0, 100]), np.array([-480.0, 0, 500])
    short = np.array([start, start + [0, 0, 19], start + [0, 0, 38], [-470.0, 0, 300],
                      end - [0, 0, 38], end - [0, 0, 19], end])
    cases = [(free, route_curve(free, [[-480.0, 100.0, 200.0], [-480.0, -100.0, 300.0]])),  # kinked
             (free, NurbsCurve(3, clamped_uniform_knots(len(short)), short, np.ones(len(short)))),  # short straights
             (beside, route_curve(beside)),  # the box's gap alone
             (free, route_curve(free, [[-440.0, 0.0, 300.0]]))]  # valid
    found = []
    for task, curve in cases:
        shape = check_shape(environment, task, curve).violations
        full = [v for v in check_route(environment, task, curve).violations
                if v.rule in ("ports", "bend-radius", "port-straight")]
        assert shape == full
        found.append(sorted({v.rule for v in shape}))
    assert found == [["bend-radius"], ["port-straight"], [], []]


def test_two_crossing_pipes_fail_the_pipes_rule_and_name_the_other_pipe(environment):
    free = environment.scene.task("free")
    across = environment.scene.task("across")
    environment.add_pipe("pipe:free", route_curve(free).sample_by_arc_length(5.0), free.diameter)
    verdict = check_route(environment, across, route_curve(across))
    assert {"pipe-spacing", "interference"} <= set(verdict.failed_rules)
    spacing = next(v for v in verdict.violations if v.rule == "pipe-spacing")
    assert spacing.detail == "pipe:free" and spacing.amount == pytest.approx(5.0 + 19.0, abs=0.6)
    assert verdict.closest_pipe == "free" and verdict.closest_pipe_clearance == pytest.approx(-19.0, abs=0.6)
    # a pipe's own registered centreline never counts against it
    assert check_route(environment, free, route_curve(free)).valid


def test_meshes_far_from_a_route_change_no_figure_of_its_verdict(default_scene_path):
    """check_route measures only the meshes that can matter; its verdict must equal the brute-force
    libigl distance to every mesh of the default engine (real STL files through trimesh)."""
    from slpr_env_server.scene import load_scene
    from slpr_planner.exact_check import mesh_signed_distance

    environment = EngineEnvironment.from_scene(load_scene(default_scene_path))
    gaps = {r.target: float(r.gap) for r in environment.scene.rules if r.kind == "repulsive"}
    assert "obstacles" in gaps and len(environment.obstacle_meshes()) > 5
    for task in environment.scene.tasks:
        curve = route_curve(task)  # the port stubs joined straight: near some meshes, through others
        verdict = check_route(environment, task, curve)
        points = curve.evaluate(curve.arc_length_parameters(np.linspace(0.0, curve.length(), 400)))
        radius = task.diameter / 2
        exact = {f"obstacle {key}": float((mesh_signed_distance(points, mesh.vertices, mesh.faces) - radius).min())
                 for key, mesh in environment.obstacle_meshes().items()}
        exact["layout boundary"] = float((environment.layout.boundary_clearance(points) - radius).min())
        nearest = min(exact, key=exact.get)
        assert verdict.nearest == nearest
        assert verdict.min_clearance == pytest.approx(exact[nearest], abs=0.5)  # 400 samples against 1 mm ones
        broken = {v.detail for v in verdict.violations if v.rule == "clearance"}
        far = {key for key, value in exact.items() if key != "layout boundary" and value > gaps["obstacles"] + 0.5}
        near = {key for key, value in exact.items() if key != "layout boundary" and value < gaps["obstacles"] - 0.5}
        assert near <= broken and not broken & far


def test_pipes_far_from_a_route_change_no_figure_of_its_verdict(default_scene_path):
    """check_route measures only the pipes and reservations that can matter; its closest pipe and
    the pipes it says are too close must equal the brute-force distance to every one of them: the
    default engine with every task's port straights reserved and every task's stubs-joined tube
    registered as a pipe (26 of them)."""
    from scipy.spatial import cKDTree

    from slpr_env_server.pipes import pipe_id, pipes_gap, straights_id, task_of_pipe
    from slpr_env_server.scene import load_scene

    environment = EngineEnvironment.from_scene(load_scene(default_scene_path), reserve_port_straights=True)
    gap = pipes_gap(environment.scene.rules)
    for task in environment.scene.tasks:
        environment.add_pipe(pipe_id(task.id), route_curve(task).sample_by_arc_length(5.0), task.diameter)
    diameters = {p.id: p.diameter for p in [*environment.pipes(), *environment.reserved_straights()]}
    tubes = {pipe_id(t.id): route_curve(t).sample_by_arc_length(0.5) for t in environment.scene.tasks}
    for reserved in environment.reserved_straights():  # two segments: start port, target port
        tubes[reserved.id] = np.vstack([a + (b - a) * np.linspace(0.0, 1.0, 400)[:, None]
                                        for a, b in (reserved.centerline[0:2], reserved.centerline[2:4])])
    trees = {key: cKDTree(points) for key, points in tubes.items()}
    checked = 0
    for task in environment.scene.tasks:
        curve = route_curve(task)
        with environment.lifted([pipe_id(task.id)]):
            verdict = check_route(environment, task, curve)
        points = curve.evaluate(curve.arc_length_parameters(np.linspace(0.0, curve.length(), 2000)))
        exact = {key: float(tree.query(points)[0].min()) - 0.5 * (task.diameter + diameters[key])
                 for key, tree in trees.items() if key not in (pipe_id(task.id), straights_id(task.id))}
        routed = {key: value for key, value in exact.items() if task_of_pipe(key) is not None}
        closest = min(routed, key=routed.get)
        assert pipe_id(verdict.closest_pipe) == closest, task.id
        assert verdict.closest_pipe_clearance == pytest.approx(routed[closest], abs=0.6)
        broken = {v.detail for v in verdict.violations if v.rule == "pipe-spacing"}
        far = {key for key, value in exact.items() if value > gap + 0.6}
        near = {key for key, value in exact.items() if value < gap - 0.6}
        assert near <= broken and not broken & far, task.id
        checked += len(far)
    assert checked > 100  # most of the 25 others are far from each route: the pruning is exercised
