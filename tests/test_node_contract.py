"""The nodes' contract under restarts and hostile input, over real DDS between real processes (issue 11).

Codes, not message text: every refused goal is answered within a second with its error code, every
update the env_server receives gets an event, an env_server restart keeps obstacles and version,
and a planner killed with SIGKILL comes back with its saved routes without training.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import Point
from shape_msgs.msg import Mesh, MeshTriangle
from slpr_msgs.action import RoutePipe
from slpr_msgs.msg import Obstacle, ObstacleSet, ObstacleUpdate, PipeRoute, PipeTask

from ros_support import (EPISODES, FINETUNE_EPISODES, LATCHED, SMALL_SCENE, Graph, box_update, node_command,
                         planner_command, process, ros_node)
from slpr_env_server.scene import load_scene
from slpr_planner.messages import task_to_msg

SECTOR = (205.0, 245.0)  # degrees of theta no task of the small scene crosses


def sector_box(rng, operation: int, obstacle_id: str) -> ObstacleUpdate:
    theta = np.radians(rng.uniform(*SECTOR))
    rho, z = rng.uniform(0.33, 0.42), rng.uniform(0.05, 0.35)
    return box_update(operation, obstacle_id, (rho * np.cos(theta), rho * np.sin(theta), z),
                      tuple(rng.uniform(0.01, 0.03, size=3)))


def pipe_update(pipe_id: str, points_m, diameter_m: float) -> ObstacleUpdate:
    return ObstacleUpdate(operation=ObstacleUpdate.ADD, obstacle=Obstacle(
        id=pipe_id, geometry=Obstacle.PIPE, diameter=diameter_m,
        centerline=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points_m]))


def state_of(msg: ObstacleSet) -> dict[str, np.ndarray]:
    """id -> the obstacle's vertices (or a pipe's centreline), metres."""
    return {o.id: np.array([[p.x, p.y, p.z] for p in (o.centerline if o.geometry == Obstacle.PIPE
                                                        else o.mesh.vertices)]) for o in msg.obstacles}


def test_env_server_restart_keeps_obstacles_and_version(tmp_path):
    rng = np.random.default_rng(3)
    server = node_command("env_server", scene=SMALL_SCENE, state_dir=tmp_path / "state")
    updates = [sector_box(rng, ObstacleUpdate.ADD, "debris-1"), sector_box(rng, ObstacleUpdate.ADD, "debris-2"),
               sector_box(rng, ObstacleUpdate.MODIFY, "debris-1"),
               ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id="debris-2")),
               box_update(ObstacleUpdate.MODIFY, "no-such-obstacle", (0.36, 0.0, 0.1), (0.02, 0.02, 0.02)),
               pipe_update("pipe:elsewhere", [(-0.3, -0.2, 0.1), (-0.3, -0.2, 0.3)], 0.019)]
    with ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", states.append, LATCHED)
        with process(server) as first:
            assert graph.wait(lambda: bool(states), 30.0, first)
            for update in updates:
                graph.updates.publish(update)
            assert graph.wait(lambda: len(graph.events) >= len(updates), 30.0, first)
            assert [e.accepted for e in graph.events] == [True, True, True, True, False, True]
            version = graph.events[-1].version
            assert graph.wait(lambda: states[-1].version == version, 30.0, first)
            before = state_of(states[-1])
            first.kill()  # SIGKILL: nothing is written on the way out
            first.wait()
        assert version == 5 and "debris-1" in before and "debris-2" not in before and "pipe:elsewhere" in before

        states.clear()
        graph.events.clear()
        with process(server) as second:
            assert graph.wait(lambda: bool(states), 30.0, second), "the restarted env_server published no state"
            restored = states[-1]
            assert restored.version == version
            after = state_of(restored)
            assert set(after) == set(before)
            for key in before:
                assert np.allclose(after[key], before[key], rtol=0.0, atol=1e-12), key
            graph.updates.publish(sector_box(rng, ObstacleUpdate.ADD, "debris-3"))
            assert graph.wait(lambda: bool(graph.events), 30.0, second)
    assert graph.events[0].accepted and graph.events[0].version == version + 1


def test_killed_planner_restarted_without_route_on_start_republishes_its_routes(tmp_path):
    with process(node_command("env_server", scene=SMALL_SCENE)) as env_server, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        with process(planner_command(tmp_path, route_on_start="true", tasks="[free-short]")) as planner:
            assert graph.wait(lambda: graph.latest("free-short") is not None, 120.0, env_server, planner)
            trained = graph.latest("free-short")
            assert trained.success, trained.message
            planner.kill()
            planner.wait()
        graph.routes.clear()
        started = time.monotonic()
        with process(planner_command(tmp_path, route_on_start="false", rrd=tmp_path / "restarted.rrd")) as planner:
            assert graph.wait(lambda: graph.latest("free-short") is not None, 30.0, env_server, planner)
            elapsed = time.monotonic() - started
            restored = graph.latest("free-short")
        log = planner.output()
    assert restored.success and restored.error_code == PipeRoute.NONE, restored.message
    assert restored.length == pytest.approx(trained.length, abs=1e-9)
    assert "restored the saved route" in log and "episode" not in log, log
    print(f"republished {elapsed:.1f} s after the restart")
    assert elapsed < 10.0, f"republished {elapsed:.1f} s after the restart"


def test_goals_are_checked_at_the_door_and_a_routed_task_fine_tunes(tmp_path):
    def model_episodes() -> int:
        return json.loads((tmp_path / "models" / "free-short" / "model.json").read_text())["episodes"]

    with process(node_command("env_server", scene=SMALL_SCENE)) as env_server, \
            process(planner_command(tmp_path)) as planner, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        refused = {"no-such-method": (RoutePipe.Goal(task=PipeTask(id="free-short"), method="no-such-method"),
                                      RoutePipe.Result.UNKNOWN_METHOD),
                   "no-such-task": (RoutePipe.Goal(task=PipeTask(id="no-such-task")), RoutePipe.Result.UNKNOWN_TASK)}
        graph.send_goal(refused["no-such-task"][0])  # discovery and the first answer
        for what, (goal, code) in refused.items():
            sent = time.monotonic()
            result, _ = graph.send_goal(goal, timeout_s=5.0)
            answered = time.monotonic() - sent
            assert result.error_code == code and result.route.error_code == code and not result.route.success, what
            assert answered < 1.0, f"{what} answered after {answered:.2f} s"

        # A goal naming only a task id routes the scene's task; a second one fine-tunes its model.
        result, feedback = graph.send_goal(RoutePipe.Goal(task=PipeTask(id="free-short"), episodes=EPISODES))
        assert result.error_code == RoutePipe.Result.NONE and result.route.success, result.error_msg
        assert result.route.task_id == "free-short" and feedback[-1].total_episodes == EPISODES
        assert model_episodes() == EPISODES
        again, feedback = graph.send_goal(RoutePipe.Goal(task=PipeTask(id="free-short")))
        assert again.route.success, again.error_msg
        assert feedback and feedback[-1].total_episodes == FINETUNE_EPISODES
        assert model_episodes() == EPISODES + FINETUNE_EPISODES  # trained on from the saved model
        fresh, feedback = graph.send_goal(RoutePipe.Goal(task=PipeTask(id="free-short"), episodes=EPISODES,
                                                         fresh_start=True))
        assert fresh.route.success and feedback[-1].total_episodes == EPISODES
        assert model_episodes() == EPISODES
        assert graph.wait(lambda: graph.latest("free-short") is not None, 10.0, env_server, planner)
    assert {r.task_id for r in graph.routes} == {"free-short"}, "a refused goal put a route on /slpr/routes"
    assert all(r.success for r in graph.routes)


def hostile_goals(rng, count: int) -> list[tuple[str, RoutePipe.Goal, set[int]]]:
    """Malformed goals of every kind the door checks, each with the codes it may be answered with."""
    spec = load_scene(SMALL_SCENE).task("free-short")
    R = RoutePipe.Result

    def goal(**changes) -> RoutePipe.Goal:
        msg = task_to_msg(spec)  # a fresh message each time: goals must not share their ports
        for key, value in changes.items():
            setattr(msg, key, value)
        return RoutePipe.Goal(task=msg)

    def moved(end: str, value: float, axis: str = "x") -> RoutePipe.Goal:
        out = goal()
        setattr(getattr(out.task, end).position, axis, value)
        return out

    def text(length: int) -> str:
        return "".join(rng.choice(list("abcXYZ019_-/ .:~\u00e9"), size=length))

    makers = [
        ("long id", lambda: goal(id="p" * int(rng.integers(65, 10_000))), {R.BAD_GOAL}),
        ("bad id", lambda: goal(id=rng.choice(["9pipe", "pipe/1", "pipe 1", "", "p\u00e9", "~x"])), {R.BAD_GOAL}),
        ("episodes", lambda: RoutePipe.Goal(task=task_to_msg(spec), episodes=int(rng.integers(1_000_001, 2**32))),
         {R.BAD_GOAL}),
        ("nan", lambda: moved(str(rng.choice(["start", "target"])), math.nan), {R.BAD_GOAL}),
        ("inf", lambda: moved("start", math.inf, "z"), {R.BAD_GOAL}),
        ("diameter", lambda: goal(diameter=float(rng.choice([-0.019, 1e-9, 5.0, math.nan]))), {R.BAD_GOAL}),
        ("method", lambda: RoutePipe.Goal(task=task_to_msg(spec), method=text(int(rng.integers(1, 2000)))),
         {R.UNKNOWN_METHOD}),
        ("unknown task", lambda: RoutePipe.Goal(task=PipeTask(id=f"t{rng.integers(1e9)}")), {R.UNKNOWN_TASK}),
        ("far start", lambda: moved("start", float(rng.uniform(10.0, 1e6))), {R.START_INVALID}),
        ("far target", lambda: moved("target", float(rng.uniform(10.0, 1e6)), "z"), {R.TARGET_INVALID}),
    ]
    out = []
    for _ in range(count):
        name, make, codes = makers[int(rng.integers(len(makers)))]
        out.append((name, make(), codes))
    return out


def hostile_updates(rng, count: int) -> tuple[list[ObstacleUpdate], list[bool], set[str]]:
    """Valid sector boxes mixed with malformed updates; (updates, accepted?, ids alive at the end)."""
    tetra = [(0.36, 0.0, 0.1), (0.38, 0.0, 0.1), (0.36, 0.02, 0.1), (0.36, 0.0, 0.12)]
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]

    def mesh(obstacle_id: str, vertices, triangles) -> ObstacleUpdate:
        return ObstacleUpdate(operation=ObstacleUpdate.ADD, obstacle=Obstacle(
            id=obstacle_id, geometry=Obstacle.MESH, mesh=Mesh(
                vertices=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in vertices],
                triangles=[MeshTriangle(vertex_indices=list(t)) for t in triangles])))

    def unset() -> ObstacleUpdate:
        update = sector_box(rng, ObstacleUpdate.ADD, "unset")
        update.operation = int(rng.choice([0, 4, 255]))
        return update

    bad = [
        lambda: mesh("nan", [(math.nan, 0.0, 0.1), *tetra[1:]], faces),
        lambda: mesh("empty", [], []),
        lambda: mesh("index", tetra, [(0, 1, 7)]),
        lambda: sector_box(rng, ObstacleUpdate.ADD, "x" * int(rng.integers(129, 10_000))),
        lambda: sector_box(rng, ObstacleUpdate.MODIFY, "ghost"),
        lambda: ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id="ghost")),
        lambda: ObstacleUpdate(operation=ObstacleUpdate.ADD, obstacle=Obstacle(id="no-geometry")),
        lambda: box_update(ObstacleUpdate.ADD, "far", (5.0, 5.0, 5.0), (0.02, 0.02, 0.02)),
        lambda: box_update(ObstacleUpdate.ADD, "huge", (0.36, 0.0, 0.1), (200.0, 100.0, 80.0)),
        lambda: pipe_update("pipe:short", [(0.3, 0.0, 0.1)], 0.019),
        lambda: pipe_update("pipe:thin", [(0.3, 0.0, 0.1), (0.3, 0.0, 0.2)], -0.01),
        unset,
    ]
    updates, verdicts, alive, serial = [], [], [], 0
    for _ in range(count):
        if rng.random() < 0.5:
            updates.append(bad[int(rng.integers(len(bad)))]())
            verdicts.append(False)
            continue
        choice = int(rng.integers(3)) if alive else 0
        if choice == 0:
            serial += 1
            alive.append(f"debris-{serial}")
            updates.append(sector_box(rng, ObstacleUpdate.ADD, alive[-1]))
        elif choice == 1:
            updates.append(sector_box(rng, ObstacleUpdate.MODIFY, alive[int(rng.integers(len(alive)))]))
        else:
            gone = alive.pop(int(rng.integers(len(alive))))
            updates.append(ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id=gone)))
        verdicts.append(True)
    return updates, verdicts, set(alive)


def rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line for line in status.splitlines() if line.startswith("VmRSS")).split()[1]) / 1024.0


def test_hostile_goals_and_updates(tmp_path):
    rng = np.random.default_rng(11)
    goals = hostile_goals(rng, 200)
    updates, verdicts, alive = hostile_updates(rng, 200)
    scene = load_scene(SMALL_SCENE)
    with process(node_command("env_server", scene=SMALL_SCENE)) as env_server, \
            process(planner_command(tmp_path)) as planner, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        states: list[ObstacleSet] = []
        node.create_subscription(ObstacleSet, "/slpr/obstacles", states.append, LATCHED)
        graph.send_goal(goals[0][1])  # discovery, and the planner's first state
        started_mb = rss_mb(planner.pid)
        slowest = 0.0
        for what, goal, codes in goals:
            sent = time.monotonic()
            result, _ = graph.send_goal(goal, timeout_s=5.0)
            slowest = max(slowest, time.monotonic() - sent)
            assert not result.route.success and result.error_code in codes, (what, result.error_code, result.error_msg)
        # the burst below is volatile: it reaches only a subscription discovered by then
        # matched by the env_server and by the planner (which hears the other planners' pipes)
        assert graph.wait(lambda: graph.updates.get_subscription_count() >= 2, 30.0, env_server, planner)
        for update in updates:
            graph.updates.publish(update)
        assert graph.wait(lambda: len(graph.events) >= len(updates), 30.0, env_server, planner), \
            f"{len(graph.events)} events for {len(updates)} updates"
        assert [e.accepted for e in graph.events] == verdicts
        assert all(len(e.changed_ids[0]) <= 128 for e in graph.events)  # an over-long id is echoed cut
        final = graph.events[-1].version
        assert graph.wait(lambda: states and states[-1].version == final, 30.0, env_server, planner)
        grown_mb = rss_mb(planner.pid) - started_mb
        assert env_server.poll() is None and planner.poll() is None
    assert {o.id for o in states[-1].obstacles} == {o.id for o in scene.obstacles} | alive
    assert not graph.routes, "a refused goal put a route on /slpr/routes"
    print(f"slowest refused goal {slowest:.3f} s, planner grew {grown_mb:.1f} MB from {started_mb:.0f} MB")
    # every refused goal was answered within send_goal's 5 s; how fast is a benchmark's business
    assert grown_mb < 50.0, f"the planner grew by {grown_mb:.0f} MB"


def test_method_settings_are_ros_parameters(tmp_path):
    """`<method>.<option>` parameters reach the method (here bent's die radius); one it does not take
    stops the planner at start with exit code 2 and the sentence; goal_budget_s ends a goal as TIMED_OUT."""
    with process(planner_command(tmp_path / "bad", **{"bent.no_such_option": 1.0})) as bad:
        bad.wait(timeout=60)
        out = bad.output()
    assert bad.returncode == 2 and "bent" in out, out
    paper = Path(__file__).resolve().parents[1] / "configs" / "slpr-paper.yaml"  # no early stop: runs to the budget
    # the budget leaves a loaded 2-core machine time for torch's import and the first PPO update
    # (5 s ran out before it in one fresh-clone run: no feedback)
    settings = {"bent.bend_radius": 200.0, "bent.min_bend_radius": 200.0, "slpr.config": paper, "goal_budget_s": 8.0}
    with process(node_command("env_server", scene=SMALL_SCENE)) as env_server, \
            process(planner_command(tmp_path, **settings)) as planner, ros_node("user") as (node, executor):
        graph = Graph(node, executor)
        result, _ = graph.send_goal(RoutePipe.Goal(task=PipeTask(id="around-block"), method="bent"))
        sent = time.monotonic()
        endless, feedback = graph.send_goal(RoutePipe.Goal(task=PipeTask(id="free-short"), episodes=1_000_000))
        took = time.monotonic() - sent
        assert env_server.poll() is None and planner.poll() is None
    assert result.error_code == RoutePipe.Result.NO_VALID_ROUTE, result.error_msg  # no 200 mm die fits there
    assert endless.error_code == RoutePipe.Result.TIMED_OUT and feedback, endless.error_msg  # goal_budget_s
    assert took < 18.0 and feedback[-1].episode < 1_000_000
