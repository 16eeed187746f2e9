"""Polish figures on fixed start routes: time per polish, length, validity, free control points.

    .venv/bin/python benchmarks/bench_polish.py --make-fixtures [--fixtures FILE] [--tasks ...]
        [--from-routes ROUTE.json ...]
    .venv/bin/python benchmarks/bench_polish.py [--fixtures FILE] [--baseline REV] [--repeats 3]
        [--set budget_ms=300 ...]

--make-fixtures trains every task of the scene once (the shipped config, polishing off) and
writes the starts the slpr planner would polish (the chosen route when it is valid, else the
shortest clean training routes and the policy's) to the fixture file (default
/tmp/slpr-polish-fixtures.json), so before/after comparisons polish identical inputs. With
--from-routes it takes the starts from route JSON files instead (the free control points of e.g.
``slpr route --method slpr --set polish.enabled=false --out ROUTE.json``), without training.
Then each start is polished ``--repeats`` times with the current `slpr_planner.polish`;
--baseline REV also polishes each once with ``polish.py`` as of git revision REV (e.g. the
Powell version) in the same process, and prints the ratios. Times are wall times on a possibly
shared machine: median and p95 over every polish.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner import polish
from slpr_planner.ports import STUB_POINTS
from slpr_planner.rl.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SHAPING_STARTS = 3  # clean training routes polished when the chosen route is invalid (planners/slpr.py)


def make_fixtures(environment, scene, config, tasks, seed: int, path: Path) -> None:
    """Train each task with polishing off and save its polish starts."""
    from slpr_planner.rl.agent import train_route  # torch: only for making fixtures

    starts = []
    for task in tasks:
        started = time.perf_counter()
        result = train_route(environment, task, replace(config, polish=replace(config.polish, enabled=False)), seed)
        if result.chosen is not None and result.chosen.success:
            chosen = [("chosen", *result.chosen_free)]
        else:
            chosen = [(f"candidate-{i}", c.free_points, c.free_weights)
                      for i, c in enumerate(result.candidates[:SHAPING_STARTS])]
            if result.chosen_free is not None:
                chosen.append(("policy", *result.chosen_free))
        for source, points, weights in chosen:
            starts.append({"task": task.id, "source": source, "points": np.asarray(points).tolist(),
                           "weights": np.asarray(weights).tolist()})
        print(f"{task.id}: {len(chosen)} start(s), trained in {time.perf_counter() - started:.1f} s",
              flush=True)
    path.write_text(json.dumps({"scene": scene.name, "seed": seed, "starts": starts}))
    print(f"wrote {len(starts)} starts to {path}")


def fixtures_from_routes(scene, paths: list[str], path: Path) -> None:
    """Save the free control points of routed JSON files as polish starts."""
    from slpr_planner.route import Route

    starts = []
    for route_path in paths:
        route = Route.from_json(route_path)
        curve = route.curve
        starts.append({"task": route.task, "source": f"{route.method} ({'valid' if route.success else 'invalid'})",
                       "points": curve.control_points[STUB_POINTS:-STUB_POINTS].tolist(),
                       "weights": curve.weights[STUB_POINTS:-STUB_POINTS].tolist()})
    path.write_text(json.dumps({"scene": scene.name, "starts": starts}))
    print(f"wrote {len(starts)} starts to {path}")


def baseline_module(revision: str):
    """slpr_planner.polish as of a git revision, imported under another name."""
    source = subprocess.run(["git", "show", f"{revision}:src/slpr_planner/slpr_planner/polish.py"],
                            cwd=ROOT, check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "polish_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("polish_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def run(module, environment, scene, start, config) -> dict:
    task = scene.task(start["task"])
    started = time.perf_counter()
    result = module.polish_route(environment, task, np.array(start["points"]), np.array(start["weights"]),
                                 config.polish, config.env)
    route = result.route
    return {"time_s": time.perf_counter() - started, "length": route.metrics.length,
            "raw": result.raw_length_mm, "valid": route.success, "points": len(result.free_points),
            "evaluations": result.evaluations}


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "configs/scenes/engine-default.yaml"))
    parser.add_argument("--config", default=str(ROOT / "configs/slpr.yaml"))
    parser.add_argument("--fixtures", default="/tmp/slpr-polish-fixtures.json")
    parser.add_argument("--make-fixtures", action="store_true")
    parser.add_argument("--from-routes", nargs="+", default=None, metavar="ROUTE.json",
                        help="with --make-fixtures: the starts of these routes, no training")
    parser.add_argument("--tasks", nargs="*", default=None, help="default: every task")
    parser.add_argument("--seed", type=int, default=0, help="training seed of --make-fixtures")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline", default=None, metavar="REV",
                        help="also polish with polish.py of this git revision")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="polish setting of the current polish (repeatable), e.g. budget_ms=300")
    args = parser.parse_args()

    scene = load_scene(args.scene)
    config = load_config(args.config)
    environment = EngineEnvironment.from_scene(scene)
    tasks = [scene.task(t) for t in args.tasks] if args.tasks else list(scene.tasks)
    path = Path(args.fixtures)
    if args.make_fixtures and args.from_routes:
        fixtures_from_routes(scene, args.from_routes, path)
        return
    if args.make_fixtures:
        make_fixtures(environment, scene, config, tasks, args.seed, path)
        return
    starts = [s for s in json.loads(path.read_text())["starts"] if s["task"] in {t.id for t in tasks}]
    for task in tasks:
        environment.table(task.diameter)  # built once, outside the timings
    current = load_config(args.config, {f"polish.{key}": yaml.safe_load(value) for key, value in
                                        (item.split("=", 1) for item in args.set)})
    baseline = baseline_module(args.baseline) if args.baseline else None

    print(f"scene {scene.name}, {len(starts)} starts from {path}, polish {current.polish}\n")
    print("| task | start | raw (mm) | new (mm) | new valid | new points | new time (s) "
          + ("| baseline (mm) | baseline valid | baseline points | baseline time (s) | length ratio | speed-up "
             if baseline else "") + "|")
    print("|---|---|---|---|---|---|---" + ("|---|---|---|---|---|---" if baseline else "") + "|")
    new_times, base_times, ratios, rows = [], [], [], []
    for start in starts:
        runs = [run(polish, environment, scene, start, current) for _ in range(args.repeats)]
        new_times += [r["time_s"] for r in runs]
        # a budget in ms makes the result depend on the machine's speed: the median of the repeats
        new = {"length": statistics.median(r["length"] for r in runs),
               "valid": all(r["valid"] for r in runs), "raw": runs[0]["raw"],
               "points": statistics.median(r["points"] for r in runs),
               "time_s": statistics.median(r["time_s"] for r in runs)}
        line = (f"| {start['task']} | {start['source']} | {new['raw']:.1f} | {new['length']:.1f} "
                f"| {sum(r['valid'] for r in runs)}/{len(runs)} | {new['points']:g} "
                f"| {new['time_s']:.3f} ")
        row = {"new": new, "runs": runs}
        if baseline:
            old = run(baseline, environment, scene, start, config)
            base_times.append(old["time_s"])
            row["old"] = old
            ratio = new["length"] / old["length"]
            if new["valid"] and old["valid"]:
                ratios.append(ratio)
            line += (f"| {old['length']:.1f} | {'yes' if old['valid'] else 'NO'} | {old['points']} "
                     f"| {old['time_s']:.2f} | {ratio:.4f} | {old['time_s'] / new['time_s']:.1f}x ")
        rows.append(row)
        print(line + "|", flush=True)

    valid = sum(run["valid"] for row in rows for run in row["runs"])
    print(f"\n- current: median {statistics.median(new_times):.3f} s, p95 {percentile(new_times, 95):.3f} s, "
          f"max {max(new_times):.3f} s per polish; valid {valid}/{len(new_times)} polishes "
          f"({len(rows)} starts x {args.repeats}); table: median length and points of the repeats")
    if baseline:
        old_valid = sum(r["old"]["valid"] for r in rows)
        print(f"- baseline {args.baseline}: median {statistics.median(base_times):.2f} s, "
              f"p95 {percentile(base_times, 95):.2f} s per polish; valid {old_valid}/{len(rows)}")
        if ratios:
            print(f"- length current / baseline where both valid ({len(ratios)}): median "
                  f"{statistics.median(ratios):.4f}, min {min(ratios):.4f}, max {max(ratios):.4f}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
