"""Environment model figures on the default scene (issue 3 targets on 2 cores, s = 19 mm).

    PYTHONPATH=src/slpr_env_server .venv/bin/python benchmarks/bench_environment.py [--scene FILE] [--repeat N]

Prints the full table build (obstacle models + table), one-obstacle incremental updates, a batch
query of 100,000 points and 10 rays for 1,000 points, each with its ratio to the full build; then
the lift and restore of every task's pipe (each a straight line between its ports here), which a
layout's probe and rip-up do round their plans (`EngineEnvironment.lifted`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.layout_space import to_cartesian
from slpr_env_server.pipes import pipe_id
from slpr_env_server.scene import load_scene

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "engine-default.yaml"
TARGETS = {"full build": 3.0, "incremental update": 0.3, "query 100k points": 0.010, "rays 1000 points": 0.020}


def best_of(repeat: int, action) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        action()
        times.append(time.perf_counter() - start)
    return min(times)


def random_points(environment: EngineEnvironment, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    layout = environment.layout
    zrt = np.column_stack(
        [
            rng.uniform(layout.z_min, layout.z_max, count),
            rng.uniform(layout.rho_min, layout.rho_max, count),
            rng.uniform(-np.pi, np.pi, count),
        ]
    )
    return to_cartesian(zrt)


def add_port_lines(environment: EngineEnvironment, step_mm: float = 5.0) -> list[str]:
    """Register each task's pipe as the straight line between its ports; -> the pipe ids."""
    ids = []
    for task in environment.scene.tasks:
        a, b = np.asarray(task.start.point, float), np.asarray(task.target.point, float)
        count = max(int(np.ceil(np.linalg.norm(b - a) / step_mm)), 1)
        environment.add_pipe(pipe_id(task.id), a + np.linspace(0.0, 1.0, count + 1)[:, None] * (b - a), task.diameter)
        ids.append(pipe_id(task.id))
    return ids


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(DEFAULT_SCENE))
    parser.add_argument("--diameter", type=float, default=19.0)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    start = time.perf_counter()
    scene = load_scene(args.scene)
    load_seconds = time.perf_counter() - start

    def full_build():
        return EngineEnvironment.from_scene(scene).table(args.diameter)

    figures = {"full build": best_of(args.repeat, full_build)}
    environment = EngineEnvironment.from_scene(scene)
    table = environment.table(args.diameter)
    updates = []
    for scenario in scene.scenarios:
        start = time.perf_counter()
        environment.apply_scenario(scenario.id)
        updates.append(time.perf_counter() - start)
    spec = scene.obstacles[0]
    start = time.perf_counter()
    environment.remove_obstacle(spec.id)
    updates.append(time.perf_counter() - start)
    start = time.perf_counter()
    environment.add_obstacle(spec)
    updates.append(time.perf_counter() - start)
    figures["incremental update"] = max(updates)

    points = random_points(environment, 100_000, seed=0)
    table.query(points)
    figures["query 100k points"] = best_of(args.repeat * 4, lambda: table.query(points))
    starts = random_points(environment, 1000, seed=1)
    table.rays(starts)
    figures["rays 1000 points"] = best_of(args.repeat * 4, lambda: table.rays(starts))

    print(f"scene {scene.name}: table {table.shape} cells of {table.cell_size:g} mm, {len(scene.obstacles)} obstacles")
    print(f"scene loading and validation (meshes, ports; not part of the build): {load_seconds:.3f} s")
    print(f"{'figure':22s} {'seconds':>10s} {'target':>8s} {'ratio to full build':>20s}")
    for name, seconds in figures.items():
        print(f"{name:22s} {seconds:10.4f} {TARGETS[name]:8.3f} {seconds / figures['full build']:20.4f}")
    print(f"incremental updates measured: {', '.join(f'{u:.3f}' for u in updates)} s (2 scenarios, remove, add)")

    pipes = add_port_lines(environment)
    environment.table(args.diameter)  # the pipes in the table before it is timed

    def lift_and_restore() -> None:
        with environment.lifted(pipes):
            environment.table(args.diameter)
        environment.table(args.diameter)

    print(f"lift and restore of {len(pipes)} pipes: {best_of(args.repeat, lift_and_restore):.4f} s")


if __name__ == "__main__":
    main()
