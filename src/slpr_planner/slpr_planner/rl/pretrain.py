"""Pretraining an engine-level policy (issue 12; beyond the paper, which trains one pipe at a time).

One PPO policy learns on a stream of random tasks of one engine (`task_sampler`), of every pipe
diameter at once: one batched environment per diameter (each on its own potential table), their
episode slots concatenated for PPO, and every slot that ends gets a fresh task from its diameter's
pool. The state already carries the task (Eq. 15's P_{t-2} - P_a), so the policy is
goal-conditioned as it stands. Beyond the per-pipe defaults:

- state and step in the annulus' own frame (``env.cylindrical_frame``), so going towards the
  goal goes round the engine, not through its core;
- an arrival must close into the end stub within the bend rule (``env.closable_arrival``), at a
  lead-in point before the stub (``env.arrival_lead_mm``): one policy for many tasks must learn
  every approach, and the state tells it which (``batched_env``'s a_t);
- the action spread has a floor (``ppo.min_log_std``): long pretraining otherwise collapses it and
  the best-of-K search (``rollout_search``) stops sampling detours;
- every ``eval_every_s`` the policy is scored on held-out random tasks (the share with a clean
  arrival among ``heldout_rollouts`` samples) and the best-scoring weights are the ones saved,
  not the last;
- the first part of the budget is ``heats``: that many seeds each train for ``heat_share`` of
  it, scored on the same held-out tasks, and only the best seed trains on. One seed's run is a
  gamble: on the default engine seed 0 stalled at 9-25% held-out (5 of 22 new tasks then needed
  the fine-tune, several routes twice the length) where seed 1 reached 66% (22 of 22 without);
  the early score told them apart (9-16% against 34% after 34 s);
- the budget is wall time (the issue's "pretrained in <= 5 min").
"""
from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np
import torch

from slpr_planner.rl.agent import Checkpoint
from slpr_planner.rl.batched_env import (ACTION_SIZE, STATE_SIZE, BatchedRoutingEnv, RoutingTask,
                                         StateScales)
from slpr_planner.rl.config import AgentConfig
from slpr_planner.rl.engine_model import (ENGINE_TASK, EngineModel, engine_signature,
                                          obstacles_sha256)
from slpr_planner.rl.policy import GaussianPolicy
from slpr_planner.rl.ppo import PPO, Trainer
from slpr_planner.rl.rollout_search import rollout_search
from slpr_planner.rl.task_sampler import TaskDistribution, TaskSampler


@dataclass(frozen=True)
class PretrainConfig:
    """budget_s: wall time of training (held-out checks included). envs_per_diameter: episode
    slots per pipe diameter. pool_per_diameter: random tasks drawn per diameter up front (slots
    draw from the pool with replacement). heldout_per_diameter / heldout_rollouts: the held-out
    check's tasks and samples per task. eval_every_s: time between held-out checks.
    actor_lr / critic_lr: 3x the per-pipe rates (many tasks, a fixed wall budget).
    arrival_lead_mm: ``env.arrival_lead_mm`` of the engine policy.
    min_log_std: the spread floor (std 0.3). search_min_std: the rollouts' std floor in the
    held-out check and in routing. include_scene_tasks: put the scene's own tasks in the pool
    too (by default they stay unseen, so routing them measures generalisation). heats /
    heat_share: seeds seed, seed + 1, ... each trained for heat_share of the budget before the
    best-scoring one trains on (module docstring); a fine-tune (init_from) has none."""

    budget_s: float = 240.0
    envs_per_diameter: int = 64
    pool_per_diameter: int = 2000
    heldout_per_diameter: int = 16
    heldout_rollouts: int = 32
    eval_every_s: float = 30.0
    heats: int = 3
    heat_share: float = 0.12
    min_log_std: float = -1.2
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    arrival_lead_mm: float = 100.0
    search_min_std: float = 0.3
    include_scene_tasks: bool = False
    distribution: TaskDistribution = field(default_factory=TaskDistribution)


@dataclass
class PretrainProgress:
    """Sent after every PPO update: wall time, episodes, clean rate of the recent episodes,
    the latest and the best held-out score (None before the first check), and which heat
    (``PretrainConfig.heats``) is training."""

    time_s: float
    budget_s: float
    episodes: int
    clean_rate: float
    heldout_solved: float | None
    best_heldout_solved: float | None
    heat: str = ""  # "heat k/n, seed s" while the seeds are tried; "" for the run that goes on


