"""The main job (`slpr demo`): the real service on a scene, driven the way a user drives it.

Starts env_server and planner as separate processes on an isolated ROS domain, waits until the
planner has routed every task as one layout and the env_server holds each valid route's pipe,
publishes each scenario of the scene as ObstacleUpdate messages (as a user would), waits until
the layout has settled again on the new environment, and writes a results table (per task and
environment version: length, samples in the table's conservative zones (no verdict: a route
tightened towards the true gap has some), control points, bend radius, closest other pipe, the
rules a route breaks, time, success as judged by the planner's one validity check), with one line
per version: how many routes are valid and the closest pair of pipes against the scene's pipes
gap. The closest other pipe of each route and the closest pair are measured here from the
published centrelines of that version's layout.
"""

from __future__ import annotations

import csv
import os
import random
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from slpr_msgs.msg import EnvironmentEvent, Obstacle, ObstacleSet, ObstacleUpdate, PipeRoute

from slpr_env_server.discovery import use_discovery_profile
from slpr_env_server.messages import scenario_updates
from slpr_env_server.pipes import PIPE_PREFIX
from slpr_env_server.scene import load_scene
from slpr_planner.error_codes import ErrorCode
from slpr_planner.layout import axis_clearances
from slpr_planner.messages import route_recency
from slpr_planner.nurbs import NurbsCurve

MM_PER_M = 1000.0
DEMO_FALLBACK = "ompl-bitstar"  # a pipe slpr cannot route is routed by BIT* (the results table names it)
ON_ROUTE_MM = 0.5  # a registered pipe lies on its route: every centreline point this close to the route's path


@dataclass
class RouteRow:
    stage: str
    version: int
    task: str
    success: bool
    length_mm: float
    violations: int
    control_points: int
    min_clearance_mm: float
    min_bend_radius_d: float  # inf when straight
    closest_pipe: str  # empty when no other pipe is registered
    closest_pipe_mm: float  # wall to wall; NaN when none
    failed_rules: str  # comma-separated; empty when valid
    planning_s: float
    wall_s: float
    message: str
    error_code: str  # the ErrorCode name PipeRoute carries; NONE when valid


