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

With ``keep`` (the routing search: it keeps only that many best arrivals per task), an episode
is dropped as soon as the best rank it could still arrive with (its table violations so far,
whether it already bends too sharply, its arc so far plus the straight line from its curve's end
to the end port: `BatchedRoutingEnv.shortest_arrival_mm`) comes after its task's keep-th best
arrival so far. Violations and the sharpest bend only grow and the arc is a lower bound, so the
kept arrivals are exactly those of the full search; only ``clean_rate`` then counts fewer.
Measured on the default engine's 22 new tasks (256 rollouts, one batch, seed 0): the same 8 best
arrivals on all 22, 41% less time (10.2 s -> 6.0 s in all), 150k -> 86k episode steps.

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
                   min_std: float = 0.0, max_std: float | None = None, keep: int | None = None) -> SearchResult:
    """Run `rollouts` stochastic episodes of each task (policy: the PPO actor's; config: the
    AgentConfig it was trained with) for exactly one episode per slot; the std floor is min_std,
    or runs from min_std to max_std over each task's rollouts; keep: only each task's keep best
    arrivals are wanted (the others may be missing); see the module docs."""
    with threadpool_limits(limits=1, user_api="blas"):
        return _search(policy, table, layout, tasks, rollouts, config, scales, rng, min_std, max_std, keep)


def _search(policy: GaussianPolicy, table, layout, tasks: list[RoutingTask], rollouts: int, config,
            scales: StateScales, rng: np.random.Generator, min_std: float, max_std: float | None,
            keep: int | None) -> SearchResult:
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
        if keep is not None:  # the best rank each episode could still arrive with, against the keep-th
            violations = env.violations
            going &= ~_ranks_after((violations, (violations > 0) | env.bent_too_sharply(),
                                    env.shortest_arrival_mm()), _kept_rank(arrivals, keep, task_of))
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


def _kept_rank(arrivals: list[list[Arrival]], keep: int, task_of: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rank (`arrival_rank`, as arrays) of each row's task's keep-th best arrival so far;
    (inf, True, inf) while the task has fewer than keep arrivals."""
    kth = [sorted(task, key=arrival_rank)[keep - 1] if len(task) >= keep else None for task in arrivals]
    ranks = np.array([(np.inf, 1.0, np.inf) if a is None else (a.violations, float(not a.bendable), a.length_mm)
                      for a in kth])[task_of]
    return ranks[:, 0], ranks[:, 1] > 0.5, ranks[:, 2]


def _ranks_after(rank: tuple[np.ndarray, ...], other: tuple[np.ndarray, ...]) -> np.ndarray:
    """(N,) bool: rank (violations, unbendable, length) comes strictly after other, row by row."""
    (v, u, length), (v_other, u_other, length_other) = rank, other
    return (v > v_other) | ((v == v_other) & ((u & ~u_other) | ((u == u_other) & (length > length_other))))


def arrival_rank(arrival: Arrival) -> tuple[int, bool, float]:
    """How arrivals are ordered: fewest table violations, then bendable, then shortest."""
    return arrival.violations, not arrival.bendable, arrival.length_mm
