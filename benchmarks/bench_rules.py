"""What the manufacturing rules cost: each task routed with them on and off (issue 10 targets:
per-task time with the rules at most 1.5 x without; length with vs without).

    .venv/bin/python benchmarks/bench_rules.py [--scene FILE] [--method M] [--tasks ID ...]
                                               [--seed N]

"On" is the scene as it is (its manufacturing rules or their defaults: bend radius 2 D, port
straights 2 D, 1 D between bends). "Off" is the same scene with no bend-radius rule, no bend
spacing and a port straight of a quarter diameter (the smallest stub that still fixes the port
tangent, about the paper's P_0/P_1 stub). The gap rules are the same in both. Each route is judged
by `validity.check_route` under its own variant's rules; ratios are over the tasks valid in both.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import yaml

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import scene_from_dict
from slpr_planner.planners import get_planner, run_planner

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "engine-default.yaml"
OFF_RULES = [{"name": "bend-radius", "kind": "bend-radius", "diameters": 0.0},
             {"name": "port-straight", "kind": "port-straight", "diameters": 0.25},
             {"name": "bend-spacing", "kind": "bend-spacing", "diameters": 0.0}]
TIME_TARGET = 1.5


def environments(path: Path) -> dict[str, EngineEnvironment]:
    """The scene with its rules ("on") and without the manufacturing ones ("off")."""
    raw = yaml.safe_load(path.read_text())
    off = dict(raw, rules=[r for r in raw["rules"] if r["kind"] in ("repulsive", "attractive")] + OFF_RULES)
    for task in off.get("tasks", []):
        task.pop("min_bend_radius_d", None)
    return {"on": EngineEnvironment.from_scene(scene_from_dict(raw, path)),
            "off": EngineEnvironment.from_scene(scene_from_dict(off, path))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(DEFAULT_SCENE))
    parser.add_argument("--method", default="slpr")
    parser.add_argument("--tasks", nargs="+")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    worlds = environments(Path(args.scene))
    tasks = args.tasks or [t.id for t in worlds["on"].scene.tasks]
    for environment in worlds.values():  # tables built before any timing
        for diameter in {t.diameter for t in environment.scene.tasks}:
            environment.table(diameter)
    print(f"{worlds['on'].scene.name}, method {args.method}, seed {args.seed}")
    print(f"{'task':10} {'on: valid':>9} {'time s':>7} {'length':>8} {'R/D':>5} | "
          f"{'off: valid':>10} {'time s':>7} {'length':>8} {'R/D':>5} | time x  length x")
    time_ratios, length_ratios, totals = [], [], [0.0, 0.0]
    for task_id in tasks:
        figures = {}
        for name, environment in worlds.items():
            task = environment.scene.task(task_id)
            started = time.perf_counter()
            route = run_planner(get_planner(args.method, seed=args.seed), task, environment)
            m = route.metrics
            figures[name] = (route.success, time.perf_counter() - started,
                             m.length if m else float("nan"),
                             m.min_bend_radius_d if m and m.min_bend_radius_d else float("inf"))
        (ok_on, t_on, l_on, r_on), (ok_off, t_off, l_off, r_off) = figures["on"], figures["off"]
        ratio = ""
        if ok_on and ok_off:
            time_ratios.append(t_on / t_off)
            totals[0] += t_on
            totals[1] += t_off
            length_ratios.append(l_on / l_off)
            ratio = f"{t_on / t_off:6.2f}  {l_on / l_off:8.3f}"
        print(f"{task_id:10} {str(ok_on):>9} {t_on:7.1f} {l_on:8.1f} {r_on:5.2f} | "
              f"{str(ok_off):>10} {t_off:7.1f} {l_off:8.1f} {r_off:5.2f} | {ratio}", flush=True)
    if time_ratios:
        print(f"over {len(time_ratios)} tasks valid in both: time x median {statistics.median(time_ratios):.2f}, "
              f"total {totals[0] / totals[1]:.2f} (target <= {TIME_TARGET}); length x median "
              f"{statistics.median(length_ratios):.3f}, max {max(length_ratios):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
