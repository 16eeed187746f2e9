"""`sac`: Soft Actor-Critic on the SLPR routing MDP, the paper's RL baseline (Section 5.3).

Same environment, state, action and reward as `slpr` (``rl.batched_env`` with the shipped
``AgentConfig`` env and reward sections, configs/slpr.yaml), trained with ``rl.sac`` (initial
entropy coefficient 0.12, auto-tuned; gamma, learning rates and 2 x 256 MLPs from Table 1) for
``episodes`` completed episodes or until ``budget_s`` seconds. The route is chosen as `slpr`
chooses it (``rl.agent.choose_route``): the shortest clean training route that passes the exact
check against the final deterministic policy's route. Unlike `slpr` the route is not polished
(the paper's SAC has no polishing step).
"""
from __future__ import annotations

import time

from slpr_planner.planners.base import (NoValidRouteFound, PlanningCancelled, PlannerTimedOut,
                                        register_planner)
from slpr_planner.route import Route


class SacPlanner:
    """Options: episodes (completed training episodes, Table 1: 5000), seed, budget_s (None: no
    time limit; training stops when it runs out), config (a YAML path for the env and reward
    sections, as for `slpr`; default the shipped ones), sac (an ``rl.sac.SACConfig``)."""

    name = "sac"

    def __init__(self, episodes: int = 5000, seed: int = 0, budget_s: float | None = None,
                 config=None, sac=None) -> None:
        from slpr_planner.rl.config import AgentConfig, load_config
        from slpr_planner.rl.sac import SACConfig

        self.episodes = int(episodes)
        self.seed = int(seed)
        self.budget_s = None if budget_s is None else float(budget_s)
        self.config: AgentConfig = config if isinstance(config, AgentConfig) else load_config(config)
        self.sac_config: SACConfig = sac or SACConfig()

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        import torch

        from slpr_planner.rl.agent import CleanRouteTracker, choose_route, policy_route
        from slpr_planner.rl.batched_env import (ACTION_SIZE, STATE_SIZE, BatchedRoutingEnv,
                                                 RoutingTask)
        from slpr_planner.rl.sac import SAC, SACTrainer

        started = time.perf_counter()
        torch.set_num_threads(self.sac_config.torch_threads)
        table = environment.table(task.diameter)
        routing_task = RoutingTask.for_environment(environment, task)
        env = BatchedRoutingEnv(table, environment.layout, [routing_task],
                                self.sac_config.num_envs, self.config.env, self.config.reward)
        sac = SAC(STATE_SIZE, ACTION_SIZE, self.sac_config, self.seed)
        tracker = CleanRouteTracker(self.episodes, self.config.candidates)
        trainer = SACTrainer(sac, env, STATE_SIZE, ACTION_SIZE)
        deadline = None if self.budget_s is None else started + self.budget_s
        reported = [0]

        def stop() -> bool:
            if cancel_checker():
                raise PlanningCancelled(f"training of {task.id} cancelled after "
                                        f"{len(tracker.curve)} episodes")
            done = len(tracker.curve)
            if progress is not None and done >= reported[0] + 100:
                reported[0] = done
                best = "-" if tracker.best_length is None else f"{tracker.best_length:.0f} mm"
                progress(f"episode {done}/{self.episodes}, alpha {sac.alpha:.3f}, best clean "
                         f"{best}", done / max(self.episodes, 1))
            out_of_time = deadline is not None and time.perf_counter() >= deadline
            return done >= self.episodes or out_of_time

        trainer.run(stop, tracker.record)
        final_free = policy_route(sac, table, environment.layout, routing_task, self.config,
                                  env.scales)
        _, _, chosen, _ = choose_route(environment, task, tracker.shortest_first(), final_free,
                                      self.name)
        episodes = len(tracker.curve)
        if chosen is None:
            error = PlannerTimedOut if episodes < self.episodes else NoValidRouteFound
            raise error(f"SAC: no training episode and not the final policy reached the target "
                        f"within {self.config.env.max_steps} steps ({episodes} episodes in "
                        f"{time.perf_counter() - started:.0f} s)")
        return chosen


register_planner("sac", SacPlanner)