class DemoClient:
    """The user's side of the graph: listens to routes and events, publishes obstacle updates."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        use_discovery_profile()  # before its own participant and the nodes it starts
        rclpy.init(context=self.context)
        self.node = Node("slpr_demo", context=self.context)
        latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.routes: dict[str, PipeRoute] = {}
        self.events: list[EnvironmentEvent] = []
        self.state: ObstacleSet | None = None
        self.node.create_subscription(PipeRoute, "/slpr/routes", self._on_route, latched)
        self.node.create_subscription(ObstacleSet, "/slpr/obstacles", self._on_state, QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.node.create_subscription(EnvironmentEvent, "/slpr/environment_events", lambda m: self.events.append(m), 100)
        self.updates = self.node.create_publisher(ObstacleUpdate, "/slpr/obstacle_updates", 100)
        self.arrival: dict[tuple[str, int], float] = {}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_route(self, msg: PipeRoute) -> None:
        known = self.routes.get(msg.task_id)
        if known is None or route_recency(msg) >= route_recency(known):
            self.routes[msg.task_id] = msg
        self.arrival.setdefault((msg.task_id, msg.environment_version), time.monotonic())

    def _on_state(self, msg: ObstacleSet) -> None:
        self.state = msg

    def settled(self, tasks: list[str]) -> bool:
        """Every task's route published for the env_server's newest state, which holds the pipe of
        each valid route, along that route, and none of the others."""
        if self.state is None or any(t not in self.routes for t in tasks):
            return False
        pipes = {o.id: o for o in self.state.obstacles if o.geometry == Obstacle.PIPE}
        for task in tasks:
            route, pipe = self.routes[task], pipes.get(f"pipe:{task}")
            if route.environment_version != self.state.version or (pipe is None) == route.success:
                return False
            if pipe is not None and not _on_route(pipe, route):
                return False
        return True

    def spin_until(self, done, timeout_s: float, what: str, children: list[subprocess.Popen]) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            for child in children:
                if child.poll() is not None:
                    raise RuntimeError(f"{Path(child.args[0]).name} exited with code {child.returncode} while "
                                       f"waiting for {what}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.1)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _xyz_mm(points) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in points], dtype=float).reshape(-1, 3) * MM_PER_M


def _on_route(pipe: Obstacle, route: PipeRoute) -> bool:
    """Whether every point of a registered pipe's centreline lies on the route's path (polyline)."""
    path = _xyz_mm([pose.pose.position for pose in route.path.poses])
    points = _xyz_mm(pipe.centerline)
    if len(path) < 2 or len(points) == 0:
        return False
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("nmk,mk->nm", points[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("mk,mk->m", ab, ab), 1e-12), 0.0, 1.0)
    distance = np.linalg.norm(points[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)
    return bool(distance.max() <= ON_ROUTE_MM)


def _start(executable: str, params: dict[str, object], log: Path, node_name: str = "") -> subprocess.Popen:
    args = [str(Path(sys.prefix) / "bin" / executable), "--ros-args"]
    if node_name:
        args += ["-r", f"__node:={node_name}"]
    for name, value in params.items():
        args += ["-p", f"{name}:={value}"]
    return subprocess.Popen(args, stdout=log.open("w"), stderr=subprocess.STDOUT, env=dict(os.environ))


def start_planners(count: int, params: dict[str, object], out_dir: Path, *, recordings: bool = True
                   ) -> list[subprocess.Popen]:
    """`count` planner processes routing one layout: one planner alone routes it itself; several take
    its tasks from the env_server's layout queue (named planner_1 ... planner_N; only planner_1
    serves the RoutePipe action). Each logs to out_dir/<name>.log and records to <name>.rrd."""
    if count == 1:
        names, extra = ["planner"], [{}]
    else:
        names = [f"planner_{i}" for i in range(1, count + 1)]
        extra = [{"layout_queue": "true", "serve_goals": "true" if i == 0 else "false"} for i in range(count)]
    return [_start("planner", params | more | ({"rrd": out_dir / f"{name}.rrd"} if recordings else {}),
                   out_dir / f"{name}.log", node_name="" if count == 1 else name)
            for name, more in zip(names, extra)]


def _isolated_domain() -> None:
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 101)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def _stop(children: list[subprocess.Popen]) -> None:
    for child in children:
        child.terminate()
    for child in children:
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.kill()


@dataclass
class LayoutRun:
    """One layout routed through the running service: wall time (s) from starting the nodes to every
    route published for the env_server's final state (which holds each valid route's pipe), the
    routes and that state."""

    planners: int
    wall_s: float
    routes: dict[str, PipeRoute]
    state: ObstacleSet


def run_layout(scene_path: Path, out_dir: Path, *, planners: int = 1, planner_params: dict[str, object] | None = None,
               timeout_s: float = 1800.0) -> LayoutRun:
    """Start env_server and `planners` planner processes on an isolated domain, route every task of
    the scene as one layout (route_on_start) and return it once settled; logs in out_dir."""
    scene = load_scene(scene_path)
    task_ids = [t.id for t in scene.tasks]
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    _isolated_domain()
    started = time.monotonic()
    children = [_start("env_server", {"scene": scene_path}, out_dir / "env_server.log")]
    params = {"scene": scene_path, "route_on_start": "true", "model_dir": out_dir / "models"} | (planner_params or {})
    client = DemoClient()
    try:
        children += start_planners(planners, params, out_dir, recordings=False)
        client.spin_until(lambda: client.settled(task_ids), timeout_s, f"the layout of {planners} planner(s)",
                          children)
        return LayoutRun(planners, time.monotonic() - started, dict(client.routes), client.state)
    finally:
        client.close()
        _stop(children)


def _rows(client: DemoClient, stage: str, version: int, tasks: list[str], since: float,
          clearances: dict[tuple[str, str], float]) -> list[RouteRow]:
    """The stage's row of each task; its closest other pipe from `clearances` (`pipe_clearances`
    of the stage's routes), not the route message's, which was measured when the route was judged
    and misses a neighbour routed after it (pipe-9 of the default scene, after new-obstacle: 394 mm
    from pipe-1 as judged, 39 mm from pipe-13 re-routed next)."""
    rows = []
    for task in tasks:
        msg = client.routes[task]
        wall = client.arrival.get((task, version), since) - since
        closest, clearance = closest_other(task, clearances)
        rows.append(RouteRow(stage, version, task, msg.success, msg.length * MM_PER_M, msg.violation_points,
                             max(len(msg.control_points) - 6, 0), msg.min_clearance * MM_PER_M,
                             msg.min_bend_radius_d, closest, clearance,
                             ", ".join(msg.failed_rules), msg.planning_time, wall, msg.message,
                             ErrorCode(msg.error_code).name))
    return rows


def _bend(row: RouteRow) -> str:
    if np.isnan(row.min_bend_radius_d):
        return "-"
    return "straight" if np.isinf(row.min_bend_radius_d) else f"{row.min_bend_radius_d:.2f}"


def _failed(row: RouteRow) -> str:
    """The rules a failed route breaks; for a search that ended without a route, its error code."""
    if row.success or row.failed_rules:
        return row.failed_rules
    return row.error_code


def _closest(row: RouteRow) -> str:
    return "-" if not row.closest_pipe or not np.isfinite(row.closest_pipe_mm) else \
        f"{row.closest_pipe_mm:.1f} ({row.closest_pipe})"


def _axis_mm(route: PipeRoute, step_mm: float = 1.0) -> np.ndarray:
    """The published NURBS centreline sampled every step_mm (mm)."""
    curve = NurbsCurve(route.degree, list(route.knots), _xyz_mm(route.control_points), list(route.weights))
    return curve.sample_by_arc_length(step_mm)


def pipe_clearances(routes: list[PipeRoute]) -> dict[tuple[str, str], float]:
    """Wall-to-wall clearance (mm) of every pair of valid routes (task ids in the order given),
    measured here from the published centrelines (1 mm samples; `layout.axis_clearances`)."""
    return axis_clearances({r.task_id: (_axis_mm(r), r.diameter * MM_PER_M) for r in routes if r.success})


def closest_other(task: str, clearances: dict[tuple[str, str], float]) -> tuple[str, float]:
    """(task id, mm) of the pipe nearest task's among the pairs of `pipe_clearances`; ("", NaN)
    when task has no valid route or no other pipe has one."""
    mine = {(b if a == task else a): gap for (a, b), gap in clearances.items() if task in (a, b)}
    if not mine:
        return "", float("nan")
    closest = min(mine, key=mine.get)
    return closest, mine[closest]


def layout_summary(stage: str, version: int, routes: list[PipeRoute], gap_mm: float,
                   clearances: dict[tuple[str, str], float] | None = None) -> str:
    """One line per environment version: valid routes, and the closest pair of valid pipes
    (clearances: `pipe_clearances` of routes, when already measured), against the pipes gap."""
    valid = [r for r in routes if r.success]
    clearances = pipe_clearances(routes) if clearances is None else clearances
    pair = "no two valid pipes"
    if clearances:
        (first, second), clearance = min(clearances.items(), key=lambda item: item[1])
        pair = (f"closest pipes {first} x {second} {clearance:.1f} mm apart "
                f"({'holds' if clearance >= gap_mm - 0.1 else 'BREAKS'} the {gap_mm:g} mm pipes gap)")
    return f"- {stage} (v{version}): {len(valid)}/{len(routes)} routes valid; {pair}"


def format_table(rows: list[RouteRow]) -> str:
    head = "| stage | env version | task | success | length (mm) | table-zone samples | free control points | " \
           "min clearance (mm) | min bend radius / D | closest other pipe (mm) | failed rule | planning (s) | " \
           "published after (s) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    body = "".join(
        f"| {r.stage} | {r.version} | {r.task} | {'yes' if r.success else 'NO: ' + r.message[:60]} | "
        f"{r.length_mm:.1f} | {r.violations} | {r.control_points} | {r.min_clearance_mm:.1f} | "
        f"{_bend(r)} | {_closest(r)} | {_failed(r)} | {r.planning_s:.1f} | {r.wall_s:.1f} |\n"
        for r in rows)
    return head + body


def run_demo(scene_path: Path, out_dir: Path, tasks: list[str] | None = None, episodes: int = 0,
             finetune_episodes: int = 100, timeout_s: float = 1800.0, log=print, planners: int = 1,
             engine_model: Path | None = None) -> list[RouteRow]:
    """Run the whole service on a scene with `planners` planner processes (start_planners), routing
    with `engine_model` (an `slpr pretrain` directory) when given; returns (and writes) the results
    table."""
    scene = load_scene(scene_path)
    task_ids = tasks or [t.id for t in scene.tasks]
    for task_id in task_ids:
        scene.task(task_id)
    if out_dir.exists():
        shutil.rmtree(out_dir)  # a re-run starts clean: fresh models, fresh recordings
    out_dir.mkdir(parents=True)
    _isolated_domain()
    env_server = _start("env_server", {"scene": scene_path, "rrd": out_dir / "env_server.rrd"},
                        out_dir / "env_server.log")
    params: dict[str, object] = {
        "scene": scene_path, "route_on_start": "true", "model_dir": out_dir / "models", "episodes": episodes,
        "finetune_episodes": finetune_episodes, "tasks": "[" + ",".join(task_ids) + "]",
        "fallback_method": DEMO_FALLBACK}
    if engine_model is not None:
        params["slpr.engine_model"] = Path(engine_model).resolve()
    children = [env_server, *start_planners(planners, params, out_dir)]
    client = DemoClient()
    rows: list[RouteRow] = []
    summaries: list[str] = []
    gap_mm = max((r.gap for r in scene.rules if r.target == "pipes" and r.kind == "repulsive"), default=0.0)

    def record(stage: str, version: int, since: float) -> None:
        routes = [client.routes[t] for t in task_ids]
        clearances = pipe_clearances(routes)
        stage_rows = _rows(client, stage, version, task_ids, since, clearances)
        rows.extend(stage_rows)
        summaries.append(layout_summary(stage, version, routes, gap_mm, clearances))
        log(format_table(stage_rows) + "\n" + summaries[-1] + "\n")
    try:
        started = time.monotonic()
        log(f"routing {len(task_ids)} tasks of {scene.name} (logs in {out_dir})")
        client.spin_until(lambda: client.settled(task_ids), timeout_s, "the first layout", children)
        record("initial", client.state.version, started)
        for scenario in scene.scenarios:
            updates = scenario_updates(scene, scenario.id)
            seen = len(client.events)
            started = time.monotonic()
            log(f"scenario {scenario.id}: publishing {len(updates)} obstacle update(s)")
            for update in updates:
                update.header.stamp = client.node.get_clock().now().to_msg()
                client.updates.publish(update)

            def answers() -> list[EnvironmentEvent]:  # not the planner's own pipe registrations
                return [e for e in client.events[seen:]
                        if not any(i.startswith(PIPE_PREFIX) for i in e.changed_ids)][:len(updates)]

            client.spin_until(lambda: len(answers()) >= len(updates), 120.0,
                              f"the env_server's answer to {scenario.id}", children)
            for event in answers():
                if not event.accepted:
                    raise RuntimeError(f"env_server rejected {scenario.id}: {event.message}")
            changed = max(e.version for e in answers())
            client.spin_until(lambda: client.state.version >= changed and client.settled(task_ids),
                              timeout_s, f"the layout after environment version {changed}", children)
            record(scenario.id, client.state.version, started)
    finally:
        client.close()
        _stop(children)
        # Whatever was measured is written, also when a wait failed.
        (out_dir / "results.md").write_text(format_table(rows) + "\n" + "".join(f"{line}\n" for line in summaries))
        with (out_dir / "results.csv").open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(RouteRow.__dataclass_fields__)
            writer.writerows([list(vars(r).values()) for r in rows])
        log(f"results: {out_dir / 'results.md'}, {out_dir / 'results.csv'}")
    log(f"recording: {out_dir / 'planner.rrd'} (open with: rerun {out_dir / 'planner.rrd'})")
    return rows
