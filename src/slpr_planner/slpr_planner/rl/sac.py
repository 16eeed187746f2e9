"""Soft Actor-Critic (Haarnoja et al., ICML 2018; automatic entropy tuning: Haarnoja et al.,
arXiv:1812.05905), the paper's SAC baseline (Section 5.3), CleanRL-style.

Written here rather than taken from stable-baselines3 for the reason ``ppo`` gives: the routing
environment is a batched numpy environment stepping N episodes at once, and SB3's VecEnv layer
plus one Python-level gradient step per single transition cost more than the routing step itself;
here each batched step adds N transitions and is followed by ``updates_per_step`` gradient steps
(update-to-data ratio updates_per_step / num_envs). Like ``ppo`` it knows nothing of pipes: any
batched environment with ``reset(mask)`` / ``step(actions)`` (results with .obs, .reward,
.terminated, .truncated) trains.

Details: squashed Gaussian actor (tanh of a state-dependent Gaussian, log std clamped to
[-5, 2]), twin Q critics with Polyak-averaged targets (tau), ReLU MLPs ``hidden_layers`` x
``hidden_size``, entropy coefficient alpha starting at ``init_alpha`` (paper: 0.12) and tuned
towards a target entropy of -action size. Truncation at the step limit bootstraps (the step count
is not in the state), termination does not. The first ``learning_starts`` transitions take
uniform random actions. Everything random comes from one seeded torch generator.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters: Table 1 of the paper where it applies (gamma, learning rates, 2 x 256
    MLPs, Adam), Section 5.3 for the initial entropy coefficient; the rest are SB3's defaults
    except num_envs / updates_per_step (batched collection, see the module docstring)."""

    num_envs: int = 16
    updates_per_step: int = 4
    gamma: float = 0.9
    tau: float = 0.005
    actor_lr: float = 1e-4
    critic_lr: float = 5e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 0.12
    batch_size: int = 256
    buffer_size: int = 200_000
    learning_starts: int = 1000
    hidden_layers: int = 2
    hidden_size: int = 256
    torch_threads: int = 1


def _mlp(in_size: int, out_size: int, config: SACConfig) -> nn.Sequential:
    layers: list[nn.Module] = []
    size = in_size
    for _ in range(config.hidden_layers):
        layers += [nn.Linear(size, config.hidden_size), nn.ReLU()]
        size = config.hidden_size
    layers.append(nn.Linear(size, out_size))
    return nn.Sequential(*layers)


class _Critic(nn.Module):
    """Twin Q networks Q1, Q2 (obs, action) -> (B,) each."""

    def __init__(self, obs_size: int, action_size: int, config: SACConfig) -> None:
        super().__init__()
        self.q1 = _mlp(obs_size + action_size, 1, config)
        self.q2 = _mlp(obs_size + action_size, 1, config)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class _Actor(nn.Module):
    def __init__(self, obs_size: int, action_size: int, config: SACConfig) -> None:
        super().__init__()
        self.body = _mlp(obs_size, 2 * action_size, config)
        self.action_size = action_size

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.body(obs).split(self.action_size, dim=-1)
        return mean, log_std.clamp(-5.0, 2.0)


