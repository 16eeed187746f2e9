"""results.csv and report.md of a bench: the paper's Tables 2-4 and Figs. 11 and 13 on any scene.

Aggregation rules (stated in the report too): a method's mean length, length / lower bound,
potential and free control points are over its successful runs (a failed route's length is not
a length a user could build); mean violation points are over every run that produced a curve
(that is where violations are); mean time is over every run. Per-task cells are the mean over the
seeds that produced a curve, marked ✗ when none of them succeeded and — when none gave a curve.
"""
from __future__ import annotations

import math
import os
import platform
from collections.abc import Callable, Iterable
from pathlib import Path

from slpr_planner.bench.runner import (MAIN, RERUN, RERUN_METHODS, BenchResult, BenchRow,
                                       write_results_csv)

NO_VALUE = "—"
FAILED = "✗"


def nanmean(values: Iterable[float]) -> float:
    """Mean of the non-nan values; nan when there are none."""
    values = [v for v in values if not math.isnan(v)]
    return sum(values) / len(values) if values else math.nan


def _fmt(value: float, digits: int) -> str:
    if math.isnan(value):
        return NO_VALUE
    return "inf" if math.isinf(value) else f"{value:.{digits}f}"


def _table(headers: list[str], lines: list[list[str]]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(cell.replace("|", "\\|") for cell in line) + " |"
            for line in lines]
    return "\n".join(out)


def _successes(rows: list[BenchRow]) -> str:
    return f"{sum(r.success for r in rows)}/{len(rows)}"


def _budgets(rows: list[BenchRow]) -> str:
    return ", ".join(dict.fromkeys(r.budget for r in rows if r.budget)) or NO_VALUE


def _summary_line(rows: list[BenchRow]) -> list[str]:
    """Success, length, ratio, potential, violations, CPs, time of a group of runs."""
    good = [r for r in rows if r.success]
    return [_successes(rows),
            _fmt(nanmean(r.length_mm for r in good), 1),
            _fmt(nanmean(r.length_ratio for r in good), 3),
            _fmt(nanmean(r.mean_potential for r in good), 3),
            _fmt(nanmean(r.violation_points for r in rows if r.has_curve), 1),
            _fmt(nanmean(r.control_points for r in good), 1),
            _fmt(nanmean(r.time_s for r in rows), 1)]


SUMMARY_HEADERS = ["Successes", "Mean length (mm)", "Length / lower bound", "Mean potential",
                   "Mean violation points", "Mean free CPs", "Mean time (s)"]


def main_rows(result: BenchResult, task: str | None = None, method: str | None = None
               ) -> list[BenchRow]:
    """Rows of the runs on the unchanged scene, optionally of one task and/or method."""
    return [r for r in result.rows if r.variant == MAIN and (task is None or r.task == task)
            and (method is None or r.method == method)]


def table3(result: BenchResult) -> str:
    """Per method over all benchmarked tasks (Table 3 of the paper, plus the lower-bound ratio)."""
    lines = [[method, _budgets(main_rows(result, method=method)),
              *_summary_line(main_rows(result, method=method))]
             for method in result.settings.methods]
    return _table(["Method", "Budget", *SUMMARY_HEADERS], lines)


PER_TASK_METRICS: tuple[tuple[str, str, int], ...] = (
    ("Length (mm)", "length_mm", 1), ("Violation points", "violation_points", 1),
    ("Mean potential", "mean_potential", 3), ("Free control points", "control_points", 1))


def _task_cell(rows: list[BenchRow], metric: str, digits: int, seeds: int) -> str:
    curves = [r for r in rows if r.has_curve]
    text = _fmt(nanmean(getattr(r, metric) for r in curves), digits) if curves else NO_VALUE
    if not any(r.success for r in rows):
        text = FAILED if not curves else f"{FAILED} {text}"
    return text + (f" ({_successes(rows)})" if seeds > 1 else "")


