"""Training a route for one task with PPO (Fig. 7 of the paper), checkpoints and fine-tuning.

``train_route`` runs PPO on the batched routing environment for a number of completed episodes,
keeps the shortest clean routes seen in training (arrived, zero table violations), then rolls out
the final deterministic policy. Clean candidates are verified shortest-first by the exact check of
``slpr_planner.evaluation`` (the table's cells are as large as the pipe diameter, so a clean table
verdict is necessary, not sufficient); the chosen route is the better of the best verified
candidate and the policy's route (valid first, then length). In the prototype the policy's own
route was 30-60% longer than the best clean route seen in training, hence the tracking.

Fine-tuning on a design change (Section 5.4) is ``train_route(..., init_from=checkpoint)`` on the
changed environment: actor, critic and optimizer state continue from the checkpoint, with the
checkpoint's state scales; ``episodes=0`` applies the old policy as is ("SLPR (old)").

Torch is imported where a network is trained or a checkpoint's tensors are read or written, not
with this module: a search with an engine model uses its results and candidates without torch
(``policy``).
"""
from __future__ import annotations

import csv
import heapq
import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from slpr_planner.evaluation import judged_route
from slpr_planner.error_codes import PlanningCancelled
from slpr_planner.ports import STUB_POINTS, route_curve
from slpr_planner.rl.batched_env import (ACTION_SIZE, STATE_SIZE, BatchedRoutingEnv, RoutingTask,
                                         StateScales)
from slpr_planner.rl.config import AgentConfig, config_from_dict
from slpr_planner.route import Route

CHECKPOINT_FILE = "model.pt"
SHARP_RANK_MM = 1e9  # ranks every too-sharp arrival after every clean one
METADATA_FILE = "model.json"


class CheckpointError(ValueError):
    """A model directory that cannot be used; str() names the directory and the fix."""


@dataclass
class TrainingProgress:
    """What a progress bar or an action feedback shows, sent after every PPO update.

    clean_success_rate is over the last 100 episodes; best_clean_length_mm is None until a clean
    route was seen (table verdict only; the exact check comes at the end).
    """

    episodes: int
    total_episodes: int
    best_return: float
    success_rate: float
    clean_success_rate: float
    best_clean_length_mm: float | None
    steps: int


@dataclass
class TrainingCurve:
    """Per completed episode: return, running max return, success (arrived), clean success
    (arrived with zero table violations and bendable, `EpisodeEnds.clean`), route length (mm;
    open curve if not arrived)."""

    returns: list[float] = field(default_factory=list)
    running_max: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    clean_success: list[bool] = field(default_factory=list)
    length_mm: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.returns)

    def append(self, returns, arrived, clean, length) -> None:
        best = self.running_max[-1] if self.running_max else -np.inf
        for r, a, c, l in zip(returns, arrived, clean, length):
            best = max(best, float(r))
            self.returns.append(float(r))
            self.running_max.append(best)
            self.success.append(bool(a))
            self.clean_success.append(bool(c))
            self.length_mm.append(float(l))

    def to_csv(self, path: str | Path) -> None:
        with open(path, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["episode", "return", "running_max_return", "success", "clean_success",
                             "length_mm"])
            for i, row in enumerate(zip(self.returns, self.running_max, self.success,
                                        self.clean_success, self.length_mm)):
                writer.writerow([i, f"{row[0]:.6g}", f"{row[1]:.6g}", int(row[2]), int(row[3]),
                                 f"{row[4]:.3f}"])

    def log_to_rerun(self, recording=None, prefix: str = "train") -> None:
        """Log the curve as scalar series on the ``episode`` timeline (entities prefix/...)."""
        import rerun as rr

        if not self.returns:
            return
        times = [rr.TimeColumn("episode", sequence=np.arange(len(self.returns)))]
        series = {"return": self.returns, "running_max_return": self.running_max,
                  "success_rate": _moving_mean(self.success), "clean_success_rate":
                  _moving_mean(self.clean_success), "length_mm": self.length_mm}
        for name, values in series.items():
            rr.send_columns(f"{prefix}/{name}", indexes=times,
                            columns=rr.Scalars.columns(scalars=np.asarray(values, float)),
                            recording=recording)


