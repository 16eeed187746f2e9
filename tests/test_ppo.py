"""PPO on a small continuous-control task of its own: it improves the return and is reproducible."""
from dataclasses import dataclass, replace

import numpy as np
import torch

from slpr_planner.rl.config import PPOConfig
from slpr_planner.rl.ppo import PPO, Trainer


@dataclass
class _Step:
    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


class ReachGoal:
    """N point masses in the plane, each steering to its own goal; 20 steps, arrival at 0.1.

    State [position, goal - position]; action = velocity in [-1, 1]^2 times 0.1; reward =
    progress towards the goal minus 0.05 per step, +1 on arrival. A policy that ignores the state
    scores about -1; a good one about +1.5.
    """

    def __init__(self, num_envs: int, seed: int) -> None:
        self.n = num_envs
        self.rng = np.random.default_rng(seed)
        self.pos = np.zeros((num_envs, 2))
        self.goal = np.zeros((num_envs, 2))
        self.t = np.zeros(num_envs, dtype=int)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.goal - self.pos], axis=1)

    def reset(self, mask=None) -> np.ndarray:
        idx = np.arange(self.n) if mask is None else np.flatnonzero(mask)
        self.pos[idx] = self.rng.uniform(-1, 1, (len(idx), 2))
        self.goal[idx] = self.rng.uniform(-1, 1, (len(idx), 2))
        self.t[idx] = 0
        return self._obs()

    def step(self, actions: np.ndarray) -> _Step:
        before = np.linalg.norm(self.goal - self.pos, axis=1)
        self.pos += 0.1 * np.clip(actions, -1, 1)
        after = np.linalg.norm(self.goal - self.pos, axis=1)
        self.t += 1
        arrived = after < 0.1
        reward = (before - after) - 0.05 + arrived
        return _Step(self._obs(), reward, arrived, ~arrived & (self.t >= 20))


def _train(episodes: int, seed: int) -> list[float]:
    config = PPOConfig(num_envs=16, rollout_steps=32, hidden_size=64, actor_lr=3e-4,
                       critic_lr=1e-3, gamma=0.95, init_log_std=-0.5)
    env = ReachGoal(config.num_envs, seed)
    ppo = PPO(4, 2, config, seed)
    trainer = Trainer(ppo, env)
    returns: list[float] = []
    running = np.zeros(config.num_envs)

    def on_step(result) -> None:
        running[:] += result.reward
        for e in np.flatnonzero(result.terminated | result.truncated):
            returns.append(float(running[e]))
            running[e] = 0.0

    trainer.run(lambda: len(returns) >= episodes, on_step)
    return returns


def test_ppo_improves_return_on_reach_goal():
    torch.set_num_threads(1)
    returns = _train(600, seed=3)
    first, last = np.mean(returns[:100]), np.mean(returns[-100:])
    assert last > first + 0.5, (first, last)


def test_ppo_is_reproducible_with_a_seed():
    torch.set_num_threads(1)
    assert _train(60, seed=5) == _train(60, seed=5)


def test_state_dict_round_trip_gives_same_actions():
    config = replace(PPOConfig(), hidden_size=32)
    a = PPO(4, 2, config, seed=1)
    b = PPO(4, 2, config, seed=2)
    b.load_state_dict(a.state_dict())
    obs = np.random.default_rng(0).normal(size=(5, 4))
    np.testing.assert_array_equal(a.deterministic_action(obs), b.deterministic_action(obs))
