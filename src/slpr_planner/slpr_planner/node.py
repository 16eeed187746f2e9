"""planner: routes the scene's pipes as one layout and re-routes them whenever the environment changes.

A thin rclpy adapter over `RoutingService`. One worker thread does all planning, in order, so
the environment mirror is never changed half-way through a plan; the executor threads only
queue work and publish. Environment states arrive latched on /slpr/obstacles (a restarted
planner gets the current one at once); when several arrive while the worker is busy, only the
newest is applied. The env_server owns the environment: the mirror is built with the table
settings its state carries, every table is compared with the one it published (a mismatch
refuses planning), and each pipe the planner routes is sent to it as an ObstacleUpdate and
waited for before the next pipe is planned: its acceptance (EnvironmentEvent) confirms it once the
mirror has followed the env_server up to it through the accepted updates it heard (its own and the
other planners' pipes, `answers`: each event names the update it answers), else the state that
holds it does.

Several planners route one layout (`layout_queue`): each claims the start tasks one at a time from
the env_server's layout queue (`/slpr/claim_task`) and routes them on its mirror of every planner's
pipes (layout.route_claimed; a rip-up takes over the blocking pipes' tasks through the queue). The
env_server registers each pipe atomically and refuses one that clashes with a pipe registered
meanwhile (EnvironmentEvent.PIPE_CLASH): the planner then syncs to the state that holds the
newcomer and routes the task again. The other planners' pipes enter the mirror as soon as their
acceptance and their update have been heard (`_catch_up`), before the state that holds them. A
task another planner took over (`/slpr/layout_queue`) is dropped: never re-checked, registered or
published again by this planner.

Goals are checked on arrival (`goals.checked_goal`): one out of bounds is accepted and aborted at
once with its code, never queued. Only a successful goal changes the latched topics. A goal goes
before the optional part of a re-check (plans that could only make valid routes shorter): what is
left of it runs as a job of its own after the goal. On its first
state the planner restores every route saved in model_dir (whatever route_on_start says),
re-checks it and republishes or re-routes it before it plans any goal.

With an engine model (`slpr.engine_model`), a state whose obstacles no model knows starts a
background fine-tune of it (`engine_tuner`, `engine_finetune_s`); plans go on with the model in
use and switch to the fine-tuned one at the first job after it is written.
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
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from slpr_msgs.action import RoutePipe
from slpr_msgs.msg import EnvironmentEvent, LayoutQueue, ObstacleSet, ObstacleUpdate, PipeRoute, PotentialTable
from slpr_msgs.srv import ClaimTask
from visualization_msgs.msg import MarkerArray

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.messages import change_from_msg
from slpr_env_server.node_main import run_node
from slpr_env_server.node import (DEFAULT_SCENE, SERVICE_CLAIM, TOPIC_EVENTS, TOPIC_LAYOUT_QUEUE, TOPIC_OBSTACLES,
                                  TOPIC_TABLE, TOPIC_UPDATES)
from slpr_env_server.pipes import pipe_id, task_of_pipe
from slpr_env_server.scene import load_scene
from slpr_planner import messages
from slpr_planner.answers import UpdateAnswers
from slpr_planner.error_codes import ErrorCode, PlannerConfigError
from slpr_planner.goals import RouteGoal, checked_goal
from slpr_planner.layout import LayoutError, LayoutProgress, routing_order
from slpr_planner.planners import available_methods, get_planner
from slpr_planner.route import Route
from slpr_planner.mirror import EnvironmentChange, holds
from slpr_planner.published_state import PublishedState
from slpr_planner.routing_service import KEPT_STAGES, RoutingService

TOPIC_ROUTES = "/slpr/routes"
TOPIC_MARKERS = "/slpr/route_markers"
ACTION_ROUTE = "/slpr/route_pipe"
MM_PER_M = 1000.0
FIRST_STATE_WAIT_S = 10.0
EXECUTOR_THREADS = 8
MAX_GOALS_IN_FLIGHT = EXECUTOR_THREADS - 3  # the rest serve cancels, states and goal requests
CONFIRM_WAIT_S = 10.0  # how long the env_server may take to hold a pipe the planner sent
TABLE_WAIT_S = 5.0  # how long the tables of a state may lag behind it
MAX_REACTIONS = 4  # re-check rounds per change (a round that moves pipes is checked once more)
CLAIM_WAIT_S = 10.0  # how long the env_server's layout queue may take to answer a claim
MAX_REFUSALS = 5  # times one claimed task is routed again after a refused registration
REFUSALS = (EnvironmentEvent.PIPE_CLASH, EnvironmentEvent.NOT_OWNER)
ENGINE_METHOD = "slpr"  # the method whose engine_model the planner fine-tunes after a change


def latched(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def option_prefix(method: str) -> str:
    """The parameter namespace of a method's settings (ROS names take no '-': ompl-rrtstar -> ompl_rrtstar)."""
    return method.replace("-", "_")


