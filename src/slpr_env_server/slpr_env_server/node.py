"""env_server: owns the engine scene, keeps the potential tables current, publishes every change.

A thin rclpy adapter over ``EngineEnvironment``. Obstacle updates are queued as they arrive and
applied in one batch once none has arrived for `coalesce_s`, or at once when an update closes it
(`ObstacleUpdate.closes_batch`, a planner's last of a burst), so a burst is coalesced: tables and
the obstacle set are published once per batch, always for a fully applied state. Every update,
accepted or not, gets an EnvironmentEvent; a rejected one leaves the environment exactly as it was.
The state carries the scene name, the table cell size and the tasks whose port straights it
reserves, and each table the SHA-256 of its repulsive grid, so a planner builds the same tables and
can prove it (it is the one owner of the environment, routed pipes included: planners register
their pipes here as PIPE updates).

With ``reserve_port_straights`` (on by default) every scene task's port straights are ECs of the
`pipes` rules from the start (`PortStraights`): each task's route must run along its own, so a
pipe laid across another task's could never be part of the finished layout, and the layout's
rip-ups for it (a probe, a pipe moved, two re-routes) never happen.

A pipe is registered atomically: within the batch, it is checked against the pipes registered at
that moment and the reserved port straights (`pipes.clashing_pipes`, the validity check's pipes
rule) and refused with reason
PIPE_CLASH, naming the pipes it comes too close to, when it would break the pipes gap even after
the rest of its batch is applied (a burst that moves several pipes at once; pipes that fit
only where they all end up, as in a swap, are registered together). Several
planners route one layout by taking its tasks from the layout queue this node owns
(`/slpr/claim_task`, `layout_queue.py`; holders latched on `/slpr/layout_queue`); a planner's pipe
of a task another planner holds is refused with reason NOT_OWNER.

Every accepted change is journaled (`journal.py`, in `state_dir`, by default next to the recording)
and replayed on restart: a restarted server holds the same obstacles and pipes at the same version
and counts on from there.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from slpr_msgs.msg import EnvironmentEvent, Obstacle, ObstacleSet, ObstacleUpdate, PotentialTable
from slpr_msgs.msg import LayoutQueue as LayoutQueueMsg
from slpr_msgs.srv import ClaimTask

from slpr_env_server import messages, table_cache
from slpr_env_server.changes import Change, apply_change
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.journal import Journal
from slpr_env_server.layout_queue import LayoutQueue
from slpr_env_server.node_main import run_node
from slpr_env_server.pipes import RoutedPipe, clashing_pipes, pipes_gap, task_of_pipe
from slpr_env_server.scene import load_scene

DEFAULT_SCENE = str(Path(__file__).resolve().parents[3] / "configs" / "scenes" / "engine-default.yaml")
TOPIC_UPDATES = "/slpr/obstacle_updates"
TOPIC_EVENTS = "/slpr/environment_events"
TOPIC_TABLE = "/slpr/potential_table"
TOPIC_OBSTACLES = "/slpr/obstacles"
TOPIC_LAYOUT_QUEUE = "/slpr/layout_queue"
SERVICE_CLAIM = "/slpr/claim_task"
# Updates queued between two batches, and events kept for slow readers: a reliable KEEP_LAST writer
# overwrites samples not yet acknowledged, so a burst larger than either depth loses events.
UPDATE_DEPTH = 1000
PRESENCE_CHECK_S = 1.0  # how often the layout queue's holders are looked for in the graph
# a batch waits until no update has arrived for coalesce_s, but never longer than this many periods:
# a planner's burst of moved pipes split over two batches had each refused for where another was
COALESCE_MAX = 10


def latched(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


@dataclass
class Answer:
    """The env_server's verdict on one update (an EnvironmentEvent once the batch is durable)."""

    obstacle_id: str
    accepted: bool
    version: int = 0
    message: str = ""
    reason: int = EnvironmentEvent.NONE
    clashing_ids: list[str] = field(default_factory=list)
    update: ObstacleUpdate | None = None  # the update answered (its source and stamp go into the event)


