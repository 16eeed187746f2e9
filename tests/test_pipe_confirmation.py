"""The planner's mirror follows the env_server's answers before its states: its own pipe is
confirmed by the acceptance, and another planner's accepted pipe, heard on the updates topic, is in
the mirror before the state that holds it arrives.

A real planner process; the test plays the env_server's side of the contract over DDS (its latched
state and tables, its events), so that it can accept a pipe and hold the state back, then send an
older state late, which no env_server process would do on purpose.
"""
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from slpr_msgs.action import RoutePipe
from slpr_msgs.msg import EnvironmentEvent, ObstacleSet, ObstacleUpdate, PotentialTable

from slpr_env_server import messages as env_messages
from slpr_env_server.changes import Change, apply_change
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import pipe_id
from slpr_env_server.scene import load_scene
from slpr_planner.answers import UpdateAnswers
from slpr_planner.messages import pipe_update, task_to_msg
from slpr_planner.mirror import EnvironmentMirror

from ros_support import SMALL_SCENE, Graph, planner_command, process, ros_node, spin_until

CONFIRM_WAIT_S = 10.0  # the planner's wait for a state when no acceptance confirms its pipe
OTHER = "/planner_other"  # another planner of the layout, played by the test


def latched(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class EnvServerSide:
    """The env_server's topics, driven by the test: states and tables on demand, answers as told."""

    def __init__(self, node, scene) -> None:
        self.node, self.scene = node, scene
        self.environment = EngineEnvironment.from_scene(scene)
        self.states = node.create_publisher(ObstacleSet, "/slpr/obstacles", latched(1))
        self.tables = node.create_publisher(PotentialTable, "/slpr/potential_table", latched(10))
        self.events = node.create_publisher(EnvironmentEvent, "/slpr/environment_events", 1000)
        self.updates = node.create_publisher(ObstacleUpdate, "/slpr/obstacle_updates", 100)
        self.received: list[ObstacleUpdate] = []
        node.create_subscription(ObstacleUpdate, "/slpr/obstacle_updates", self._on_update, 1000)

    def _on_update(self, update: ObstacleUpdate) -> None:
        if update.source != OTHER:
            self.received.append(update)

    def publish_state(self, version: int) -> ObstacleSet:
        env, stamp = self.environment, self.node.get_clock().now().to_msg()
        obstacles = [env_messages.obstacle_to_msg(i, env.obstacle_mesh(i), env.obstacle(i).attractive)
                     for i in env.obstacle_ids()]
        obstacles += [env_messages.pipe_to_msg(i, env.pipe(i).centerline, env.pipe(i).diameter) for i in env.pipe_ids()]
        state = env_messages.obstacle_set_to_msg(version, obstacles, "engine", stamp, scene=self.scene.name)
        self.states.publish(state)
        for diameter in sorted({task.diameter for task in self.scene.tasks}):
            self.tables.publish(env_messages.table_to_msg(env.table(diameter), version, "engine", stamp))
        return state

    def accept(self, update: ObstacleUpdate, version: int) -> None:
        """Answer the update as accepted at `version` (and hold its state back)."""
        event = EnvironmentEvent(version=version, changed_ids=[update.obstacle.id], accepted=True,
                                 source=update.source, update_stamp=update.header.stamp)
        event.header.frame_id, event.header.stamp = "engine", self.node.get_clock().now().to_msg()
        self.events.publish(event)

    def other_planners_pipe(self, task) -> ObstacleUpdate:
        """Another planner's registration of `task`'s pipe: straight from port to port."""
        line = np.linspace(task.start.point, task.target.point, 50)
        update = pipe_update("ADD", pipe_id(task.id), line, task.diameter, "engine", source=OTHER)
        update.header.stamp = self.node.get_clock().now().to_msg()
        return update


@contextmanager
def env_server_side() -> Iterator[tuple[EnvServerSide, Graph, object]]:
    with ros_node("env_server_side") as (node, executor):
        yield EnvServerSide(node, load_scene(SMALL_SCENE)), Graph(node, executor), executor


def test_an_accepted_pipe_is_confirmed_by_its_event_and_an_older_state_does_not_undo_it(tmp_path):
    with env_server_side() as (server, graph, executor):
        task = server.scene.tasks[0]
        with process(planner_command(tmp_path, method="bent")) as planner:
            first = server.publish_state(5)
            assert graph.wait(lambda: "environment version 5" in planner.output(), 60.0, planner)
            handle = graph.send_goal_handle(RoutePipe.Goal(task=task_to_msg(task), method="bent"), [])
            result = handle.get_result_async()
            assert graph.wait(lambda: server.received, 60.0, planner), "the planner sent no pipe"
            answered = time.monotonic()
            server.accept(server.received[0], 6)  # and no state of version 6 yet
            assert spin_until(executor, result.done, CONFIRM_WAIT_S + 20.0)
            waited = time.monotonic() - answered
            route = result.result().result.route
            assert route.success and route.environment_version == 6, (route.message, route.environment_version)
            assert waited < 0.5 * CONFIRM_WAIT_S, waited  # not the wait for a state that never came

            server.states.publish(first)  # an older state, published before the acceptance, arrives late
            spin_until(executor, lambda: False, 2.0)  # time for the planner to apply it, if it would
            apply_change(server.environment, env_messages.change_from_msg(server.received[0]))
            server.publish_state(6)  # then the state that holds the pipe
            assert graph.wait(lambda: "environment version 6" in planner.output(), 30.0, planner)
            log = planner.output()
            assert "environment version 6: changed nothing" in log  # the mirror held the pipe already
            assert log.count("environment version 5") == 1  # the late one was not applied
            assert len(server.received) == 1  # nor was the pipe sent again


def test_another_planners_accepted_pipe_is_in_the_mirror_before_its_state(tmp_path):
    """Another planner's pipe accepted as version 6, this planner's as 7, and no state after 5: the
    idle planner's mirror takes the other pipe at once, the goal's route is judged with it and
    confirmed at once as version 7."""
    with env_server_side() as (server, graph, executor):
        task, other = server.scene.tasks[0], server.scene.tasks[1]
        with process(planner_command(tmp_path, method="bent")) as planner:
            server.publish_state(5)
            assert graph.wait(lambda: "environment version 5" in planner.output(), 60.0, planner)
            registration = server.other_planners_pipe(other)
            server.updates.publish(registration)
            server.accept(registration, 6)
            followed = f"environment version 6: ADD {pipe_id(other.id)} from {OTHER} (ahead of its state)"
            assert graph.wait(lambda: followed in planner.output(), 30.0, planner)  # at once, idle as it is
            handle = graph.send_goal_handle(RoutePipe.Goal(task=task_to_msg(task), method="bent"), [])
            result = handle.get_result_async()
            assert graph.wait(lambda: server.received, 60.0, planner), "the planner sent no pipe"
            answered = time.monotonic()
            server.accept(server.received[0], 7)
            assert spin_until(executor, result.done, CONFIRM_WAIT_S + 20.0)
            waited = time.monotonic() - answered
            route = result.result().result.route
            assert route.success and route.environment_version == 7, (route.message, route.environment_version)
            assert route.closest_pipe == other.id, route.closest_pipe  # judged with the other planner's pipe
            assert waited < 0.5 * CONFIRM_WAIT_S, waited
            assert "environment version 6: changed" not in planner.output()  # no state of 6 was ever sent


def test_answers_pair_updates_with_their_events_and_the_mirror_follows_them():
    """Pairing by source and stamp in either order of arrival; a refused update makes no version,
    an update without a source none either; the mirror advanced by an accepted pipe holds the tables
    the env_server's environment holds after applying it."""
    scene = load_scene(SMALL_SCENE)
    server, mirror = EngineEnvironment.from_scene(scene), EnvironmentMirror(EngineEnvironment.from_scene(scene))
    task = scene.tasks[1]
    updates = []
    for i, source in enumerate([OTHER, OTHER, OTHER, ""]):
        line = np.linspace(task.start.point, task.target.point, 50) + [0.0, 0.0, float(i)]
        update = pipe_update("ADD" if i == 0 else "MODIFY", pipe_id(task.id), line, task.diameter, "engine",
                             source=source)
        update.header.stamp.sec = 100 + i
        updates.append(update)

    def event(update, version, accepted=True):
        return EnvironmentEvent(version=version, changed_ids=[update.obstacle.id], accepted=accepted,
                                source=update.source, update_stamp=update.header.stamp)

    answers = UpdateAnswers()
    answers.heard(updates[0])
    answers.answered(event(updates[0], 1))           # heard, then answered
    answers.answered(event(updates[1], 2))           # answered, then heard
    assert answers.accepted(2) is None
    answers.heard(updates[1])
    answers.heard(updates[2])
    answers.answered(event(updates[2], 2, accepted=False))  # refused: no version
    answers.heard(updates[3])
    answers.answered(event(updates[3], 3))           # no source: no planner's update to pair
    assert [answers.accepted(v).update.header.stamp.sec if answers.accepted(v) else None for v in (1, 2, 3)] \
        == [100, 101, None]

    for version in (1, 2):
        change = env_messages.change_from_msg(answers.accepted(version).update)
        apply_change(server, change)
        followed = mirror.advance(version, change, own=False)
        assert followed.changed_ids == [pipe_id(task.id)] and followed.version == version
    assert mirror.version == 2
    assert np.array_equal(mirror.environment.table(task.diameter).data, server.table(task.diameter).data)
    assert np.allclose(mirror.environment.pipe(pipe_id(task.id)).centerline, server.pipe(pipe_id(task.id)).centerline)
    answers.forget(2)
    assert answers.accepted(1) is None and answers.accepted(2) is None
    own = Change("REMOVE", pipe_id(task.id))
    assert not mirror.advance(3, own, own=True)  # this planner's own change: the mirror made it already
    try:
        mirror.advance(5, own, own=True)
    except ValueError as error:
        assert "does not follow" in str(error)
    else:
        raise AssertionError("a version out of turn was followed")


def test_the_mirror_knows_when_it_reserves_port_straights_the_env_server_does_not():
    """A goal's rip-up reserves its planner's other goals' port straights (`layout.make_room`):
    the mirror's tables then differ from the env_server's on purpose, and are not compared."""
    scene = load_scene(SMALL_SCENE)
    mirror = EnvironmentMirror(EngineEnvironment.from_scene(scene))
    mirror.sync({}, 1, reserved=[scene.tasks[0].id])
    assert not mirror.reserves_own_straights()
    mirror.environment.reserve_port_straights([scene.tasks[1]], lead_ins=False)
    assert mirror.reserves_own_straights()
    mirror.environment.release_port_straights([scene.tasks[1].id])
    assert not mirror.reserves_own_straights()
