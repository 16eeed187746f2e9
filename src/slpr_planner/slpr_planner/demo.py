"""The main job (`slpr demo`): the real service on a scene, driven the way a user drives it.

Starts env_server and planner as separate processes on an isolated ROS domain, waits for every
task's route, publishes each scenario of the scene as ObstacleUpdate messages (as a user would),
waits until every route is republished for the new environment version, and writes a results
table (per task and environment version: length, violations, control points, time, success).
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

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from slpr_msgs.msg import EnvironmentEvent, ObstacleUpdate, PipeRoute

from slpr_env_server.messages import scenario_updates
from slpr_env_server.scene import load_scene

MM_PER_M = 1000.0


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
    planning_s: float
    wall_s: float
    message: str


class DemoClient:
    """The user's side of the graph: listens to routes and events, publishes obstacle updates."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node("slpr_demo", context=self.context)
        latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.routes: dict[str, PipeRoute] = {}
        self.events: list[EnvironmentEvent] = []
        self.node.create_subscription(PipeRoute, "/slpr/routes", self._on_route, latched)
        self.node.create_subscription(EnvironmentEvent, "/slpr/environment_events", lambda m: self.events.append(m), 100)
        self.updates = self.node.create_publisher(ObstacleUpdate, "/slpr/obstacle_updates", 100)
        self.arrival: dict[tuple[str, int], float] = {}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_route(self, msg: PipeRoute) -> None:
        self.routes[msg.task_id] = msg
        self.arrival.setdefault((msg.task_id, msg.environment_version), time.monotonic())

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


def _start(executable: str, params: dict[str, object], log: Path) -> subprocess.Popen:
    args = [str(Path(sys.prefix) / "bin" / executable), "--ros-args"]
    for name, value in params.items():
        args += ["-p", f"{name}:={value}"]
    return subprocess.Popen(args, stdout=log.open("w"), stderr=subprocess.STDOUT, env=dict(os.environ))


def _rows(client: DemoClient, stage: str, version: int, tasks: list[str], since: float) -> list[RouteRow]:
    rows = []
    for task in tasks:
        msg = client.routes[task]
        wall = client.arrival.get((task, version), since) - since
        rows.append(RouteRow(stage, version, task, msg.success, msg.length * MM_PER_M, msg.violation_points,
                             max(len(msg.control_points) - 6, 0), msg.min_clearance * MM_PER_M, msg.planning_time,
                             wall, msg.message))
    return rows


def format_table(rows: list[RouteRow]) -> str:
    head = "| stage | env version | task | success | length (mm) | violations | free control points | " \
           "min clearance (mm) | planning (s) | published after (s) |\n|---|---|---|---|---|---|---|---|---|---|\n"
    body = "".join(
        f"| {r.stage} | {r.version} | {r.task} | {'yes' if r.success else 'NO: ' + r.message[:60]} | "
        f"{r.length_mm:.1f} | {r.violations} | {r.control_points} | {r.min_clearance_mm:.1f} | {r.planning_s:.1f} | "
        f"{r.wall_s:.1f} |\n"
        for r in rows)
    return head + body


def run_demo(scene_path: Path, out_dir: Path, tasks: list[str] | None = None, episodes: int = 0,
             finetune_episodes: int = 100, timeout_s: float = 1800.0, log=print) -> list[RouteRow]:
    """Run the whole service on a scene; returns (and writes) the results table."""
    scene = load_scene(scene_path)
    task_ids = tasks or [t.id for t in scene.tasks]
    for task_id in task_ids:
        scene.task(task_id)
    if out_dir.exists():
        shutil.rmtree(out_dir)  # a re-run starts clean: fresh models, fresh recordings
    out_dir.mkdir(parents=True)
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 101)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env_server = _start("env_server", {"scene": scene_path, "rrd": out_dir / "env_server.rrd"},
                        out_dir / "env_server.log")
    planner = _start("planner", {"scene": scene_path, "route_on_start": "true", "model_dir": out_dir / "models",
                                 "rrd": out_dir / "planner.rrd", "episodes": episodes,
                                 "finetune_episodes": finetune_episodes, "tasks": "[" + ",".join(task_ids) + "]"},
                     out_dir / "planner.log")
    children = [env_server, planner]
    client = DemoClient()
    rows: list[RouteRow] = []
    try:
        started = time.monotonic()
        log(f"routing {len(task_ids)} tasks of {scene.name} (logs in {out_dir})")
        client.spin_until(lambda: all(t in client.routes for t in task_ids), timeout_s, "the first routes", children)
        rows += _rows(client, "initial", 0, task_ids, started)
        log(format_table(rows))
        version = 0
        for scenario in scene.scenarios:
            updates = scenario_updates(scene, scenario.id)
            seen = len(client.events)
            started = time.monotonic()
            log(f"scenario {scenario.id}: publishing {len(updates)} obstacle update(s)")
            for update in updates:
                update.header.stamp = client.node.get_clock().now().to_msg()
                client.updates.publish(update)
            client.spin_until(lambda: len(client.events) >= seen + len(updates), 120.0,
                              f"the env_server's answer to {scenario.id}", children)
            answers = client.events[seen:seen + len(updates)]
            for event in answers:
                if not event.accepted:
                    raise RuntimeError(f"env_server rejected {scenario.id}: {event.message}")
            version = max(e.version for e in answers)
            client.spin_until(lambda: all(client.routes[t].environment_version >= version for t in task_ids),
                              timeout_s, f"routes for environment version {version}", children)
            stage_rows = _rows(client, scenario.id, version, task_ids, started)
            rows += stage_rows
            log(format_table(stage_rows))
    finally:
        client.close()
        for child in children:
            child.terminate()
        for child in children:
            try:
                child.wait(timeout=20)
            except subprocess.TimeoutExpired:
                child.kill()
        # Whatever was measured is written, also when a wait failed.
        (out_dir / "results.md").write_text(format_table(rows))
        with (out_dir / "results.csv").open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(RouteRow.__dataclass_fields__)
            writer.writerows([list(vars(r).values()) for r in rows])
        log(f"results: {out_dir / 'results.md'}, {out_dir / 'results.csv'}")
    log(f"recording: {out_dir / 'planner.rrd'} (open with: rerun {out_dir / 'planner.rrd'})")
    return rows