@dataclass
class _Run:
    """One seed's training: its task pools' environments, PPO and trainer, and its episode counts."""

    seed: int
    ppo: PPO
    trainer: Trainer
    episodes: int = 0
    recent: list[tuple[int, int]] = field(default_factory=list)

    def on_step(self, result: _EngineStep) -> None:
        self.episodes += result.ended
        if result.ended:
            self.recent.append((result.ended, result.clean))
            del self.recent[:-50]

    def clean_rate(self) -> float:
        """The clean share of the recent episodes."""
        return sum(c for _, c in self.recent) / max(sum(e for e, _ in self.recent), 1)


@dataclass
class _EngineStep:
    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    ended: int
    clean: int


class EngineTaskEnv:
    """The per-diameter batched environments as one for PPO (``ppo`` module's protocol); an
    ended slot gets a fresh task from its diameter's pool at its reset."""

    def __init__(self, envs: list[BatchedRoutingEnv], pools: list[list[RoutingTask]],
                 rng: np.random.Generator) -> None:
        self.envs, self.pools, self.rng = envs, pools, rng
        self.bounds = np.cumsum([0] + [env.num_envs for env in envs])
        for env, pool in zip(envs, pools):
            self._draw(env, pool, np.arange(env.num_envs))

    def _draw(self, env: BatchedRoutingEnv, pool: list[RoutingTask], slots: np.ndarray) -> None:
        env.assign(slots, [pool[i] for i in self.rng.integers(len(pool), size=len(slots))])

    def _parts(self, array: np.ndarray | None):
        for k, env in enumerate(self.envs):
            yield env, self.pools[k], (None if array is None else array[self.bounds[k]:self.bounds[k + 1]])

    def reset(self, mask: np.ndarray | None = None) -> np.ndarray:
        obs = []
        for env, pool, part in self._parts(mask):
            slots = np.arange(env.num_envs) if part is None else np.flatnonzero(part)
            if slots.size:
                self._draw(env, pool, slots)
            obs.append(env.reset(part) if part is None or slots.size else env._obs)
        return np.concatenate(obs)

    def step(self, actions: np.ndarray) -> _EngineStep:
        results = [env.step(part) for env, _, part in self._parts(actions)]
        return _EngineStep(np.concatenate([r.obs for r in results]),
                           np.concatenate([r.reward for r in results]),
                           np.concatenate([r.terminated for r in results]),
                           np.concatenate([r.truncated for r in results]),
                           sum(int(r.ends.env.size) for r in results),
                           sum(int(r.ends.clean.sum()) for r in results))


def engine_config(config: AgentConfig, settings: PretrainConfig) -> AgentConfig:
    """The per-pipe config with what an engine policy needs (module docstring)."""
    env = replace(config.env, closable_arrival=True, cylindrical_frame=True,
                  arrival_lead_mm=settings.arrival_lead_mm)
    ppo = replace(config.ppo, min_log_std=settings.min_log_std, actor_lr=settings.actor_lr,
                  critic_lr=settings.critic_lr)
    return replace(config, env=env, ppo=ppo)


def scene_diameters(environment) -> list[float]:
    """The pipe diameters of the scene's tasks, sorted."""
    return sorted({float(task.diameter) for task in environment.scene.tasks})


