"""PNG figures of a bench (matplotlib, Agg canvas: no display needed).

methods.png: per method, successes, mean length / lower bound and mean time (Table 3);
per_task.png: per task, length, violation points, potential and free control points by method
(Fig. 11); scenario-<id>.png: maximum return so far against episode, fine-tuning vs retraining
(Fig. 13). The same aggregation rules as report.py.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from slpr_planner.bench.report import PER_TASK_METRICS, main_rows, nanmean
from slpr_planner.bench.runner import BenchResult

DPI = 110


def _bars(axes, groups: list[str], series: dict[str, list[float]], ylabel: str) -> None:
    """Grouped bars: one group per entry of groups, one bar per series (nan: no bar)."""
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for i, (name, values) in enumerate(series.items()):
        axes.bar(x + (i - (len(series) - 1) / 2) * width, np.nan_to_num(values, nan=0.0),
                 width, label=name)
    axes.set_xticks(x, groups, rotation=45, ha="right", fontsize=8)
    axes.set_ylabel(ylabel)
    axes.grid(axis="y", alpha=0.3)


def plot_methods(result: BenchResult, path: Path) -> Path:
    methods = list(result.settings.methods)
    rows = {m: main_rows(result, method=m) for m in methods}
    figure = Figure(figsize=(11, 3.8), layout="constrained")
    panels = figure.subplots(1, 3)
    values = {
        "successes": [sum(r.success for r in rows[m]) for m in methods],
        "length / lower bound (successful)": [
            nanmean(r.length_ratio for r in rows[m] if r.success) for m in methods],
        "mean time (s)": [nanmean(r.time_s for r in rows[m]) for m in methods],
    }
    for axes, (label, series) in zip(panels, values.items()):
        _bars(axes, methods, {label: series}, label)
    panels[1].axhline(1.0, color="k", lw=0.8)
    figure.suptitle(f"{result.scene.name}: methods over {len(result.settings.tasks)} tasks")
    figure.savefig(path, dpi=DPI)
    return path


def plot_per_task(result: BenchResult, path: Path) -> Path:
    tasks, methods = list(result.settings.tasks), list(result.settings.methods)
    figure = Figure(figsize=(max(8.0, 0.9 * len(tasks) + 4), 9), layout="constrained")
    panels = figure.subplots(len(PER_TASK_METRICS), 1, sharex=True)
    for axes, (title, metric, _) in zip(panels, PER_TASK_METRICS):
        # violations are where failures are: every route with a curve; the rest: successes
        counts = (lambda r: r.has_curve) if metric == "violation_points" else (lambda r: r.success)
        series = {m: [nanmean(getattr(r, metric) for r in main_rows(result, t, m) if counts(r))
                      for t in tasks] for m in methods}
        _bars(axes, tasks, series, title)
    handles, labels = panels[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncol=min(len(methods), 9),
                  fontsize=8)
    figure.suptitle(f"{result.scene.name} per task: violation points of every route, the rest "
                    f"of successful routes (no bar: none)")
    figure.savefig(path, dpi=DPI)
    return path


def plot_scenario(result: BenchResult, scenario: str, path: Path) -> Path | None:
    """Fig. 13: running maximum return of the slpr fine-tuned and retrained runs (None when
    neither trained)."""
    curves = [(job, curve) for job, curve in result.curves.items()
              if job.scenario == scenario and job.variant in ("fine-tuned", "retrained")
              and len(curve)]
    if not curves:
        return None
    figure = Figure(figsize=(7, 4), layout="constrained")
    axes = figure.subplots()
    for job, curve in curves:
        best = np.asarray(curve.running_max, dtype=float)
        axes.plot(np.arange(1, len(best) + 1), best, label=f"{job.label} (seed {job.seed})")
    axes.set_xlabel("episode")
    axes.set_ylabel("maximum return so far")
    axes.set_xscale("log")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8)
    figure.suptitle(f"{result.scene.name}, scenario {scenario}: fine-tuning vs retraining")
    figure.savefig(path, dpi=DPI)
    return path


def write_plots(result: BenchResult, out: Path) -> dict[str, Path]:
    """Write every figure under out; keys as report.md refers to them."""
    images = {"methods": plot_methods(result, out / "methods.png"),
              "per_task": plot_per_task(result, out / "per_task.png")}
    for scenario in result.settings.scenarios:
        path = plot_scenario(result, scenario, out / f"scenario-{scenario}.png")
        if path is not None:
            images[f"scenario-{scenario}"] = path
    return images

