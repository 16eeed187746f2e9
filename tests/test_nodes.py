"""End to end: env_server and planner as real processes, driven over DDS like a user would.

Small budgets (a few hundred PPO episodes on the small scene) keep each test to seconds of
training; the rest is process start-up and discovery.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import Point
from shape_msgs.msg import Mesh, MeshTriangle
from slpr_msgs.action import RoutePipe
from slpr_msgs.msg import Obstacle, ObstacleUpdate, PipeRoute
from visualization_msgs.msg import MarkerArray

from ros_support import (EPISODES, LATCHED, SMALL_SCENE, Graph, box_update, node_command, planner_command,
                          process, ros_node, spin_until)
from slpr_env_server.messages import scenario_updates
from slpr_env_server.scene import load_scene
from slpr_planner.messages import task_to_msg

SCENE = SMALL_SCENE


def mesh_update(operation: int, obstacle_id: str, vertices, triangles) -> ObstacleUpdate:
    update = ObstacleUpdate(operation=operation)
    update.header.frame_id = "engine"
    update.obstacle = Obstacle(id=obstacle_id, geometry=Obstacle.MESH, mesh=Mesh(
        vertices=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in vertices],
        triangles=[MeshTriangle(vertex_indices=list(t)) for t in triangles]))
    return update


def invalid_updates() -> list[tuple[str, ObstacleUpdate]]:
    tetra = [(0.36, 0.0, 0.1), (0.38, 0.0, 0.1), (0.36, 0.02, 0.1), (0.36, 0.0, 0.12)]
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    nan = [(math.nan, 0.0, 0.1), *tetra[1:]]
    unset = box_update(ObstacleUpdate.ADD, "unset", (0.36, 0.0, 0.1), (0.02, 0.02, 0.02))
    unset.operation = 0
    return [
        ("NaN vertex", mesh_update(ObstacleUpdate.ADD, "nan-mesh", nan, faces)),
        ("empty mesh", mesh_update(ObstacleUpdate.ADD, "empty", [], [])),
        ("unknown id", box_update(ObstacleUpdate.MODIFY, "no-such-obstacle", (0.36, 0.0, 0.1), (0.02, 0.02, 0.02))),
        ("remove unknown", ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id="ghost"))),
        ("duplicate id", box_update(ObstacleUpdate.ADD, "block", (0.36, 0.0, 0.1), (0.02, 0.02, 0.02))),
        ("out of space", box_update(ObstacleUpdate.ADD, "far-away", (5.0, 5.0, 5.0), (0.02, 0.02, 0.02))),
        ("zero size", box_update(ObstacleUpdate.ADD, "flat", (0.36, 0.0, 0.1), (0.02, 0.0, 0.02))),
        ("unset operation", unset),
        ("millimetres sent as metres", box_update(ObstacleUpdate.ADD, "huge", (0.36, 0.0, 0.1), (200.0, 100.0, 80.0))),
    ]


@pytest.fixture()
def env_server():
    with process(node_command("env_server", scene=SCENE)) as proc:
        yield proc


def test_route_block_reject_and_reroute(tmp_path, env_server):
    scene = load_scene(SCENE)
    with process(planner_command(tmp_path)) as planner, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        markers: list[MarkerArray] = []
        node.create_subscription(MarkerArray, "/slpr/route_markers", markers.append, LATCHED)
        route, feedback = graph.route_via_action(scene.task("free-short"))
        assert route.success, route.message
        assert route.task_id == "free-short" and route.header.frame_id == "engine"
        assert route.path.poses and route.length > 0.29  # metres: a 300 mm straight run at least
        assert graph.wait(lambda: markers, 30.0, planner)  # the tubes follow the result
        tube = next(m for m in markers[-1].markers if m.ns == "free-short")
        assert len(tube.points) == len(route.path.poses) and tube.scale.x == pytest.approx(route.diameter)
        assert feedback and feedback[-1].total_episodes == EPISODES
        assert max(f.episode for f in feedback) <= EPISODES

        # Bad goals get a failed result with the code; the planner stays up.
        nan_goal = task_to_msg(scene.task("free-short"))
        nan_goal.start.position.x = math.nan
        in_obstacle = task_to_msg(scene.task("around-block"))
        in_obstacle.target.position.z = 0.2  # the centre of obstacle `block`
        for bad_task, expected in ((nan_goal, PipeRoute.BAD_GOAL), (in_obstacle, PipeRoute.TARGET_INVALID)):
            failed, _ = graph.route_via_action(bad_task)
            assert not failed.success and failed.error_code == expected, (failed.error_code, failed.message)
        unknown, _ = graph.route_via_action(scene.task("free-short"), method="no-such-method")
        assert not unknown.success and unknown.error_code == PipeRoute.UNKNOWN_METHOD, unknown.message

        # Invalid updates: each rejected with a reason, the version does not move, nodes stay up.
        registered = route.environment_version  # the env_server's version once it holds the routed pipe
        assert registered == 1
        bad = invalid_updates()
        for _, update in bad:
            graph.updates.publish(update)
        assert graph.wait(lambda: len(graph.user_events()) >= len(bad), 30.0, env_server, planner)
        for (what, _), event in zip(bad, graph.user_events()):
            assert not event.accepted, what
            assert event.message, what
            assert event.version == registered, what

        # A wall across the straight route: the planner re-routes around it.
        for update in scenario_updates(scene, "blocked"):
            graph.updates.publish(update)
        assert graph.wait(lambda: any(e.accepted for e in graph.user_events()), 30.0, env_server, planner)
        accepted = [e for e in graph.user_events() if e.accepted]
        assert accepted[0].version == registered + 1 and accepted[0].changed_ids == ["wall"]
        assert graph.wait(lambda: (graph.latest("free-short") or route).environment_version > registered, 120.0,
                          env_server, planner)
        rerouted = graph.latest("free-short")
        assert rerouted.success, rerouted.message
        assert not list(rerouted.failed_rules) and rerouted.min_clearance >= 0.0
        assert rerouted.length > route.length  # it had to go around the wall
        assert env_server.poll() is None and planner.poll() is None


def test_planner_restart_restores_saved_routes_and_records(tmp_path, env_server):
    from rerun.chunk import RrdReader

    first = planner_command(tmp_path, route_on_start="true", tasks="[free-short]")
    with ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        with process(first) as planner:
            assert graph.wait(lambda: graph.latest("free-short") is not None, 120.0, env_server, planner)
            trained = graph.latest("free-short")
            assert trained.success, trained.message
        assert (tmp_path / "models" / "free-short" / "route.json").is_file()

        graph.routes.clear()
        started = time.monotonic()
        restart = planner_command(tmp_path, route_on_start="true", tasks="[free-short]",
                                  rrd=tmp_path / "restarted.rrd")
        with process(restart) as planner:
            assert graph.wait(lambda: graph.latest("free-short") is not None, 60.0, env_server, planner)
            restored = graph.latest("free-short")
            elapsed = time.monotonic() - started
        log = planner.output()
    assert restored.success and restored.length == pytest.approx(trained.length, abs=1e-6)
    assert "restored" in log, log
    assert "training" not in log.lower(), log
    assert elapsed < 60.0

    chunks = list(RrdReader(tmp_path / "planner.rrd").stream())
    entities = {str(chunk.entity_path) for chunk in chunks}
    assert "/engine/casing" in entities and "/engine/obstacles/block" in entities
    assert any(e.startswith("/routes/free-short/") for e in entities), sorted(entities)
    assert any(e.startswith("/train/") for e in entities), sorted(entities)
    timelines = {name for chunk in chunks for name in chunk.timeline_names}
    assert "env_version" in timelines


def random_valid_updates(rng, count: int) -> list[ObstacleUpdate]:
    """ADD, MODIFY and REMOVE of small boxes in a sector no task of the small scene crosses."""
    updates, alive, serial = [], [], 0
    for _ in range(count):
        theta = np.radians(rng.uniform(205.0, 245.0))
        rho, z = rng.uniform(0.33, 0.42), rng.uniform(0.05, 0.35)
        center = (rho * np.cos(theta), rho * np.sin(theta), z)
        size = tuple(rng.uniform(0.01, 0.03, size=3))
        choice = rng.integers(3) if alive else 0
        if choice == 0:
            serial += 1
            alive.append(f"debris-{serial}")
            updates.append(box_update(ObstacleUpdate.ADD, alive[-1], center, size))
        elif choice == 1:
            updates.append(box_update(ObstacleUpdate.MODIFY, alive[rng.integers(len(alive))], center, size))
        else:
            gone = alive.pop(rng.integers(len(alive)))
            updates.append(ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id=gone)))
    return updates


def test_burst_of_valid_and_invalid_updates(tmp_path, env_server):
    from slpr_msgs.msg import ObstacleSet

    from slpr_env_server.environment import EngineEnvironment
    from slpr_planner.evaluation import judged_route
    from slpr_planner.messages import obstacles_from_msg
    from slpr_planner.route import Route
    from slpr_planner.routing_service import RoutingService

    rng = np.random.default_rng(7)
    valid = random_valid_updates(rng, 50)
    invalid = [u for _, u in invalid_updates()]
    burst = []
    for i, update in enumerate(valid):
        burst += [update, invalid[(i * 3) % len(invalid)]]
    scene = load_scene(SCENE)
    with process(planner_command(tmp_path, route_on_start="true", tasks="[free-short]")) as planner, \
            ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", lambda m: states.append(m), LATCHED)
        assert graph.wait(lambda: graph.latest("free-short") is not None, 120.0, env_server, planner)
        for update in burst:
            graph.updates.publish(update)
        assert graph.wait(lambda: len(graph.user_events()) >= len(burst), 60.0, env_server, planner)
        verdicts = [e.accepted for e in graph.user_events()]
        assert verdicts == [True, False] * len(valid), "every valid update accepted, every invalid one rejected"
        final = max(e.version for e in graph.user_events())
        assert final >= len(valid)  # and one more for each registration of the planner's pipe
        assert graph.wait(lambda: states and states[-1].version >= final
                          and graph.latest("free-short").environment_version == states[-1].version, 120.0,
                          env_server, planner)
        final = states[-1].version
        route_msg = graph.latest("free-short")
    assert route_msg.success, route_msg.message

    # Judge the published route independently, on the environment the env_server ended with.
    mirror = RoutingService(EngineEnvironment.from_scene(scene))
    mirror.sync(obstacles_from_msg(states[-1]), final, reserved=states[-1].reserved_tasks)
    expected_ids = {o.id for o in scene.obstacles}
    alive = set()
    for update in valid:
        if update.operation == ObstacleUpdate.REMOVE:
            alive.discard(update.obstacle.id)
        else:
            alive.add(update.obstacle.id)
    assert set(mirror.environment.obstacle_ids()) == expected_ids | alive
    saved = Route.from_json(tmp_path / "models" / "free-short" / "route.json")
    verdict = judged_route(mirror.environment, scene.task("free-short"), saved.curve, saved.method)
    assert verdict.success, verdict.message
    assert verdict.metrics.length == pytest.approx(route_msg.length * 1000.0, rel=1e-9)


TWO_PIPES = Path(__file__).resolve().parent / "scenes" / "two-pipes.yaml"


def centreline_mm(route: PipeRoute, step_mm: float = 0.5) -> np.ndarray:
    """The published NURBS centreline (m) sampled every step_mm, in mm."""
    from slpr_planner.nurbs import NurbsCurve

    points = [[p.x, p.y, p.z] for p in route.control_points]
    curve = NurbsCurve(route.degree, list(route.knots), np.array(points) * 1000.0, list(route.weights))
    return curve.sample_by_arc_length(step_mm)


def wall_gap_mm(a: PipeRoute, b: PipeRoute) -> float:
    """Wall-to-wall distance of two published pipes, from their centrelines (not from the planner's figures)."""
    from scipy.spatial import cKDTree

    axis_gap = cKDTree(centreline_mm(b)).query(centreline_mm(a))[0].min()
    return float(axis_gap - 500.0 * (a.diameter + b.diameter))


def test_layout_keeps_the_pipes_gap_and_reroutes_around_a_neighbour(tmp_path):
    """Both tasks of two-pipes.yaml routed on start as one layout (bent pipes, env_server with its own
    cell size): crossing, routed second, keeps the pipes gap from axial's registered pipe (or, if it
    finds no way around, axial is ripped up and goes around it); a box then put on crossing's route
    makes it invalid and it is re-routed, still clear of axial."""
    from slpr_msgs.msg import ObstacleSet

    from slpr_planner.messages import pipes_from_msg

    gap = 5.0  # the scene's pipe-spacing rule, mm
    with process(node_command("env_server", scene=TWO_PIPES, cell_size=15.0)) as env_server, \
            process(planner_command(tmp_path, scene=TWO_PIPES, method="bent", route_on_start="true")) as planner, \
            ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", lambda m: states.append(m), LATCHED)

        def settled() -> bool:
            """Both routes published for the newest state, which holds both their pipes."""
            routes = [graph.latest(t) for t in ("axial", "crossing")]
            return bool(states) and all(r is not None and r.environment_version == states[-1].version
                                        for r in routes) and {"pipe:axial", "pipe:crossing"} <= set(
                pipes_from_msg(states[-1]))

        assert graph.wait(settled, 120.0, env_server, planner), "the layout was not routed and registered"
        axial, crossing = graph.latest("axial"), graph.latest("crossing")
        assert axial.success and crossing.success, (axial.message, crossing.message)
        assert wall_gap_mm(axial, crossing) >= gap - 0.1, f"pipes {wall_gap_mm(axial, crossing):.1f} mm apart"
        # Alone, both would run straight and cross at (375, 0, 200): the gap is the layout's doing.
        assert axial.length > 0.361 or crossing.length > 0.341, "neither pipe went around the other"
        for route, other in ((axial, "crossing"), (crossing, "axial")):
            assert route.closest_pipe == other and route.min_bend_radius_d >= 2.0 - 1e-6
            assert not list(route.failed_rules)
        pipes = pipes_from_msg(states[-1])
        assert np.allclose(pipes["pipe:crossing"][0][[0, -1]], centreline_mm(crossing)[[0, -1]], atol=1e-6)

        # A box where crossing passes beside axial: crossing must move, keeping clear of axial and the box.
        points = centreline_mm(crossing)
        centre = points[np.argmin(np.abs(points[:, 1]))] / 1000.0
        before = states[-1].version
        graph.updates.publish(box_update(ObstacleUpdate.ADD, "bracket", tuple(centre), (0.012, 0.012, 0.012)))
        assert graph.wait(lambda: settled() and states[-1].version > before + 1, 120.0, env_server, planner), \
            "crossing was not re-routed and re-registered after the box"
        moved, axial_now = graph.latest("crossing"), graph.latest("axial")
    assert moved.success and axial_now.success, (moved.message, axial_now.message)
    assert wall_gap_mm(axial_now, moved) >= gap - 0.1, f"pipes {wall_gap_mm(axial_now, moved):.1f} mm apart"
    box_gap = np.abs(centreline_mm(moved) - centre * 1000.0).max(axis=1).min() - 6.0 - 9.5  # Chebyshev: a lower bound
    assert box_gap >= 0.0, f"the re-routed crossing still touches the box ({box_gap:.1f} mm)"
    assert axial_now.length == pytest.approx(axial.length, abs=1e-9), "axial was valid and should have stayed"


def test_a_removed_neighbour_pipe_lets_a_route_get_shorter(tmp_path):
    """Planner B routes crossing around planner A's registered axial pipe; once A is gone and its
    pipe removed at the env_server, B's crossing could be shorter and is re-routed straight."""
    from slpr_msgs.msg import ObstacleSet

    from slpr_planner.messages import pipes_from_msg

    with process(node_command("env_server", scene=TWO_PIPES)) as env_server, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", lambda m: states.append(m), LATCHED)
        holds = lambda key: bool(states) and key in pipes_from_msg(states[-1])
        with process(planner_command(tmp_path / "a", scene=TWO_PIPES, method="bent", route_on_start="true",
                                     tasks="[axial]")) as planner_a:
            assert graph.wait(lambda: holds("pipe:axial"), 60.0, env_server, planner_a)
        with process(planner_command(tmp_path / "b", scene=TWO_PIPES, method="bent", route_on_start="true",
                                     tasks="[crossing]")) as planner_b:
            assert graph.wait(lambda: holds("pipe:crossing") and graph.latest("crossing") is not None, 60.0,
                              env_server, planner_b)
            around = graph.latest("crossing")
            assert around.success and around.length > 0.341, around.length  # the straight run is 340 mm
            removal = ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id="pipe:axial"))
            graph.updates.publish(removal)
            assert graph.wait(lambda: not holds("pipe:axial") and graph.latest("crossing").length < around.length,
                              60.0, env_server, planner_b), "crossing did not get shorter"
            straight_registered = graph.wait(lambda: holds("pipe:crossing") and np.allclose(
                pipes_from_msg(states[-1])["pipe:crossing"][0][:, 0], 375.0, atol=1e-6), 30.0, env_server, planner_b)
        shorter = graph.latest("crossing")
    assert shorter.success and shorter.length == pytest.approx(0.340, abs=1e-6), shorter.length
    assert straight_registered, "the straight crossing was not registered in place of the detour"


