"""The `slpr` command line: route, evaluate and export pipe routes (millimetres throughout).

  slpr route --scene FILE --task ID [--method M] [--scenario ID] [--seed N] [--out FILE.json]
             [--rrd FILE.rrd] [--param KEY=VALUE ...] [--no-table-cache]
             [--episodes N] [--config FILE] [--set KEY=VALUE ...] [--save-model DIR]
             [--from-model DIR] [--training-csv FILE]          (methods that train: slpr)
             [--engine-model DIR]                     (slpr: route with a pretrained engine model)
  slpr pretrain --scene FILE --out DIR [--budget-min N] [--seed N] [--include-scene-tasks]
                [--tables-only]                          (write DIR's cached tables again)
             [--config FILE] [--set KEY=VALUE ...]     (one policy for every pipe of the engine)
  slpr evaluate --scene FILE ROUTE.json [--scenario ID] [--pipes ROUTE.json ...] [--out FILE.json]
             [--no-table-cache]
             (rule by rule: which rule, where (arc length, point), by how much; exit 1 if any fails)
  slpr export ROUTE.json [--scene FILE] --format stl|glb|step|csv [--out FILE]
  slpr demo [--scene FILE] [--out DIR] [--tasks ID ...] [--episodes N] [--finetune-episodes N]
            [--planners N] [--engine-model DIR]
  slpr bench --scene FILE [--methods M ...] [--tasks ID ...] [--scenarios [ID ...]] [--seeds N]
             [--budget-s T] [--episodes N] [--finetune-episodes N] [--quick] --out DIR
  slpr layout --scene FILE --out DIR [--method M] [--seed N] [--scenario ID] [--rrd FILE.rrd]
              [--order ID ...] [--max-rounds N] [--param KEY=VALUE ...] [--no-table-cache]

Fine-tuning after a design change (Section 5.4 of the paper): route with --save-model on the
unchanged scene, then --scenario ID --from-model DIR --episodes 100 (--episodes 0 applies the old
policy as is). The scenario is applied before planning, so the model trains on the changed table.

An engine model (issue 12): `slpr pretrain` trains one policy on random tasks of the scene's engine
(the scene's own tasks left out) for a wall-time budget and writes it with its tables; `slpr route
--method slpr --engine-model DIR` then routes any task of that engine by a batched search of the
policy's rollouts (`--param rollouts=N`), fine-tuning only when none is valid. A model for another
scene, layout space or rule set is refused.

route, evaluate and layout read the potential tables of the scene from a per-user cache
($SLPR_CACHE_DIR/tables, default ~/.cache/slpr/tables; off: --no-table-cache or
$SLPR_NO_TABLE_CACHE=1) and write the ones they had to build. Heavy modules (trimesh, torch,
OMPL) are imported by the command that needs them, so `slpr --help` and `slpr evaluate` never
load torch or OMPL.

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
REPOSITORY = Path(__file__).resolve().parents[3]
DEFAULT_DEMO_SCENE = REPOSITORY / "configs" / "scenes" / "engine-default.yaml"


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


def _cached_tables(environment, diameters, args) -> None:
    """Load the potential tables of these pipe diameters (mm) from the user's table cache and
    write back the ones that had to be built, so the next process skips the build (0.3 s for a
    19 mm table of the default scene). The cache is keyed by everything a table depends on
    (slpr_env_server/table_cache.py); --no-table-cache or $SLPR_NO_TABLE_CACHE turn it off. A
    folder that cannot be written is reported on stderr and otherwise ignored."""
    from slpr_env_server.table_cache import default_directory

    directory = None if args.no_table_cache else default_directory()
    try:
        environment.tables_through_cache(directory, diameters)
    except OSError as error:
        print(f"slpr: the table cache {directory} was not written: {error}", file=sys.stderr)


def _config(pairs: list[str], flag: str = "--param", dotted: bool = False) -> dict:
    """KEY=VALUE pairs, values parsed as YAML scalars (numbers, booleans, strings, null).
    dotted: keys are dotted hyperparameter paths (--set ppo.num_envs=32), kept as written."""
    config = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise CliError(f"{flag} expects KEY=VALUE, got '{pair}'")
        config[key if dotted else key.replace("-", "_")] = yaml.safe_load(value)
    return config


def _training_settings(args) -> dict:
    """The planner settings of the training flags that were given (slpr's keyword names)."""
    settings = {"episodes": args.episodes, "save_model": args.save_model,
                "from_model": args.from_model, "training_csv": args.training_csv,
                "config": args.config, "engine_model": args.engine_model}
    if args.set:
        settings["overrides"] = _config(args.set, "--set", dotted=True)
    return {key: value for key, value in settings.items() if value is not None}


class _TrainingBar:
    """tqdm progress bar on stderr for planners that train: episodes, best return, clean-success
    rate (last 100 episodes) and the best clean length (table verdict) so far."""

    def __init__(self) -> None:
        self.bar = None

    def __call__(self, p) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=p.total_episodes, unit="ep", file=sys.stderr, dynamic_ncols=True,
                            desc="training")
        clean = "-" if p.best_clean_length_mm is None else f"{p.best_clean_length_mm:.0f}mm"
        self.bar.set_postfix_str(f"best return {p.best_return:.2f}, clean "
                                 f"{100 * p.clean_success_rate:.0f}%, best clean {clean}",
                                 refresh=False)
        self.bar.update(min(p.episodes, p.total_episodes) - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _summary(route) -> str:
    if route.metrics is None:
        return f"{route.task} {route.method}: FAILED: {route.message}"
    m = route.metrics
    bend = "none" if m.min_bend_radius == float("inf") else \
        f"{m.min_bend_radius:.1f} mm ({m.min_bend_radius_d:.2f} D)"
    pipe = "" if m.closest_pipe is None else \
        f", closest pipe {m.closest_pipe} at {m.closest_pipe_clearance:.1f} mm"
    verdict = "valid: every rule holds" if route.success else \
        f"INVALID: {len(route.violations)} rule violation(s)" if route.violations else \
        f"FAILED: {route.message}"
    lines = [f"{route.task} {route.method}: {verdict}",
             f"  length {m.length:.1f} mm, min bend radius {bend}, port straights "
             f"{m.start_straight:.1f} / {m.target_straight:.1f} mm, min clearance "
             f"{m.min_clearance:.2f} mm{pipe}, free control points {m.control_points}, table "
             f"violation points {m.violation_points}, time {m.time_s:.2f} s"]
    lines += [f"  - {v.describe()}" for v in route.violations]
    return "\n".join(lines)


def _write_recording(rec, route, environment) -> None:
    """Log the scene (one training tab: this route's task) and the route, and flush the file."""
    from slpr_env_server.recording import log_scene
    from slpr_planner.recording import log_route

    log_scene(rec, environment, tasks=[environment.scene.task(route.task)])
    log_route(rec, route, environment)
    rec.flush()


def cmd_route(args) -> int:
    from slpr_planner.planners import get_planner, run_planner

    if args.engine_model and (args.from_model or args.episodes is not None):
        raise CliError("--engine-model routes with the engine policy (and fine-tunes it only "
                       "when needed): leave out --from-model and --episodes")

    scene, environment = _load_environment(args.scene, args.scenario)
    task = scene.task(args.task)
    _cached_tables(environment, [task.diameter], args)
    config = _config(args.param) | _training_settings(args)
    if args.seed is not None:
        config["seed"] = args.seed
    planner = get_planner(args.method, **config)
    rec = None
    if args.rrd:
        from slpr_env_server.recording import open_recording

        rec = open_recording("slpr", args.rrd)
    bar = _TrainingBar()
    progress = lambda text, fraction: print(f"[{fraction:4.0%}] {text}", file=sys.stderr)
    if hasattr(planner, "training_progress"):  # a planner that trains: the bar instead of lines
        planner.training_progress, progress = bar, None
        if rec is not None:
            planner.recording = rec  # the training curve goes into the same recording
    try:
        route = run_planner(planner, task, environment, scenario=args.scenario, progress=progress)
    finally:
        bar.close()
    text = route.to_json()
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    print(_summary(route), file=sys.stderr)
    for bend in route.extras.get("bend_table", []):
        print(f"  bend: feed {bend.feed_mm:.1f} mm, rotation {bend.rotation_deg:.1f} deg, "
              f"angle {bend.angle_deg:.1f} deg", file=sys.stderr)
    if rec is not None:
        _write_recording(rec, route, environment)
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
    _cached_tables(environment, [task.diameter], args)  # before the pipes: the state a route caches
    _register_pipes(environment, args.pipes, skip=task.id)
    route = judged_route(environment, task, original.curve, original.method,
                         scenario=args.scenario,
                         time_s=original.metrics.time_s if original.metrics else 0.0,
                         raw_length=original.metrics.raw_length if original.metrics else None)
    if args.out:
        route.to_json(args.out)
    data = route.to_dict()
    print(json.dumps(data["metrics"] | {"success": route.success, "message": route.message,
                                        "violations": data["violations"]}, indent=2))
    print(_summary(route), file=sys.stderr)
    return 0 if route.success else 1


def _register_pipes(environment, paths: list[str], skip: str) -> None:
    """Register the routes in paths (route JSON files of other tasks) as pipes, so the judged route
    is checked against them (the `pipes` rules); a route of task skip itself is left out."""
    from slpr_env_server.pipes import pipe_id
    from slpr_planner.route import Route

    for path in paths:
        other = Route.from_json(path)
        if other.task == skip:
            continue
        if other.curve is None:
            raise CliError(f"{path}: the route of {other.task} has no curve to register as a pipe")
        environment.add_pipe(pipe_id(other.task), other.curve.sample_by_arc_length(1.0), other.diameter)


def cmd_export(args) -> int:
    from slpr_planner.export import SUFFIXES, export_route
    from slpr_planner.route import Route

    route = Route.from_json(args.route)
    if route.curve is None:
        raise CliError(f"{args.route}: the route has no curve to export ({route.message})")
    if args.scene:
        from slpr_env_server.scene import load_scene
        load_scene(args.scene).task(route.task)
    suffix = SUFFIXES.get(args.format, f".{args.format}")
    out = args.out or str(Path(args.route).with_suffix(suffix))
    export_route(route.curve, route.diameter, args.format, out, method=route.method,
                 task=route.task)
    print(out)
    return 0


def cmd_demo(args) -> int:
    from slpr_planner.demo import run_demo

    try:
        rows = run_demo(Path(args.scene), Path(args.out), args.tasks, args.episodes,
                        args.finetune_episodes, planners=args.planners,
                        engine_model=args.engine_model)
    except (RuntimeError, TimeoutError) as error:  # a node died or never answered: say which, keep the logs
        print(f"slpr demo: {error} (node logs in {args.out})", file=sys.stderr)
        return 1
    return 0 if all(row.success for row in rows) else 1


def cmd_pretrain(args) -> int:
    from slpr_planner.rl.config import load_config
    from slpr_planner.rl.pretrain import PretrainConfig, pretrain, scene_diameters

    if not args.budget_min > 0:
        raise CliError(f"--budget-min must be > 0, got {args.budget_min}")
    _, environment = _load_environment(args.scene, None)
    if args.tables_only:
        return _refresh_tables(args, environment)
    diameters = scene_diameters(environment)
    _cached_tables(environment, diameters, args)
    config = load_config(args.config, _config(args.set, "--set", dotted=True))
    settings = PretrainConfig(budget_s=60.0 * args.budget_min,
                              include_scene_tasks=args.include_scene_tasks)
    last = [-1.0]

    def progress(p) -> None:
        if p.time_s - last[0] >= 10.0 or p.heldout_solved is not None:
            last[0] = p.time_s
            held = "" if p.heldout_solved is None else \
                f", held-out solved {p.heldout_solved:.0%} (best {p.best_heldout_solved:.0%})"
            print(f"[{p.time_s:5.0f}/{p.budget_s:.0f} s] {p.heat + ': ' if p.heat else ''}{p.episodes} episodes, clean "
                  f"{p.clean_rate:.0%}{held}", file=sys.stderr)

    model = pretrain(environment, config, settings, args.seed, diameters, progress)
    model.save(args.out, environment)
    best = model.heldout[model.chosen]
    print(f"engine model of '{environment.scene.name}' (pipe diameters "
          f"{', '.join(f'{d:g}' for d in diameters)} mm) written to {args.out}: "
          f"{model.episodes} episodes, held-out random tasks solved "
          f"{best['solved']:.0%} (check at {best['time_s']:.0f} s, the best of "
          f"{len(model.heldout)}), {model.pretrain['wall_s']:.0f} s")
    return 0


def _refresh_tables(args, environment) -> int:
    """`slpr pretrain --tables-only`: the engine model in --out, checked against the scene, gets
    its tables written again for this code (after an update of slpr_env_server a model's saved
    tables no longer match, and every new process would build them), trained nothing."""
    from slpr_planner.rl.engine_model import TABLES_DIR, EngineModel

    model = EngineModel.load(args.out)
    model.check_compatible(environment, args.out)
    _cached_tables(environment, model.diameters, args)
    written = model.save_tables(args.out, environment)
    print(f"tables of '{environment.scene.name}' (pipe diameters {', '.join(f'{d:g}' for d in model.diameters)} "
          f"mm) written to {Path(args.out) / TABLES_DIR} ({len(written)} table{'' if len(written) == 1 else 's'})")
    return 0


def cmd_bench(args) -> int:
    from slpr_env_server.scene import load_scene
    from slpr_planner.bench import plots, recording, report
    from slpr_planner.bench.runner import BenchError, BenchSettings, run_bench

    scene = load_scene(args.scene)
    try:
        settings = BenchSettings.resolve(
            scene, methods=args.methods, tasks=args.tasks, scenarios=args.scenarios,
            seeds=args.seeds, budget_s=args.budget_s, episodes=args.episodes,
            finetune_episodes=args.finetune_episodes, quick=args.quick)
    except BenchError as error:
        raise CliError(str(error)) from None
    result = run_bench(scene, settings, args.out)
    recording.write_recordings(result, args.out)
    path = report.write_report(result, args.out, plots.write_plots)
    print(report.table3(result))
    print(f"{len(result.rows)} runs in {result.wall_s / 60:.1f} min; report: {path}",
          file=sys.stderr)
    return 0


def cmd_layout(args) -> int:
    """Route every task as one layout; DIR/<task>.json per route, DIR/layout.json, a table."""
    from slpr_planner.layout import DEFAULT_MAX_ROUNDS, LayoutError, PlannerRouter, route_layout

    scene, environment = _load_environment(args.scene, args.scenario)
    diameters = [task.diameter for task in scene.tasks]
    _cached_tables(environment, diameters, args)  # before any pipe is registered
    options = _config(args.param)
    if args.seed is not None:
        options["seed"] = args.seed

    def progress(step) -> None:
        if step.route is not None:
            verdict = "valid" if step.route.success else f"FAILED: {step.route.message}"
            print(f"[{step.index}/{step.total}] {step.task} ({step.stage}): {verdict}",
                  file=sys.stderr)

    try:
        result = route_layout(environment, PlannerRouter(args.method, options, args.scenario),
                              order=args.order, progress=progress,
                              max_rounds=DEFAULT_MAX_ROUNDS if args.max_rounds is None
                              else args.max_rounds)
    except LayoutError as error:
        raise CliError(str(error)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for task_id, route in result.routes.items():
        route.to_json(out / f"{task_id}.json")
    (out / "layout.json").write_text(json.dumps(result.to_dict(), indent=2, allow_nan=False)
                                     + "\n")
    print(result.report())
    print(f"written to {out}")
    if args.rrd:
        from slpr_env_server.recording import log_scene, open_recording
        from slpr_planner.recording import log_route

        rec = open_recording("slpr", args.rrd)
        _, bare = _load_environment(args.scene, args.scenario)  # potentials without the pipes
        _cached_tables(bare, diameters, args)
        log_scene(rec, bare)
        for route in result.routes.values():
            log_route(rec, route, bare)
        rec.flush()
    return 0 if result.success else 1


def _add_table_cache_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-table-cache", action="store_true",
                        help="neither read nor write the potential-table cache "
                        "($SLPR_CACHE_DIR/tables, default ~/.cache/slpr/tables)")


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
    _add_table_cache_flag(route)
    train = route.add_argument_group("methods that train (slpr)")
    train.add_argument("--episodes", type=int, help="training episodes (default: the config's; "
                       "0 with --from-model applies the loaded policy as is)")
    train.add_argument("--config", help="hyperparameter YAML (default: the shipped defaults, "
                       "configs/slpr.yaml; the paper's Table 1: configs/slpr-paper.yaml)")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="hyperparameter override, dotted, e.g. ppo.num_envs=64 (repeatable)")
    train.add_argument("--save-model", metavar="DIR", help="write the trained model here")
    train.add_argument("--from-model", metavar="DIR", help="start from this model (fine-tuning)")
    train.add_argument("--training-csv", metavar="FILE", help="write the training curve as CSV")
    train.add_argument("--engine-model", metavar="DIR", help="route with this engine model "
                       "(slpr pretrain): rollouts of its policy, no per-pipe training unless none "
                       "is valid")
    route.set_defaults(run=cmd_route)
    pretrain = sub.add_parser("pretrain", help="pretrain one routing policy for every pipe of a "
                              "scene's engine (random tasks; the scene's own left out)")
    pretrain.add_argument("--scene", required=True, metavar="FILE", help="scene YAML file")
    pretrain.add_argument("--out", required=True, metavar="DIR", help="model directory to write")
    pretrain.add_argument("--budget-min", type=float, default=4.0, metavar="N",
                          help="training wall time in minutes (default 4)")
    pretrain.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    pretrain.add_argument("--include-scene-tasks", action="store_true",
                          help="train on the scene's own tasks too (default: held out)")
    pretrain.add_argument("--tables-only", action="store_true",
                          help="train nothing: write the potential tables of the engine model in --out "
                               "again (after an update of slpr, its saved tables no longer match)")
    pretrain.add_argument("--config", help="hyperparameter YAML (default: the shipped defaults)")
    pretrain.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                          help="hyperparameter override, dotted, e.g. ppo.actor_lr=3e-4")
    _add_table_cache_flag(pretrain)
    pretrain.set_defaults(run=cmd_pretrain)
    evaluate = sub.add_parser("evaluate", help="re-evaluate a route JSON on a scene")
    evaluate.add_argument("route", help="route JSON file")
    evaluate.add_argument("--scene", required=True, help="scene YAML file")
    evaluate.add_argument("--scenario", help="design-change scenario id to apply first")
    evaluate.add_argument("--out", help="write the re-evaluated route JSON here")
    evaluate.add_argument("--pipes", nargs="+", default=[], metavar="ROUTE.json",
                          help="other tasks' routes: judge the route against them as routed pipes "
                               "(e.g. DIR/*.json of slpr layout)")
    _add_table_cache_flag(evaluate)
    evaluate.set_defaults(run=cmd_evaluate)
    export = sub.add_parser("export", help="export a route as a CAD file or a bending program")
    export.add_argument("route", help="route JSON file")
    export.add_argument("--scene", help="scene YAML file (checks the route's task exists)")
    export.add_argument("--format", required=True, choices=FORMATS,
                        help="stl|glb|step: the pipe solid; csv: the control points; bending: "
                        "the bender's program, an LRA table (bend, length, rotation, angle, "
                        "radius) for a bent route, curvature and torsion every 1 mm of arc "
                        "length for a free-form one")
    export.add_argument("--out", help="output file (default: ROUTE with the format's suffix, "
                        ".bending.csv for bending)")
    export.set_defaults(run=cmd_export)
    demo = sub.add_parser("demo", help="run the ROS service on a scene, publish its scenarios, "
                          "print the results table")
    demo.add_argument("--scene", default=str(DEFAULT_DEMO_SCENE),
                      help="scene YAML file (default: configs/scenes/engine-default.yaml)")
    demo.add_argument("--out", default="results/demo", help="output folder (default: results/demo)")
    demo.add_argument("--tasks", nargs="+", metavar="ID", help="task ids (default: all)")
    demo.add_argument("--episodes", type=int, default=0,
                      help="training episodes per task (default 0: the planner's config)")
    demo.add_argument("--finetune-episodes", type=int, default=100,
                      help="fine-tuning episodes after each scenario (default 100)")
    demo.add_argument("--planners", type=int, default=1, help="planner processes routing the "
                      "layout (they share the env_server's layout queue; default 1)")
    demo.add_argument("--engine-model", metavar="DIR", help="route with this engine model "
                      "(slpr pretrain) instead of training every pipe")
    demo.set_defaults(run=cmd_demo)
    bench = sub.add_parser("bench", help="run methods x tasks x seeds and the scenarios; write "
                           "results.csv, report.md, PNG plots and a Rerun recording")
    bench.add_argument("--scene", required=True, metavar="FILE", help="scene YAML file")
    bench.add_argument("--methods", nargs="+", metavar="M", help="methods (default: all)")
    bench.add_argument("--tasks", nargs="+", metavar="ID", help="task ids (default: all)")
    bench.add_argument("--scenarios", nargs="*", metavar="ID", help="design-change scenarios "
                       "(default: every one whose task is benchmarked; none when given empty)")
    bench.add_argument("--seeds", type=int, metavar="N", help="seeds 0..N-1 per run (default 1)")
    bench.add_argument("--budget-s", type=float, metavar="T", help="wall-clock budget (s) per "
                       "run of the methods that take one (default 10; --quick 3)")
    bench.add_argument("--episodes", type=int, metavar="N", help="slpr training episodes "
                       "(default: its config's; --quick 300)")
    bench.add_argument("--finetune-episodes", type=int, metavar="N",
                       help="slpr fine-tuning episodes after a scenario (default 100)")
    bench.add_argument("--quick", action="store_true", help="smoke check: 1 seed, 3 s budgets, "
                       "300 slpr episodes (the default scene in under 10 min on 2 cores)")
    bench.add_argument("--out", required=True, metavar="DIR", help="output folder")
    bench.set_defaults(run=cmd_bench)
    layout = sub.add_parser("layout", help="route every task of a scene as one layout (each "
                            "routed pipe an obstacle for the next); write DIR/<task>.json and "
                            "DIR/layout.json")
    layout.add_argument("--scene", required=True, metavar="FILE", help="scene YAML file")
    layout.add_argument("--out", required=True, metavar="DIR", help="output folder")
    layout.add_argument("--method", default="bent", help="routing method (default: bent)")
    layout.add_argument("--seed", type=int, help="random seed for stochastic methods")
    layout.add_argument("--scenario", help="design-change scenario id to apply first")
    layout.add_argument("--rrd", help="Rerun recording of the scene and every route")
    layout.add_argument("--order", nargs="+", metavar="ID", help="route these tasks first, in "
                        "this order (default: larger diameter, then longer port distance first)")
    layout.add_argument("--max-rounds", type=int, metavar="N",
                        help="rip-up and re-route rounds for tasks left without a route (default 3)")
    layout.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="method setting, e.g. budget_s=2 (repeatable)")
    _add_table_cache_flag(layout)
    layout.set_defaults(run=cmd_layout)
    return parser


def _user_errors() -> tuple[type[Exception], ...]:
    """The exception types that are user mistakes (one line, exit 2). A model-file error is one
    only once the agent is loaded, so `slpr evaluate` never imports torch just to name it."""
    from slpr_planner.export import ExportError
    from slpr_planner.planners.base import PlannerConfigError
    from slpr_planner.rl.config import ConfigError
    from slpr_planner.route import RouteFileError
    from slpr_env_server.errors import SceneError

    errors = (CliError, RouteFileError, ExportError, PlannerConfigError, SceneError, ConfigError,
              OSError)
    agent = sys.modules.get("slpr_planner.rl.agent")
    return errors + ((agent.CheckpointError,) if agent is not None else ())


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except _user_errors() as exc:  # evaluated only when an exception arrives
        print(f"slpr {args.command}: error: {exc}", file=sys.stderr)
        return USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