def pretrain(environment, config: AgentConfig = AgentConfig(),
             settings: PretrainConfig = PretrainConfig(), seed: int = 0,
             diameters: list[float] | None = None,
             progress: Callable[[PretrainProgress], None] | None = None,
             init_from: EngineModel | None = None) -> EngineModel:
    """Pretrain an engine model on environment (see the module docstring). init_from: go on
    from this model's weights, config and state scales (a fine-tune after a design change:
    the environment is the changed one, settings.budget_s a short budget)."""
    torch.set_num_threads(config.ppo.torch_threads)
    if init_from is not None:
        init_from.check_compatible(environment)
        diameters = diameters or init_from.diameters
    diameters = diameters or scene_diameters(environment)
    if not diameters:
        raise ValueError(f"scene '{environment.scene.name}' has no tasks to take pipe diameters "
                         f"from; pass the diameters to pretrain for")
    config = engine_config(config, settings) if init_from is None else init_from.config
    started = time.perf_counter()
    scales = StateScales.for_scene(environment.layout, environment.table(diameters[0]), config.env) \
        if init_from is None else init_from.scales
    heldout = [[RoutingTask.for_environment(environment, t) for t in
                TaskSampler(environment, d, np.random.default_rng(seed + 10_000), settings.distribution)
                .sample(settings.heldout_per_diameter, f"heldout-{d:g}")] for d in diameters]

    def start(run_seed: int) -> _Run:
        rng = np.random.default_rng(run_seed)
        envs, pools = [], []
        for diameter in diameters:
            sampler = TaskSampler(environment, diameter, rng, settings.distribution)
            pool = [RoutingTask.for_environment(environment, t)
                    for t in sampler.sample(settings.pool_per_diameter, f"pool-{diameter:g}")]
            if settings.include_scene_tasks:
                pool += [RoutingTask.for_environment(environment, t) for t in environment.scene.tasks
                         if float(t.diameter) == diameter]
            pools.append(pool)
            envs.append(BatchedRoutingEnv(environment.table(diameter), environment.layout, pool[:1],
                                          settings.envs_per_diameter, config.env, config.reward, scales))
        ppo = PPO(STATE_SIZE, ACTION_SIZE, config.ppo, run_seed)
        if init_from is not None:
            ppo.load_state_dict(init_from.checkpoint.ppo_state)
        return _Run(run_seed, ppo, Trainer(ppo, EngineTaskEnv(envs, pools, rng)))

    search_rng = np.random.default_rng(seed + 20_000)
    evaluations: list[dict] = []
    best: tuple[float, dict] | None = None
    last_eval = time.perf_counter()

    def check(run: _Run) -> float:
        """Score the run's weights now on the held-out tasks; keep them if none scored better (a
        tie goes to the later, longer-trained weights)."""
        nonlocal best
        policy = GaussianPolicy.from_actor_state(run.ppo.actor.state_dict())
        solved = float(np.concatenate([
            rollout_search(policy, environment.table(d), environment.layout, tasks, settings.heldout_rollouts,
                           config, scales, search_rng, settings.search_min_std).solved()
            for d, tasks in zip(diameters, heldout)]).mean())
        evaluations.append({"time_s": round(time.perf_counter() - started, 1), "episodes": run.episodes,
                            "solved": solved, "seed": run.seed})
        if best is None or solved >= best[0]:
            best = (solved, {"ppo": copy.deepcopy(run.ppo.state_dict()), "index": len(evaluations) - 1,
                             "episodes": run.episodes, "seed": run.seed})
        return solved

    def train(run: _Run, until_s: float, heat: str = "") -> None:
        def on_update() -> None:
            nonlocal last_eval
            now = time.perf_counter()
            solved = None
            if not heat and now - last_eval >= settings.eval_every_s:  # a heat is scored at its end
                solved = check(run)
                last_eval = time.perf_counter()
            if progress is not None:
                progress(PretrainProgress(now - started, settings.budget_s, run.episodes, run.clean_rate(), solved,
                                          None if best is None else best[0], heat))
        run.trainer.run(lambda: time.perf_counter() - started >= until_s, run.on_step, on_update)

    heats = 1 if init_from is not None else max(1, settings.heats)
    if heats == 1:
        run = start(seed)
        if init_from is not None:
            check(run)  # the weights it starts from stay if the fine-tune never beats them
    else:
        trials = []
        for k in range(heats):
            trial, label = start(seed + k), f"heat {k + 1}/{heats}, seed {seed + k}"
            train(trial, time.perf_counter() - started + settings.heat_share * settings.budget_s, label)
            solved = check(trial)
            trials.append(trial)
            if progress is not None:
                progress(PretrainProgress(time.perf_counter() - started, settings.budget_s, trial.episodes,
                                          trial.clean_rate(), solved, best[0], label))
        run = next(trial for trial in trials if trial.seed == best[1]["seed"])  # the kept weights' seed
        del trials, trial  # the other seeds' environments
        last_eval = time.perf_counter()
    train(run, settings.budget_s)
    check(run)
    state = best[1]
    before = 0 if init_from is None else init_from.episodes
    checkpoint = Checkpoint(scales, environment.scene.name, ENGINE_TASK, int(environment.version), config,
                            int(state["seed"]), before + int(state["episodes"]), ppo_state=state["ppo"])
    return EngineModel.of(checkpoint, engine_signature(environment), obstacles_sha256(environment),
                       int(environment.version), list(diameters),
                       {"settings": asdict(settings), "wall_s": round(time.perf_counter() - started, 1),
                        "steps": run.trainer.steps, "seed": run.seed,
                        "fine_tuned_from_version": None if init_from is None
                        else init_from.environment_version},
                       evaluations, int(state["index"]))