def fig11_tables(result: BenchResult) -> str:
    """Per task, one table per metric, methods as columns (Fig. 11 of the paper)."""
    methods, seeds = result.settings.methods, result.settings.seeds
    parts = []
    for title, metric, digits in PER_TASK_METRICS:
        bound = metric == "length_mm"
        lines = []
        for task in result.settings.tasks:
            line = [task]
            if bound:
                line.append(_fmt(result.lower_bounds.get((None, task), math.nan), 1))
            line += [_task_cell(main_rows(result, task, m), metric, digits, seeds)
                     for m in methods]
            lines.append(line)
        headers = ["Task", *(["Lower bound"] if bound else []), *methods]
        parts.append(f"**{title}**\n\n" + _table(headers, lines))
    return "\n\n".join(parts)


def table2(result: BenchResult) -> str:
    """Free-form (slpr) vs bent pipe on the largest-diameter tasks (Table 2: 27 mm)."""
    methods = [m for m in ("slpr", "bent") if m in result.settings.methods]
    if not methods:
        return "Neither slpr nor bent was benchmarked."
    diameters = {r.task: r.diameter_mm for r in main_rows(result)}
    if not diameters:
        return "No runs."
    largest = max(diameters.values())
    lines = []
    for task in (t for t in result.settings.tasks if diameters.get(t) == largest):
        for method in methods:
            rows = main_rows(result, task, method)
            good = [r for r in rows if r.success]
            lines.append([task, method, *_summary_line(rows),
                          _fmt(nanmean(r.min_bend_radius_mm for r in good), 1)])
    headers = ["Task", "Method", *SUMMARY_HEADERS, "Min bend radius (mm)"]
    return f"Tasks of {largest:g} mm diameter.\n\n" + _table(headers, lines)


def table4(result: BenchResult, scenario: str) -> str:
    """The routes after one design change (Table 4 of the paper), with slpr on the unchanged
    scene first for reference."""
    task = result.scene.scenario(scenario).task
    groups: dict[str, list[BenchRow]] = {}
    before = main_rows(result, task, "slpr")
    if before:
        groups["slpr (unchanged scene)"] = before
    for row in result.rows:
        if row.scenario == scenario:
            groups.setdefault(row.method, []).append(row)
    lines = [[label, _budgets(rows), *_summary_line(rows)] for label, rows in groups.items()]
    return f"Scenario `{scenario}` (task {task}).\n\n" + _table(["Method", "Budget",
                                                                  *SUMMARY_HEADERS], lines)


def shortest_per_task(result: BenchResult) -> str:
    """Per task: the method with the shortest successful route, and slpr's length against it."""
    lines = []
    for task in result.settings.tasks:
        good = [r for r in main_rows(result, task) if r.success]
        if not good:
            lines.append([task, NO_VALUE, NO_VALUE, NO_VALUE])
            continue
        best = min(good, key=lambda r: r.length_mm)
        slpr = [r.length_mm for r in good if r.method == "slpr"]
        lines.append([task, best.method, _fmt(best.length_mm, 1),
                      _fmt(min(slpr) / best.length_mm, 3) if slpr else FAILED])
    return _table(["Task", "Shortest successful", "Length (mm)", "slpr / shortest"], lines)


def _cut(text: str, limit: int) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit - 1] + "…"


def _machine() -> str:
    return (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, Python "
            f"{platform.python_version()} (timings on a shared machine are noisy)")


def command_line(result: BenchResult, out: str | Path) -> str:
    """The `slpr bench` command that repeats this bench, every default spelled out."""
    s = result.settings
    parts = ["slpr bench", f"--scene {result.scene.path}", *(["--quick"] if s.quick else []),
             "--methods " + " ".join(s.methods), "--tasks " + " ".join(s.tasks),
             "--scenarios" + "".join(f" {x}" for x in s.scenarios), f"--seeds {s.seeds}",
             f"--budget-s {s.budget_s:g}",
             *([f"--episodes {s.episodes}"] if s.episodes is not None else []),
             f"--finetune-episodes {s.finetune_episodes}", f"--out {out}"]
    return " ".join(parts)


