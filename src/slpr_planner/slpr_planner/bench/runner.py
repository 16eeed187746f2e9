"""Run the benchmark: each method on each task and seed under one budget, then the scenarios.

Budgets: a method whose planner takes `budget_s` (bsrrt, qpso, sac, ompl-*) gets the same
wall-clock budget per run; slpr trains for `episodes` (its budget is episodes, not seconds);
bent and straight are one-shot constructions without a budget. Every row states the budget it
ran under. Every run ends as a row: a RoutingError (through run_planner) or any other exception
becomes success false with the message (the traceback goes to errors.log), so one broken method
never loses the other results.

Scenarios (Table 4 / Fig. 13 of the paper), for each scenario and seed, on the scene with the
scenario applied (a fresh environment per scenario):
- `slpr-old-policy`: the model the main slpr run trained on the unchanged scene, as is (0 episodes);
- `slpr-fine-tuned`: that model trained `finetune_episodes` more (the paper: 100);
- `slpr-retrained`: a fresh model trained for `episodes`, as in the main run;
- `bsrrt` and `qpso` re-run under the budget (those of them that are benchmarked).
The slpr variants run only when slpr is benchmarked (they need its model of the unchanged scene).

Quick mode (QUICK, `slpr bench --quick`): every task, method and scenario of the scene with one
seed, 3 s budgets and 300 slpr episodes (fine-tuning still 100): a smoke check, not a result;
the default scene's 127 runs took 5.8-6.6 min on 2 cores. slpr learns only the short tasks in 300
episodes; its paper budget is the full mode's 5000.

Output files under the bench folder: results.csv (rewritten after every run, so a bench cut
short keeps its rows), routes/<main|scenario>/<task>/<method>-seed<s>.json,
models/<task>/seed-<s>/ (slpr models of the unchanged scene), curves/<main|scenario>/<task>/
<method>-seed<s>.csv (slpr training curves), errors.log (tracebacks of crashed runs).
"""
from __future__ import annotations

import csv
import math
import shutil
import sys
import time
import traceback
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, fields
from pathlib import Path

from slpr_planner.route import Route

PREFERRED_ORDER = ("slpr", "sac", "bsrrt", "qpso", "ompl-rrtstar", "ompl-bitstar",
                   "ompl-informed", "bent", "straight")
RERUN_METHODS = ("bsrrt", "qpso")   # the peers Table 4 re-runs after a design change
MAIN = "main"                       # variant of the runs on the unchanged scene
SLPR_VARIANTS = ("old-policy", "fine-tuned", "retrained")
RERUN = "re-run"
QUICK = {"seeds": 1, "budget_s": 3.0, "episodes": 300, "finetune_episodes": 100}
FULL = {"seeds": 1, "budget_s": 10.0, "episodes": None, "finetune_episodes": 100}


class BenchError(ValueError):
    """A bench request that cannot run; str() says which option to change."""


class MissingModel(Exception):
    """An slpr scenario variant whose model of the unchanged scene was never saved."""