class EnvServer(Node):
    def __init__(self) -> None:
        super().__init__("env_server")
        self.declare_parameter("scene", DEFAULT_SCENE, ParameterDescriptor(description="scene YAML file (mm)"))
        self.declare_parameter("frame_id", "engine", ParameterDescriptor(description="frame of every message"))
        self.declare_parameter("cell_size", 0.0, ParameterDescriptor(
            description="potential table cell size in mm; 0 = the pipe diameter (the paper's choice)"))
        self.declare_parameter("rrd", "", ParameterDescriptor(description="Rerun recording path; empty = none"))
        self.declare_parameter("coalesce_s", 0.02, ParameterDescriptor(
            description="updates are applied and published as one batch once none has arrived for this "
                        "long (at most COALESCE_MAX times this after the first)"))
        self.declare_parameter("planner_timeout_s", 5.0, ParameterDescriptor(
            description="a planner gone from the graph this long loses its layout-queue tasks to the others"))
        self.declare_parameter("scenario", "", ParameterDescriptor(
            description="set to a scenario id of the scene file to apply it (at start or at run time)"))
        self.declare_parameter("reserve_port_straights", True, ParameterDescriptor(
            description="reserve every scene task's port straights (the pipes gap kept from them by every "
                        "other pipe, routed or not): a layout then never lays a pipe across a later task's"))
        self.declare_parameter("state_dir", "", ParameterDescriptor(
            description="directory of the journal of accepted changes, replayed on restart; empty = next to "
                        "the recording (<rrd>.state/), or none without a recording"))
        self.frame_id = self.get_parameter("frame_id").value
        scene = load_scene(self.get_parameter("scene").value)
        cell_size = self.get_parameter("cell_size").value or None
        self.environment = EngineEnvironment.from_scene(
            scene, cell_size=cell_size, reserve_port_straights=self.get_parameter("reserve_port_straights").value)
        self.diameters = sorted({task.diameter for task in scene.tasks})
        self.pipes_gap = pipes_gap(scene.rules)
        self.queue = LayoutQueue(task.id for task in scene.tasks)
        self.journal = self._open_journal(self.get_parameter("state_dir").value, self.get_parameter("rrd").value)
        self.recording = self._open_recording(self.get_parameter("rrd").value)

        self.table_pub = self.create_publisher(PotentialTable, TOPIC_TABLE, latched(max(1, len(self.diameters))))
        self.obstacles_pub = self.create_publisher(ObstacleSet, TOPIC_OBSTACLES, latched(1))
        self.event_pub = self.create_publisher(EnvironmentEvent, TOPIC_EVENTS, UPDATE_DEPTH)
        self.pending: deque[ObstacleUpdate] = deque()
        self.pending_since = self.last_arrival = 0.0  # monotonic s: the first pending update's arrival, the last's
        self._messages: dict[str, tuple[object, Obstacle]] = {}  # id -> (its EC, its message): see publish_state
        self.queue_pub = self.create_publisher(LayoutQueueMsg, TOPIC_LAYOUT_QUEUE, latched(1))
        self.create_subscription(ObstacleUpdate, TOPIC_UPDATES, self._on_update, UPDATE_DEPTH)
        self.create_service(ClaimTask, SERVICE_CLAIM, self._on_claim)
        self.planner_timeout_s = float(self.get_parameter("planner_timeout_s").value)
        self.missing_since: dict[str, float] = {}  # holder -> when it was first missing from the graph
        self.create_timer(PRESENCE_CHECK_S, self.release_vanished)
        self.coalesce_s = float(self.get_parameter("coalesce_s").value)
        self.create_timer(self.coalesce_s, self.apply_pending)
        self.add_on_set_parameters_callback(self._on_parameters)

        try:  # the user's table cache, as `slpr` uses it: a restart or a second env_server skips the build
            self.environment.tables_through_cache(table_cache.default_directory(), self.diameters)
        except OSError as error:
            self.get_logger().warning(f"the table cache was not written: {error}")
        scenario = self.get_parameter("scenario").value
        self.publish_queue()
        self.publish_state(self._apply_scenario(scenario)[0] if scenario else [])
        self.get_logger().info(
            f"scene {scene.name!r}: {len(self.environment.obstacle_ids())} obstacles, tables for diameters "
            f"{self.diameters} mm, version {self.environment.version}")

    def _open_journal(self, state_dir: str, rrd: str) -> Journal | None:
        """Replay the journal onto the scene's environment (before any table is built)."""
        if not state_dir and rrd:
            state_dir = str(Path(rrd).with_suffix(".state"))
        if not state_dir:
            return None
        journal = Journal(state_dir)
        replay = journal.replay(self.environment)
        for problem in replay.problems:
            self.get_logger().warning(f"{problem}: starting at the next version, {replay.version}")
        if replay.applied or replay.version:
            self.get_logger().info(f"replayed {replay.applied} changes from {journal.path}: version {replay.version}")
        return journal

    def _open_recording(self, path: str):
        if not path:
            return None
        from slpr_env_server import recording

        rec = recording.open_recording("slpr_env_server", path)
        recording.log_scene(rec, self.environment, training=False)  # the env_server trains nothing
        return rec

    def _on_update(self, update: ObstacleUpdate) -> None:
        self.last_arrival = time.monotonic()
        if not self.pending:
            self.pending_since = self.last_arrival
        self.pending.append(update)
        if update.closes_batch:
            # the sender's burst is complete: waiting out coalesce_s and the timer's next tick cost
            # each registered pipe 21-38 ms, on the critical path of a goal and of a layout's next task
            self.apply_pending(closed=True)

    def apply_pending(self, closed: bool = False) -> None:
        """Apply every queued update in arrival order, a pipe that clashes after the rest of the
        batch (`_apply_batch`), journal the accepted ones durably, then answer each with an event
        and publish the final state once. The tables are updated after the answers, for the state
        (`EngineEnvironment.defer_table_updates`): a pipe's clash check is on its geometry, and a
        planner waits for the answer. closed: the last update closed the batch; else it waits
        until none has arrived for coalesce_s."""
        if not self.pending:
            return
        now = time.monotonic()
        if not closed and now - self.last_arrival < self.coalesce_s \
                and now - self.pending_since < COALESCE_MAX * self.coalesce_s:
            return  # a burst still arriving: a planner's moved pipes must land in one batch (`_apply_batch`)
        self.environment.defer_table_updates()
        answers = self._apply_batch([self.pending.popleft() for _ in range(len(self.pending))])
        changed = [answer.obstacle_id for answer in answers if answer.accepted]
        if changed and self.journal is not None:
            self.journal.sync()  # durable before any event or state announces it
        for answer in answers:
            event = EnvironmentEvent(version=answer.version, changed_ids=[messages.shown_id(answer.obstacle_id)],
                                     accepted=answer.accepted, message=answer.message, reason=answer.reason,
                                     clashing_ids=answer.clashing_ids, source=answer.update.source,
                                     update_stamp=answer.update.header.stamp)
            event.header.frame_id, event.header.stamp = self.frame_id, self.get_clock().now().to_msg()
            self.event_pub.publish(event)
        if changed:
            self.publish_state(changed)
        self.environment.update_tables()  # publish_state did, unless nothing was accepted

    def _apply_batch(self, batch: list[ObstacleUpdate]) -> list[Answer]:
        """The answers to a batch's updates, in the order they were applied. A pipe refused for a
        clash is tried again once the rest of the batch is in, as long as a round accepts
        something (an update waits behind an earlier one of the same id), and refused only then:
        a planner that puts several moved pipes back sends them in one burst, and one of them may
        clash only with where another still is. Measured: a goal's undo had pipe-13 refused for
        new-4's moved route, which the next update of the burst put back. The pipes still refused
        then are registered together when they keep the gap where they all end up (`_clean_together`):
        a rip-up that swaps two pipes' room leaves each clashing with the other's old route
        (measured: a goal's four moved pipes refused, then 80 s of re-routing)."""
        answers: list[Answer] = []
        waiting = batch
        while True:
            deferred: list[ObstacleUpdate] = []
            for update in waiting:
                after = any(d.obstacle.id == update.obstacle.id for d in deferred)
                answer = None if after else self._apply(update, clash="defer")
                if answer is None:
                    deferred.append(update)
                else:
                    answer.version, answer.update = self.environment.version, update
                    answers.append(answer)
            if not deferred or len(deferred) == len(waiting):
                break
            waiting = deferred
        together = self._clean_together(deferred)
        for update in deferred:  # nothing more of the batch got in alone: together, or refused as they stand
            answer = self._apply(update, clash="checked" if together else "refuse")
            answer.version, answer.update = self.environment.version, update
            answers.append(answer)
        return answers

    def _clean_together(self, updates: list[ObstacleUpdate]) -> bool:
        """Whether the pipes of updates (one update each) keep the pipes gap from each other's new
        routes, from every other registered pipe and from the reserved port straights."""
        if len({update.obstacle.id for update in updates}) < len(updates) or len(updates) < 2:
            return False
        try:
            changes = [messages.change_from_msg(update) for update in updates]
            candidates = [RoutedPipe(change.id, *change.pipe) for change in changes if change.pipe is not None]
        except (SceneError, ValueError):
            return False  # refused one by one, each with its own reason
        if len(candidates) < len(updates):
            return False
        moving = {candidate.id for candidate in candidates}
        fixed = [pipe for pipe in self.environment.pipes() if pipe.id not in moving]
        fixed += self.environment.reserved_straights()
        return not any(clashing_pipes(candidate, [*fixed, *candidates], self.pipes_gap) for candidate in candidates)

    def _apply(self, update: ObstacleUpdate, clash: str = "refuse") -> Answer | None:
        """Apply one update: its answer, or None when clash is "defer" and it is a pipe that
        clashes; clash "checked": the batch's pipes were found clean together (`_clean_together`)."""
        env, obstacle = self.environment, update.obstacle
        # Never more than the id limit in a log line: rosout log messages thousands of characters
        # long stalled this node's publishers, so that whole bursts of events were lost (measured).
        shown = repr(messages.shown_id(obstacle.id))
        try:
            change = messages.change_from_msg(update)
            refusal = self._refusal(change, update.source)
            if refusal is not None and refusal.reason == EnvironmentEvent.PIPE_CLASH and clash != "refuse":
                if clash == "defer":
                    return None
                refusal = None
            if refusal is not None:
                self.get_logger().warning(f"refused {change.operation} {shown}: {refusal.message}")
                return refusal
            apply_change(env, change)
        except SceneError as error:
            self.get_logger().warning(f"rejected update of {shown}: {error}")
            return Answer(obstacle.id, False, message=str(error), reason=EnvironmentEvent.INVALID_UPDATE)
        except Exception as error:  # e.g. out of memory on absurd geometry: reject, stay up
            self.get_logger().error(f"rejected update of {shown}: {type(error).__name__}: {error}")
            return Answer(obstacle.id, False, reason=EnvironmentEvent.INVALID_UPDATE,
                          message=f"{TOPIC_UPDATES}: {shown}: could not be applied: {type(error).__name__}: {error}")
        if self.journal is not None:
            self.journal.record(change, env.version, env)
        self.get_logger().info(f"{change.operation} {shown}: version {env.version}")
        return Answer(obstacle.id, True)

    def _refusal(self, change: Change, source: str) -> Answer | None:
        """Why a pipe update may not be applied now, or None: a planner's pipe of a task another
        planner holds (NOT_OWNER), or a pipe that breaks the pipes gap to a pipe registered at this
        moment (PIPE_CLASH). Obstacle updates are never refused here."""
        task_id = task_of_pipe(change.id)
        holder = None if task_id is None else self.queue.holder(task_id)
        shown = messages.shown_id(change.id)
        if source and holder is not None and holder != source:
            return Answer(change.id, False, reason=EnvironmentEvent.NOT_OWNER,
                          message=f"{TOPIC_UPDATES}: {shown!r}: task {task_id!r} is held by planner {holder}, "
                                  f"not by {messages.shown_id(source)}")
        if change.pipe is None:
            return None
        centerline, diameter = change.pipe
        try:
            candidate = RoutedPipe(change.id, centerline, diameter)
        except ValueError as error:
            raise SceneError(TOPIC_UPDATES, f"{shown!r}.centerline", str(error)) from None
        clashes = clashing_pipes(candidate, [*self.environment.pipes(), *self.environment.reserved_straights()],
                                 self.pipes_gap)
        if not clashes:
            return None
        return Answer(change.id, False, reason=EnvironmentEvent.PIPE_CLASH,
                      clashing_ids=[clash.pipe_id for clash in clashes],
                      message=f"{TOPIC_UPDATES}: pipe {shown!r} clashes with registered pipes: "
                              + "; ".join(clash.describe() for clash in clashes))

    def _on_claim(self, request: ClaimTask.Request, response: ClaimTask.Response) -> ClaimTask.Response:
        """The layout queue's door: hand out the next task, or hand tasks over for a rip-up."""
        claim = self.queue.claim(request.planner, list(request.tasks), list(request.take))
        response.task_id, response.taken = claim.task_id, claim.taken
        response.remaining, response.message = claim.remaining, claim.message
        if claim.task_id or claim.taken:
            self.get_logger().info(f"layout queue: {request.planner} holds "
                                   f"{claim.task_id or ', '.join(claim.taken)} ({claim.remaining} left)")
            self.publish_queue()
        elif claim.message:
            self.get_logger().warning(f"layout queue: claim of {request.planner!r} refused: {claim.message}")
        return response

    def release_vanished(self) -> None:
        """Return to the queue the tasks of every holder missing from the graph for planner_timeout_s
        (a crashed or stopped planner: its registered pipes stay, a new holder moves them)."""
        present = {f"{namespace.rstrip('/')}/{name}" for name, namespace in self.get_node_names_and_namespaces()}
        now = time.monotonic()
        for planner in sorted(set(self.queue.holders.values())):
            if planner in present:
                self.missing_since.pop(planner, None)
            elif now - self.missing_since.setdefault(planner, now) >= self.planner_timeout_s:
                released = self.queue.release(planner)
                del self.missing_since[planner]
                self.get_logger().warning(f"layout queue: {planner} left the graph; {', '.join(released)} "
                                          "back in the queue")
                self.publish_queue()

    def publish_queue(self) -> None:
        """Latch who holds each task of the layout queue."""
        holders = self.queue.holders
        msg = LayoutQueueMsg(task_ids=list(holders), planners=list(holders.values()))
        msg.header.frame_id, msg.header.stamp = self.frame_id, self.get_clock().now().to_msg()
        self.queue_pub.publish(msg)

    def _apply_scenario(self, scenario_id: str) -> tuple[list[str], str]:
        """Apply a scene scenario as one change; (changed ids, "") or ([], why it was refused)."""
        try:
            changed = self.environment.apply_scenario(scenario_id)
        except SceneError as error:
            self.get_logger().warning(f"scenario {scenario_id!r} refused: {error}")
            return [], str(error)
        if self.journal is not None:
            scenario = self.environment.scene.scenario(scenario_id)
            first = self.environment.version - len(changed)
            for i, change in enumerate([Change("ADD", spec.id, obstacle=spec) for spec in scenario.add]
                                       + [Change("MODIFY", spec.id, obstacle=spec) for spec in scenario.modify]
                                       + [Change("REMOVE", i) for i in scenario.remove], start=1):
                self.journal.record(change, first + i, self.environment)
            self.journal.sync()
        event = EnvironmentEvent(version=self.environment.version, changed_ids=changed, accepted=True)
        event.header.frame_id, event.header.stamp = self.frame_id, self.get_clock().now().to_msg()
        self.event_pub.publish(event)
        return changed, ""

    def _on_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name == "scenario" and param.value:
                changed, reason = self._apply_scenario(param.value)
                if reason:
                    return SetParametersResult(successful=False, reason=reason)
                self.publish_state(changed)
            elif param.name in ("scene", "cell_size", "frame_id", "state_dir"):
                return SetParametersResult(successful=False, reason=f"{param.name} is read at start only")
        return SetParametersResult(successful=True)

    def _message(self, component_id: str, component, convert) -> Obstacle:
        """The message of an EC, converted again only when the EC changed (a change replaces the EC
        object): a state is published for every registered pipe, and converting the scene's meshes
        each time took 30 ms of it."""
        cached = self._messages.get(component_id)
        if cached is None or cached[0] is not component:
            cached = self._messages[component_id] = (component, convert(component))
        return cached[1]

    def publish_state(self, changed_ids: list[str] = ()) -> None:
        """Latch the obstacle set and one table per task diameter for the current version."""
        stamp = self.get_clock().now().to_msg()
        env = self.environment
        obstacles = [self._message(i, env.obstacle(i), lambda c: messages.obstacle_to_msg(c.id, c.mesh, c.attractive))
                     for i in env.obstacle_ids()]
        obstacles += [self._message(i, env.pipe(i), lambda c: messages.pipe_to_msg(c.id, c.centerline, c.diameter))
                      for i in env.pipe_ids()]
        for gone in set(self._messages) - {*env.obstacle_ids(), *env.pipe_ids()}:
            del self._messages[gone]
        self.obstacles_pub.publish(messages.obstacle_set_to_msg(env.version, obstacles, self.frame_id, stamp,
                                                                scene=env.scene.name, cell_size_mm=env.cell_size,
                                                                reserved_tasks=env.reserved_tasks()))
        for diameter in self.diameters:
            self.table_pub.publish(messages.table_to_msg(env.table(diameter), env.version, self.frame_id, stamp))
        if self.recording is not None:
            from slpr_env_server import recording

            recording.log_environment_version(self.recording, env, changed_ids)
            self.recording.flush(timeout_sec=5.0)


def main(args: list[str] | None = None) -> None:
    run_node("env_server", EnvServer, SingleThreadedExecutor, args)
