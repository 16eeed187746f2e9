"""Layouts routed by several planners over DDS (issue 12, part 3): the scene's layout through the
running service with one planner and with N planners in the same run (target on 2 cores: two
planners <= 0.65x one planner's wall time, the layout identical in validity).

    .venv/bin/python benchmarks/bench_parallel_layout.py [--scene FILE] [--method M] [--param KEY=VALUE ...]
                                                         [--planners N] [--out DIR]

Each run starts env_server and the planner process(es) on an isolated ROS domain and stops once
every task's route is published for the env_server's final state (which holds every valid route's
pipe); its wall time runs from starting the nodes to then (process start-up and table builds
included, the same for every run). One planner routes the layout itself (layout.route_layout); N
planners take its tasks from the env_server's layout queue. Every published route is then judged
here, independently, by validity.check_route on the scene with all the other published pipes
registered, and the closest pipe pair is measured from the published centrelines. Default method
bent (about 1 s a pipe); `--method slpr` trains every pipe (minutes).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import pipe_id
from slpr_env_server.scene import load_scene
from slpr_planner.demo import LayoutRun, layout_summary, run_layout
from slpr_planner.layout import CENTRELINE_STEP_MM, pipe_gap
from slpr_planner.messages import obstacles_from_msg
from slpr_planner.mirror import EnvironmentMirror
from slpr_planner.node import option_prefix
from slpr_planner.nurbs import NurbsCurve
from slpr_planner.validity import check_route

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "engine-default.yaml"
TARGET_RATIO = 0.65
MM_PER_M = 1000.0


def curve_of(route) -> NurbsCurve:
    points = np.array([[p.x, p.y, p.z] for p in route.control_points], dtype=float) * MM_PER_M
    return NurbsCurve(route.degree, list(route.knots), points, list(route.weights))


def judged(scene, run: LayoutRun) -> dict[str, str]:
    """Each task's verdict by validity.check_route on the final state's obstacles with every other
    published valid pipe registered: "valid", or the rules it breaks."""
    mirror = EnvironmentMirror(EngineEnvironment.from_scene(scene))
    mirror.sync(obstacles_from_msg(run.state), int(run.state.version), reserved=run.state.reserved_tasks)
    environment = mirror.environment
    valid = {task: route for task, route in run.routes.items() if route.success}
    for task, route in valid.items():
        environment.add_pipe(pipe_id(task), curve_of(route).sample_by_arc_length(CENTRELINE_STEP_MM),
                             route.diameter * MM_PER_M)
    verdicts = {}
    for task in scene.tasks:
        route = run.routes.get(task.id)
        if route is None or not route.success:
            verdicts[task.id] = f"no valid route ({route.message[:60] if route else 'none published'})"
            continue
        verdict = check_route(environment, task, curve_of(route))
        verdicts[task.id] = "valid" if verdict.valid else f"BREAKS {', '.join(verdict.failed_rules)}"
    return verdicts


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(DEFAULT_SCENE))
    parser.add_argument("--method", default="bent")
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="method setting, passed to the planners as <method>.<key> (repeatable)")
    parser.add_argument("--planners", type=int, default=2, help="planners of the parallel run (default 2)")
    parser.add_argument("--out", default="results/bench-parallel-layout", help="node logs (one folder per run)")
    parser.add_argument("--timeout-s", type=float, default=1800.0)
    args = parser.parse_args()
    scene = load_scene(args.scene)
    params: dict[str, object] = {"method": args.method}
    for key, _, value in (pair.partition("=") for pair in args.param):
        params[f"{option_prefix(args.method)}.{key.replace('-', '_')}"] = value  # -p parses it as YAML

    runs = []
    for count in (1, args.planners):
        print(f"routing {len(scene.tasks)} tasks of {scene.name} with {count} planner(s), method {args.method} ...",
              file=sys.stderr, flush=True)
        runs.append(run_layout(Path(args.scene), Path(args.out) / f"planners-{count}", planners=count,
                               planner_params=params, timeout_s=args.timeout_s))
    gap = pipe_gap(EngineEnvironment.from_scene(scene))
    verdicts = [judged(scene, run) for run in runs]
    print(f"{scene.name}, method {args.method}, {len(scene.tasks)} tasks")
    print(f"{'task':<12} " + " ".join(f"{f'{run.planners} planner(s)':<28}" for run in runs))
    for task in scene.tasks:
        cells = []
        for run, verdict in zip(runs, verdicts):
            route = run.routes[task.id]
            length = f"{route.length * MM_PER_M:.1f} mm" if route.success else "-"
            cells.append(f"{verdict[task.id][:16]:<16} {length:>11}")
        print(f"{task.id:<12} " + " ".join(cells))
    for run in runs:
        print(f"{run.planners} planner(s): {run.wall_s:.1f} s wall; "
              + layout_summary("final", int(run.state.version), list(run.routes.values()), gap).removeprefix("- "))
    ratio = runs[1].wall_s / runs[0].wall_s
    same = [v == "valid" for v in verdicts[0].values()] == [v == "valid" for v in verdicts[1].values()]
    print(f"ratio {runs[1].planners} planners / 1 planner: {ratio:.2f} (target <= {TARGET_RATIO}); validity "
          f"{'identical' if same else 'DIFFERS'} ({sum(v == 'valid' for v in verdicts[1].values())}/"
          f"{len(scene.tasks)} valid with {runs[1].planners}, {sum(v == 'valid' for v in verdicts[0].values())}/"
          f"{len(scene.tasks)} with 1)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
