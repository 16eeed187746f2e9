"""Start-up figures of the `slpr` command line (issue 12: a one-shot route <= 1.5 s on 2 cores).

    .venv/bin/python benchmarks/bench_start.py [--scene FILE] [--task ID] [--repeat N]

Prints the wall time of whole `slpr` processes (Python start-up included), the median of
--repeat runs and the fastest run (the least disturbed one on a machine shared with other work),
and the median CPU time (user + system). The runs: `slpr --help`, `slpr evaluate`, and `slpr route --method bent|straight` with a
cold table cache (an empty cache folder for every run) and a warm one (a folder filled by one
run before). The cache folder is a temporary one ($SLPR_CACHE_DIR), so the user's own
~/.cache/slpr is neither read nor written. To time another version of the code with the same
script, put its packages first on the path:
PYTHONPATH=OLD/src/slpr_planner:OLD/src/slpr_env_server .venv/bin/python benchmarks/bench_start.py
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
DEFAULT_SCENE = REPOSITORY / "configs" / "scenes" / "engine-default.yaml"
SLPR = Path(sys.executable).with_name("slpr")


def run_s(command: list[str], cache_dir: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of one process, from spawn to exit (output discarded; a failure raises)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env=os.environ | {"SLPR_CACHE_DIR": str(cache_dir)})
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime


def timings_s(command: list[str], repeat: int, cold: bool, cache_dir: Path
              ) -> tuple[float, float, float]:
    """(median wall, fastest wall, median CPU) seconds over repeat runs; cold: each run gets an
    empty cache folder."""
    runs = [run_s(command, Path(tempfile.mkdtemp(dir=cache_dir)) if cold else cache_dir)
            for _ in range(repeat)]
    walls = [w for w, _ in runs]
    return statistics.median(walls), min(walls), statistics.median(c for _, c in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(DEFAULT_SCENE))
    parser.add_argument("--task", default="pipe-2")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="slpr-bench-start-") as work:
        work = Path(work)
        routes = {method: work / f"{method}.json" for method in ("bent", "straight")}

        def route(method: str) -> list[str]:
            return [str(SLPR), "route", "--scene", args.scene, "--task", args.task,
                    "--method", method, "--out", str(routes[method])]

        warm = work / "warm"
        warm.mkdir()
        run_s(route("bent"), warm)  # fills the warm cache and writes the route to evaluate
        evaluate = [str(SLPR), "evaluate", "--scene", args.scene, str(routes["bent"])]
        rows = [("slpr --help", [str(SLPR), "--help"], (False,)),
                ("slpr evaluate", evaluate, (True, False)),
                ("slpr route --method bent", route("bent"), (True, False)),
                ("slpr route --method straight", route("straight"), (True, False))]
        print(f"median of {args.repeat} runs, {args.scene} task {args.task}, load average "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"{'':<45} {'wall':>8} {'fastest':>8} {'CPU':>8}")
        for name, command, modes in rows:
            for cold in modes:
                label = name if len(modes) == 1 else f"{name} ({'cold' if cold else 'warm'} cache)"
                wall, fastest, cpu = timings_s(command, args.repeat, cold, work if cold else warm)
                print(f"{label:<45} {wall:6.2f} s {fastest:6.2f} s {cpu:6.2f} s")


if __name__ == "__main__":
    main()