LAYOUT_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-layout.yaml"


def test_every_goal_keeps_the_gap_from_the_env_servers_reserved_port_straights(tmp_path):
    """test-layout.yaml, bent pipes: the env_server reserves every task's port straights and says
    so in its state; axial's goal goes round short-stub's at once (its straight line runs 10 mm
    from them), so short-stub's goal takes its straight line and moves nothing."""
    from slpr_msgs.msg import ObstacleSet

    scene = load_scene(LAYOUT_SCENE)
    with process(node_command("env_server", scene=LAYOUT_SCENE)) as env_server, \
            process(planner_command(tmp_path, scene=LAYOUT_SCENE, method="bent")) as planner, \
            ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", lambda m: states.append(m), LATCHED)
        axial, _ = graph.route_via_action(scene.task("axial"), method="bent")
        stub, _ = graph.route_via_action(scene.task("short-stub"), method="bent")
        assert graph.wait(lambda: bool(states) and states[-1].version >= stub.environment_version, 30.0,
                          env_server, planner)
    assert sorted(states[-1].reserved_tasks) == sorted(task.id for task in scene.tasks)
    assert axial.success and axial.length > 0.7405, (axial.message, axial.length)  # round short-stub's straights
    assert stub.success and stub.length == pytest.approx(0.140, abs=1e-3), stub.message
    assert graph.latest("axial").environment_version == axial.environment_version  # not moved
    assert wall_gap_mm(axial, stub) >= 5.0 - 0.1