class ReplayBuffer:
    """A ring of transitions (obs, action, reward, next_obs, terminated), float32 numpy."""

    def __init__(self, capacity: int, obs_size: int, action_size: int) -> None:
        self.obs = np.zeros((capacity, obs_size), np.float32)
        self.actions = np.zeros((capacity, action_size), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_size), np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.capacity, self.size, self.cursor = capacity, 0, 0

    def add(self, obs, actions, rewards, next_obs, terminated) -> None:
        idx = (self.cursor + np.arange(len(obs))) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.terminated[idx] = next_obs, terminated
        self.cursor = int(idx[-1] + 1) % self.capacity
        self.size = min(self.size + len(obs), self.capacity)

    def sample(self, batch: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(self.size, (batch,), generator=generator).numpy()
        return tuple(torch.from_numpy(a[idx]) for a in
                     (self.obs, self.actions, self.rewards, self.next_obs, self.terminated))


class SAC:
    """Actor, twin critics + targets, log alpha, their optimizers and the update rule."""

    def __init__(self, obs_size: int, action_size: int, config: SACConfig, seed: int = 0) -> None:
        self.config = config
        torch.manual_seed(seed)
        self.actor = _Actor(obs_size, action_size, config)
        self.critic = _Critic(obs_size, action_size, config)
        self.critic_target = _Critic(obs_size, action_size, config)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.tensor(float(np.log(config.init_alpha)), requires_grad=True)
        self.target_entropy = -float(action_size)
        # fused: one kernel per step instead of one per tensor (as in ``ppo``)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr,
                                                fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr,
                                                 fused=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr)
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def _sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized squashed action (B, A) and its log probability (B,)."""
        mean, log_std = self.actor(obs)
        std = log_std.exp()
        noise = torch.randn(mean.shape, generator=self.generator)
        raw = mean + std * noise
        action = torch.tanh(raw)
        logprob = (-0.5 * noise.pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        logprob = logprob - (2 * (np.log(2.0) - raw - nn.functional.softplus(-2 * raw))).sum(-1)
        return action, logprob

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Sampled actions (N, A) in [-1, 1] for obs (N, S)."""
        return self._sample(torch.as_tensor(obs, dtype=torch.float32))[0].numpy().astype(np.float64)

    @torch.no_grad()
    def deterministic_action(self, obs: np.ndarray) -> np.ndarray:
        """tanh of the policy mean for obs (N, S), (N, A)."""
        mean, _ = self.actor(torch.as_tensor(obs, dtype=torch.float32))
        return torch.tanh(mean).numpy().astype(np.float64)

    def update(self, batch: tuple[torch.Tensor, ...]) -> None:
        """One gradient step of critics, actor and alpha, then the target update."""
        cfg = self.config
        obs, actions, rewards, next_obs, terminated = batch
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_action, next_logprob = self._sample(next_obs)
            q1, q2 = self.critic_target(next_obs, next_action)
            target = rewards + cfg.gamma * (1.0 - terminated) * (torch.min(q1, q2) - alpha * next_logprob)
        q1, q2 = self.critic(obs, actions)
        critic_loss = (q1 - target).pow(2).mean() + (q2 - target).pow(2).mean()
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()

        action, logprob = self._sample(obs)
        q1, q2 = self.critic(obs, action)
        actor_loss = (alpha * logprob - torch.min(q1, q2)).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()

        alpha_loss = -(self.log_alpha * (logprob.detach() + self.target_entropy)).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()

        with torch.no_grad():
            for p, p_target in zip(self.critic.parameters(), self.critic_target.parameters()):
                p_target.lerp_(p, cfg.tau)


class SACTrainer:
    """Runs SAC on one batched environment until stop(): step all episodes, store, update.

    on_step(result) sees every environment step (episode bookkeeping lives with the caller).
    """

    def __init__(self, sac: SAC, env, obs_size: int, action_size: int) -> None:
        self.sac = sac
        self.env = env
        self.buffer = ReplayBuffer(sac.config.buffer_size, obs_size, action_size)
        self.action_size = action_size
        self.obs = env.reset()
        self.steps = 0

    def run(self, stop: Callable[[], bool], on_step: Callable[[object], None]) -> None:
        cfg = self.sac.config
        while not stop():
            if self.steps < cfg.learning_starts:
                shape = (len(self.obs), self.action_size)
                actions = (torch.rand(shape, generator=self.sac.generator) * 2 - 1).numpy()
                actions = actions.astype(np.float64)
            else:
                actions = self.sac.act(self.obs)
            result = self.env.step(actions)
            self.buffer.add(self.obs, actions, result.reward, result.obs, result.terminated)
            self.steps += len(actions)
            on_step(result)
            ended = result.terminated | result.truncated
            self.obs = self.env.reset(ended) if ended.any() else result.obs
            if self.steps >= cfg.learning_starts and self.buffer.size >= cfg.batch_size:
                for _ in range(cfg.updates_per_step):
                    self.sac.update(self.buffer.sample(cfg.batch_size, self.sac.generator))
