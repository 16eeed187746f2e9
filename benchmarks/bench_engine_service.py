"""Goal to published valid route through the running service, with an engine model (issue 12).

    .venv/bin/python benchmarks/bench_engine_service.py --model DIR [--scene FILE] [--random N]

Starts env_server and a planner (`slpr.engine_model:=DIR`) as separate processes on an isolated
ROS domain, then sends RoutePipe goals one after another, as a user's tool would: the scene's
tasks (never trained on) and --random fresh random tasks of the same engine. Each goal's time is
measured here, from sending the goal to its result (the route published and, when valid, its
pipe registered with the env_server, so later goals route round it). The first goal also loads
torch and the model and is reported apart. Prints per goal: valid, wall time, the planner's own
planning time (PipeRoute.planning_time, the route JSON's metrics.time_s), length; then median
and p95 of the warm goals and the valid share.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.action import ActionClient
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from slpr_msgs.action import RoutePipe

from slpr_env_server.discovery import use_discovery_profile
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.demo import _isolated_domain, _start, _stop
from slpr_planner.messages import task_to_msg

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "engine-default.yaml"
RANDOM_SEED = 424_242  # a sampler seed pretraining never uses


def _spin(executor, future, timeout_s: float, children) -> bool:
    deadline = time.monotonic() + timeout_s
    while not future.done() and time.monotonic() < deadline:
        for child in children:
            if child.poll() is not None:
                raise RuntimeError(f"{child.args[0]} exited with code {child.returncode}")
        executor.spin_once(timeout_sec=0.01)
    return future.done()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="engine model directory (slpr pretrain)")
    parser.add_argument("--scene", default=str(DEFAULT_SCENE))
    parser.add_argument("--random", type=int, default=10, help="fresh random tasks (default 10)")
    args = parser.parse_args()

    from slpr_planner.rl.task_sampler import TaskSampler

    scene = load_scene(args.scene)
    environment = EngineEnvironment.from_scene(scene)
    tasks = list(scene.tasks)
    sampler = TaskSampler(environment, 19.0, np.random.default_rng(RANDOM_SEED))
    tasks += sampler.sample(args.random, "new")

    _isolated_domain()
    use_discovery_profile()  # the nodes' own discovery settings, for this process and the nodes
    out = Path(tempfile.mkdtemp(prefix="bench-engine-service-"))
    children = [_start("env_server", {"scene": args.scene, "state_dir": out / "state"},
                       out / "env_server.log"),
                _start("planner", {"scene": args.scene, "method": "slpr", "model_dir": out / "models",
                                   "slpr.engine_model": str(Path(args.model).resolve())},
                       out / "planner.log")]
    rclpy.init()
    node = Node("bench_engine_service")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    client = ActionClient(node, RoutePipe, "/slpr/route_pipe")
    rows = []
    try:
        if not client.wait_for_server(timeout_sec=120.0):
            raise TimeoutError("the planner's action server never came up")
        print(f"{'goal':10s} {'route':>6s} {'wall s':>7s} {'plan s':>7s} {'length':>7s}")
        for task in tasks:
            started = time.perf_counter()
            sent = client.send_goal_async(RoutePipe.Goal(task=task_to_msg(task)))
            if not _spin(executor, sent, 60.0, children) or not sent.result().accepted:
                raise RuntimeError(f"goal {task.id} was not accepted")
            result = sent.result().get_result_async()
            if not _spin(executor, result, 600.0, children):
                raise TimeoutError(f"goal {task.id} got no result in 600 s")
            wall = time.perf_counter() - started
            route = result.result().result.route
            rows.append((task.id, route.success, wall, route.planning_time, route.length * 1000.0))
            print(f"{task.id:10s} {'valid' if route.success else 'FAIL':>6s} {wall:7.2f} "
                  f"{route.planning_time:7.2f} {route.length * 1000.0:7.0f}"
                  + ("" if route.success else f"  {route.message[:80]}"), flush=True)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        _stop(children)
    warm = [r for r in rows[1:] if r[1]]
    walls = np.array([r[2] for r in warm])
    print(f"\n{len(rows)} goals (first, cold: {rows[0][2]:.2f} s): valid {np.mean([r[1] for r in rows]):.0%}")
    if walls.size:
        print(f"goal to published valid route (warm): median {np.median(walls):.2f} s, "
              f"p95 {np.percentile(walls, 95):.2f} s; planner's planning time median "
              f"{np.median([r[3] for r in warm]):.2f} s")
    print(f"node logs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