@dataclass(frozen=True)
class BenchSettings:
    """What to run. methods, tasks, scenarios: ids in run order; seeds: seeds 0..seeds-1;
    budget_s: wall-clock budget (s) per run of the methods that take one; episodes: slpr
    training episodes (None: its config's, 5000); finetune_episodes: slpr episodes after a
    change; quick: the QUICK defaults were used."""

    methods: tuple[str, ...]
    tasks: tuple[str, ...]
    scenarios: tuple[str, ...]
    seeds: int
    budget_s: float
    episodes: int | None
    finetune_episodes: int
    quick: bool = False

    @classmethod
    def resolve(cls, scene, *, methods=None, tasks=None, scenarios=None, seeds=None,
                budget_s=None, episodes=None, finetune_episodes=None, quick=False
                ) -> "BenchSettings":
        """Settings with the defaults filled in (QUICK or FULL for numbers; every registered
        method, every task, every scenario whose task is benchmarked), checked against scene."""
        from slpr_planner.planners import available_methods

        known = available_methods()
        methods = list(methods) if methods else (
            [m for m in PREFERRED_ORDER if m in known] + [m for m in known
                                                          if m not in PREFERRED_ORDER])
        unknown = [m for m in methods if m not in known]
        if unknown:
            raise BenchError(f"--methods: unknown {', '.join(unknown)}; available: "
                             f"{', '.join(known)}")
        tasks = list(tasks) if tasks else [t.id for t in scene.tasks]
        for task_id in tasks:
            scene.task(task_id)  # SceneError names the unknown id
        if scenarios is None:
            scenarios = [s.id for s in scene.scenarios if s.task in tasks]
        for scenario_id in scenarios:
            if scene.scenario(scenario_id).task not in tasks:
                raise BenchError(f"--scenarios: scenario '{scenario_id}' changes the scene for "
                                 f"task '{scene.scenario(scenario_id).task}', which --tasks "
                                 f"leaves out; add it to --tasks")
        numbers = QUICK if quick else FULL
        given = {"seeds": seeds, "budget_s": budget_s, "episodes": episodes,
                 "finetune_episodes": finetune_episodes}
        values = numbers | {k: v for k, v in given.items() if v is not None}
        if values["seeds"] < 1:
            raise BenchError(f"--seeds must be at least 1, got {values['seeds']}")
        if not values["budget_s"] > 0:
            raise BenchError(f"--budget-s must be > 0 s, got {values['budget_s']}")
        for key in ("episodes", "finetune_episodes"):
            if values[key] is not None and values[key] < 0:
                raise BenchError(f"--{key.replace('_', '-')} must be >= 0, got {values[key]}")
        return cls(tuple(dict.fromkeys(methods)), tuple(dict.fromkeys(tasks)),
                   tuple(dict.fromkeys(scenarios)), quick=quick, **values)


@dataclass(frozen=True)
class Job:
    """One run: method on task with seed; variant MAIN on the unchanged scene, else a scenario
    variant (SLPR_VARIANTS or RERUN) on the scene with scenario applied."""

    task: str
    method: str
    seed: int
    variant: str = MAIN
    scenario: str | None = None

    @property
    def label(self) -> str:
        """The method as tables and the recording name it: slpr-fine-tuned, bsrrt, ..."""
        return self.method if self.variant in (MAIN, RERUN) else f"{self.method}-{self.variant}"

    @property
    def stem(self) -> str:
        return f"{self.scenario or MAIN}/{self.task}/{self.label}-seed{self.seed}"


@dataclass
class BenchRow:
    """One run's result (a results.csv row). Lengths in mm; nan where the run gave no curve."""

    scene: str
    task: str
    diameter_mm: float
    method: str           # Job.label
    variant: str
    scenario: str         # "" on the unchanged scene
    seed: int
    budget: str           # what the method ran under, e.g. "10 s", "300 episodes"
    success: bool
    message: str
    length_mm: float
    lower_bound_mm: float
    length_ratio: float   # length / lower bound
    mean_potential: float
    violation_points: float
    control_points: float
    min_bend_radius_mm: float
    min_clearance_mm: float
    time_s: float         # the method's own time (training + verification for slpr)
    wall_s: float         # the whole run, evaluation included
    table_verdict: bool
    exact_verdict: bool

    @property
    def has_curve(self) -> bool:
        return not math.isnan(self.length_mm)

    @classmethod
    def columns(cls) -> list[str]:
        return [f.name for f in fields(cls)]


def write_results_csv(rows: Iterable[BenchRow], path: str | Path) -> Path:
    """One line per run, columns BenchRow.columns(); empty where a run gave no value (nan)."""
    path = Path(path)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(BenchRow.columns())
        for row in rows:
            writer.writerow(["" if isinstance(v, float) and math.isnan(v) else v
                             for v in (getattr(row, c) for c in BenchRow.columns())])
    return path


@dataclass
class BenchResult:
    """Everything a report needs: rows in run order, the route and (slpr) training curve of each
    job, the environments (key None: the unchanged scene) and the total wall time (s)."""

    scene: object
    settings: BenchSettings
    rows: list[BenchRow]
    jobs: list[Job]
    routes: dict[Job, Route]
    curves: dict[Job, object]
    environments: dict[str | None, object]
    lower_bounds: dict[tuple[str | None, str], float]
    wall_s: float


