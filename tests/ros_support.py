"""Helpers for tests that talk to real ROS processes over DDS (no mocks of ROS)."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import rclpy
from geometry_msgs.msg import Point
from rclpy.action import ActionClient
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from shape_msgs.msg import SolidPrimitive
from slpr_msgs.action import RoutePipe
from slpr_msgs.msg import EnvironmentEvent, Obstacle, ObstacleUpdate, PipeRoute, PipeTask

from slpr_env_server.discovery import use_discovery_profile
from slpr_planner.messages import route_recency, task_to_msg

PEERS = Path(__file__).resolve().parent / "peers"
SMALL_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"
EPISODES = 300  # a few seconds of PPO on the small scene
FINETUNE_EPISODES = 150
LATCHED = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@contextmanager
def ros_node(name: str) -> Iterator[tuple[Node, SingleThreadedExecutor]]:
    """An rclpy node in its own context, torn down afterwards even when the test fails."""
    context = rclpy.Context()
    use_discovery_profile()
    rclpy.init(context=context)
    node = Node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def spin_until(executor: SingleThreadedExecutor, done: Callable[[], bool], timeout_s: float,
               on_tick: Callable[[], None] | None = None) -> bool:
    """Spin until `done()` is true or the timeout passes; `on_tick` runs between spins."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if done():
            return True
        if on_tick is not None:
            on_tick()
        executor.spin_once(timeout_sec=0.05)
    return done()


CHILD_LOGS = Path(tempfile.mkdtemp(prefix="slpr-test-children-"))  # this run's child-process logs
SHOWN_LINES = 60  # lines of each child's log shown when a test fails