@dataclass
class RouteJob:
    """One RoutePipe goal on its way through the worker; `done` is set once `result` is."""

    goal: RouteGoal
    goal_handle: object
    done: threading.Event
    result: Route | None = None
    version: int = 0  # the environment version the result was judged on
    published: PipeRoute | None = None  # the result as published on /slpr/routes (the action's result reuses it)


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("planner")
        p = self._param
        scene_path = p("scene", DEFAULT_SCENE, "scene YAML file (for its task list and rules)")
        method = p("method", "slpr", "default routing method (slpr, bent, straight, ...)")
        fallback = p("fallback_method", "", "method tried when a task's own finds no valid route (e.g. "
                                            "ompl-bitstar; the route names it); empty = none")
        model_dir = p("model_dir", "", "where each task's model and route are saved; empty = not saved")
        rrd = p("rrd", "", "Rerun recording path; empty = none")
        self.route_on_start = p("route_on_start", False, "route every task of the scene once the first state arrives")
        finetune = p("finetune_episodes", 100, "episodes of fine-tuning after a change")
        episodes = p("episodes", 0, "training episodes for a new route; 0 = the method's default")
        budget = p("goal_budget_s", 0.0, "wall-clock limit of one goal's plan (it then fails as TIMED_OUT); "
                                         "0 = none")
        self.goal_budget_s = budget if budget > 0.0 else None
        tasks = p("tasks", [""], "subset of the scene's tasks to route on start; empty = all")
        self.frame_id = p("frame_id", "engine", "frame of every message")
        seed = p("seed", 0, "random seed of the training runs")
        register_pipes = p("register_pipes", True, "route the tasks as one layout: register each routed pipe "
                                                   "with env_server (rule target `pipes`); false = each alone")
        order = [t for t in p("order", [""], "tasks routed first, in this order; the rest in the default "
                                             "order (larger diameter, then longer, first)") if t]
        self.layout_queue = p("layout_queue", False, "take the start tasks one at a time from the env_server's "
                                                     "layout queue, so that several planners route one layout")
        serve_goals = p("serve_goals", True, f"serve {ACTION_ROUTE} (one planner of several serves it)")
        move_pipes = p("move_pipes_for_goals", True, "a goal that this planner's pipes block moves them (rip-up; "
                                                   "with an engine model at once when they grow by at most 15%, "
                                                   "else when nothing else routes it, and a moved pipe can come "
                                                   "out much longer); false = it fails")
        engine_finetune_s = p("engine_finetune_s", 60.0, "with slpr.engine_model: seconds of background "
                                                         "fine-tuning of the engine policy after a change of "
                                                         "its obstacles (routes use the current model "
                                                         "meanwhile); 0 = off")

        self.scene = load_scene(scene_path)
        try:
            routing_order(self.scene.tasks, order)
        except LayoutError as error:
            raise SceneError("planner parameter", "order", str(error)) from None
        environment = EngineEnvironment.from_scene(self.scene)  # rebuilt with env_server's settings on its first state
        self.recording = self._open_recording(rrd, environment)
        self.service = RoutingService(
            environment, method=method, model_dir=Path(model_dir) if model_dir else None,
            episodes=episodes or None, finetune_episodes=finetune, seed=seed, recording=self.recording,
            register_pipes=register_pipes, order=order, method_options=self._method_options(),
            fallback_method=fallback or None, move_pipes_for_goals=move_pipes)
        self.start_tasks = [self.scene.task(t) for t in tasks if t] or list(self.scene.tasks)
        self.tuner = None  # an engine_tuner.EngineTuner when the engine model is fine-tuned after changes
        engine_model = self.service.method_options.get(ENGINE_METHOD, {}).get("engine_model")
        if engine_model and engine_finetune_s > 0.0:
            from slpr_planner.engine_tuner import EngineTuner  # imports torch: only for an engine model

            self.tuner = EngineTuner(engine_model, scene_path, engine_finetune_s, seed=seed, logger=self.get_logger())

        self.routes_pub = self.create_publisher(PipeRoute, TOPIC_ROUTES, latched(100))
        self.markers_pub = self.create_publisher(MarkerArray, TOPIC_MARKERS, latched(1))
        self.updates_pub = self.create_publisher(ObstacleUpdate, TOPIC_UPDATES, 100)
        self.path_pubs: dict[str, object] = {}
        self.jobs: queue.Queue = queue.Queue()
        self.latest_state: PublishedState | None = None
        self.tables: dict[float, PotentialTable] = {}  # the env_server's latest table per diameter (mm)
        self.state_lock = threading.Lock()
        self.synced_once = False
        self.started = False  # the first state has been reacted to (and route_on_start routed)
        self.pending: EnvironmentChange | None = None  # changes applied to the mirror, not yet reacted to
        self.refusal = ""  # why planning is refused (the tables differ from the env_server's); empty = none
        self.announced = ""  # the refusal last published as the start tasks' routes
        self.goals_in_flight = 0
        self.markers_due = False  # a "markers" job is queued (`_publish_markers`)
        self.tubes = messages.TubeMarkers()
        self.refused: dict[int, tuple[object, ErrorCode, str]] = {}  # id(goal) -> (goal, code, why), until executed
        self.name = self.get_fully_qualified_name()  # this planner in the layout queue and in its pipe updates
        self.refusals: dict[str, EnvironmentEvent] = {}  # pipe id -> the env_server's refusal of its last update
        self.acceptances: dict[str, EnvironmentEvent] = {}  # pipe id -> its acceptance (since it was last sent)
        self.confirmed_stamp = 0  # ns: the env_server's stamp on the last answer the mirror followed (`_catch_up`)
        self.followed_version = -1  # the version of that answer
        self.answers = UpdateAnswers()  # the pipe updates heard, paired with the env_server's answers
        self.sent_stamp = 0  # ns: the stamp of this planner's last update (each a new one: answers name it)
        self.holders: dict[str, str] = {}  # task id -> the planner the layout queue gives it to
        self.queue_heard = False  # whether the latched layout queue has arrived (it may hold no task)
        group = ReentrantCallbackGroup()
        self.create_subscription(ObstacleSet, TOPIC_OBSTACLES, self._on_state, latched(1), callback_group=group,
                                 raw=True)  # built in the worker, when not followed already (`PublishedState`)
        self.create_subscription(PotentialTable, TOPIC_TABLE, self._on_table, latched(10), callback_group=group)
        self.create_subscription(EnvironmentEvent, TOPIC_EVENTS, self._on_event, 1000, callback_group=group)
        self.create_subscription(ObstacleUpdate, TOPIC_UPDATES, self._on_update, 100, callback_group=group)
        self.create_subscription(LayoutQueue, TOPIC_LAYOUT_QUEUE, self._on_queue, latched(1), callback_group=group)
        self.claims = self.create_client(ClaimTask, SERVICE_CLAIM, callback_group=group)
        if serve_goals:
            self.action = ActionServer(self, RoutePipe, ACTION_ROUTE, execute_callback=self._execute,
                                       goal_callback=self._on_goal,
                                       cancel_callback=lambda handle: CancelResponse.ACCEPT, callback_group=group)
        self.worker = threading.Thread(target=self._work, daemon=True)
        self.worker.start()
        self.get_logger().info(f"planner ready: method {method}, {len(self.scene.tasks)} tasks in {self.scene.name!r}")

    def destroy_node(self) -> None:
        """A fine-tune in flight is a child process: it ends with the node."""
        if self.tuner is not None:
            self.tuner.close()
        super().destroy_node()

    def _param(self, name: str, default, description: str):
        return self.declare_parameter(name, default, ParameterDescriptor(description=description)).value

    def _method_options(self) -> dict[str, dict]:
        """Every method's settings given as `<method>.<option>` parameters (e.g. `bsrrt.budget_s:=5.0`,
        `ompl_rrtstar.budget_s`, `slpr.config:=configs/slpr-paper.yaml`), checked against the method."""
        options: dict[str, dict] = {}
        for method in available_methods():
            prefix = f"{option_prefix(method)}."
            for name, override in self._parameter_overrides.items():  # what -p / a params file set
                if name.startswith(prefix):
                    value = self.declare_parameter(name, override.value, ParameterDescriptor(
                        description=f"setting {name[len(prefix):]} of method {method}", dynamic_typing=True)).value
                    options.setdefault(method, {})[name[len(prefix):]] = value
            if method in options:
                try:
                    get_planner(method, **options[method])
                except (PlannerConfigError, TypeError, ValueError) as error:
                    raise SceneError("planner parameter", f"{prefix}*", str(error)) from None
        return options

    def _open_recording(self, path: str, environment: EngineEnvironment):
        if not path:
            return None
        from slpr_env_server import recording

        rec = recording.open_recording("slpr_planner", path)
        recording.log_scene(rec, environment)
        return rec

    # ----- executor side: queue work ------------------------------------------------------
    def _on_state(self, raw: bytes) -> None:
        state = PublishedState(raw)
        with self.state_lock:
            self.latest_state = state
        self.jobs.put("sync")

    def _on_table(self, msg: PotentialTable) -> None:
        with self.state_lock:
            self.tables[round(msg.diameter * MM_PER_M, 6)] = msg

    def _on_event(self, msg: EnvironmentEvent) -> None:
        with self.state_lock:
            self.answers.answered(msg)
            for key in msg.changed_ids:
                if msg.accepted:
                    self.acceptances[key] = msg
                elif msg.reason in REFUSALS:
                    self.refusals[key] = msg
        if msg.accepted and msg.source and msg.source != self.name:
            self.jobs.put("sync")  # the mirror can follow another planner's pipe before its state (`_catch_up`)

    def _on_update(self, msg: ObstacleUpdate) -> None:
        """Another planner's update, heard as the env_server hears it (this planner's own are kept as sent)."""
        if msg.source != self.name:
            with self.state_lock:
                self.answers.heard(msg)

    def _on_queue(self, msg: LayoutQueue) -> None:
        with self.state_lock:
            self.holders = dict(zip(msg.task_ids, msg.planners))
            self.queue_heard = True
            self.service.cores_shared = any(planner != self.name for planner in self.holders.values())
        self.jobs.put("sync")  # the worker drops what was taken over before it plans again

    def _on_goal(self, goal) -> GoalResponse:
        """Check the goal at the door. One out of bounds is accepted only to be aborted at once with
        its code (a rejection carries no reason). Each goal in flight holds an executor thread
        until its plan is done: keep some free for cancel requests, environment states and new goals."""
        try:
            checked_goal(goal, self.scene, self.service.method)
        except Exception as error:  # typed errors carry their code; anything else is a bug: INTERNAL
            code = getattr(error, "code", ErrorCode.INTERNAL)
            with self.state_lock:
                self.refused[id(goal)] = (goal, code, f"{type(error).__name__}: {error}")
            return GoalResponse.ACCEPT
        with self.state_lock:
            if self.goals_in_flight >= MAX_GOALS_IN_FLIGHT:
                self.get_logger().warning(f"goal for {goal.task.id!r} rejected: {MAX_GOALS_IN_FLIGHT} goals in flight")
                return GoalResponse.REJECT
            self.goals_in_flight += 1
        return GoalResponse.ACCEPT

    def _execute(self, goal_handle) -> RoutePipe.Result:
        with self.state_lock:
            refused = self.refused.pop(id(goal_handle.request), None)
        if refused is not None:
            _, code, why = refused
            goal = goal_handle.request
            self.get_logger().warning(f"goal refused ({code.name}): {why}"[:500])
            goal_handle.abort()
            return RoutePipe.Result(error_code=int(code), error_msg=why, route=PipeRoute(
                task_id=goal.task.id[:64], method=goal.method[:64], success=False, message=why, error_code=int(code),
                environment_version=int(self.service.version)))
        try:
            return self._execute_goal(goal_handle)
        finally:
            with self.state_lock:
                self.goals_in_flight -= 1

    def _execute_goal(self, goal_handle) -> RoutePipe.Result:
        job = RouteJob(checked_goal(goal_handle.request, self.scene, self.service.method), goal_handle,
                       threading.Event())
        self.jobs.put(job)
        while not job.done.wait(0.1):
            if not rclpy.ok(context=self.context):
                break
        route = job.result
        if route is None:  # shut down while waiting
            goal_handle.abort()
            return RoutePipe.Result(error_code=int(ErrorCode.INTERNAL), error_msg="the planner shut down")
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif route.success:
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return self._result(route, job.version, job.published)

    def _result(self, route: Route, version: int, published: PipeRoute | None = None) -> RoutePipe.Result:
        """The action's result: the message published for the route when there is one (building it
        again took 5-50 ms for a long pipe's path), else built here."""
        msg = published if published is not None and published.environment_version == version else \
            messages.route_to_msg(route, version, self.frame_id, self.get_clock().now().to_msg())
        return RoutePipe.Result(route=msg, error_code=int(route.code), error_msg="" if route.success else route.message)

    # ----- worker side: plan --------------------------------------------------------------
    def _work(self) -> None:
        while rclpy.ok(context=self.context):
            try:
                job = self.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            self._adopt_tuned_model()
            try:
                if job == "sync":
                    self._sync()
                elif job == "markers":
                    self._publish_markers()
                elif job == "tables":  # the mirror's table work for a goal's pipe, deferred for its answer
                    self.service.environment.update_tables()
                elif job == "shorter":
                    self._shorten_deferred()
                else:
                    self._route(job)
            except Exception as error:  # the node must stay up whatever a plan does
                # after Ctrl-C mid-job a publish fails on the shut context (RCLError) or the destroyed
                # node (InvalidHandle), as it must: no error
                shut_down = (rclpy_implementation.RCLError, rclpy_implementation.InvalidHandle)
                if not (isinstance(error, shut_down) and not rclpy.ok(context=self.context)):
                    self.get_logger().error(f"{type(error).__name__}: {error}")
                if isinstance(job, RouteJob):
                    job.result = self._failed(job.goal, f"internal error: {type(error).__name__}: {error}",
                                              ErrorCode.INTERNAL)
            finally:
                if isinstance(job, RouteJob):
                    job.done.set()

    def _adopt_tuned_model(self) -> None:
        """Plan with the engine model the tuner has now (a fine-tune that finished since the last job)."""
        if self.tuner is not None:
            self.service.method_options[ENGINE_METHOD]["engine_model"] = str(self.tuner.model)

    def _await_first_state(self, timeout_s: float = FIRST_STATE_WAIT_S) -> None:
        """Plan on the env_server's environment, not the scene file's: wait for its first state."""
        deadline = time.monotonic() + timeout_s
        while (not (self.synced_once or self.refusal) and time.monotonic() < deadline
               and rclpy.ok(context=self.context)):
            with self.state_lock:
                arrived = self.latest_state is not None
            if arrived:
                self._sync()
            else:
                time.sleep(0.05)
        if not (self.synced_once or self.refusal):
            self.get_logger().warning(f"no environment state from env_server after {timeout_s:.0f} s: "
                                      "planning on the scene file's obstacles")

    def _failed(self, goal: RouteGoal, message: str, code: ErrorCode) -> Route:
        return Route(task=goal.task.id, method=goal.method, scene=self.scene.name, diameter=goal.task.diameter,
                     success=False, message=message, error_code=code.name)

    def _route(self, job: RouteJob) -> None:
        self._await_first_state()
        self._apply_state()  # the goal is planned on the newest environment known here
        goal = job.goal
        if self.refusal:
            job.result = self._failed(goal, f"refused: {self.refusal}", ErrorCode.ENVIRONMENT_NOT_READY)
            return
        handle = job.goal_handle

        def feedback(progress) -> None:
            handle.publish_feedback(RoutePipe.Feedback(
                episode=int(progress.episodes), total_episodes=int(progress.total_episodes),
                best_return=float(progress.best_return),
                best_length=float(progress.best_clean_length_mm or 0.0) / MM_PER_M))

        def rip_up_step(step: LayoutProgress) -> None:  # moving this planner's pipes to make room
            if step.route is None:
                self._on_layout_step(step)  # the pipes moved so far go to the env_server first

        before = dict(self.service.results)
        job.result = self.service.route(goal.task, method=goal.method, episodes=goal.episodes,
                                        fresh_start=goal.fresh_start, training_progress=feedback,
                                        cancel_checker=lambda: handle.is_cancel_requested, budget_s=self.goal_budget_s,
                                        layout_progress=rip_up_step)
        job.version = self.service.version
        moved = [route for task_id, route in self.service.results.items()  # to make room (`_make_room`)
                 if task_id != goal.task.id and task_id in before and before[task_id] is not route]
        if not job.result.success:  # the latched topics keep what they had; the result and the log say why
            self._push_pipes()  # pipes moved for it and put back
            job.version = self.service.version
            self.get_logger().warning(f"goal for {goal.task.id} ({goal.method}) failed ({job.result.code.name}): "
                                      f"{job.result.message}")
            return
        self.service.environment.defer_table_updates()  # done once the goal has its result (job "tables")
        self.service.hold_pipe(goal.task.id)
        self._push_pipes()
        job.version = self.service.version
        if moved:
            lengths = ", ".join(f"{r.task} {before[r.task].metrics.length:.0f} -> {r.metrics.length:.0f} mm"
                                for r in moved)
            self.get_logger().info(f"goal for {goal.task.id}: moved {lengths} to make room")
        job.published = self.publish(job.result, *moved)[0]
        self.jobs.put("tables")

    # ----- the environment state ----------------------------------------------------------
    def _apply_state(self) -> None:
        """Make the mirror the newest state, then follow the env_server past it (`_catch_up`)."""
        self._apply_published_state()
        self._catch_up()

    def _apply_published_state(self) -> None:
        """Make the mirror the newest published state (with the env_server's table settings), check
        its tables, and keep what changed for the next re-check. A state the mirror has followed
        to already through the env_server's answers (`_catch_up`) changes nothing: it is not built
        (`PublishedState`), and its tables are checked when they are here already, unless a goal's
        rip-up reserves port straights the env_server does not (they differ on purpose)."""
        with self.state_lock:
            state, self.latest_state = self.latest_state, None
        if state is None:
            return  # an older queued sync already applied the newest state
        if state.version < self.service.version and state.stamp_ns < self.confirmed_stamp:
            return  # published before the answers the mirror followed already (`_catch_up`)
        followed = state.version == self.service.version == self.followed_version
        if followed:
            change = EnvironmentChange(version=state.version)
        else:
            msg = state.message
            if msg.scene and msg.scene != self.scene.name:
                self._refuse(f"the env_server publishes scene {msg.scene!r}, this planner loaded {self.scene.name!r}")
                return
            cell_size = messages.table_cell_size_mm(msg)
            if self.service.adopt_cell_size(cell_size):
                self.get_logger().info(f"tables built like the env_server's: cell size "
                                       f"{'the pipe diameter' if cell_size is None else f'{cell_size:g} mm'}")
            change = self.service.sync(messages.obstacles_from_msg(msg), int(state.version),
                                       messages.pipes_from_msg(msg), list(msg.reserved_tasks))
        self.synced_once = True
        with self.state_lock:
            self.answers.forget(int(state.version))
        self.get_logger().info(f"environment version {state.version}: changed {change.changed_ids or 'nothing'}")
        if self.recording is not None:
            from slpr_env_server import recording

            recording.log_environment_version(self.recording, self.service.environment, change.changed_ids,
                                              version=int(state.version))
            self.recording.flush(timeout_sec=5.0)
        if not (followed and self.service.mirror.reserves_own_straights()):
            self._check_tables(int(state.version), wait=not followed)
        if self.tuner is not None:
            self.tuner.on_change(self.service.environment, self.service.version)  # a fine-tune when stale
        self._note(change)

    def _note(self, change: EnvironmentChange) -> None:
        """Keep a change for the next re-check; one that changed nothing here (the echo of this
        planner's own pipe) asks for none."""
        if change:
            self.pending = change if self.pending is None else self.pending.merge(change)

    def _catch_up(self) -> None:
        """Follow the env_server version by version through the pipe updates it answered it accepted
        (`answers`), before the states that hold them come: another planner's pipe is applied to the
        mirror, this planner's own counted as the env_server's. Stops at a version whose change no
        heard update tells (a user's obstacle): its state brings it. Never before the first state,
        which makes the mirror the env_server's."""
        while self.synced_once:
            with self.state_lock:
                accepted = self.answers.accepted(self.service.version + 1)
            if accepted is None:
                return
            try:
                change = change_from_msg(accepted.update)
            except SceneError:
                return
            if change.obstacle is not None:
                return  # planners send pipes only
            own = accepted.update.source == self.name
            self._note(self.service.advance(accepted.version, change, own=own))
            self.followed_version = int(accepted.version)
            self.confirmed_stamp = max(self.confirmed_stamp, accepted.answered_ns)
            if not own:
                self.get_logger().info(f"environment version {accepted.version}: {change.operation} {change.id} "
                                       f"from {accepted.update.source} (ahead of its state)")

    def _check_tables(self, version: int, wait: bool = True) -> None:
        """Compare each table of the mirror with the one the env_server published for this version.
        wait False: only when they are here already (a state the mirror followed to through the
        answers: the env_server publishes the tables after it, and waiting for them held up a
        planner's next goal by 10-45 ms, measured; the tables guide the search, the exact check
        judges every route)."""
        deadline = time.monotonic() + TABLE_WAIT_S
        while True:
            with self.state_lock:
                tables = dict(self.tables)
            if tables and min(t.version for t in tables.values()) >= version:
                break
            if not wait:
                return
            if time.monotonic() > deadline or not rclpy.ok(context=self.context):
                self.get_logger().warning(f"no potential tables of version {version} from the env_server within "
                                          f"{TABLE_WAIT_S:.0f} s: tables not checked")
                return
            time.sleep(0.01)
        self.service.load_cached_tables(sorted(tables))
        problems = [messages.table_mismatch(self.service.environment.table(diameter), msg)
                    for diameter, msg in sorted(tables.items()) if msg.version == version]
        problems = [p for p in problems if p]
        if problems:
            self._refuse(f"version {version}: {'; '.join(problems)}")
        elif self.refusal:
            self.get_logger().info(f"tables of version {version} equal the env_server's again: planning resumes")
            self.refusal = ""

    def _refuse(self, reason: str) -> None:
        self.refusal = (f"the planner would not plan on the env_server's environment ({reason}); "
                        "start both nodes with the same scene file")
        self.get_logger().error(self.refusal)

    def _push_pipes(self) -> list[str]:
        """Send the env_server every pipe the mirror holds differently, as one batch (the last update
        closes it), and wait until it holds them:
        their acceptances, once the mirror has followed the env_server to them through the updates
        it answered (`_catch_up`), else its state that holds them (applied), so the next plan runs
        on what it holds. Returns the tasks whose pipe it refused (a clash with a pipe registered
        meanwhile, or a task another planner holds), once the mirror holds the state it refused
        them on."""
        updates = self.service.pipe_updates()
        if not updates:
            return []
        updates.sort(key=lambda update: update.operation != "REMOVE")  # room is made before it is taken
        with self.state_lock:
            for update in updates:
                self.refusals.pop(update.pipe_id, None)
                self.acceptances.pop(update.pipe_id, None)
        burst = [messages.pipe_update(update.operation, update.pipe_id, update.centerline, update.diameter,
                                      self.frame_id, source=self.name) for update in updates]
        burst[-1].closes_batch = True  # one batch, applied as soon as the last arrives
        now = self.get_clock().now().nanoseconds
        for msg in burst:  # back to back and in order (one reliable writer)
            self.sent_stamp = max(now, self.sent_stamp + 1)
            msg.header.stamp = Time(nanoseconds=self.sent_stamp).to_msg()
            with self.state_lock:
                self.answers.heard(msg)
            self.updates_pub.publish(msg)
        if not self.synced_once:
            return []  # no env_server (yet): the mirror alone holds them
        deadline, seen = time.monotonic() + CONFIRM_WAIT_S, None
        while time.monotonic() < deadline and rclpy.ok(context=self.context):
            # the other planners' pipes accepted before the burst enter the mirror while it waits for
            # the burst's answers (their table updates took 30-110 ms a pipe after them, measured)
            self._catch_up()
            with self.state_lock:
                state = self.latest_state
                refused = {u.pipe_id: self.refusals[u.pipe_id] for u in updates if u.pipe_id in self.refusals}
                acceptances = [self.acceptances[u.pipe_id] for u in updates if u.pipe_id in self.acceptances]
            if not refused and len(acceptances) == len(updates) \
                    and self.service.version >= max(int(event.version) for event in acceptances):
                return []  # the mirror has followed the env_server to them
            accepted = [u for u in updates if u.pipe_id not in refused]
            needed = max((int(event.version) for event in refused.values()), default=0)
            if state is not None and (id(state), len(refused)) != seen and state.version >= needed:
                seen = (id(state), len(refused))
                done = holds(messages.pipes_from_msg(state.message), accepted)
                if done:
                    self._apply_state()
            else:  # a batch refused whole publishes no state: the mirror may hold the one it was refused on
                done = bool(refused) and not accepted and self.service.version >= needed
            if done:
                for key, event in refused.items():
                    self.get_logger().warning(f"the env_server refused {key}: {event.message}")
                    if event.reason == EnvironmentEvent.NOT_OWNER:
                        self.service.release(task_of_pipe(key))  # another planner holds it now
                    else:
                        self.service.refused(task_of_pipe(key))
                return [task_of_pipe(key) for key in refused]
            time.sleep(0.01)
        self.get_logger().error(f"the env_server did not confirm {[u.pipe_id for u in updates]} within "
                                f"{CONFIRM_WAIT_S:.0f} s")
        return []

    # ----- the layout queue ---------------------------------------------------------------
    def _claim(self, order: list[str], take: list[str] = ()) -> ClaimTask.Response | None:
        """Ask the env_server's layout queue for the next task of `order` (or to take over `take`);
        None when it does not answer within CLAIM_WAIT_S."""
        if not self.claims.wait_for_service(timeout_sec=CLAIM_WAIT_S):
            self.get_logger().error(f"no layout queue at {SERVICE_CLAIM} within {CLAIM_WAIT_S:.0f} s")
            return None
        future = self.claims.call_async(ClaimTask.Request(planner=self.name, tasks=order, take=list(take)))
        deadline = time.monotonic() + CLAIM_WAIT_S
        while not future.done() and time.monotonic() < deadline and rclpy.ok(context=self.context):
            time.sleep(0.005)
        if not future.done():
            self.get_logger().error(f"the layout queue did not answer within {CLAIM_WAIT_S:.0f} s")
            return None
        response = future.result()
        if response.message:
            self.get_logger().error(f"layout queue: {response.message}")
        return response

    def _drop_taken(self) -> None:
        """Forget every task the layout queue now gives to another planner."""
        with self.state_lock:
            holders = dict(self.holders)
        for task_id in [t for t in self.service.tasks if holders.get(t, self.name) != self.name]:
            self.get_logger().info(f"{task_id}: taken over by {holders[task_id]}; dropped here")
            self.service.release(task_id)

    def _route_from_queue(self, tasks: list) -> None:
        """Route the layout's tasks as they come out of the env_server's queue, one at a time; a task
        whose registration was refused is routed again on the state holding the newcomer."""
        started = time.perf_counter()
        layout = {task.id: task for task in tasks}
        order = self.service.start_order(tasks)

        def take(task_ids: list[str]) -> list[str]:
            response = self._claim(order, take=task_ids)
            return [] if response is None else list(response.taken)

        claimed = []
        while rclpy.ok(context=self.context):
            self._drop_taken()
            response = self._claim(order)
            if response is None or not response.task_id:
                break
            claimed.append(response.task_id)
            pending, attempts = [response.task_id], 0
            while pending and attempts <= MAX_REFUSALS:
                for task_id in pending:
                    others = {t: layout[t] for t in order if t not in self.service.tasks and t != task_id}
                    self.service.route_claimed(layout[task_id], others=others, take=take,
                                               progress=self._on_layout_step)
                refused = self._push_pipes()
                self._drop_taken()
                pending = [t for t in refused if t in self.service.tasks]
                attempts += 1
        valid = sum(self.service.results[t].success for t in self.service.tasks if t in self.service.results)
        self.get_logger().info(f"layout queue: claimed {', '.join(claimed) or 'nothing'}; holding "
                               f"{len(self.service.tasks)} tasks, {valid} valid, in {time.perf_counter() - started:.1f} s")

    # ----- reacting -----------------------------------------------------------------------
    def _sync(self) -> None:
        self._drop_taken()
        self._apply_state()
        if self.refusal and self.route_on_start and not self.started and self.announced != self.refusal:
            self.announced = self.refusal  # say on the topics why the layout is not routed
            self.publish(*[Route(task=task.id, method=self.service.method, scene=self.scene.name,
                                 diameter=task.diameter, success=False, message=f"refused: {self.refusal}",
                                 error_code=ErrorCode.ENVIRONMENT_NOT_READY.name) for task in self.start_tasks])
        if not self.synced_once or self.refusal:
            return
        if not self.started:
            self.started = True
            self.pending = None  # the first layout is planned on this very state
            tasks = self._restart_tasks()
            if tasks:
                self._route_start_tasks(tasks)
        elif self._released():
            self._route_start_tasks(self.start_tasks)  # the tasks of a planner that left the graph
        self._react()

    def _released(self) -> list[str]:
        """The layout's tasks the queue holds for no planner (the env_server released those of a
        planner that left the graph); none without a layout queue."""
        if not (self.layout_queue and self.route_on_start):
            return []
        with self.state_lock:
            heard, holders = self.queue_heard, dict(self.holders)
        return [task.id for task in self.start_tasks if heard and task.id not in holders]

    def _restart_tasks(self) -> list:
        """The start tasks (route_on_start) and every task with a route saved in model_dir: a planner
        restarted with any parameters restores, re-checks and republishes (or re-routes) them."""
        tasks = list(self.start_tasks) if self.route_on_start else []
        saved, problems = self.service.saved_tasks()
        for problem in problems:
            self.get_logger().warning(problem)
        known = {task.id for task in tasks}
        restored = [task for task in saved if task.id not in known]
        if restored:
            self.get_logger().info(f"restoring the saved routes of {', '.join(t.id for t in restored)}")
        return tasks + restored

    def _route_start_tasks(self, tasks: list) -> None:
        if self.layout_queue:
            self._route_from_queue(tasks)
            # the other planners' pipes came in while the layout was routed: they are the layout, as
            # one planner's own rip-ups are (not a change to re-plan neighbours for); obstacles stay
            change = self.pending.without({pipe_id(task.id) for task in tasks}) if self.pending else None
            self.pending = change or EnvironmentChange(self.service.version)  # judge all on the final layout
            return
        result = self.service.route_layout(tasks, progress=self._on_layout_step)
        self._push_pipes()
        self.pending = self.pending or EnvironmentChange(self.service.version)  # judge all on the final layout
        if result is None:
            return
        pair = result.closest_pair
        closest = "-" if pair is None else f"{pair.first} x {pair.second} {pair.clearance:.1f} mm"
        self.get_logger().info(f"layout of {len(result.order)} tasks in {result.wall_s:.1f} s, order "
                               f"{', '.join(result.order)}; closest pipes {closest} (gap {result.pipe_gap:g} mm), "
                               f"{result.rounds} rip-up rounds")
        for conflict in result.conflicts:
            self.get_logger().warning(f"{conflict.task}: {conflict.message}")

    def _react(self) -> None:
        """Re-check every route after the changes not yet reacted to; publish them all once a round
        ran without a new state (a round that moved pipes is checked again on the state holding them)."""
        if self.pending is None:
            return
        for reaction in range(MAX_REACTIONS):
            change, self.pending = self.pending, None
            if change is None or self.refusal:
                break
            # the last round is judged to the end whatever arrives; before it, a change of the mirror
            # stops the judgement, which starts again on it (the first of two planners to finish a
            # layout judged and published its routes twice: on its last state, then on the one
            # holding the other's last pipe, 0.25 s of the layout's end)
            last = reaction == MAX_REACTIONS - 1
            decisions = self.service.decide(change, interrupt=None if last else self._state_changed)
            if decisions is None:
                self.pending = change.merge(self.pending) if self.pending is not None else change
                continue
            for decision in decisions.values():
                self.get_logger().info(f"{decision.task_id}: {decision.action} ({decision.reason})")
            try:
                problems = self.service.carry_out(decisions, progress=self._on_layout_step,
                                                  interrupt=self._goal_waiting)
            except Exception as error:  # a planner crashed: the re-check stops, invalid routes go out as failures
                self.get_logger().error(f"re-check failed: {type(error).__name__}: {error}")
                break
            for problem in problems:
                self.get_logger().error(problem)
            self._push_pipes()
            if self.pending is None:
                break  # no state arrived during the round: every route was judged on the current one
        if self.refusal:
            return  # nothing is republished for an environment the planner cannot plan on
        # a task whose layout was cut short has no result
        self.publish(*[self.service.results[t] for t in self.service.layout_order() if t in self.service.results])
        if self.service.deferred:
            self.jobs.put("shorter")  # after the goals waiting now

    def _state_changed(self) -> bool:
        """Whether the env_server's environment changed here since the judgement began: a newer
        state, or another planner's accepted pipe heard before its state (either is applied now)."""
        self._apply_state()
        return self.pending is not None

    def _goal_waiting(self) -> bool:
        """Whether a goal waits in the job queue (optional re-plans then go after it)."""
        with self.jobs.mutex:
            return any(isinstance(job, RouteJob) for job in self.jobs.queue)

    def _shorten_deferred(self) -> None:
        """The "shorter" re-plans a goal went before (`RoutingService.carry_out`), until the next goal."""
        if self.refusal or not self.service.deferred:
            return
        planned, problems = self.service.carry_out_deferred(progress=self._on_layout_step,
                                                            interrupt=self._goal_waiting)
        for problem in problems:
            self.get_logger().error(problem)
        self._push_pipes()
        self.publish(*[self.service.results[t] for t in planned if t in self.service.results])
        if self.service.deferred:
            self.jobs.put("shorter")

    def _on_layout_step(self, step: LayoutProgress) -> None:
        if step.route is None:
            self._push_pipes()  # every pipe placed so far is on the env_server before the next plan
            self._apply_state()  # and every pipe other planners registered meanwhile is in the mirror
            self.get_logger().info(f"layout {step.index}/{step.total}: {step.task} ({step.stage})")
        elif step.stage in KEPT_STAGES and step.route.success:
            if self.service.is_restored(step.task) and step.stage == "layout":
                self.get_logger().info(f"{step.task}: restored the saved route (still valid for this environment)")
            self.publish(step.route)
        elif step.stage in KEPT_STAGES:  # a probe and rip-up may follow: the failure goes out with the layout's end
            self.get_logger().info(f"layout {step.index}/{step.total}: {step.task} ({step.stage}) found no valid "
                                   f"route yet: {step.route.message}")

    def publish(self, *routes: Route) -> list[PipeRoute]:
        """Record the routes, then publish each (PipeRoute, its task's Path); all tubes as markers
        come after the goal's result (`_publish_markers`). -> the PipeRoutes published."""
        if self.recording is not None:
            from slpr_planner.recording import log_route

            self.recording.set_time("env_version", sequence=self.service.version)
            for route in routes:
                log_route(self.recording, route, self.service.environment)
            self.recording.flush(timeout_sec=5.0)  # on disk before anyone hears of them
        stamp = self.get_clock().now().to_msg()
        published = []
        for route in routes:
            msg = messages.route_to_msg(route, self.service.version, self.frame_id, stamp)
            published.append(msg)
            self.routes_pub.publish(msg)
            topic = f"/slpr/paths/{messages.topic_name(route.task)}"
            if topic not in self.path_pubs:
                self.path_pubs[topic] = self.create_publisher(PathMsg, topic, latched(1))
            self.path_pubs[topic].publish(msg.path)
            status = "ok" if route.success else f"FAILED: {route.message}"
            length = f"{route.metrics.length:.1f} mm" if route.metrics else "-"
            self.get_logger().info(f"route {route.task} ({route.method}) v{self.service.version}: {length} {status}")
        if not self.markers_due:
            self.markers_due = True
            self.jobs.put("markers")
        return published

    def _publish_markers(self) -> None:
        """Every route's tube, once for the publications since the last (a job of its own: building
        and sending 23 tubes took 40-100 ms, which a goal's result no longer waits for; each tube
        is built once per route, `TubeMarkers`, as the next goal waited for the rest)."""
        self.markers_due = False
        stamp = self.get_clock().now().to_msg()
        self.markers_pub.publish(self.tubes.message(list(self.service.routes.values()), self.frame_id, stamp))


def main(args: list[str] | None = None) -> None:
    run_node("planner", PlannerNode, lambda: MultiThreadedExecutor(num_threads=EXECUTOR_THREADS), args)
