"""planner: routes pipes on request and re-routes them whenever the environment changes.

A thin rclpy adapter over `RoutingService`. One worker thread does all planning, in order, so
the environment mirror is never changed half-way through a plan; the executor threads only
queue work and publish. Environment states arrive latched on /slpr/obstacles (a restarted
planner gets the current one at once); when several arrive while the worker is busy, only the
newest is applied.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import rclpy
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from slpr_msgs.action import RoutePipe
from slpr_msgs.msg import ObstacleSet, ObstacleUpdate, PipeRoute
from visualization_msgs.msg import MarkerArray

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.node_main import run_node
from slpr_env_server.node import DEFAULT_SCENE, TOPIC_OBSTACLES, TOPIC_UPDATES
from slpr_env_server.scene import load_scene
from slpr_planner import messages
from slpr_planner.route import Route
from slpr_planner.routing_service import RoutingService

TOPIC_ROUTES = "/slpr/routes"
TOPIC_MARKERS = "/slpr/route_markers"
ACTION_ROUTE = "/slpr/route_pipe"
MM_PER_M = 1000.0
FIRST_STATE_WAIT_S = 10.0
EXECUTOR_THREADS = 8
MAX_GOALS_IN_FLIGHT = EXECUTOR_THREADS - 3  # the rest serve cancels, states and goal requests


def latched(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


@dataclass
class RouteJob:
    """One RoutePipe goal on its way through the worker; `done` is set once `result` is."""

    task: object
    method: str
    episodes: int | None
    goal_handle: object
    done: threading.Event
    result: Route | None = None
    version: int = 0  # the environment version the result was judged on


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("planner")
        p = self._param
        scene_path = p("scene", DEFAULT_SCENE, "scene YAML file (for its task list and rules)")
        method = p("method", "slpr", "default routing method (slpr, bent, straight, ...)")
        model_dir = p("model_dir", "", "where each task's model and route are saved; empty = not saved")
        rrd = p("rrd", "", "Rerun recording path; empty = none")
        self.route_on_start = p("route_on_start", False, "route every task of the scene once the first state arrives")
        finetune = p("finetune_episodes", 100, "episodes of fine-tuning after a change")
        episodes = p("episodes", 0, "training episodes for a new route; 0 = the method's default")
        tasks = p("tasks", [""], "subset of the scene's tasks to route on start; empty = all")
        self.frame_id = p("frame_id", "engine", "frame of every message")
        seed = p("seed", 0, "random seed of the training runs")
        self.register_pipes = p("register_pipes", False,
                                "register each routed pipe with env_server as an EC (rule target `pipes`)")

        self.scene = load_scene(scene_path)
        environment = EngineEnvironment.from_scene(self.scene)
        self.recording = self._open_recording(rrd, environment)
        self.service = RoutingService(
            environment, method=method, model_dir=Path(model_dir) if model_dir else None,
            episodes=episodes or None, finetune_episodes=finetune, seed=seed, recording=self.recording)
        self.start_tasks = [self.scene.task(t) for t in tasks if t] or list(self.scene.tasks)

        self.routes_pub = self.create_publisher(PipeRoute, TOPIC_ROUTES, latched(100))
        self.markers_pub = self.create_publisher(MarkerArray, TOPIC_MARKERS, latched(1))
        self.updates_pub = self.create_publisher(ObstacleUpdate, TOPIC_UPDATES, 100)
        self.path_pubs: dict[str, object] = {}
        self.jobs: queue.Queue = queue.Queue()
        self.latest_state: ObstacleSet | None = None
        self.state_lock = threading.Lock()
        self.synced_once = False
        self.goals_in_flight = 0
        group = ReentrantCallbackGroup()
        self.create_subscription(ObstacleSet, TOPIC_OBSTACLES, self._on_state, latched(1), callback_group=group)
        self.action = ActionServer(self, RoutePipe, ACTION_ROUTE, execute_callback=self._execute,
                                   goal_callback=self._on_goal,
                                   cancel_callback=lambda handle: CancelResponse.ACCEPT, callback_group=group)
        self.worker = threading.Thread(target=self._work, daemon=True)
        self.worker.start()
        self.get_logger().info(f"planner ready: method {method}, {len(self.scene.tasks)} tasks in {self.scene.name!r}")

    def _param(self, name: str, default, description: str):
        return self.declare_parameter(name, default, ParameterDescriptor(description=description)).value

    def _open_recording(self, path: str, environment: EngineEnvironment):
        if not path:
            return None
        from slpr_env_server import recording

        rec = recording.open_recording("slpr_planner", path)
        recording.log_scene(rec, environment)
        return rec

    # ----- executor side: queue work ------------------------------------------------------
    def _on_state(self, msg: ObstacleSet) -> None:
        with self.state_lock:
            self.latest_state = msg
        self.jobs.put("sync")

    def _on_goal(self, goal) -> GoalResponse:
        """Each goal in flight holds an executor thread until its plan is done: keep some free
        for cancel requests, environment states and new goals."""
        with self.state_lock:
            if self.goals_in_flight >= MAX_GOALS_IN_FLIGHT:
                self.get_logger().warning(f"goal for {goal.task.id!r} rejected: {MAX_GOALS_IN_FLIGHT} goals in flight")
                return GoalResponse.REJECT
            self.goals_in_flight += 1
        return GoalResponse.ACCEPT

    def _execute(self, goal_handle) -> RoutePipe.Result:
        try:
            return self._execute_goal(goal_handle)
        finally:
            with self.state_lock:
                self.goals_in_flight -= 1

    def _execute_goal(self, goal_handle) -> RoutePipe.Result:
        goal = goal_handle.request
        try:
            task = messages.task_from_msg(goal.task)
        except SceneError as error:
            goal_handle.abort()
            return self._result(Route(task=goal.task.id, method=goal.method or self.service.method,
                                      scene=self.scene.name, diameter=max(goal.task.diameter * MM_PER_M, 0.0),
                                      success=False, message=str(error)), self.service.version)
        job = RouteJob(task, goal.method or self.service.method, goal.episodes or None, goal_handle, threading.Event())
        self.jobs.put(job)
        while not job.done.wait(0.1):
            if not rclpy.ok(context=self.context):
                break
        route = job.result
        if route is None:
            goal_handle.abort()
            return RoutePipe.Result()
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif route.success:
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return self._result(route, job.version)

    def _result(self, route: Route, version: int) -> RoutePipe.Result:
        stamp = self.get_clock().now().to_msg()
        return RoutePipe.Result(route=messages.route_to_msg(route, version, self.frame_id, stamp))

    # ----- worker side: plan --------------------------------------------------------------
    def _work(self) -> None:
        while rclpy.ok(context=self.context):
            try:
                job = self.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if job == "sync":
                    self._sync()
                else:
                    self._route(job)
            except Exception as error:  # the node must stay up whatever a plan does
                self.get_logger().error(f"{type(error).__name__}: {error}")
                if isinstance(job, RouteJob):
                    job.result = Route(task=job.task.id, method=job.method, scene=self.scene.name,
                                       diameter=job.task.diameter, success=False,
                                       message=f"internal error: {type(error).__name__}: {error}")
            finally:
                if isinstance(job, RouteJob):
                    job.done.set()

    def _await_first_state(self, timeout_s: float = FIRST_STATE_WAIT_S) -> None:
        """Plan on the env_server's environment, not the scene file's: wait for its first state."""
        deadline = time.monotonic() + timeout_s
        while not self.synced_once and time.monotonic() < deadline and rclpy.ok(context=self.context):
            with self.state_lock:
                arrived = self.latest_state is not None
            if arrived:
                self._sync()
            else:
                time.sleep(0.05)
        if not self.synced_once:
            self.get_logger().warning(f"no environment state from env_server after {timeout_s:.0f} s: "
                                      "planning on the scene file's obstacles")

    def _route(self, job: RouteJob) -> None:
        self._await_first_state()
        handle = job.goal_handle

        def feedback(progress) -> None:
            handle.publish_feedback(RoutePipe.Feedback(
                episode=int(progress.episodes), total_episodes=int(progress.total_episodes),
                best_return=float(progress.best_return),
                best_length=float(progress.best_clean_length_mm or 0.0) / MM_PER_M))

        job.result = self.service.route(job.task, method=job.method, episodes=job.episodes,
                                        training_progress=feedback,
                                        cancel_checker=lambda: handle.is_cancel_requested)
        job.version = self.service.version
        remembered = self.service.routes.get(job.task.id)
        # The latched topics keep the task's valid route when a goal for it failed or was cancelled;
        # the failure itself goes back as the action's result.
        self.publish(job.result if job.result.success or remembered is None else remembered)

    def _sync(self) -> None:
        with self.state_lock:
            state, self.latest_state = self.latest_state, None
        if state is None:
            return  # an older queued sync already applied the newest state
        change = self.service.sync(messages.obstacles_from_msg(state), int(state.version),
                                   messages.pipes_from_msg(state))
        self.get_logger().info(f"environment version {state.version}: changed {change.changed_ids or 'nothing'}")
        if self.recording is not None:
            from slpr_env_server import recording

            recording.log_environment_version(self.recording, self.service.environment, change.changed_ids,
                                              version=int(state.version))
            self.recording.flush(timeout_sec=5.0)
        if not self.synced_once:
            self.synced_once = True
            if self.route_on_start:
                self._route_start_tasks()
            if not change:
                return
        for decision in self.service.decide(change).values():
            self.get_logger().info(f"{decision.task_id}: {decision.action} ({decision.reason})")
            try:
                route = self.service.reroute(decision)
            except Exception as error:  # one planner's crash must not skip the other routes
                self.get_logger().error(f"{decision.task_id}: re-routing failed: {type(error).__name__}: {error}")
                continue
            self.publish(route)

    def _route_start_tasks(self) -> None:
        for task in self.start_tasks:
            restored = self.service.restore(task)
            if restored is not None and self.service.is_restored(task.id):
                self.get_logger().info(f"{task.id}: restored the saved route (still valid for this environment)")
            route = restored if restored is not None else self.service.route(task)
            self.publish(route)

    def publish(self, route: Route) -> None:
        """Record the route, then publish it (PipeRoute, the task's Path, all tubes as markers)."""
        if self.recording is not None:
            from slpr_planner.recording import log_route

            self.recording.set_time("env_version", sequence=self.service.version)
            log_route(self.recording, route, self.service.environment)
            self.recording.flush(timeout_sec=5.0)  # on disk before anyone hears of it
        stamp = self.get_clock().now().to_msg()
        self.routes_pub.publish(messages.route_to_msg(route, self.service.version, self.frame_id, stamp))
        topic = f"/slpr/paths/{messages.topic_name(route.task)}"
        if topic not in self.path_pubs:
            self.path_pubs[topic] = self.create_publisher(PathMsg, topic, latched(1))
        self.path_pubs[topic].publish(messages.path_msg(route, self.frame_id, stamp))
        self.markers_pub.publish(messages.markers_msg(list(self.service.routes.values()), self.frame_id, stamp))
        if self.register_pipes and route.success and self.service.routes.get(route.task) is route:
            self._register_pipe(route.task)
        status = "ok" if route.success else f"FAILED: {route.message}"
        length = f"{route.metrics.length:.1f} mm" if route.metrics else "-"
        self.get_logger().info(f"route {route.task} ({route.method}) v{self.service.version}: {length} {status}")


    def _register_pipe(self, task_id: str) -> None:
        registered = self.service.register_pipe(task_id)
        if registered is None:
            return
        pipe_id, is_new, centerline, diameter = registered
        operation = ObstacleUpdate.ADD if is_new else ObstacleUpdate.MODIFY
        self.updates_pub.publish(messages.pipe_update(operation, pipe_id, centerline, diameter, self.frame_id))


def main(args: list[str] | None = None) -> None:
    run_node("planner", PlannerNode, lambda: MultiThreadedExecutor(num_threads=EXECUTOR_THREADS), args)
