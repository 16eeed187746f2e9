"""Layouts routed by several planners over DDS (issue 12, part 3): env_server and two planner
processes on one isolated domain, the planners taking the layout's tasks from the env_server's
layout queue. No two registered pipes ever clash, the layout is valid by the exact check, and a
clashing registration is refused with its reason and the pipe it clashes with.
"""
from __future__ import annotations

import time
from contextlib import ExitStack
from itertools import combinations
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from slpr_msgs.msg import EnvironmentEvent, LayoutQueue, ObstacleSet, ObstacleUpdate

from ros_support import LATCHED, Graph, node_command, planner_command, process, ros_node
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.messages import pipe_to_msg
from slpr_env_server.pipes import pipe_id
from slpr_env_server.scene import load_scene
from slpr_planner.layout import CENTRELINE_STEP_MM
from slpr_planner.messages import obstacles_from_msg, pipes_from_msg
from slpr_planner.mirror import EnvironmentChange, EnvironmentMirror
from slpr_planner.nurbs import NurbsCurve
from slpr_planner.validity import check_route

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-layout.yaml"
GAP_MM = 5.0  # the scene's pipe-spacing rule
TOLERANCE_MM = 0.1  # registered centrelines are the curves sampled every 5 mm


def closest_wall_gap(pipes: dict[str, tuple[np.ndarray, float]]) -> tuple[float, str]:
    """The smallest wall-to-wall gap (mm) between two registered pipes, measured here from their
    centrelines resampled every 0.5 mm, and which pair."""
    dense = {}
    for key, (centreline, diameter) in pipes.items():
        steps = [np.linspace(a, b, max(2, int(np.ceil(np.linalg.norm(b - a) / 0.5)) + 1))
                 for a, b in zip(centreline[:-1], centreline[1:])]
        dense[key] = (np.vstack(steps), diameter)
    gaps = [(float(cKDTree(dense[b][0]).query(dense[a][0])[0].min() - 0.5 * (dense[a][1] + dense[b][1])), f"{a} x {b}")
            for a, b in combinations(dense, 2)]
    return min(gaps, default=(np.inf, "-"))


def curve_of(route) -> NurbsCurve:
    points = np.array([[p.x, p.y, p.z] for p in route.control_points]) * 1000.0
    return NurbsCurve(route.degree, list(route.knots), points, list(route.weights))


def _along(centerline: np.ndarray, route) -> bool:
    """The registered centreline is the route's, sampled as the planner registers it."""
    samples = curve_of(route).sample_by_arc_length(CENTRELINE_STEP_MM)
    return centerline.shape == samples.shape and np.allclose(centerline, samples, atol=1e-6)


def listening(node) -> tuple[list[ObstacleSet], list[LayoutQueue]]:
    """Every state and layout queue the env_server latches, as they arrive at node."""
    states: list[ObstacleSet] = []
    queues: list[LayoutQueue] = []
    node.create_subscription(ObstacleSet, "/slpr/obstacles", states.append, LATCHED)
    node.create_subscription(LayoutQueue, "/slpr/layout_queue", queues.append, LATCHED)
    return states, queues


def queue_planner(tmp_path: Path, name: str, **extra) -> list[str]:
    """A bent planner named name that takes its tasks from the layout queue."""
    return planner_command(tmp_path / name, scene=SCENE, method="bent", route_on_start="true",
                           layout_queue="true", **extra) + ["-r", f"__node:={name}"]


