"""SLPR agent figures on a scene: batched env speed, PPO speed, per-task routing table, fine-tuning.

    PYTHONPATH=src/slpr_env_server:src/slpr_planner .venv/bin/python benchmarks/bench_agent.py \
        [--scene configs/scenes/engine-default.yaml] [--seeds 0 1 2] [--config configs/slpr.yaml]
        [--tasks pipe-1 pipe-2 ...] [--episodes 5000] [--skip-tasks] [--skip-finetune]

Prints steps/s of the batched environment with random actions at 64 parallel episodes, then for
every task and seed: success (table and exact verdicts), raw and polished length, violation
points, mean potential, free control points, training time, steps/s and episodes/s; then the
fine-tuning of the task of each scenario (train on the unchanged scene, apply the scenario,
100 episodes from the model).
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time
from pathlib import Path

import numpy as np

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.rl.agent import train_route
from slpr_planner.rl.batched_env import BatchedRoutingEnv, RoutingTask
from slpr_planner.rl.config import load_config
from slpr_planner.rl.polish import polish_route

ROOT = Path(__file__).resolve().parents[1]


def env_speed(environment, task, num_envs: int = 64, steps: int = 500) -> float:
    env = BatchedRoutingEnv(environment.table(task.diameter), environment.layout,
                            [RoutingTask.from_spec(task)], num_envs)
    env.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, num_envs, 4))
    started = time.perf_counter()
    for a in actions:
        result = env.step(a)
        ended = result.terminated | result.truncated
        if ended.any():
            env.reset(ended)
    return steps * num_envs / (time.perf_counter() - started)


def route_task(environment, task, config, seed: int, episodes: int) -> dict:
    result = train_route(environment, task, config, seed, episodes)
    row = {"task": task.id, "seed": seed, "train_s": result.train_time_s,
           "steps_per_s": result.steps_per_s, "episodes_per_s": result.episodes / result.train_time_s}
    route = result.chosen
    if route is not None and route.success and config.polish.enabled:
        route = polish_route(environment, task, *result.chosen_free, config.polish, config.env).route
    if route is None:
        row.update(success=False, length=float("nan"), raw=float("nan"), violations=-1,
                   potential=float("nan"), points=0, exact=False)
    else:
        m = route.metrics
        row.update(success=route.success, length=m.length, raw=m.raw_length or m.length,
                   violations=m.violation_points, potential=m.mean_potential,
                   points=m.control_points, exact=m.exact_verdict)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "configs/scenes/engine-default.yaml"))
    parser.add_argument("--config", default=str(ROOT / "configs/slpr.yaml"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="*", default=None, help="default: every 19 mm task")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--skip-tasks", action="store_true")
    parser.add_argument("--skip-finetune", action="store_true")
    args = parser.parse_args()

    scene = load_scene(args.scene)
    config = load_config(args.config)
    episodes = config.episodes if args.episodes is None else args.episodes
    environment = EngineEnvironment.from_scene(scene)
    tasks = [scene.task(t) for t in args.tasks] if args.tasks else \
        [t for t in scene.tasks if t.diameter == 19.0]
    print(f"scene {scene.name}, config {args.config}, {episodes} episodes")
    print(f"batched env, random actions, 64 episodes: {env_speed(environment, tasks[0]):,.0f} steps/s")

    if not args.skip_tasks:
        print(f"{'task':8} {'seed':>4} {'ok':>3} {'exact':>5} {'length':>8} {'raw':>8} {'viol':>4} "
              f"{'pot':>6} {'pts':>3} {'time s':>6} {'steps/s':>7} {'ep/s':>5}")
        rows = []
        for task in tasks:
            for seed in args.seeds:
                r = route_task(environment, task, config, seed, episodes)
                rows.append(r)
                print(f"{r['task']:8} {r['seed']:>4} {int(r['success']):>3} {int(r['exact']):>5} "
                      f"{r['length']:8.1f} {r['raw']:8.1f} {r['violations']:>4} "
                      f"{r['potential']:6.3f} {r['points']:>3} {r['train_s']:6.1f} "
                      f"{r['steps_per_s']:7.0f} {r['episodes_per_s']:5.0f}", flush=True)
        ok = [r for r in rows if r["success"]]
        print(f"success {len(ok)}/{len(rows)}; median train time "
              f"{statistics.median(r['train_s'] for r in rows):.1f} s; mean control points "
              f"{np.mean([r['points'] for r in ok]) if ok else float('nan'):.1f}; mean length "
              f"{np.mean([r['length'] for r in ok]) if ok else float('nan'):.1f} mm")

    if not args.skip_finetune:
        for scenario in scene.scenarios:
            task = scene.task(scenario.task)
            base = train_route(environment, task, config, args.seeds[0], episodes)
            changed = copy.deepcopy(environment)
            changed.apply_scenario(scenario.id)
            for label, n, init in (("old policy", 0, base.checkpoint), ("fine-tune", 100, base.checkpoint),
                                   ("scratch", episodes, None)):
                r = train_route(changed, task, config, args.seeds[0], n, init_from=init)
                route = r.chosen
                print(f"scenario {scenario.id} ({task.id}) {label:10}: {n:5} episodes "
                      f"{r.train_time_s:5.1f} s, success {bool(route and route.success)}, "
                      f"length {route.metrics.length if route else float('nan'):.1f}, "
                      f"violations {route.metrics.violation_points if route else -1}", flush=True)


if __name__ == "__main__":
    main()
