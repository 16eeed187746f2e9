"""Layout figures: every task of a scene routed as one layout (issue 10 target: the default scene
in at most 3 min on 2 cores).

    .venv/bin/python benchmarks/bench_layout.py [--scene FILE] [--method M] [--seed N]
                                                [--param KEY=VALUE ...]

Prints the wall time of the whole layout (table builds included), each task's planning time,
attempts (probes and rip-up re-routes included), length and closest other pipe, the closest pipe
pair with its wall-to-wall clearance, the rip-up rounds and the conflicts left. Default method
bent (about 10 s); `--method slpr` gives the real figure (minutes).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import yaml

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.layout import PlannerRouter, route_layout

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "engine-default.yaml"
TARGET_S = 180.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(DEFAULT_SCENE))
    parser.add_argument("--method", default="bent")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="method setting, value parsed as YAML (repeatable)")
    args = parser.parse_args()
    options = {key.replace("-", "_"): yaml.safe_load(value)
               for key, _, value in (pair.partition("=") for pair in args.param)}
    if args.seed is not None:
        options["seed"] = args.seed

    started = time.perf_counter()
    environment = EngineEnvironment.from_scene(load_scene(args.scene))
    result = route_layout(environment, PlannerRouter(args.method, options),
                          progress=lambda step: step.route is None and print(
                              f"[{step.index}/{step.total}] {step.task} ({step.stage})",
                              file=sys.stderr))
    total_s = time.perf_counter() - started

    print(f"{result.scene}, method {args.method}, {len(result.order)} tasks")
    print(result.report())
    print(f"layout: {total_s:.1f} s wall, table builds included (target {TARGET_S:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