def test_two_planners_never_register_clashing_pipes(tmp_path):
    scene = load_scene(SCENE)
    tasks = [t.id for t in scene.tasks]
    with ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states, queues = listening(node)
        planners = [queue_planner(tmp_path, name, serve_goals=str(i == 0).lower())
                    for i, name in enumerate(("planner_1", "planner_2"))]
        with process(node_command("env_server", scene=SCENE)) as env_server, process(planners[0]) as first, \
                process(planners[1]) as second:
            def settled() -> bool:
                """Every task's route published for the newest state, which holds each valid one's
                pipe along that very route (a re-plan published before its pipe is registered is
                not settled yet), and the queue's holders of all tasks heard (a latched topic
                arrives when discovery matches its endpoints: on a loaded machine that was after a
                bent layout had settled)."""
                if not states or not queues or set(queues[-1].task_ids) != set(tasks):
                    return False
                routes = [graph.latest(t) for t in tasks]
                pipes = pipes_from_msg(states[-1])
                return all(r is not None and r.environment_version == states[-1].version
                           and (pipe_id(r.task_id) in pipes) == r.success
                           and (not r.success or _along(pipes[pipe_id(r.task_id)][0], r)) for r in routes)

            assert graph.wait(settled, 60.0, env_server, first, second), "the layout did not settle"
            routes = {t: graph.latest(t) for t in tasks}
            final = states[-1]

            # A deliberate clash: a pipe 3 mm (wall to wall) beside the registered axial pipe.
            axial, diameter = pipes_from_msg(final)["pipe:axial"]
            beside = axial + np.array([0.0, diameter + 3.0, 0.0])
            intruder = ObstacleUpdate(operation=ObstacleUpdate.ADD, obstacle=pipe_to_msg("pipe:intruder", beside,
                                                                                         diameter))
            seen = len(graph.events)  # the planners' own refusals during the layout are not these answers
            graph.updates.publish(intruder)
            # A planner's pipe of a task the queue gives to the other planner.
            holders = dict(zip(queues[-1].task_ids, queues[-1].planners))
            stranger = next(name for name in ("/planner_1", "/planner_2") if name != holders["axial"])
            moved = ObstacleUpdate(operation=ObstacleUpdate.MODIFY, source=stranger,
                                   obstacle=pipe_to_msg("pipe:axial", axial + np.array([0.0, 0.0, 1.0]), diameter))
            graph.updates.publish(moved)
            answer = lambda key: next((e for e in graph.events[seen:] if list(e.changed_ids) == [key]), None)
            assert graph.wait(lambda: answer("pipe:intruder") and answer("pipe:axial"), 20.0, env_server, first,
                              second)

    clash, not_owner = answer("pipe:intruder"), answer("pipe:axial")
    assert not clash.accepted and clash.reason == EnvironmentEvent.PIPE_CLASH, clash.message
    assert "pipe:axial" in clash.clashing_ids and "pipe:axial" in clash.message
    assert clash.version == final.version  # refused: the environment did not move
    assert not not_owner.accepted and not_owner.reason == EnvironmentEvent.NOT_OWNER, not_owner.message
    assert states[-1].version == final.version and "pipe:intruder" not in pipes_from_msg(states[-1])

    # Both planners worked the one queue: every task held by exactly one of them.
    assert set(holders) == set(tasks) and set(holders.values()) <= {"/planner_1", "/planner_2"}
    # No state the env_server ever published held two pipes closer than the gap.
    for state in states:
        gap, pair = closest_wall_gap(pipes_from_msg(state))
        assert gap >= GAP_MM - TOLERANCE_MM, f"version {state.version}: {pair} {gap:.2f} mm apart"
    # The layout is valid by the exact check, judged here on the env_server's final state.
    assert all(r.success for r in routes.values()), {t: r.message for t, r in routes.items()}
    mirror = EnvironmentMirror(EngineEnvironment.from_scene(scene))
    mirror.sync(obstacles_from_msg(final), int(final.version), pipes_from_msg(final), final.reserved_tasks)
    for task in scene.tasks:
        registered = mirror.environment.pipe(pipe_id(task.id)).centerline
        assert _along(registered, routes[task.id])
        verdict = check_route(mirror.environment, task, curve_of(routes[task.id]))
        assert verdict.valid, f"{task.id}: {verdict.describe()}"


