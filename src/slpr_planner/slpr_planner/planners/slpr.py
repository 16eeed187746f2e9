"""`slpr`: self-learning pipe routing (Zhang et al., "Self-Learning-Based Optimization for Free-form
Pipe Routing in Aeroengine with Dynamic Design Environment", Sections 3.2 and 4.4).

PPO trains a routing policy for the task on the potential table (``slpr_planner.rl.agent``), the
better of the best clean training route and the final policy's route is polished for length
(``slpr_planner.polish``, beyond the paper) and judged by the shared evaluation. Deviations from the paper
(reward weight mu_3, step limit, best-route tracking, polishing) are documented in
configs/slpr.yaml and ``rl.config``. Fine-tuning on a design change: ``from_model`` (a directory
written with ``save_model``) plus a small ``episodes``; ``episodes=0`` applies the old policy.
"""
from __future__ import annotations

import time
from pathlib import Path

from slpr_planner.planners.base import (NoValidRouteFound, PlanningCancelled,
                                        register_planner)
from slpr_planner.route import Route

SHAPE_TRIES = 3  # clean training routes the shaping polish tries when none meets every rule


class SlprPlanner:
    """Options: config (AgentConfig, or a YAML path such as configs/slpr-paper.yaml; default the
    shipped defaults), overrides (dotted keys, e.g. {"ppo.num_envs": 32}), seed, episodes (None:
    the config's), from_model / save_model (checkpoint directories), training_csv (write the
    training curve), recording (a rerun RecordingStream to log the curve to), polish (None: the
    config's), training_progress (called with each TrainingProgress: the ROS action feedback)."""

    name = "slpr"

    def __init__(self, config=None, overrides: dict | None = None, seed: int = 0,
                 episodes: int | None = None, from_model: str | Path | None = None,
                 save_model: str | Path | None = None, training_csv: str | Path | None = None,
                 recording=None, polish: bool | None = None, training_progress=None) -> None:
        from dataclasses import replace

        from slpr_planner.rl.config import AgentConfig, load_config

        if not isinstance(config, AgentConfig):
            config = load_config(config, overrides)
        elif overrides:
            raise ValueError("pass overrides with a config file path, not with an AgentConfig")
        if polish is not None:
            config = replace(config, polish=replace(config.polish, enabled=bool(polish)))
        self.config: AgentConfig = config
        self.seed = int(seed)
        self.episodes = episodes
        self.from_model = from_model
        self.save_model = save_model
        self.training_csv = training_csv
        self.recording = recording
        self.training_progress = training_progress
        self.last_result = None  # the TrainResult of the last plan (curve, timings, checkpoint)

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        from slpr_planner.rl.agent import train_route
        from slpr_planner.polish import polish_route

        total = self.config.episodes if self.episodes is None else int(self.episodes)

        def report(p) -> None:
            if self.training_progress is not None:
                self.training_progress(p)
            if progress is not None:
                clean = "-" if p.best_clean_length_mm is None else f"{p.best_clean_length_mm:.0f} mm"
                progress(f"episode {p.episodes}/{p.total_episodes}, best return "
                         f"{p.best_return:.2f}, clean {100 * p.clean_success_rate:.0f}%, "
                         f"best clean {clean}", p.episodes / max(p.total_episodes, 1))

        result = train_route(environment, task, self.config, self.seed, total, self.from_model,
                             report, cancel_checker)
        self.last_result = result
        if self.training_csv is not None:
            result.curve.to_csv(self.training_csv)
        if self.recording is not None:
            result.curve.log_to_rerun(self.recording, f"train/{task.id}")
        if cancel_checker():
            raise PlanningCancelled(f"routing of {task.id} cancelled")
        starts = self._starts(result)
        if not starts:
            raise NoValidRouteFound(
                f"no training episode and not the final policy reached the target within "
                f"{self.config.env.max_steps} steps ({result.episodes} episodes)")
        started = time.perf_counter()
        route = result.chosen
        if self.config.polish.enabled:
            for points, weights in starts:
                polished = polish_route(environment, task, points, weights, self.config.polish,
                                        self.config.env).route
                if route is None or polished.success:
                    route = polished
                if route.success:
                    break
        elif route is None:
            raise NoValidRouteFound(f"no clean training route of {task.id} passed the rules "
                                    f"(polishing is off)")
        if self.save_model is not None and route.success:
            # Only a model that produced a valid route replaces what is there: a failed or
            # cancelled fine-tune must not overwrite the model the next fine-tune starts from.
            result.checkpoint.save(self.save_model)
        route.metrics.time_s = result.train_time_s + result.verify_time_s + \
            time.perf_counter() - started
        return route

    @staticmethod
    def _starts(result) -> list[tuple]:
        """Free (points, weights) to polish, best first: the chosen route when it is valid;
        otherwise the shortest clean training routes and the policy's (the shaping polish may
        make one of them meet the bend rule)."""
        if result.chosen is not None and result.chosen.success:
            return [result.chosen_free]
        starts = [(c.free_points, c.free_weights) for c in result.candidates[:SHAPE_TRIES]]
        return starts + ([result.chosen_free] if result.chosen_free is not None else [])


register_planner("slpr", SlprPlanner)
