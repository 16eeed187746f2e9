"""Gymnasium door to the routing MDP: one episode of ``BatchedRoutingEnv`` behind reset/step.

For interop (other RL libraries, ``gymnasium.utils.env_checker``) and tests; training uses the
batched environment directly, which is where the speed is.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from slpr_planner.rl.batched_env import ACTION_SIZE, STATE_SIZE, BatchedRoutingEnv, RoutingTask
from slpr_planner.rl.config import AgentConfig


class RoutingEnv(gym.Env):
    """Route one task on an EngineEnvironment. Observation: the state of Eq. 15 (extended, `batched_env`);
    action: [dx, dy, dz, w] in [-1, 1]^4 (Eq. 16); reward: Eq. 22.

    info of step: ``terms`` (R1..R6 unweighted), ``violations`` and ``length_mm`` of the route so
    far, and on termination ``free_points`` (k, 3) mm and ``free_weights`` (k,) of the route.
    """

    metadata = {"render_modes": []}

    def __init__(self, environment, task, config: AgentConfig = AgentConfig()) -> None:
        table = environment.table(task.diameter)
        self.core = BatchedRoutingEnv(table, environment.layout, [RoutingTask.for_environment(environment, task)], 1,
                                      config.env, config.reward)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (STATE_SIZE,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_SIZE,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self.core.reset()[0].astype(np.float32), {}

    def step(self, action):
        result = self.core.step(np.asarray(action, dtype=np.float64).reshape(1, ACTION_SIZE))
        info = {"terms": result.terms[0], "violations": int(self.core.violations[0]),
                "length_mm": float(self.core.arc_mm[0])}
        if result.terminated[0]:
            n = self.core.count[0] - 3
            info["free_points"] = self.core.points[0, 3:n].copy()
            info["free_weights"] = self.core.weights[0, 3:n].copy()
        return (result.obs[0].astype(np.float32), float(result.reward[0]),
                bool(result.terminated[0]), bool(result.truncated[0]), info)
