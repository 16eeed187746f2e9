"""The planner's pipe registration is confirmed by the env_server's acceptance, before its state.

A real planner process; the test plays the env_server's side of the contract over DDS (its latched
state and tables, its events), so that it can accept a pipe and hold the state back, then send an
older state late, which no env_server process would do on purpose.
"""
import time

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from slpr_msgs.action import RoutePipe
from slpr_msgs.msg import EnvironmentEvent, ObstacleSet, ObstacleUpdate, PotentialTable

from slpr_env_server import messages as env_messages
from slpr_env_server.changes import apply_change
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.messages import task_to_msg

from ros_support import SMALL_SCENE, Graph, planner_command, process, ros_node, spin_until

CONFIRM_WAIT_S = 10.0  # the planner's wait for a state when no acceptance confirms its pipe


def latched(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def test_an_accepted_pipe_is_confirmed_by_its_event_and_an_older_state_does_not_undo_it(tmp_path):
    scene = load_scene(SMALL_SCENE)
    environment = EngineEnvironment.from_scene(scene)
    task = scene.tasks[0]
    with ros_node("env_server_side") as (node, executor):
        graph = Graph(node, executor)
        states = node.create_publisher(ObstacleSet, "/slpr/obstacles", latched(1))
        tables = node.create_publisher(PotentialTable, "/slpr/potential_table", latched(10))
        events = node.create_publisher(EnvironmentEvent, "/slpr/environment_events", 1000)
        updates: list[ObstacleUpdate] = []
        node.create_subscription(ObstacleUpdate, "/slpr/obstacle_updates", updates.append, 1000)

        def publish_state(version: int) -> ObstacleSet:
            stamp = node.get_clock().now().to_msg()
            obstacles = [env_messages.obstacle_to_msg(i, environment.obstacle_mesh(i), environment.obstacle(i).attractive)
                         for i in environment.obstacle_ids()]
            obstacles += [env_messages.pipe_to_msg(i, environment.pipe(i).centerline, environment.pipe(i).diameter)
                          for i in environment.pipe_ids()]
            state = env_messages.obstacle_set_to_msg(version, obstacles, "engine", stamp, scene=scene.name)
            states.publish(state)
            tables.publish(env_messages.table_to_msg(environment.table(task.diameter), version, "engine", stamp))
            return state

        with process(planner_command(tmp_path, method="bent")) as planner:
            first = publish_state(5)
            assert graph.wait(lambda: "environment version 5" in planner.output(), 60.0, planner)
            handle = graph.send_goal_handle(RoutePipe.Goal(task=task_to_msg(task), method="bent"), [])
            result = handle.get_result_async()
            assert graph.wait(lambda: updates, 60.0, planner), "the planner sent no pipe"
            accepted = EnvironmentEvent(version=6, changed_ids=[updates[0].obstacle.id], accepted=True)
            accepted.header.frame_id, accepted.header.stamp = "engine", node.get_clock().now().to_msg()
            answered = time.monotonic()
            events.publish(accepted)  # and no state of version 6 yet
            assert spin_until(executor, result.done, CONFIRM_WAIT_S + 20.0)
            waited = time.monotonic() - answered
            route = result.result().result.route
            assert route.success and route.environment_version == 6, (route.message, route.environment_version)
            assert waited < 0.5 * CONFIRM_WAIT_S, waited  # not the wait for a state that never came

            states.publish(first)  # an older state, published before the acceptance, arrives late
            spin_until(executor, lambda: False, 2.0)  # time for the planner to apply it, if it would
            apply_change(environment, env_messages.change_from_msg(updates[0]))
            publish_state(6)  # then the state that holds the pipe
            assert graph.wait(lambda: "environment version 6" in planner.output(), 30.0, planner)
            log = planner.output()
            assert "environment version 6: changed nothing" in log  # the mirror held the pipe already
            assert log.count("environment version 5") == 1  # the late one was not applied
            assert len(updates) == 1  # nor was the pipe sent again