def _moving_mean(flags: list[bool], window: int = 100) -> np.ndarray:
    x = np.asarray(flags, dtype=float)
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(1, len(x) + 1)
    return (c[i] - c[np.maximum(i - window, 0)]) / np.minimum(i, window)


@dataclass
class CheckpointMetadata:
    """A checkpoint's readable part (model.json): the state scales and where it came from (scene
    name, task id, table version, config, seed, episodes trained); a search needs no more besides
    the actor."""

    scales: StateScales
    scene: str
    task: str
    table_version: int
    config: AgentConfig
    seed: int
    episodes: int

    def metadata(self) -> dict:
        return {"scene": self.scene, "task": self.task, "table_version": self.table_version,
                "seed": self.seed, "episodes": self.episodes, "scales": asdict(self.scales),
                "config": self.config.to_dict(), "state_size": STATE_SIZE,
                "action_size": ACTION_SIZE}


@dataclass
class Checkpoint(CheckpointMetadata):
    """A trained model: its metadata and the PPO state (actor, critic, optimizers, generator)."""

    ppo_state: dict = field(default_factory=dict)

    def save(self, directory: str | Path) -> Path:
        """Write model.pt (tensors) and model.json (readable metadata) into directory."""
        import torch

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        torch.save({"ppo": self.ppo_state, "metadata": self.metadata()}, directory / CHECKPOINT_FILE)
        (directory / METADATA_FILE).write_text(json.dumps(self.metadata(), indent=2) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> "Checkpoint":
        path = Path(directory) / CHECKPOINT_FILE
        if not path.is_file():
            raise CheckpointError(f"{directory}: no {CHECKPOINT_FILE} here; pass a directory "
                                  f"written by --save-model")
        import torch

        try:
            data = torch.load(path, weights_only=False)
        except (RuntimeError, EOFError) as error:
            raise CheckpointError(f"{path}: not a readable SLPR model ({error})") from error
        meta = checkpoint_metadata(data, path)
        return cls(**{f.name: getattr(meta, f.name) for f in fields(meta)}, ppo_state=data["ppo"])


def checkpoint_metadata(source: dict | str | Path, path: str | Path | None = None) -> CheckpointMetadata:
    """The metadata of a checkpoint: from a directory's model.json (no torch), or from the dict a
    model.pt holds (path: the file, for messages). CheckpointError when it cannot be used."""
    if not isinstance(source, dict):
        path = Path(source) / METADATA_FILE
        try:
            source = {"metadata": json.loads(path.read_text())}
        except (OSError, ValueError) as error:
            raise CheckpointError(f"{path}: not a readable SLPR model ({error})") from error
    try:
        meta = source["metadata"]
        config = config_from_dict(meta["config"], f"{path}: config")
        if (meta["state_size"], meta["action_size"]) != (STATE_SIZE, ACTION_SIZE):
            raise CheckpointError(f"{path}: model has state/action sizes "
                                  f"{meta['state_size']}/{meta['action_size']}, this version "
                                  f"uses {STATE_SIZE}/{ACTION_SIZE}; retrain it")
        return CheckpointMetadata(StateScales(**meta["scales"]), meta["scene"], meta["task"],
                                  int(meta["table_version"]), config, int(meta["seed"]), int(meta["episodes"]))
    except (KeyError, TypeError) as error:
        raise CheckpointError(f"{path}: not a readable SLPR model ({error})") from error


@dataclass
class Candidate:
    """A clean route seen in training: free control points (k, 3) mm, weights (k,)."""

    length_mm: float
    free_points: np.ndarray
    free_weights: np.ndarray
    episode: int


@dataclass
class TrainResult:
    """best_clean: shortest training route that passed the exact check (or None); final: the
    deterministic policy's route (None if it did not arrive); chosen: the better of the two
    (None if neither arrived). Routes carry method "slpr" and are judged by the evaluation."""

    best_clean: Route | None
    final: Route | None
    chosen: Route | None
    chosen_free: tuple[np.ndarray, np.ndarray] | None
    candidates: list[Candidate]   # the tracked clean training routes, shortest first
    curve: TrainingCurve
    checkpoint: Checkpoint | None  # None for a search with an engine model: nothing was trained
    episodes: int
    steps: int
    train_time_s: float
    verify_time_s: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / max(self.train_time_s, 1e-9)


class CleanRouteTracker:
    """Episode bookkeeping shared by the RL methods: the training curve (up to ``target``
    episodes) and the ``capacity`` best distinct arrivals with zero table violations: clean ones
    (the bend rule held too) shortest first, then the ones that only bend too sharply (the
    shaping polish may mend those). ``record`` takes every environment step's result (``.ends``)."""

    def __init__(self, target: int, capacity: int) -> None:
        self.target = target
        self.capacity = capacity
        self.curve = TrainingCurve()
        self.best_length: float | None = None
        self.improved_at = 0  # episodes recorded when best_length last fell
        self._heap: list[tuple[float, int, Candidate]] = []  # max-heap by length (negated)
        self._seen: set[float] = set()

    def record(self, result) -> None:
        ends = result.ends
        if ends.env.size == 0:
            return
        keep = slice(0, max(self.target - len(self.curve), 0))
        clean = ends.clean
        first_episode = len(self.curve)
        self.curve.append(ends.returns[keep], ends.arrived[keep], clean[keep], ends.length_mm[keep])
        kept_envs = set(ends.env[keep].tolist())
        lengths = dict(zip(ends.env.tolist(), ends.length_mm.tolist()))
        for env_index, points, weights, bendable in ends.routes:
            length = round(lengths[env_index], 6)
            if env_index not in kept_envs or length in self._seen:
                continue
            rank = length if bendable else length + SHARP_RANK_MM
            candidate = Candidate(length, points, weights, first_episode)
            if len(self._heap) < self.capacity:
                heapq.heappush(self._heap, (-rank, first_episode, candidate))
            elif rank < -self._heap[0][0]:
                heapq.heapreplace(self._heap, (-rank, first_episode, candidate))
            else:
                continue
            self._seen.add(length)
            if bendable and (self.best_length is None or length < self.best_length):
                self.best_length, self.improved_at = length, len(self.curve)

    def shortest_first(self) -> list[Candidate]:
        return [c for _, _, c in sorted(self._heap, key=lambda item: -item[0])]


def choose_route(environment, task, candidates: list[Candidate],
                 final_free: tuple[np.ndarray, np.ndarray] | None, method: str):
    """(best_clean, final, chosen, chosen_free): the first of candidates (clean routes, shortest
    first) that passes the exact check, the final policy's route (final_free, None if it did not
    arrive) and the better of the two (valid first, then length); routes judged by the
    evaluation as method."""
    final = None if final_free is None else _judge(environment, task, *final_free, method)
    best_clean, best_free = (valid_candidates(environment, task, candidates, 1, method) or
                             [(None, None)])[0]
    chosen, chosen_free = best_clean, best_free
    if final is not None and (chosen is None or _better(final, chosen)):
        chosen, chosen_free = final, final_free
    return best_clean, final, chosen, chosen_free


def valid_candidates(environment, task, candidates: list[Candidate], limit: int, method: str
                     ) -> list[tuple[Route, tuple[np.ndarray, np.ndarray]]]:
    """The first `limit` of candidates (in their order) that pass the exact check, each as
    (route judged as method, (free points, free weights))."""
    valid = []
    for candidate in candidates:
        if len(valid) >= limit:
            break
        route = _judge(environment, task, candidate.free_points, candidate.free_weights, method)
        if route.success:
            valid.append((route, (candidate.free_points, candidate.free_weights)))
    return valid


def train_route(
    environment,
    task,
    config: AgentConfig = AgentConfig(),
    seed: int = 0,
    episodes: int | None = None,
    init_from: Checkpoint | str | Path | None = None,
    progress: Callable[[TrainingProgress], None] | None = None,
    cancel_checker: Callable[[], bool] = lambda: False,
    reset_spread: bool = False,
) -> TrainResult:
    """Train (or fine-tune) a routing policy for task on environment and pick the route.

    episodes: completed training episodes (default config.episodes; 0 = apply the policy as is).
    init_from: a Checkpoint or a directory written by ``Checkpoint.save``; its networks, optimizer
    state and state scales are the starting point; reset_spread: start from config.ppo's
    initial action spread instead of the checkpoint's (a fine-tune of an engine policy, whose
    spread pretraining narrowed, must explore this task's detours again). Raises
    PlanningCancelled when cancel_checker() turns true during training.
    """
    import torch

    from slpr_planner.rl.ppo import PPO, Trainer

    torch.set_num_threads(config.ppo.torch_threads)
    target = config.episodes if episodes is None else int(episodes)
    if isinstance(init_from, (str, Path)):
        init_from = Checkpoint.load(init_from)
    table = environment.table(task.diameter)
    routing_task = RoutingTask.for_environment(environment, task)
    scales = init_from.scales if init_from is not None else None
    env = BatchedRoutingEnv(table, environment.layout, [routing_task], config.ppo.num_envs,
                            config.env, config.reward, scales)
    ppo = PPO(STATE_SIZE, ACTION_SIZE, config.ppo, seed)
    if init_from is not None:
        ppo.load_state_dict(init_from.ppo_state)
        if reset_spread:
            with torch.no_grad():
                ppo.actor.log_std.fill_(float(config.ppo.init_log_std))

    tracker = CleanRouteTracker(target, config.candidates)
    curve = tracker.curve

    def stop() -> bool:
        if cancel_checker():
            raise PlanningCancelled(f"training of {task.id} cancelled after {len(curve)} episodes")
        settled = config.patience > 0 and tracker.best_length is not None and \
            len(curve) - tracker.improved_at >= config.patience
        return len(curve) >= target or settled

    trainer = Trainer(ppo, env)
    report = None if progress is None else (
        lambda: progress(_progress(curve, target, tracker.best_length, trainer.steps)))
    started = time.perf_counter()
    trainer.run(stop, tracker.record, report, lambda: len(curve) / max(target, 1))
    train_time = time.perf_counter() - started

    started = time.perf_counter()
    final_free = policy_route(ppo, table, environment.layout, routing_task, config, env.scales)
    best_clean, final, chosen, chosen_free = choose_route(environment, task,
                                                          tracker.shortest_first(), final_free,
                                                          "slpr")
    verify_time = time.perf_counter() - started

    trained = (init_from.episodes if init_from is not None else 0) + len(curve)
    checkpoint = Checkpoint(env.scales, environment.scene.name, task.id, int(table.version), config, seed,
                            trained, ppo_state=ppo.state_dict())
    return TrainResult(best_clean, final, chosen, chosen_free, tracker.shortest_first(), curve,
                       checkpoint, len(curve),
                       trainer.steps, train_time, verify_time)


def policy_route(ppo, table, layout, routing_task: RoutingTask, config: AgentConfig,
                 scales: StateScales) -> tuple[np.ndarray, np.ndarray] | None:
    """Roll out the policy's mean action once (ppo: anything with ``deterministic_action(obs)``,
    PPO or SAC); (free points, weights) if it arrives, else None."""
    env = BatchedRoutingEnv(table, layout, [routing_task], 1, config.env, config.reward, scales)
    obs = env.reset()
    for _ in range(config.env.max_steps):
        result = env.step(ppo.deterministic_action(obs))
        if result.terminated[0]:
            n = env.count[0] - STUB_POINTS
            return env.points[0, STUB_POINTS:n].copy(), env.weights[0, STUB_POINTS:n].copy()
        if result.truncated[0]:
            return None
        obs = result.obs
    return None


def _judge(environment, task, free_points, free_weights, method: str = "slpr") -> Route:
    return judged_route(environment, task, route_curve(task, free_points, free_weights,
                                                    straight_mm=environment.manufacturing(task).port_straight_mm), method,
                        free_control_points=len(free_points))


def _better(a: Route, b: Route) -> bool:
    """a is better than b: valid first, then shorter."""
    if a.success != b.success:
        return a.success
    return a.metrics.length < b.metrics.length


def _progress(curve: TrainingCurve, total: int, best_clean: float | None, steps: int) -> TrainingProgress:
    recent = slice(max(len(curve) - 100, 0), len(curve))
    return TrainingProgress(
        episodes=len(curve), total_episodes=total,
        best_return=curve.running_max[-1] if curve.running_max else float("nan"),
        success_rate=float(np.mean(curve.success[recent])) if len(curve) else 0.0,
        clean_success_rate=float(np.mean(curve.clean_success[recent])) if len(curve) else 0.0,
        best_clean_length_mm=best_clean, steps=steps)