def plan_jobs(scene, settings: BenchSettings) -> list[Job]:
    """Main runs task by task, then each scenario's variants."""
    seeds = range(settings.seeds)
    jobs = [Job(t, m, s) for t in settings.tasks for m in settings.methods for s in seeds]
    for scenario_id in settings.scenarios:
        task = scene.scenario(scenario_id).task
        for s in seeds:
            if "slpr" in settings.methods:
                jobs += [Job(task, "slpr", s, v, scenario_id) for v in SLPR_VARIANTS]
            jobs += [Job(task, m, s, RERUN, scenario_id) for m in RERUN_METHODS
                     if m in settings.methods]
    return jobs


class _TimeLeft:
    """Seconds left: the mean wall time of the completed runs of the same method and variant,
    else of the same method, else the budget."""

    def __init__(self, settings: BenchSettings) -> None:
        self.settings = settings
        self.done: dict[tuple[str, str], list[float]] = defaultdict(list)

    def add(self, job: Job, wall_s: float) -> None:
        self.done[job.method, job.variant].append(wall_s)

    def estimate(self, job: Job) -> float:
        seen = self.done.get((job.method, job.variant)) or [
            w for (method, _), walls in self.done.items() if method == job.method for w in walls]
        return sum(seen) / len(seen) if seen else self.settings.budget_s

    def left(self, jobs: list[Job]) -> float:
        return sum(self.estimate(job) for job in jobs)


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


class _Bench:
    """Runs jobs against cached environments and lower bounds; writes per-run files."""

    def __init__(self, scene, settings: BenchSettings, out: Path) -> None:
        from slpr_env_server.environment import EngineEnvironment

        self.scene, self.settings, self.out = scene, settings, out
        self.environments = {None: EngineEnvironment.from_scene(scene)}
        self.lower_bounds: dict[tuple[str | None, str], float] = {}
        self.errors = out / "errors.log"
        self.errors.unlink(missing_ok=True)

    def environment(self, scenario: str | None):
        if scenario not in self.environments:
            from slpr_env_server.environment import EngineEnvironment

            environment = EngineEnvironment.from_scene(self.scene)
            environment.apply_scenario(scenario)
            self.environments[scenario] = environment
        return self.environments[scenario]

    def lower_bound(self, scenario: str | None, task) -> float:
        from slpr_planner.lower_bound import length_lower_bound

        key = (scenario, task.id)
        if key not in self.lower_bounds:
            try:
                self.lower_bounds[key] = length_lower_bound(self.environment(scenario), task)
            except Exception:  # the ratio column is lost, not the run
                self._log_error(f"lower bound of {task.id} ({scenario or MAIN})")
                self.lower_bounds[key] = math.nan
        return self.lower_bounds[key]

    def _log_error(self, what: str) -> str:
        with self.errors.open("a") as handle:
            handle.write(f"--- {what}\n{traceback.format_exc()}\n")
        return traceback.format_exc(limit=0).strip().splitlines()[-1]

    def model_dir(self, job: Job) -> Path:
        return self.out / "models" / job.task / f"seed-{job.seed}"

    def planner(self, job: Job):
        """(planner, budget text) for the job."""
        from slpr_planner.planners import PlannerConfigError, get_planner

        settings = self.settings
        if job.method == "slpr":
            config: dict = {"seed": job.seed}
            if job.variant in ("old-policy", "fine-tuned"):
                model = self.model_dir(job)
                if not model.is_dir():
                    raise MissingModel(f"no slpr model of the unchanged scene for {job.task} "
                                       f"seed {job.seed}: its main run saved none (see its row)")
                episodes = 0 if job.variant == "old-policy" else settings.finetune_episodes
                config |= {"from_model": str(model), "episodes": episodes}
            else:
                config["episodes"] = settings.episodes
                if job.variant == MAIN:  # a stale model of an earlier bench must not stand in
                    shutil.rmtree(self.model_dir(job), ignore_errors=True)
                    config["save_model"] = str(self.model_dir(job))
            planner = get_planner("slpr", **config)
            episodes = planner.config.episodes if planner.episodes is None else planner.episodes
            return planner, f"{episodes} episodes"
        try:  # the same wall-clock budget for every method that takes one
            return (get_planner(job.method, seed=job.seed, budget_s=settings.budget_s),
                    f"{settings.budget_s:g} s")
        except PlannerConfigError:
            return get_planner(job.method, seed=job.seed), "none (one-shot)"

    def run(self, job: Job, progress) -> tuple[BenchRow, Route, object]:
        """Run one job; never raises (a crash becomes a failed row)."""
        from slpr_planner.planners import run_planner

        task = self.scene.task(job.task)
        budget, curve, lower_bound = "", None, math.nan
        started = time.perf_counter()
        try:
            environment = self.environment(job.scenario)
            lower_bound = self.lower_bound(job.scenario, task)
            started = time.perf_counter()  # the run's time leaves the cached bound out
            planner, budget = self.planner(job)
            route = run_planner(planner, task, environment, scenario=job.scenario,
                                progress=progress)
            result = getattr(planner, "last_result", None)
            curve = None if result is None else result.curve
        except MissingModel as missing:
            route = self._failed(job, task, str(missing))
        except Exception:  # a crashing method must not lose the other results
            route = self._failed(job, task, f"crashed: {self._log_error(job.stem)}")
        wall_s = time.perf_counter() - started
        self._write(job, route, curve)
        return _row(self.scene.name, task, job, budget, route, lower_bound, wall_s), route, curve

    def _failed(self, job: Job, task, message: str) -> Route:
        return Route(task=task.id, method=job.method, scene=self.scene.name,
                     diameter=task.diameter, success=False, scenario=job.scenario,
                     message=message)

    def _write(self, job: Job, route: Route, curve) -> None:
        path = self.out / "routes" / f"{job.stem}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            route.to_json(path)
        except ValueError:  # a non-finite metric: the row keeps the figures
            self._log_error(f"route JSON {path}")
        if curve is not None and len(curve):
            path = self.out / "curves" / f"{job.stem}.csv"
            path.parent.mkdir(parents=True, exist_ok=True)
            curve.to_csv(path)