def test_a_goal_that_an_own_pipe_blocks_moves_it_and_both_are_registered(tmp_path):
    """test-layout.yaml, bent pipes, no port straights reserved: axial runs straight along the
    engine; short-stub's goal then finds no way past it, so the planner moves axial around
    short-stub (the layout's rip-up), publishes axial's new route and registers both pipes. (The
    conflict is a port straight, which the env_server's reservation avoids: above.)"""
    from slpr_msgs.msg import ObstacleSet

    from slpr_planner.messages import pipes_from_msg

    scene = load_scene(LAYOUT_SCENE)
    with process(node_command("env_server", scene=LAYOUT_SCENE, reserve_port_straights="false")) as env_server, \
            process(planner_command(tmp_path, scene=LAYOUT_SCENE, method="bent")) as planner, \
            ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", lambda m: states.append(m), LATCHED)
        axial, _ = graph.route_via_action(scene.task("axial"), method="bent")
        assert axial.success and axial.length == pytest.approx(0.740, abs=1e-3), axial.message
        assert graph.wait(lambda: bool(states) and states[-1].version >= axial.environment_version, 30.0,
                          env_server, planner)
        straight = pipes_from_msg(states[-1])["pipe:axial"][0]
        stub, _ = graph.route_via_action(scene.task("short-stub"), method="bent")
        assert stub.success, stub.message
        assert stub.length == pytest.approx(0.140, abs=1e-3)  # its straight line, where axial ran
        assert graph.wait(lambda: bool(states) and states[-1].version >= stub.environment_version, 30.0,
                          env_server, planner)
        moved = graph.latest("axial")
        published = graph.latest("short-stub")
        pipes = pipes_from_msg(states[-1])
    # the action's result is the route published on /slpr/routes, not a second message built later
    assert (published.header.stamp.sec, published.header.stamp.nanosec) == (stub.header.stamp.sec,
                                                                            stub.header.stamp.nanosec)
    assert published.planning_time == stub.planning_time and published.length == stub.length
    assert moved.success and moved.length > 0.7405, (moved.message, moved.length)  # around short-stub now
    assert moved.environment_version == stub.environment_version
    assert wall_gap_mm(moved, stub) >= 5.0 - 0.1
    assert set(pipes) == {"pipe:axial", "pipe:short-stub"}
    assert np.allclose(pipes["pipe:axial"][0][[0, -1]], centreline_mm(moved)[[0, -1]], atol=1e-6)
    registered = pipes["pipe:axial"][0]
    assert len(registered) != len(straight) or not np.allclose(registered, straight)  # the registration moved too


