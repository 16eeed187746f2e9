"""Fine-tuning the engine policy in the background after a design change (issue 12).

An engine model (`rl.engine_model`) is pretrained on one set of obstacles. When the planner
applies a state whose obstacles differ (`EngineModel.stale_for`), `EngineTuner.on_change` starts
a short fine-tune (`rl.pretrain.pretrain` with ``init_from``) on a snapshot of that state, and
every route meanwhile goes on at once with the model in use. A finished fine-tune is a complete
model directory in the planner's own folder next to the user's model,
``<model>.tuned/v<version>-<obstacles sha256[:12]>``, made visible by one rename, so no reader
ever sees half a model; `EngineTuner.model` then names it and the planner routes with it from
its next plan on (`engine_routing.load_policy` loads it once). The user's model is never
written. A change to other obstacles during a fine-tune supersedes it: it is stopped and a new
one starts from the model in use. Obstacles a model already knows (the user's, or an earlier
fine-tune's, found by the name) take that model at once, without training.

The fine-tune runs in a child process (``python -m slpr_planner.engine_tuner JOB``) at a lower
priority (nice 10), not in a thread: PPO's rollouts are Python and numpy between small torch
calls, so a thread holds the GIL for much of every step. Measured on 2 shared cores
(engine-default, scenario modified-obstacle, pipe-9 routed with the engine model over and over
during a 60 s fine-tune): 0.55-0.72 s a route alone, 0.88 s (median) beside the child process,
1.47 s beside a thread. The child rebuilds the environment from the scene file plus the
snapshot's obstacles; registered pipes are left out on purpose: they change with every route
and are no part of the engine's design (`stale_for` ignores them too).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_env_server.table_cache import default_directory
from slpr_planner.mirror import EnvironmentMirror
from slpr_planner.rl.agent import CheckpointError
from slpr_planner.rl.engine_model import ENGINE_FILE, TABLES_DIR, EngineModel, obstacles_sha256

if TYPE_CHECKING:
    from slpr_planner.rl.pretrain import PretrainConfig

TUNED_SUFFIX = ".tuned"  # <model>.tuned/: the planner's fine-tuned versions of <model>
JOB_FILE = "job.json"
OBSTACLES_FILE = "obstacles.npz"
LOG_FILE = "finetune.log"
MODEL_DIR = "model"  # inside the staging folder, renamed to the version's folder when complete
KEEP_MODELS = 3  # fine-tuned versions kept besides the one in use (older ones are deleted)
NICE = 10  # the child's niceness: a route in the planner gets the cores first
STOP_WAIT_S = 5.0  # how long a superseded child may take to exit after SIGTERM


@dataclass(frozen=True)
class TuneJob:
    """What one child process trains (``job.json`` in its staging folder).

    scene: the scene file; cell_size: the env_server's table cell size (mm; None = each table's
    pipe diameter); version: the env_server's version of the snapshot; init_from: the model to
    go on from; budget_s: training wall time; staging: the folder the child writes in (the
    snapshot's obstacles, its log, the model); out: the folder the model is renamed to; tables:
    folders of cached potential tables to load before the changed obstacles are applied.
    """

    scene: str
    cell_size: float | None
    version: int
    init_from: str
    budget_s: float
    seed: int
    staging: str
    out: str
    tables: list[str]

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> TuneJob:
        return cls(**json.loads(Path(path).read_text()))


def save_obstacles(environment: EngineEnvironment, path: Path) -> None:
    """The environment's obstacles (ids, meshes in mm, attractive flags) as one npz file."""
    meshes = environment.obstacle_meshes()
    arrays = {"ids": np.array(list(meshes), dtype=str),
              "attractive": np.array([environment.obstacle(i).attractive for i in meshes], dtype=bool)}
    for k, mesh in enumerate(meshes.values()):
        arrays[f"vertices_{k}"] = np.asarray(mesh.vertices, float)
        arrays[f"faces_{k}"] = np.asarray(mesh.faces, np.int64)
    np.savez(path, **arrays)


def load_obstacles(path: Path) -> dict[str, tuple[trimesh.Trimesh, bool]]:
    """What `save_obstacles` wrote, as `EnvironmentMirror.sync` takes it: id -> (mesh mm, attractive)."""
    with np.load(path) as data:
        return {str(obstacle_id): (trimesh.Trimesh(data[f"vertices_{k}"], data[f"faces_{k}"], process=False),
                                   bool(data["attractive"][k]))
                for k, obstacle_id in enumerate(data["ids"])}


def snapshot_environment(job: TuneJob) -> EngineEnvironment:
    """The environment of the job's snapshot: the scene file's, its cached tables loaded while
    it still is the scene's (so they are updated, not built), then the snapshot's obstacles."""
    environment = EngineEnvironment.from_scene(load_scene(job.scene), cell_size=job.cell_size)
    for directory in job.tables:
        environment.load_tables(directory)
    EnvironmentMirror(environment, register_pipes=False).sync(
        load_obstacles(Path(job.staging) / OBSTACLES_FILE), job.version)
    environment.version = job.version  # the model records the env_server's version it was tuned for
    return environment


def finetune_settings(model: EngineModel, budget_s: float) -> PretrainConfig:
    """The model's own pretraining settings (task distribution, pools, held-out check) with the
    fine-tune's budget and a held-out check half-way and at the end."""
    from slpr_planner.rl.pretrain import PretrainConfig  # torch: in the fine-tune's process only
    from slpr_planner.rl.task_sampler import TaskDistribution

    stored = dict(model.pretrain.get("settings", {}))
    known = {f.name for f in fields(PretrainConfig)}
    distribution = {k: v for k, v in dict(stored.pop("distribution", {})).items()
                    if k in {f.name for f in fields(TaskDistribution)}}
    settings = {k: v for k, v in stored.items() if k in known}
    return PretrainConfig(**settings | {"budget_s": float(budget_s), "eval_every_s": float(budget_s) / 2.0,
                                        "distribution": TaskDistribution(**distribution)})


def run_job(job: TuneJob) -> Path:
    """Fine-tune job.init_from on the snapshot and rename the result to job.out (the child's work).

    Exits when the planner that started it is gone (its parent changes), so no orphan trains on."""
    parent = os.getppid()

    def progress(_) -> None:
        if os.getppid() != parent:
            raise SystemExit("the planner that started this fine-tune exited")

    from slpr_planner.rl.pretrain import pretrain

    environment = snapshot_environment(job)
    init = EngineModel.load(job.init_from)
    model = pretrain(environment, settings=finetune_settings(init, job.budget_s), seed=job.seed,
                     progress=progress, init_from=init)
    staged = model.save(Path(job.staging) / MODEL_DIR)
    out = Path(job.out)
    try:
        staged.rename(out)
    except OSError:
        if not (out / ENGINE_FILE).is_file():
            raise  # another planner renaming the same version first is fine; anything else is not
    print(json.dumps(model.summary() | {"out": str(out)}), flush=True)
    return out


@dataclass
class _Run:
    """A fine-tune in flight: its job, the obstacles it tunes for, the child process."""

    job: TuneJob
    target: str  # obstacles_sha256 of the snapshot
    process: subprocess.Popen
    started: float


class EngineTuner:
    """Keeps the engine model in use up to date with the environment's obstacles (module docstring).

    model: the user's engine model directory; scene: the scene file the planner and env_server
    load; budget_s: wall time of one fine-tune (> 0); logger: anything with info / warning /
    error (the planner node's logger). `on_change` and `model` are called from the planner's
    worker thread; a watcher thread per fine-tune waits for its child and logs its end.
    """

    def __init__(self, model: str | Path, scene: str | Path, budget_s: float, *, seed: int = 0,
                 logger=None) -> None:
        if not budget_s > 0.0:
            raise ValueError(f"a fine-tune needs a positive budget, got {budget_s} s")
        self.base = Path(model)
        self.root = self.base.with_name(self.base.name + TUNED_SUFFIX)
        self.scene = str(scene)
        self.budget_s = float(budget_s)
        self.seed = int(seed)
        self.logger = logger or logging.getLogger(__name__)
        self._lock = threading.Lock()
        self._model = self.base
        self._run: _Run | None = None
        self._base_sha: str | None = None
        self._disabled = ""  # why no fine-tune is started (a model that cannot be read or used)

    @property
    def model(self) -> Path:
        """The model directory routes use now."""
        with self._lock:
            return self._model

    @property
    def running(self) -> bool:
        with self._lock:
            return self._run is not None

    def on_change(self, environment: EngineEnvironment, version: int | None = None) -> None:
        """The planner now plans on environment, the env_server's `version` of it (default: the
        environment's own counter; a mirror's is not the env_server's: its lifts and reservations
        move it on): start (or supersede) a fine-tune when no model knows its obstacles; switch at
        once to one that does."""
        version = environment.version if version is None else int(version)
        target = obstacles_sha256(environment)
        with self._lock:
            run = self._run
        if run is not None and run.target == target:
            return  # already tuning for these obstacles
        known = self._model_for(target)
        if known is None and not self._usable(environment):
            return
        if run is not None:
            self._stop(run, f"superseded by version {version}")
        if known is not None:
            with self._lock:
                previous, self._model = self._model, known
            if known != previous:
                self.logger.info(f"engine model: {known} knows the obstacles of version "
                                 f"{version}; routing with it")
            return
        self._start(environment, version, target)

    def wait(self, timeout_s: float) -> bool:
        """Wait until no fine-tune is in flight; False when one still is after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while self.running and time.monotonic() < deadline:
            time.sleep(0.05)
        return not self.running

    def close(self) -> None:
        """Stop a fine-tune in flight (the planner shuts down)."""
        with self._lock:
            run = self._run
        if run is not None:
            self._stop(run, "the planner shuts down")

    # ----- internals ----------------------------------------------------------------------
    def _model_for(self, target: str) -> Path | None:
        """A model pretrained or fine-tuned for exactly these obstacles: the user's, or a version
        in root (its name carries the obstacles' digest; it exists only once complete)."""
        if self._base_digest() == target:
            return self.base
        found = sorted(self.root.glob(f"v*-{target[:12]}"), key=lambda p: p.stat().st_mtime)
        return found[-1] if found else None

    def _base_digest(self) -> str | None:
        if self._base_sha is None and not self._disabled:
            try:
                self._base_sha = EngineModel.load(self.base).obstacles_sha256
            except CheckpointError as error:
                self._disable(str(error))
        return self._base_sha

    def _usable(self, environment: EngineEnvironment) -> bool:
        """Whether the model in use can be fine-tuned on environment (logged once when not)."""
        if self._disabled:
            return False
        try:
            EngineModel.load(self.model).check_compatible(environment, self.model)
        except CheckpointError as error:
            self._disable(str(error))
            return False
        return True

    def _disable(self, why: str) -> None:
        self._disabled = why
        self.logger.error(f"engine model not fine-tuned after changes: {why}")

    def _start(self, environment: EngineEnvironment, version: int, target: str) -> None:
        init = self.model
        name = f"v{version}-{target[:12]}"
        staging = self.root / f".staging-{name}-{os.getpid()}"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        save_obstacles(environment, staging / OBSTACLES_FILE)
        tables = [str(d) for d in (init / TABLES_DIR, self.base / TABLES_DIR, default_directory())
                  if d is not None and d.is_dir()]
        job = TuneJob(self.scene, environment.cell_size, version, str(init), self.budget_s,
                      self.seed, str(staging), str(self.root / name), tables)
        job.save(staging / JOB_FILE)
        with open(staging / LOG_FILE, "w") as log:
            process = subprocess.Popen([sys.executable, "-m", __name__, str(staging / JOB_FILE)],
                                       stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        run = _Run(job, target, process, time.monotonic())
        with self._lock:
            self._run = run
        threading.Thread(target=self._watch, args=(run,), name="engine-tuner", daemon=True).start()
        self.logger.info(f"engine model stale for version {version} (obstacles changed): "
                         f"fine-tuning {init} for {self.budget_s:g} s in the background (pid {process.pid}); "
                         f"routes use it meanwhile")

    def _stop(self, run: _Run, why: str) -> None:
        with self._lock:
            if self._run is run:
                self._run = None
        if run.process.poll() is None:
            run.process.terminate()
            try:
                run.process.wait(STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                run.process.kill()
                run.process.wait()
        shutil.rmtree(run.job.staging, ignore_errors=True)
        self.logger.info(f"engine fine-tune for version {run.job.version} stopped after "
                         f"{time.monotonic() - run.started:.1f} s: {why}")

    def _watch(self, run: _Run) -> None:
        """Wait for run's child; adopt its model unless it was superseded; log; clean up. All of it
        before `running` says the run is over (a caller that waits may look at once)."""
        code = run.process.wait()
        out, staging = Path(run.job.out), Path(run.job.staging)
        log = staging / LOG_FILE
        tail = log.read_text(errors="replace")[-1500:] if code != 0 and log.is_file() else ""
        shutil.rmtree(staging, ignore_errors=True)
        done = ""
        if code == 0:
            model = EngineModel.load(out)
            best = model.heldout[model.chosen] if model.heldout else {}
            scores = ", ".join(f"{e['solved']:.0%} at {e['time_s']:g} s" for e in model.heldout)
            done = (f"engine fine-tune for version {run.job.version} done in {time.monotonic() - run.started:.1f} s: "
                    f"held-out random tasks solved {best.get('solved', float('nan')):.0%} (checks: {scores}); "
                    f"routing with {out}")
        with self._lock:
            if self._run is run:
                if code == 0:
                    self._model = out
                    self.logger.info(done)
                else:
                    self.logger.error(f"engine fine-tune for version {run.job.version} failed (exit code {code}); "
                                      f"routes keep {self._model}:\n{tail}")
                self._prune()
                self._run = None

    def _prune(self) -> None:
        """Keep the KEEP_MODELS newest fine-tuned versions and the one in use (called holding the lock)."""
        in_use = self._model
        versions = sorted((p for p in self.root.glob("v*-*") if p.is_dir()), key=lambda p: p.stat().st_mtime)
        for old in versions[:-KEEP_MODELS]:
            if old != in_use:
                shutil.rmtree(old, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    """The child process: ``python -m slpr_planner.engine_tuner JOB_FILE``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m slpr_planner.engine_tuner JOB_FILE (written by EngineTuner)", file=sys.stderr)
        return 2
    os.nice(NICE)
    run_job(TuneJob.load(argv[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