def _row(scene: str, task, job: Job, budget: str, route: Route, lower_bound: float,
         wall_s: float) -> BenchRow:
    m = route.metrics
    nan = math.nan
    length = m.length if m else nan
    ratio = length / lower_bound if m and math.isfinite(lower_bound) and lower_bound > 0 else nan
    return BenchRow(
        scene=scene, task=task.id, diameter_mm=float(task.diameter), method=job.label,
        variant=job.variant, scenario=job.scenario or "", seed=job.seed, budget=budget,
        success=bool(route.success), message=route.message, length_mm=length,
        lower_bound_mm=lower_bound, length_ratio=ratio,
        mean_potential=m.mean_potential if m else nan,
        violation_points=float(m.violation_points) if m else nan,
        control_points=float(m.control_points) if m else nan,
        min_bend_radius_mm=m.min_bend_radius if m else nan,
        min_clearance_mm=m.min_clearance if m else nan,
        time_s=m.time_s if m and m.time_s > 0 else wall_s, wall_s=wall_s,
        table_verdict=bool(m and m.table_verdict), exact_verdict=bool(m and m.exact_verdict))


def run_bench(scene, settings: BenchSettings, out: str | Path, show_progress: bool = True
              ) -> BenchResult:
    """Run every job of settings on scene (a loaded Scene), writing per-run files under out.

    show_progress: a tqdm bar on stderr naming the running task and method and the time left.
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    bench = _Bench(scene, settings, out)
    jobs = plan_jobs(scene, settings)
    clock = _TimeLeft(settings)
    rows, routes, curves = [], {}, {}
    bar = tqdm(total=len(jobs), unit="run", file=sys.stderr, dynamic_ncols=True,
               disable=not show_progress)
    try:
        for index, job in enumerate(jobs):
            where = f" @{job.scenario}" if job.scenario else ""
            left = f"~{_duration(clock.left(jobs[index:]))} left"
            bar.set_description_str(f"{job.task} {job.label}{where} seed {job.seed}")
            bar.set_postfix_str(left)
            progress = lambda text, fraction: bar.set_postfix_str(f"{text[:60]} | {left}")
            row, route, curve = bench.run(job, progress)
            clock.add(job, row.wall_s)
            rows.append(row)
            write_results_csv(rows, out / "results.csv")  # a cut-short bench keeps its rows
            routes[job] = route
            if curve is not None:
                curves[job] = curve
            bar.update(1)
    finally:
        bar.close()
    return BenchResult(scene, settings, rows, jobs, routes, curves, bench.environments,
                       bench.lower_bounds, time.perf_counter() - started)