def write_report(result: BenchResult, out: str | Path,
                 plot: Callable[[BenchResult, Path], dict[str, Path]] | None = None) -> Path:
    """Write out/results.csv and out/report.md (plot: writes the PNGs and names them by key,
    see plots.write_plots)."""
    out = Path(out)
    command = command_line(result, out)
    write_results_csv(result.rows, out / "results.csv")
    images = plot(result, out) if plot is not None else {}
    settings = result.settings

    def image(key: str) -> str:
        return f"\n\n![{key}]({images[key].name})" if key in images else ""

    budgets = [f"- `{m}`: {_budgets(main_rows(result, method=m))}" for m in settings.methods]
    sections = [
        f"# Benchmark of scene `{result.scene.name}`",
        f"Command: `{command}`\n\nScene: `{result.scene.path}`; {len(settings.tasks)} tasks, "
        f"{len(settings.methods)} methods, {settings.seeds} seed(s), scenarios: "
        f"{', '.join(settings.scenarios) or 'none'}{' (quick mode)' if settings.quick else ''}."
        f"\n\nMachine: {_machine()}. Total wall time: {result.wall_s / 60:.1f} min.",
        "## Budgets\n\nThe same wall-clock budget per run for every method that takes one; slpr "
        "trains for a number of episodes (its time column is training plus verification); "
        "one-shot methods have none. OMPL seeds its generator once per process (the first "
        "run's seed), and every budgeted method's result depends on how many iterations the "
        "machine's load allowed.\n\n" + "\n".join(budgets),
        "## How to read the tables\n\nLength / lower bound divides by "
        "`slpr_planner.lower_bound.length_lower_bound` (a geodesic bound no valid route can "
        "undercut). Means of length, ratio, potential and free control points are over "
        "successful runs (so mean lengths of methods with different successes cover different "
        "tasks: compare the ratio); mean violation points over every run that produced a curve; "
        "mean time over every run. Per-task cells average the seeds that produced a curve; "
        f"{FAILED}: no seed succeeded, {NO_VALUE}: no curve. Full rows: results.csv; routes: routes/; "
        "3D comparison: bench.rrd (and scenario-<id>.rrd), open with `rerun FILE`.",
        "## Table 3 style: per method\n\n" + table3(result) + image("methods"),
        "## Shortest successful route per task\n\n" + shortest_per_task(result),
        "## Fig. 11 style: per task\n\n" + fig11_tables(result) + image("per_task"),
        "## Table 2 style: free-form (slpr) vs bent pipe\n\n" + table2(result),
    ]
    if settings.scenarios:
        parts = [table4(result, s) + image(f"scenario-{s}") for s in settings.scenarios]
        peers = ", ".join(m for m in RERUN_METHODS if m in settings.methods) or "no peers"
        sections.append(
            "## Table 4 / Fig. 13 style: design changes\n\n`slpr-old-policy`: the model trained "
            "on the unchanged scene applied as is (0 episodes); `slpr-fine-tuned`: that model "
            f"trained {settings.finetune_episodes} more episodes; `slpr-retrained`: a new model "
            f"trained from scratch; {peers} {RERUN} under the budget. The plot: maximum return so far against episode, "
            "fine-tuning vs retraining.\n\n" + "\n\n".join(parts))
    failed = [r for r in result.rows if not r.success]
    if failed:
        crashed = any(r.message.startswith("crashed:") for r in failed)
        sections.append(
            "## Failed runs\n\n" + ("Tracebacks of crashed runs in errors.log. " if crashed
                                     else "") + "Messages cut at 160 characters (full: "
            "results.csv).\n\n" + _table(
                ["Task", "Method", "Scenario", "Seed", "Why"],
                [[r.task, r.method, r.scenario or NO_VALUE, str(r.seed), _cut(r.message, 160)]
                 for r in failed]))
    path = out / "report.md"
    path.write_text("\n\n".join(sections) + "\n")
    return path
