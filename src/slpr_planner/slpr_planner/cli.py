"""The `slpr` command line: route, evaluate and export pipe routes (millimetres throughout).

  slpr route --scene FILE --task ID [--method M] [--scenario ID] [--seed N] [--out FILE.json]
             [--rrd FILE.rrd] [--param KEY=VALUE ...]
  slpr evaluate --scene FILE ROUTE.json [--scenario ID] [--out FILE.json]
  slpr export ROUTE.json [--scene FILE] --format stl|glb|step|csv [--out FILE]

Exit codes: 0 done (route/evaluate: the route is a success), 1 the route is not a success,
2 a user error (one line on stderr, no traceback).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

USER_ERROR = 2


class CliError(Exception):
    """A user mistake on the command line; str() is the whole message."""


def _load_environment(scene_path: str, scenario: str | None):
    from slpr_env_server.environment import EngineEnvironment
    from slpr_env_server.scene import load_scene

    scene = load_scene(scene_path)
    environment = EngineEnvironment.from_scene(scene)
    if scenario is not None:
        environment.apply_scenario(scenario)
    return scene, environment


def _config(pairs: list[str]) -> dict:
    """--param KEY=VALUE pairs, values parsed as YAML scalars (numbers, booleans, strings)."""
    config = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise CliError(f"--param expects KEY=VALUE, got '{pair}'")
        config[key.replace("-", "_")] = yaml.safe_load(value)
    return config


def _summary(route) -> str:
    if route.metrics is None:
        return f"{route.task} {route.method}: FAILED: {route.message}"
    m = route.metrics
    bend = "none" if m.min_bend_radius == float("inf") else f"{m.min_bend_radius:.1f} mm"
    verdict = "success" if route.success else f"FAILED: {route.message}"
    return (f"{route.task} {route.method}: {verdict}\n  length {m.length:.1f} mm, mean potential "
            f"{m.mean_potential:.3f}, violation points {m.violation_points}, free control points "
            f"{m.control_points}, min bend radius {bend}, min clearance {m.min_clearance:.2f} mm, "
            f"time {m.time_s:.2f} s")


def _write_recording(path: str, route, environment) -> None:
    import rerun as rr

    from slpr_planner.recording import log_route

    rec = rr.RecordingStream("slpr")
    rec.save(path)
    try:
        from slpr_env_server.recording import log_scene
    except ImportError:  # the scene logger lands with the environment server
        log_scene = None
    if log_scene is not None:
        log_scene(rec, environment)
    log_route(rec, route, environment)
    rec.flush()


def cmd_route(args) -> int:
    from slpr_planner.planners import get_planner, run_planner

    scene, environment = _load_environment(args.scene, args.scenario)
    task = scene.task(args.task)
    config = _config(args.param)
    if args.seed is not None:
        config["seed"] = args.seed
    planner = get_planner(args.method, **config)
    route = run_planner(planner, task, environment, scenario=args.scenario,
                        progress=lambda text, fraction: print(
                            f"[{fraction:4.0%}] {text}", file=sys.stderr))
    text = route.to_json()
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    print(_summary(route), file=sys.stderr)
    for bend in route.extras.get("bend_table", []):
        print(f"  bend: feed {bend.feed_mm:.1f} mm, rotation {bend.rotation_deg:.1f} deg, "
              f"angle {bend.angle_deg:.1f} deg", file=sys.stderr)
    if args.rrd:
        _write_recording(args.rrd, route, environment)
    return 0 if route.success else 1


def cmd_evaluate(args) -> int:
    from slpr_planner.evaluation import judged_route
    from slpr_planner.route import Route

    original = Route.from_json(args.route)
    if original.curve is None:
        raise CliError(f"{args.route}: the route has no curve to evaluate "
                       f"(it records a failed search: {original.message})")
    scene, environment = _load_environment(args.scene, args.scenario)
    task = scene.task(original.task)
    if abs(task.diameter - original.diameter) > 1e-9:
        raise CliError(f"{args.route}: diameter {original.diameter} mm differs from task "
                       f"'{task.id}' in {args.scene} ({task.diameter} mm)")
    route = judged_route(environment, task, original.curve, original.method,
                         scenario=args.scenario,
                         time_s=original.metrics.time_s if original.metrics else 0.0,
                         raw_length=original.metrics.raw_length if original.metrics else None)
    if args.out:
        route.to_json(args.out)
    print(json.dumps(route.to_dict()["metrics"] | {"success": route.success,
                                                   "message": route.message}, indent=2))
    print(_summary(route), file=sys.stderr)
    return 0 if route.success else 1


def cmd_export(args) -> int:
    from slpr_planner.export import export_route
    from slpr_planner.route import Route

    route = Route.from_json(args.route)
    if route.curve is None:
        raise CliError(f"{args.route}: the route has no curve to export ({route.message})")
    if args.scene:
        from slpr_env_server.scene import load_scene
        load_scene(args.scene).task(route.task)
    out = args.out or str(Path(args.route).with_suffix(f".{args.format}"))
    export_route(route.curve, route.diameter, args.format, out)
    print(out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from slpr_planner.export import FORMATS

    parser = argparse.ArgumentParser(prog="slpr", description="Free-form pipe routing (SLPR).")
    sub = parser.add_subparsers(dest="command", required=True)
    route = sub.add_parser("route", help="route one task and write the route JSON")
    route.add_argument("--scene", required=True, help="scene YAML file")
    route.add_argument("--task", required=True, help="task id in the scene")
    route.add_argument("--method", default="bent", help="routing method (default: bent)")
    route.add_argument("--scenario", help="design-change scenario id to apply first")
    route.add_argument("--seed", type=int, help="random seed for stochastic methods")
    route.add_argument("--out", help="route JSON file (default: stdout)")
    route.add_argument("--rrd", help="Rerun recording of the scene and the route")
    route.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                       help="method setting, e.g. bend_radius=40 (repeatable)")
    route.set_defaults(run=cmd_route)
    evaluate = sub.add_parser("evaluate", help="re-evaluate a route JSON on a scene")
    evaluate.add_argument("route", help="route JSON file")
    evaluate.add_argument("--scene", required=True, help="scene YAML file")
    evaluate.add_argument("--scenario", help="design-change scenario id to apply first")
    evaluate.add_argument("--out", help="write the re-evaluated route JSON here")
    evaluate.set_defaults(run=cmd_evaluate)
    export = sub.add_parser("export", help="export a route as a CAD file")
    export.add_argument("route", help="route JSON file")
    export.add_argument("--scene", help="scene YAML file (checks the route's task exists)")
    export.add_argument("--format", required=True, choices=FORMATS)
    export.add_argument("--out", help="output file (default: ROUTE with the format's suffix)")
    export.set_defaults(run=cmd_export)
    return parser


def main(argv: list[str] | None = None) -> int:
    from slpr_planner.export import ExportError
    from slpr_planner.planners.base import PlannerConfigError
    from slpr_planner.route import RouteFileError
    from slpr_env_server.errors import SceneError

    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (CliError, RouteFileError, ExportError, PlannerConfigError, SceneError,
            OSError) as exc:
        print(f"slpr {args.command}: error: {exc}", file=sys.stderr)
        return USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
