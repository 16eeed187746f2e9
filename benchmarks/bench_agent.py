"""SLPR agent figures on a scene, as markdown tables: env and PPO speed, per-task routing, paper
preset, fine-tuning after each scenario, and free-form vs bent pipes (Table 2 of the paper).

    .venv/bin/python benchmarks/bench_agent.py [--scene configs/scenes/engine-default.yaml]
        [--seeds 0 1 2] [--config configs/slpr.yaml] [--paper configs/slpr-paper.yaml]
        [--paper-seeds 0] [--tasks pipe-1 ...] [--episodes 5000] [--skip-tasks] [--skip-paper]
        [--skip-finetune] [--skip-table2] [--profile]

Per task and seed: success, table violation points and exact verdict of the polished route,
polished and raw length, mean potential, free control points, training wall and CPU time (the
machine may be shared: CPU time is this process's), PPO steps/s. Fine-tuning: train on the
unchanged scene, apply the scenario, then the old policy as is, 100 episodes from the model, and
retraining from scratch. Table 2: the free-form (slpr) route vs the bent pipe (method bent) of
every 27 mm task. --profile prints a pyinstrument profile of the batched env step.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.planners import get_planner, run_planner
from slpr_planner.rl.agent import train_route
from slpr_planner.rl.batched_env import STATE_SIZE, BatchedRoutingEnv, RoutingTask
from slpr_planner.rl.config import load_config
from slpr_planner.polish import polish_route
from slpr_planner.rl.ppo import PPO, Trainer

ROOT = Path(__file__).resolve().parents[1]


def env_speed(environment, task, num_envs: int = 64, steps: int = 500) -> tuple[float, float]:
    """Random-action steps/s of the batched env at num_envs episodes: (wall, CPU)."""
    env = BatchedRoutingEnv(environment.table(task.diameter), environment.layout,
                            [RoutingTask.from_spec(task)], num_envs)
    env.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, num_envs, 4))
    wall, cpu = time.perf_counter(), time.process_time()
    for a in actions:
        result = env.step(a)
        ended = result.terminated | result.truncated
        if ended.any():
            env.reset(ended)
    return (steps * num_envs / (time.perf_counter() - wall),
            steps * num_envs / (time.process_time() - cpu))


def ppo_speed(environment, task, config, steps: int = 40_000) -> tuple[float, float]:
    """PPO steps/s including updates (rollouts + GAE + epochs), no route bookkeeping: (wall, CPU)."""
    torch.set_num_threads(config.ppo.torch_threads)
    env = BatchedRoutingEnv(environment.table(task.diameter), environment.layout,
                            [RoutingTask.from_spec(task)], config.ppo.num_envs, config.env, config.reward)
    trainer = Trainer(PPO(STATE_SIZE, 4, config.ppo, 0), env)
    wall, cpu = time.perf_counter(), time.process_time()
    trainer.run(lambda: trainer.steps >= steps, lambda result: None)
    return trainer.steps / (time.perf_counter() - wall), trainer.steps / (time.process_time() - cpu)


def profile_env(environment, task) -> None:
    from pyinstrument import Profiler

    profiler = Profiler(interval=0.0005)
    profiler.start()
    env_speed(environment, task)
    profiler.stop()
    print("```\n" + profiler.output_text(unicode=False, color=False) + "```")


def route_task(environment, task, config, seed: int, episodes: int) -> dict:
    cpu = time.process_time()
    result = train_route(environment, task, config, seed, episodes)
    cpu = time.process_time() - cpu
    row = {"task": task.id, "seed": seed, "train_s": result.train_time_s, "cpu_s": cpu,
           "steps_per_s": result.steps_per_s}
    route = result.chosen
    started = time.perf_counter()
    if route is not None and route.success and config.polish.enabled:
        route = polish_route(environment, task, *result.chosen_free, config.polish, config.env).route
    row["polish_s"] = time.perf_counter() - started
    if route is None:
        row.update(success=False, length=float("nan"), raw=float("nan"), violations=-1,
                   potential=float("nan"), points=0, exact=False)
    else:
        m = route.metrics
        row.update(success=route.success, length=m.length, raw=m.raw_length or m.length,
                   violations=m.violation_points, potential=m.mean_potential,
                   points=m.control_points, exact=m.exact_verdict)
    return row


def task_table(environment, tasks, config, seeds, episodes, label: str) -> list[dict]:
    print(f"\n### {label}\n")
    print("| task | seed | success | violations (table) | exact check | length (mm) | raw length (mm) "
          "| mean potential | free control points | train (s) | train CPU (s) | polish (s) | PPO steps/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for task in tasks:
        for seed in seeds:
            r = route_task(environment, task, config, seed, episodes)
            rows.append(r)
            print(f"| {r['task']} | {r['seed']} | {'yes' if r['success'] else 'NO'} | {r['violations']} "
                  f"| {'pass' if r['exact'] else 'FAIL'} | {r['length']:.1f} | {r['raw']:.1f} "
                  f"| {r['potential']:.3f} | {r['points']} | {r['train_s']:.1f} | {r['cpu_s']:.1f} "
                  f"| {r['polish_s']:.1f} | {r['steps_per_s']:.0f} |", flush=True)
    ok = [r for r in rows if r["success"]]
    print(f"\nsuccess {len(ok)}/{len(rows)} (zero violations by table and exact check); "
          f"median train time {statistics.median(r['train_s'] for r in rows):.1f} s wall, "
          f"{statistics.median(r['cpu_s'] for r in rows):.1f} s CPU; mean free control points "
          f"{np.mean([r['points'] for r in ok]) if ok else float('nan'):.2f}; mean length "
          f"{np.mean([r['length'] for r in ok]) if ok else float('nan'):.1f} mm; median PPO "
          f"{statistics.median(r['steps_per_s'] for r in rows):.0f} steps/s", flush=True)
    return rows


def finetune_table(environment, scene, config, seed: int, episodes: int) -> None:
    print("\n### Fine-tuning after a design change (Section 5.4)\n")
    print("| scenario | task | run | episodes | train (s) | success | length (mm) | violations |")
    print("|---|---|---|---|---|---|---|---|")
    for scenario in scene.scenarios:
        task = scene.task(scenario.task)
        base = train_route(environment, task, config, seed, episodes)
        changed = copy.deepcopy(environment)
        changed.apply_scenario(scenario.id)
        for label, n, init in (("old policy", 0, base.checkpoint), ("fine-tuned", 100, base.checkpoint),
                               ("retrained", episodes, None)):
            r = train_route(changed, task, config, seed, n, init_from=init)
            route = r.chosen
            if route is not None and route.success and config.polish.enabled:
                route = polish_route(changed, task, *r.chosen_free, config.polish, config.env).route
            print(f"| {scenario.id} | {task.id} | {label} | {n} | {r.train_time_s:.1f} "
                  f"| {'yes' if route and route.success else 'NO'} "
                  f"| {route.metrics.length if route else float('nan'):.1f} "
                  f"| {route.metrics.violation_points if route else '-'} |", flush=True)


def bent_table(environment, scene, config, seed: int, episodes: int) -> None:
    print("\n### Free-form (slpr) vs bent pipe, 27 mm tasks (Table 2)\n")
    print("| task | method | success | length (mm) | mean potential | violations | free control points "
          "| min bend radius (mm) | time (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task in [t for t in scene.tasks if t.diameter == 27.0]:
        for method, settings in (("slpr", {"config": config, "seed": seed, "episodes": episodes}),
                                 ("bent", {})):
            route = run_planner(get_planner(method, **settings), task, environment)
            m = route.metrics
            if m is None:
                print(f"| {task.id} | {method} | NO: {route.message[:60]} | | | | | | |")
                continue
            print(f"| {task.id} | {method} | {'yes' if route.success else 'NO'} | {m.length:.1f} "
                  f"| {m.mean_potential:.3f} | {m.violation_points} | {m.control_points} "
                  f"| {m.min_bend_radius:.1f} | {m.time_s:.1f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "configs/scenes/engine-default.yaml"))
    parser.add_argument("--config", default=str(ROOT / "configs/slpr.yaml"))
    parser.add_argument("--paper", default=str(ROOT / "configs/slpr-paper.yaml"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--paper-seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--tasks", nargs="*", default=None, help="default: every 19 mm task")
    parser.add_argument("--episodes", type=int, default=None)
    for part in ("tasks", "paper", "finetune", "table2"):
        parser.add_argument(f"--skip-{part}", action="store_true")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()

    scene = load_scene(args.scene)
    config = load_config(args.config)
    episodes = config.episodes if args.episodes is None else args.episodes
    environment = EngineEnvironment.from_scene(scene)
    tasks = [scene.task(t) for t in args.tasks] if args.tasks else \
        [t for t in scene.tasks if t.diameter == 19.0]
    print(f"scene {scene.name}, config {args.config}, {episodes} episodes, "
          f"torch threads {config.ppo.torch_threads}\n")
    wall, cpu = env_speed(environment, tasks[0])
    print(f"- batched env, random actions, 64 episodes: {wall:,.0f} steps/s wall ({cpu:,.0f} per CPU second)")
    wall, cpu = ppo_speed(environment, tasks[0], config)
    print(f"- PPO incl. updates, {config.ppo.num_envs} episodes: {wall:,.0f} steps/s wall "
          f"({cpu:,.0f} per CPU second)", flush=True)
    if args.profile:
        profile_env(environment, tasks[0])
    if not args.skip_tasks:
        task_table(environment, tasks, config, args.seeds, episodes, f"Shipped defaults ({args.config})")
    if not args.skip_paper:
        paper = load_config(args.paper)
        task_table(environment, tasks, paper, args.paper_seeds,
                   paper.episodes if args.episodes is None else args.episodes,
                   f"Paper preset ({args.paper})")
    if not args.skip_finetune:
        finetune_table(environment, scene, config, args.seeds[0], episodes)
    if not args.skip_table2:
        bent_table(environment, scene, config, args.seeds[0], episodes)


if __name__ == "__main__":
    main()