def test_planner_refuses_tables_that_differ_from_the_env_servers(tmp_path):
    """A planner whose scene file builds other tables than the env_server's fails goals and says why."""
    import yaml

    other = yaml.safe_load(TWO_PIPES.read_text())
    other["rules"][0]["gap"] = 8.0  # same scene name, another clearance: other tables
    scene_file = tmp_path / "two-pipes.yaml"
    scene_file.write_text(yaml.safe_dump(other))
    with process(node_command("env_server", scene=TWO_PIPES)) as env_server, \
            process(planner_command(tmp_path, scene=scene_file, route_on_start="true",
                                    tasks="[crossing]")) as planner, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        route, _ = graph.route_via_action(load_scene(TWO_PIPES).task("axial"), method="bent")
        assert graph.wait(lambda: graph.latest("crossing") is not None, 20.0, env_server, planner)
        assert env_server.poll() is None and planner.poll() is None
    assert not route.success and route.error_code == PipeRoute.ENVIRONMENT_NOT_READY, route.message
    announced = graph.latest("crossing")  # the layout it would not route says why on /slpr/routes
    assert not announced.success and announced.error_code == PipeRoute.ENVIRONMENT_NOT_READY
    assert announced.message == route.message


def test_cancel_a_long_training_goal(tmp_path, env_server):
    from action_msgs.msg import GoalStatus

    scene = load_scene(SCENE)
    with process(planner_command(tmp_path)) as planner, ros_node("user") as (node, executor):
        feedback: list = []
        goal = RoutePipe.Goal(task=task_to_msg(scene.task("around-block")), method="slpr", episodes=1_000_000)
        handle = Graph(node, executor).send_goal_handle(goal, feedback)
        assert spin_until(executor, lambda: bool(feedback), 60.0), "no feedback while training"
        cancel = handle.cancel_goal_async()
        assert spin_until(executor, cancel.done, 10.0)
        result = handle.get_result_async()
        assert spin_until(executor, result.done, 30.0), "training did not stop after the cancel"
        assert result.result().status == GoalStatus.STATUS_CANCELED
        route = result.result().result.route
        assert not route.success and route.error_code == PipeRoute.CANCELLED, route.message
        assert result.result().result.error_code == RoutePipe.Result.CANCELLED
        assert feedback[-1].episode < 1_000_000
        assert planner.poll() is None