def test_pipes_moved_in_one_burst_are_registered_against_where_the_others_end_up():
    """A burst that moves pipe a onto where pipe b is and pipe b out of the way (in that order, as a
    planner putting moved pipes back sends them) is one batch: a is checked again once b has moved,
    and both are registered. A burst that swaps them (each clashes with where the other is) is
    registered together, even when its second update comes 0.25 s after the first (a batch waits
    until none has arrived for coalesce_s, here 0.4 s); a pipe that still clashes after its batch
    is refused."""
    # clear of the reserved port straights and lead-ins (axial's start ends at z = 125 mm)
    line = np.column_stack([np.full(11, 390.0), np.zeros(11), np.linspace(160.0, 260.0, 11)])
    at = lambda y: line + np.array([0.0, y, 0.0])
    update = lambda op, key, y: ObstacleUpdate(operation=op, obstacle=pipe_to_msg(key, at(y), 19.0))
    with ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states, _ = listening(node)
        # a long coalescing period: each burst below lands in one batch
        with process(node_command("env_server", scene=SCENE, coalesce_s=0.4)) as env_server:
            answer = lambda key, n: [e for e in graph.events if list(e.changed_ids) == [key]][n - 1:n]
            assert graph.wait(lambda: states, 30.0, env_server)  # up, and matched with this node
            graph.updates.publish(update(ObstacleUpdate.ADD, "pipe:a", 0.0))
            graph.updates.publish(update(ObstacleUpdate.ADD, "pipe:b", 40.0))
            assert graph.wait(lambda: answer("pipe:a", 1) and answer("pipe:b", 1), 30.0, env_server)
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:a", 40.0))  # onto b, which moves next
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:b", 80.0))
            assert graph.wait(lambda: answer("pipe:a", 2) and answer("pipe:b", 2), 30.0, env_server)
            # a swap (neither fits alone), sent 0.25 s after the last batch (the answers came just
            # after a timer tick) and its halves 0.25 s apart: the next tick falls between them
            time.sleep(0.25)
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:a", 80.0))
            time.sleep(0.25)
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:b", 40.0))
            assert graph.wait(lambda: answer("pipe:a", 3) and answer("pipe:b", 3), 30.0, env_server)
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:b", 83.0))  # 3 mm from a: a clash
            assert graph.wait(lambda: answer("pipe:b", 4), 30.0, env_server)
            assert graph.wait(lambda: states and states[-1].version == 6, 10.0, env_server)
    moved_a, moved_b = answer("pipe:a", 2)[0], answer("pipe:b", 2)[0]
    assert moved_a.accepted and moved_b.accepted, (moved_a.message, moved_b.message)
    assert moved_b.version < moved_a.version  # a went in after b had moved
    swapped = answer("pipe:a", 3)[0], answer("pipe:b", 3)[0]
    assert all(event.accepted for event in swapped), [event.message for event in swapped]
    pipes = pipes_from_msg(states[-1])
    np.testing.assert_allclose(pipes["pipe:a"][0], at(80.0), atol=1e-6)
    np.testing.assert_allclose(pipes["pipe:b"][0], at(40.0), atol=1e-6)
    clash = answer("pipe:b", 4)[0]
    assert not clash.accepted and clash.reason == EnvironmentEvent.PIPE_CLASH and "pipe:a" in clash.clashing_ids


def test_an_update_that_closes_its_batch_is_applied_at_once():
    """A planner's burst ends with `closes_batch`: the env_server applies it when that update
    arrives, as one batch (the first update moves pipe a onto pipe b, which the second moves away),
    instead of waiting until none has arrived for coalesce_s (here 60 s, so an open batch waits at
    least a minute); an update that does not close its batch still waits for it."""
    line = np.column_stack([np.full(11, 390.0), np.zeros(11), np.linspace(160.0, 260.0, 11)])
    update = lambda op, key, y, closes=False: ObstacleUpdate(
        operation=op, obstacle=pipe_to_msg(key, line + np.array([0.0, y, 0.0]), 19.0), closes_batch=closes)
    with ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states, _ = listening(node)
        with process(node_command("env_server", scene=SCENE, coalesce_s=60.0)) as env_server:
            answer = lambda key, n: [e for e in graph.events if list(e.changed_ids) == [key]][n - 1:n]
            assert graph.wait(lambda: states, 30.0, env_server)
            graph.updates.publish(update(ObstacleUpdate.ADD, "pipe:a", 0.0))
            graph.updates.publish(update(ObstacleUpdate.ADD, "pipe:b", 40.0, closes=True))
            assert graph.wait(lambda: answer("pipe:a", 1) and answer("pipe:b", 1), 20.0, env_server)
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:a", 40.0))  # onto b, which moves next
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:b", 80.0, closes=True))
            assert graph.wait(lambda: answer("pipe:a", 2) and answer("pipe:b", 2), 20.0, env_server)
            graph.updates.publish(update(ObstacleUpdate.MODIFY, "pipe:a", 120.0))  # leaves its batch open
            assert not graph.wait(lambda: answer("pipe:a", 3), 3.0, env_server)
    assert all(answer(key, n)[0].accepted for key in ("pipe:a", "pipe:b") for n in (1, 2))
    assert answer("pipe:b", 2)[0].version < answer("pipe:a", 2)[0].version  # one batch: a went in after b moved
    assert [s.version for s in states][-1] == 4