class Child(subprocess.Popen):
    """A child process whose stdout and stderr go to a log file, never to a pipe: a pipe nobody reads
    fills up and blocks the child at its next log line, and a test that fails shows the log."""

    def __init__(self, args: list[str], **kwargs) -> None:
        fd, name = tempfile.mkstemp(prefix=f"{Path(args[0]).name}-", suffix=".log", dir=CHILD_LOGS)
        self.log = Path(name)
        with os.fdopen(fd, "w") as out:
            super().__init__(args, stdout=out, stderr=subprocess.STDOUT, text=True, env=dict(os.environ), **kwargs)

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for_line(self, line: str, timeout_s: float) -> bool:
        """Whether the child printed `line` (a whole line) within the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if line in self.output().splitlines():
                return True
            if self.poll() is not None:
                break
            time.sleep(0.02)
        return line in self.output().splitlines()


@contextmanager
def process(args: list[str], **kwargs) -> Iterator[Child]:
    """A child process (inherits the test's ROS_DOMAIN_ID); stopped on exit if still running. When
    the test fails in it, the end of the child's log is printed (pytest shows it with the failure)."""
    proc = Child(args, **kwargs)
    try:
        yield proc
    except BaseException:
        _stop(proc)
        shown = "\n".join(proc.output().splitlines()[-SHOWN_LINES:])
        print(f"--- {' '.join(map(str, args[:1]))} (exit {proc.returncode}), the end of {proc.log}:\n{shown}")
        raise
    finally:
        _stop(proc)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def peer(script: str, *args: str) -> list[str]:
    """Command line for one of the test-side peer scripts in tests/peers/."""
    return [sys.executable, str(PEERS / script), *args]


def node_command(executable: str, **params) -> list[str]:
    args = [executable, "--ros-args"]
    for name, value in params.items():
        args += ["-p", f"{name}:={value}"]
    return args


def planner_command(tmp: Path, **extra) -> list[str]:
    """The planner on the small scene, saving its models and recording under tmp."""
    params = {"scene": SMALL_SCENE, "model_dir": tmp / "models", "rrd": tmp / "planner.rrd", "episodes": EPISODES,
              "finetune_episodes": FINETUNE_EPISODES}
    return node_command("planner", **(params | extra))


class Graph:
    """The test's view of the graph: routes and events received, updates published."""

    def __init__(self, node, executor):
        self.node, self.executor = node, executor
        self.client = None
        self.routes: list[PipeRoute] = []
        self.events: list[EnvironmentEvent] = []
        node.create_subscription(PipeRoute, "/slpr/routes", lambda m: self.routes.append(m), LATCHED)
        node.create_subscription(EnvironmentEvent, "/slpr/environment_events", lambda m: self.events.append(m), 1000)
        self.updates = node.create_publisher(ObstacleUpdate, "/slpr/obstacle_updates", 1000)

    def wait(self, done, timeout_s: float, *children) -> bool:
        def finished():
            for child in children:
                assert child.poll() is None, f"{child.args[0]} died:\n{child.output()}"
            return done()
        return spin_until(self.executor, finished, timeout_s)

    def user_events(self) -> list[EnvironmentEvent]:
        """The events of updates other than the planner's own pipe registrations."""
        return [e for e in self.events if not any(i.startswith("pipe:") for i in e.changed_ids)]

    def latest(self, task_id: str) -> PipeRoute | None:
        """The task's newest route (by route_recency, not by arrival)."""
        return max((r for r in self.routes if r.task_id == task_id), key=route_recency, default=None)

    def route_via_action(self, task, timeout_s: float = 120.0, method: str = "slpr", episodes: int = EPISODES,
                         fresh_start: bool = False):
        """Send a RoutePipe goal (a TaskSpec, or a PipeTask message as is); (route, feedback)."""
        task_msg = task if isinstance(task, PipeTask) else task_to_msg(task)
        result, feedback = self.send_goal(RoutePipe.Goal(task=task_msg, method=method, episodes=episodes,
                                                         fresh_start=fresh_start), timeout_s)
        assert result.error_code == result.route.error_code
        return result.route, feedback

    def action_client(self) -> ActionClient:
        """The RoutePipe client, once a probe has gone through every service of the action both ways.
        A request sent while discovery is still matching endpoints can be lost, or its answer can:
        the probe (a goal for a task no scene has, which the planner aborts at once) is sent again
        until it is answered, so that no real goal is ever sent twice."""
        if self.client is None:
            client = ActionClient(self.node, RoutePipe, "/slpr/route_pipe")
            assert client.wait_for_server(timeout_sec=60.0), "planner's action server never came up"
            probe = RoutePipe.Goal(task=PipeTask(id="probe-of-the-tests"))
            handle = self._answered(lambda: client.send_goal_async(probe), "a goal")
            self._answered(handle.get_result_async, "a result request")
            self._answered(handle.cancel_goal_async, "a cancel request")
            self.client = client
        return self.client

    def _answered(self, request: Callable[[], object], what: str, attempts: int = 6, wait_s: float = 5.0):
        for _ in range(attempts):
            future = request()
            if spin_until(self.executor, future.done, wait_s):
                return future.result()
        raise AssertionError(f"the planner answered none of {attempts} probes ({what}) within {wait_s:g} s each")

    def send_goal_handle(self, goal, feedback: list):
        """Send a RoutePipe goal as is; its accepted goal handle (feedback messages go to `feedback`)."""
        sent = self.action_client().send_goal_async(goal, feedback_callback=lambda f: feedback.append(f.feedback))
        assert spin_until(self.executor, sent.done, 30.0), "the planner did not answer the goal"
        assert sent.result().accepted, "the planner did not accept the goal"
        return sent.result()

    def send_goal(self, goal, timeout_s: float = 120.0):
        """Send a RoutePipe goal as is; (RoutePipe.Result, feedback)."""
        feedback: list = []
        result = self.send_goal_handle(goal, feedback).get_result_async()
        assert spin_until(self.executor, result.done, timeout_s)
        return result.result().result, feedback


def box_update(operation: int, obstacle_id: str, center_m, size_m) -> ObstacleUpdate:
    update = ObstacleUpdate(operation=operation)
    update.obstacle = Obstacle(id=obstacle_id, geometry=Obstacle.PRIMITIVE,
                               primitive=SolidPrimitive(type=SolidPrimitive.BOX, dimensions=list(size_m)))
    update.obstacle.pose.position = Point(x=center_m[0], y=center_m[1], z=center_m[2])
    update.obstacle.pose.orientation.w = 1.0
    return update
