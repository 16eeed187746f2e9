"""Routing one task with an engine model: best-of-K rollouts, then a short fine-tune if needed.

``search_route`` runs K stochastic rollouts of the pretrained policy on the task at once
(``rollout_search``; another K while fewer than SEARCH_MIN_CLEAN arrived clean; only the
``config.candidates`` best arrivals are kept, so the rollouts that can no longer be among them
are dropped early), checks the table-clean arrivals shortest first with the exact check (the
same `choose_route` as per-pipe training), and returns a `TrainResult`, so the planner polishes
and judges it exactly as a trained route. When no rollout gives a valid route,
``finetune_route`` trains from the engine policy for a few hundred episodes with its action
spread reset (issue 12's experiment: that fixed every remaining failure). The search runs the
model's numpy actor (`policy`): torch is imported only when a fine-tune trains.
"""
from __future__ import annotations

import time
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from slpr_planner.rl.agent import (Candidate, TrainingCurve, TrainResult, train_route,
                                   valid_candidates)
from slpr_planner.rl.batched_env import RoutingTask
from slpr_planner.rl.engine_model import ENGINE_FILE, EngineModel
from slpr_planner.rl.rollout_search import arrival_rank, rollout_search


FINETUNE_PATIENCE = 300  # episodes; a fine-tune starts from a policy that already routes nearby
SEARCH_MAX_STD = 1.2  # the widest rollouts' spread floor (rollout_search: the ladder, measured)
# Fewer clean arrivals than this after a batch of rollouts: another batch, SEARCH_MAX_BATCHES in all
# (the planner asks for none when the straight tube is valid: it already has a route to beat).
# Measured on the default engine's 22 new tasks, each alone, seeds 0-2 (within 3% of per-pipe
# training; median planning time): one batch 16, 20, 19, 0.63 s; up to 3 batches for fewer than 4
# clean 20, 21, 18, 0.63-0.66 s, but through the service, where the registered pipes make clean
# arrivals rarer, a goal's median rose to 1.11 s (0.94-1.02 s with 2 batches); up to 2 batches for
# fewer than 2 clean 17, 21, 18, 0.63 s, and 0.88 s a goal through the service.
SEARCH_MIN_CLEAN = 2
SEARCH_MAX_BATCHES = 2


class EnginePolicy:
    """An engine model's actor, loaded once and kept for every task a planner routes."""

    def __init__(self, model: EngineModel) -> None:
        self.model = model
        self.config = model.config
        # the narrowest rollouts' spread floor, as the held-out checks of its pretraining sampled
        self.min_std = float(model.pretrain.get("settings", {}).get("search_min_std", 0.3))

    def search_route(self, environment, task, rollouts: int, seed: int = 0,
                     check: bool = True, min_clean: int = SEARCH_MIN_CLEAN) -> TrainResult:
        """K = rollouts samples of the policy on task, another K while fewer than min_clean of
        them arrived clean (SEARCH_MAX_BATCHES batches at most: a task where 1-3 of 256 arrive
        clean finds its short way round on one seed and not on the next); ``candidates``: the
        arrivals, for the planner to rank and polish (another way round may polish shorter; the
        shaping polish may mend one that broke the table); ``chosen``: the shortest clean one that
        passes the exact check (None if none did, or without check: a planner that polishes has its
        gate judge)."""
        started = time.perf_counter()
        routing_task = RoutingTask.for_environment(environment, task)
        rng = np.random.default_rng(int(seed))
        found, steps = [], 0
        for _ in range(SEARCH_MAX_BATCHES):
            search = rollout_search(self.model.policy, environment.table(task.diameter), environment.layout,
                                    [routing_task], int(rollouts), self.config, self.model.scales, rng,
                                    self.min_std, max(self.min_std, SEARCH_MAX_STD), keep=self.config.candidates)
            found += search.arrivals[0]
            steps += search.steps
            if sum(a.clean for a in found) >= min_clean:
                break
        arrivals = sorted(found, key=arrival_rank)[: self.config.candidates]
        candidates = [Candidate(a.length_mm, a.free_points, a.free_weights, 0) for a in arrivals]
        search_time = time.perf_counter() - started
        started = time.perf_counter()
        valid = valid_candidates(environment, task,
                                 [c for c, a in zip(candidates, arrivals) if a.clean and check], 1, "slpr")
        chosen, chosen_free = valid[0] if valid else (None, None)
        curve = TrainingCurve()
        curve.append(np.zeros(len(arrivals)), np.ones(len(arrivals), bool),
                     [a.clean for a in arrivals], [a.length_mm for a in arrivals])
        return TrainResult(chosen, None, chosen, chosen_free, candidates, curve, None, 0, steps, search_time,
                           time.perf_counter() - started)

    def finetune_route(self, environment, task, episodes: int, seed: int = 0, progress=None,
                       cancel_checker=lambda: False) -> TrainResult:
        """A short per-pipe training from the engine policy, its spread reset; it stops once a
        clean route has had FINETUNE_PATIENCE episodes without a shorter one."""
        config = replace(self.config, patience=FINETUNE_PATIENCE)
        return train_route(environment, task, config, seed, int(episodes),
                           self.model.checkpoint, progress, cancel_checker, reset_spread=True)


def load_policy(directory: str | Path) -> EnginePolicy:
    """The EnginePolicy of a model directory, loaded once per process and again only when its
    engine.json changed (a model pretrained again in place)."""
    path = Path(directory).resolve()
    stamp = (path / ENGINE_FILE).stat().st_mtime_ns if (path / ENGINE_FILE).is_file() else 0
    return _load(path, stamp)


@lru_cache(maxsize=4)
def _load(path: Path, stamp: int) -> EnginePolicy:
    return EnginePolicy(EngineModel.load(path))
