"""Engine-model figures (issue 12): new tasks of an engine routed with one pretrained policy,
against per-pipe training and OMPL BIT* on the same tasks, every route judged by the one validity
check (rules on for all).

    .venv/bin/python benchmarks/bench_engine.py [--scene FILE] [--model DIR | --pretrain-min N]
        [--random N] [--rollouts K] [--per-pipe] [--ompl] [--out FILE.csv]

Tasks: the scene's own (kept out of pretraining) and --random fresh random tasks of the same
engine (a sampler seed the pretraining never used). Per task it prints the engine route's
planning time (`metrics.time_s`: rollouts, exact checks, polish, and the fine-tune when no
rollout was valid), whether it needed the fine-tune, its length and bend radius; with --ompl,
BIT* given the same search budget (at least 1 s; its wall time, fit and polish included, is
printed beside); with --per-pipe, slpr trained for that task
alone (the default config). Then median / p95 time, the valid shares, and the length ratios.
"""
from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.planners import get_planner, run_planner

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "engine-default.yaml"
RANDOM_SEED = 777_777  # not a seed pretrain uses for its pool or held-out tasks
TIE_MM = 0.5  # BIT* ahead by less than this: the same route to the polish's precision


def _route(method: str, task, environment, **options):
    started = time.perf_counter()
    planner = get_planner(method, **options)
    route = run_planner(planner, task, environment)
    return route, time.perf_counter() - started, planner


def _bend_d(route) -> float:
    m = route.metrics
    return float("nan") if m is None else m.min_bend_radius_d


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(DEFAULT_SCENE))
    parser.add_argument("--model", help="an engine model directory (default: pretrain one)")
    parser.add_argument("--pretrain-min", type=float, default=4.5,
                        help="pretraining budget when no --model is given (minutes)")
    parser.add_argument("--save-model", help="where to write the pretrained model")
    parser.add_argument("--random", type=int, default=10, help="fresh random tasks (default 10)")
    parser.add_argument("--rollouts", type=int, default=256)
    parser.add_argument("--per-pipe", action="store_true", help="also train slpr per task")
    parser.add_argument("--ompl", action="store_true", help="also run BIT* at equal wall budget")
    parser.add_argument("--out", help="per-task CSV")
    args = parser.parse_args()

    environment = EngineEnvironment.from_scene(load_scene(args.scene))
    model_dir = args.model
    if model_dir is None:
        from slpr_planner.rl.pretrain import PretrainConfig, pretrain

        started = time.perf_counter()
        model = pretrain(environment, settings=PretrainConfig(budget_s=60.0 * args.pretrain_min))
        model_dir = args.save_model or "results/engine-model"
        model.save(model_dir, environment)
        print(f"pretrained in {time.perf_counter() - started:.0f} s (held-out solved "
              f"{model.heldout[model.chosen]['solved']:.0%}) -> {model_dir}")
    from slpr_planner.rl.task_sampler import TaskSampler

    tasks = list(environment.scene.tasks)
    for diameter in sorted({float(t.diameter) for t in tasks}):
        share = round(args.random * sum(float(t.diameter) == diameter for t in tasks) / len(tasks))
        sampler = TaskSampler(environment, diameter, np.random.default_rng(RANDOM_SEED))
        tasks += sampler.sample(share, f"new-{diameter:g}")

    rows = []
    header = (f"{'task':12s} {'engine':>7s} {'time s':>7s} {'tuned':>5s} {'length':>7s} {'bend D':>6s}"
              + (f" {'bit*':>6s} {'length':>7s} {'wall s':>6s}" if args.ompl else "")
              + (f" {'per-pipe':>8s} {'length':>7s} {'time s':>7s}" if args.per_pipe else ""))
    print(header)
    for task in tasks:
        route, _, planner = _route("slpr", task, environment, engine_model=model_dir,
                                   rollouts=args.rollouts)
        tuned = planner.last_result is not None and planner.last_result.episodes > 0
        row = {"task": task.id, "valid": route.success, "time_s": route.metrics.time_s
               if route.metrics else float("nan"), "finetuned": tuned,
               "length_mm": route.metrics.length if route.success else float("nan"),
               "bend_d": _bend_d(route)}
        line = (f"{task.id:12s} {'valid' if route.success else 'FAIL':>7s} {row['time_s']:7.2f} "
                f"{'yes' if tuned else 'no':>5s} {row['length_mm']:7.0f} {row['bend_d']:6.2f}")
        if args.ompl:
            budget = max(1.0, row["time_s"] if np.isfinite(row["time_s"]) else 1.0)
            ompl, ompl_wall, _ = _route("ompl-bitstar", task, environment, budget_s=budget)
            row |= {"ompl_valid": ompl.success, "ompl_budget_s": budget, "ompl_wall_s": ompl_wall,
                    "ompl_length_mm": ompl.metrics.length if ompl.success else float("nan")}
            line += (f" {'valid' if ompl.success else 'FAIL':>6s} {row['ompl_length_mm']:7.0f}"
                     f" {ompl_wall:6.1f}")
        if args.per_pipe:
            alone, wall, _ = _route("slpr", task, environment)
            row |= {"per_pipe_valid": alone.success, "per_pipe_time_s": wall,
                    "per_pipe_length_mm": alone.metrics.length if alone.success else float("nan")}
            line += (f" {'valid' if alone.success else 'FAIL':>8s} "
                     f"{row['per_pipe_length_mm']:7.0f} {wall:7.1f}")
        print(line, flush=True)
        rows.append(row)

    times = np.array([r["time_s"] for r in rows if r["valid"]])
    untuned = [r["valid"] and not r["finetuned"] for r in rows]
    print(f"\n{len(rows)} tasks never trained on: valid without per-pipe training "
          f"{np.mean(untuned):.0%}, valid in the end {np.mean([r['valid'] for r in rows]):.0%}")
    if times.size:
        print(f"planning time of the valid routes: median {np.median(times):.2f} s, "
              f"p95 {np.percentile(times, 95):.2f} s")
    if args.ompl:
        both = [r for r in rows if r["valid"]]
        shorter = [r["length_mm"] < r["ompl_length_mm"] or not r["ompl_valid"] for r in both]
        close = [r["length_mm"] < r["ompl_length_mm"] + TIE_MM or not r["ompl_valid"] for r in both]
        print(f"shorter than BIT* at equal wall budget (or BIT* found none): "
              f"{np.mean(shorter):.0%} of {len(both)} valid engine routes ({sum(shorter)}; "
              f"{sum(close)} shorter or within {TIE_MM} mm)")
    if args.per_pipe:
        ratio = [r["length_mm"] / r["per_pipe_length_mm"] for r in rows
                 if r["valid"] and r.get("per_pipe_valid")]
        if ratio:
            print(f"length / per-pipe training: median {np.median(ratio):.3f}, "
                  f"max {np.max(ratio):.3f}, within 3% on {sum(r <= 1.03 for r in ratio)} of {len(ratio)} tasks")
    if args.out:
        with open(args.out, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=sorted({k for r in rows for k in r}))
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