def test_scenario_applied_by_parameter_at_run_time(env_server):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from slpr_msgs.msg import ObstacleSet

    with ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", lambda m: states.append(m), LATCHED)
        client = AsyncParameterClient(node, "env_server")
        assert client.wait_for_services(timeout_sec=30.0)

        def set_scenario(name: str):
            future = client.set_parameters([Parameter("scenario", value=name)])
            assert spin_until(executor, future.done, 20.0)
            return future.result().results[0]

        refused = set_scenario("no-such-scenario")
        assert not refused.successful and "no scenario" in refused.reason
        assert set_scenario("blocked").successful
        assert graph.wait(lambda: any(e.accepted for e in graph.events), 20.0, env_server)
        event = next(e for e in graph.events if e.accepted)
        assert event.version == 1 and list(event.changed_ids) == ["wall"]
        assert graph.wait(lambda: states and states[-1].version == 1, 20.0, env_server)
        assert "wall" in {o.id for o in states[-1].obstacles}


def test_planner_fine_tunes_a_stale_engine_model_after_an_obstacle_update(tmp_path, env_server):
    from slpr_env_server.environment import EngineEnvironment
    from slpr_planner.rl.engine_model import EngineModel, obstacles_sha256
    from slpr_planner.rl.pretrain import PretrainConfig, pretrain

    scene = load_scene(SCENE)
    settings = PretrainConfig(budget_s=4.0, pool_per_diameter=150, heldout_per_diameter=4, heldout_rollouts=8,
                              eval_every_s=2.0)
    model = pretrain(EngineEnvironment.from_scene(scene), settings=settings).save(tmp_path / "engine")
    moved = EngineEnvironment.from_scene(scene)
    moved.apply_scenario("moved-block")
    tuned = tmp_path / "engine.tuned"
    command = planner_command(tmp_path, **{"slpr.engine_model": model, "engine_finetune_s": "4.0"})
    with process(command) as planner, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        # matched by the env_server and by the planner (which hears the other planners' pipes)
        assert graph.wait(lambda: graph.updates.get_subscription_count() >= 2, 30.0, env_server, planner)
        for update in scenario_updates(scene, "moved-block"):
            graph.updates.publish(update)
        assert graph.wait(lambda: sum(e.accepted for e in graph.user_events()) == 2, 30.0, env_server, planner)
        assert graph.wait(lambda: any(tuned.glob(f"v2-{obstacles_sha256(moved)[:12]}/engine.json")), 60.0,
                          env_server, planner)
        assert graph.wait(lambda: not any(tuned.glob(".staging-*")), 10.0, env_server, planner)  # logged, cleaned
    log = planner.output()
    fine_tuned = EngineModel.load(next(tuned.glob("v2-*")))
    assert not fine_tuned.stale_for(moved) and fine_tuned.environment_version == 2
    assert "fine-tuning" in log and "engine fine-tune for version 2 done" in log, log
