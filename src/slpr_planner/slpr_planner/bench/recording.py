"""Rerun recordings of a bench: every method's route per task, to compare them in 3D.

bench.rrd: the unchanged scene (slpr_env_server.recording.log_scene) and, per task and method,
one route at routes/<task>/<method> (slpr_planner.recording.log_route): the shortest successful
seed, else the first that produced a curve. scenario-<id>.rrd: the scene with the scenario
applied and the routes of its runs (routes/<task>/slpr-fine-tuned, routes/<task>/bsrrt, ...).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from slpr_planner.bench.runner import MAIN, BenchResult
from slpr_planner.route import Route


def _representative(routes: list[Route]) -> Route | None:
    good = [r for r in routes if r.success]
    if good:
        return min(good, key=lambda r: r.metrics.length)
    return next((r for r in routes if r.curve is not None), None)


def _write(path: Path, environment, groups: dict[tuple[str, str], list[Route]]) -> Path:
    from slpr_env_server.recording import PIPE_PALETTE, log_legend, log_scene, open_recording
    from slpr_planner.recording import log_route

    rec = open_recording("slpr-bench", path)
    log_scene(rec, environment, training=False)
    # Several methods share a task here: a colour per method tells them apart (and replaces the pipe legend).
    labels = list(dict.fromkeys(label for _, label in groups))
    colors = {label: PIPE_PALETTE[i % len(PIPE_PALETTE)] for i, label in enumerate(labels)}
    log_legend(rec, "Methods", colors, "Routes at routes/<task>/<method>; red: violations and closest approaches.")
    for (_, label), routes in groups.items():
        route = _representative(routes)
        if route is not None:  # entity path from the bench label (slpr-fine-tuned, ...)
            log_route(rec, replace(route, method=label), environment, color=colors[label])
    rec.flush()
    return path


def write_recordings(result: BenchResult, out: str | Path) -> list[Path]:
    """Write bench.rrd and one scenario-<id>.rrd per scenario under out; their paths."""
    out = Path(out)
    by_scenario: dict[str | None, dict[tuple[str, str], list[Route]]] = {}
    for job in result.jobs:
        if job in result.routes:
            key = None if job.variant == MAIN else job.scenario
            by_scenario.setdefault(key, {}).setdefault((job.task, job.label), []).append(
                result.routes[job])
    paths = []
    for scenario, groups in by_scenario.items():
        name = "bench.rrd" if scenario is None else f"scenario-{scenario}.rrd"
        paths.append(_write(out / name, result.environments[scenario], groups))
    return paths
