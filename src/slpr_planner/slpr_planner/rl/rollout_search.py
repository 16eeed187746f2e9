"""Best-of-K search with a learned proposal: many stochastic rollouts of a trained policy at once.

A pretrained engine-level policy's mean action reaches a clean arrival on only about half of new
tasks; its samples do far better (issue 12's experiment: the shortest checked arrival among 256
rollouts routed 10 of 10). So routing with it is a search: K episodes per task in one batched
environment, every episode's first end recorded, the table-clean arrivals kept shortest first
(bendable ones before those that only bend too sharply, as in training) for the exact check.
The rollout spread is the policy's own std, floored at ``min_std``: the detours next to a port
live in the tails. With ``max_std`` the floors form a ladder across each task's rollouts, evenly
from ``min_std`` to ``max_std``: the wide ones try other ways round, the narrow ones keep the
clean arrivals coming. Measured on the default engine (22 new tasks, seeds 0-2): a ladder from 0.3
to 1.2 made 17-19 routes within 3% of per-pipe training and 10-12 shorter than BIT*, where one
floor of 0.3 made 12-14 and 9 (0.45: 15, 0.6: 16 on seed 0), all 22 valid either way, in the same
time.

Each slot runs one episode; a slot whose episode ended, or that can no longer reach its arrival
sphere in the steps it has left (the longest step is bounded), is dropped from the batch
(`BatchedRoutingEnv.keep`) instead of stepped on: the same arrivals, from the same random numbers,
a quarter less time on the default engine's 13 tasks (6.3 s -> 4.7 s).

The policy is the actor in numpy (`policy`), on one BLAS thread: OpenBLAS threads its matrix
products of 256 rollouts, and two planners on 2 cores then spin four threads against each other
(each plan took 0.8-1.3 s instead of 0.65 s in the two-planner layout), as torch's one thread
(``ppo.torch_threads``) never did.

Arrivals that broke the table (a few samples inside an accessory's zone) are kept too, after the
clean ones and fewest violations first (the polish's own objective, 1000 mm a violation sample,
orders them so): they are the shaping polish's starts when no clean arrival passes the exact
check. Measured on the default engine (256 rollouts, the shipped model): 8 of 22 new tasks had
no rollout valid by the exact check, 4 of them no table-clean arrival at all (pipe-7's every
arrival broke the table by 4 samples or more); the shaping polish made a valid route of one of
its three starts on all 8, where the fine-tune that ran instead took 3-24 s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from slpr_planner.rl.batched_env import BatchedRoutingEnv, RoutingTask, StateScales
from slpr_planner.rl.policy import GaussianPolicy


@dataclass
class Arrival:
    """One arrival: free control points (k, 3) mm, weights (k,), length (mm), whether it keeps
    the bend rule on the dense samples too, and its table violation samples (0: table-clean)."""

    length_mm: float
    free_points: np.ndarray
    free_weights: np.ndarray
    bendable: bool
    violations: int = 0

    @property
    def clean(self) -> bool:
        return self.violations == 0 and self.bendable


@dataclass
class SearchResult:
    """Per task (in the order given): its arrivals, fewest violations first, then bendable, then
    by length; and the fraction of each task's rollouts that arrived clean (table-clean and
    bendable)."""

    arrivals: list[list[Arrival]]
    clean_rate: np.ndarray
    steps: int

    def solved(self) -> np.ndarray:
        """(T,) bool: a bendable table-clean arrival exists (the held-out success measure)."""
        return np.array([any(a.clean for a in task) for task in self.arrivals], dtype=bool)


def rollout_search(policy: GaussianPolicy, table, layout, tasks: list[RoutingTask], rollouts: int, config,
                   scales: StateScales, rng: np.random.Generator,
                   min_std: float = 0.0, max_std: float | None = None) -> SearchResult:
    """Run `rollouts` stochastic episodes of each task (policy: the PPO actor's; config: the
    AgentConfig it was trained with) for exactly one episode per slot; the std floor is min_std,
    or runs from min_std to max_std over each task's rollouts; see the module docs."""
    with threadpool_limits(limits=1, user_api="blas"):
        return _search(policy, table, layout, tasks, rollouts, config, scales, rng, min_std, max_std)


def _search(policy: GaussianPolicy, table, layout, tasks: list[RoutingTask], rollouts: int, config,
            scales: StateScales, rng: np.random.Generator, min_std: float, max_std: float | None) -> SearchResult:
    slots = len(tasks) * rollouts
    env = BatchedRoutingEnv(table, layout, tasks[:1], slots, config.env, config.reward, scales, record_misses=True)
    env.assign(np.arange(slots), [task for task in tasks for _ in range(rollouts)])
    obs = env.reset()
    floors = np.tile(np.linspace(min_std, min_std if max_std is None else max_std, rollouts), len(tasks))
    std = np.maximum(policy.std[None, :], floors[:, None])
    live = np.arange(slots)  # the slot of each of env's rows: ended and hopeless episodes are dropped
    reach = np.sqrt(3.0) * env.scales.max_step_mm  # the longest step (each of dx, dy, dz is bounded)
    arrivals: list[list[Arrival]] = [[] for _ in tasks]
    clean = np.zeros(len(tasks))
    steps = 0
    for _ in range(config.env.max_steps):
        noise = rng.standard_normal((slots, std.shape[1]))  # drawn for every slot: a slot's samples
        result = env.step(policy.mean(obs) + std[live] * noise[live])  # do not depend on which ended
        steps += live.size
        ends = result.ends
        task_of = live // rollouts
        np.add.at(clean, task_of[ends.env], ends.clean)
        lengths = dict(zip(ends.env.tolist(), ends.length_mm.tolist()))
        for row, points, weights, bendable in ends.routes:
            arrivals[task_of[row]].append(Arrival(lengths[row], points, weights, bendable))
        for row, points, weights, violations in ends.misses:
            arrivals[task_of[row]].append(Arrival(lengths[row], points, weights, False, violations))
        # An episode that cannot reach its arrival sphere in the steps it has left ends without an
        # arrival, as if truncated: it is dropped now.
        left = config.env.max_steps - env.steps
        hopeless = np.linalg.norm(env.goal - env.current_point(), axis=1) - left * reach > config.env.arrival_mm
        going = ~(result.terminated | result.truncated | hopeless)
        if not going.any():
            break
        obs = result.obs
        if not going.all():
            rows = np.flatnonzero(going)
            env.keep(rows)
            live, obs = live[rows], obs[rows]
    for task_arrivals in arrivals:
        task_arrivals.sort(key=arrival_rank)
    return SearchResult(arrivals, clean / rollouts, steps)


def arrival_rank(arrival: Arrival) -> tuple[int, bool, float]:
    """How arrivals are ordered: fewest table violations, then bendable, then shortest."""
    return arrival.violations, not arrival.bendable, arrival.length_mm