def test_the_tasks_of_a_planner_that_leaves_go_to_the_other(tmp_path):
    """A planner killed mid-layout: the env_server returns its tasks to the queue once it has been
    gone planner_timeout_s, and the planner left routes them; the layout ends complete and valid."""
    scene = load_scene(SCENE)
    tasks = [t.id for t in scene.tasks]
    with ros_node("user") as (node, executor), ExitStack() as stack:
        graph = Graph(node, executor)
        states, queues = listening(node)
        planners = [queue_planner(tmp_path, name) for name in ("planner_1", "planner_2")]
        held_by = lambda name: [t for t, p in zip(queues[-1].task_ids, queues[-1].planners) if p == name] \
            if queues else []
        with process(node_command("env_server", scene=SCENE, planner_timeout_s=3.0)) as env_server, \
                process(planners[1]) as second:
            # planner_2 alone first, killed once it holds a task: a planner started beside it may
            # claim every task before a loaded machine has started planner_2 at all
            assert graph.wait(lambda: held_by("/planner_2"), 60.0, env_server, second)
            second.kill()
            second.wait()
            first = stack.enter_context(process(planners[0]))

            def settled() -> bool:
                if not states or sorted(held_by("/planner_1")) != sorted(tasks):
                    return False
                pipes = pipes_from_msg(states[-1])
                routes = [graph.latest(t) for t in tasks]
                return all(r is not None and r.success and r.environment_version == states[-1].version
                           and pipe_id(r.task_id) in pipes and _along(pipes[pipe_id(r.task_id)][0], r)
                           for r in routes)

            assert graph.wait(settled, 60.0, env_server, first), "the layout did not settle on planner_1"
            assert "/planner_2 left the graph" in env_server.output()
            final, routes = states[-1], {t: graph.latest(t) for t in tasks}
    mirror = EnvironmentMirror(EngineEnvironment.from_scene(scene))
    mirror.sync(obstacles_from_msg(final), int(final.version), pipes_from_msg(final), final.reserved_tasks)
    for task in scene.tasks:
        verdict = check_route(mirror.environment, task, curve_of(routes[task.id]))
        assert verdict.valid, f"{task.id}: {verdict.describe()}"


def test_layout_queue_hands_each_task_to_one_planner():
    from slpr_env_server.layout_queue import LayoutQueue as Queue

    queue = Queue(["a", "b", "c"])
    assert queue.claim("/p1", ["c", "a", "b"]).task_id == "c"
    assert queue.claim("/p2", ["c", "a", "b"]).task_id == "a"
    taken = queue.claim("/p2", ["c", "a", "b"], take=["c"])
    assert taken.taken == ["c"] and taken.task_id == "" and queue.holder("c") == "/p2"
    last = queue.claim("/p1", ["c", "a", "b"])
    assert last.task_id == "b" and last.remaining == 0
    assert queue.claim("/p1", ["c", "a", "b"]).task_id == ""
    refused = queue.claim("/p1", ["nope"])
    assert refused.task_id == "" and "nope" in refused.message
    assert sorted(queue.release("/p2")) == ["a", "c"] and queue.holder("a") is None and queue.holder("b") == "/p1"
    assert queue.claim("/p1", ["c", "a", "b"]).task_id == "c"  # claimed again


def test_a_pipe_closer_than_the_gap_clashes():
    from slpr_env_server.pipes import RoutedPipe, clashing_pipes

    line = np.array([[375.0, 0.0, 20.0], [375.0, 0.0, 380.0]])
    registered = RoutedPipe("pipe:a", line, 19.0)
    apart = RoutedPipe("pipe:b", line + [0.0, 19.0 + GAP_MM, 0.0], 19.0)
    close = RoutedPipe("pipe:c", line + [0.0, 19.0 + GAP_MM - 0.5, 0.0], 19.0)
    assert clashing_pipes(apart, [registered], GAP_MM) == []
    [clash] = clashing_pipes(close, [registered, close], GAP_MM)
    assert clash.pipe_id == "pipe:a" and abs(clash.clearance - (GAP_MM - 0.5)) < 1e-6


def test_a_layouts_own_pipes_are_no_change_to_react_to():
    """After a layout from the queue, the pipes other planners placed meanwhile are part of it (as one
    planner's own rip-ups): only the obstacles that changed remain for the re-check."""
    moved = (np.zeros((2, 3)), 19.0)
    change = EnvironmentChange(7, ["pipe:axial", "lug"], {"lug": None}, {"pipe:axial": moved})
    left = change.without({pipe_id("axial"), pipe_id("crossing")})
    assert (left.version, left.changed_ids, list(left.previous_meshes), left.previous_pipes) == (7, ["lug"], ["lug"], {})
    assert not EnvironmentChange(7, ["pipe:axial"]).without({pipe_id("axial")})
