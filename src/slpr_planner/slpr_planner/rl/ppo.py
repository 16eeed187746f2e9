"""Proximal policy optimization (Schulman et al. 2017; Eq. 12-14 of the SLPR paper), CleanRL-style.

Written here rather than taken from stable-baselines3 because the speed of SLPR comes from the
batched numpy environment: SB3's VecEnv layer, its rollout buffer and its per-step Python overhead
cost more than the whole routing step, and its PPO has one optimizer where Table 1 gives the actor
and the critic separate learning rates. This module is one readable loop (rollout -> GAE ->
epochs of minibatch updates) and knows nothing of pipes: any batched environment with

    reset(mask: bool (N,) | None) -> obs (N, S)
    step(actions (N, A)) -> result with .obs (N, S), .reward (N,), .terminated (N,), .truncated (N,)

can be trained (``step`` must not reset; ``reset(mask)`` is called on the episodes that ended).

Details: Gaussian actor with a state-independent log std, critic MLP, both ``hidden_layers`` x
``hidden_size`` tanh with orthogonal init (CleanRL's gains); actions are sampled unclipped (the
environment clips); truncation at the step limit bootstraps from the critic's value of the final
state (the step count is not part of the state, so the limit is not part of the MDP); termination
does not. Advantages are normalized per minibatch. Everything random comes from one seeded torch
generator, so a run is reproducible on the same machine.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn

from slpr_planner.rl.config import PPOConfig


def _layer(in_size: int, out_size: int, gain: float) -> nn.Linear:
    layer = nn.Linear(in_size, out_size)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_size: int, out_size: int, hidden_size: int, hidden_layers: int, out_gain: float) -> nn.Sequential:
    """tanh MLP with orthogonal init: gain sqrt(2) on hidden layers, out_gain on the output."""
    layers: list[nn.Module] = []
    size = in_size
    for _ in range(hidden_layers):
        layers += [_layer(size, hidden_size, np.sqrt(2.0)), nn.Tanh()]
        size = hidden_size
    layers.append(_layer(size, out_size, out_gain))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Gaussian policy: mean = MLP(state), std = exp(log_std) shared over states."""

    def __init__(self, obs_size: int, action_size: int, config: PPOConfig) -> None:
        super().__init__()
        self.mean = mlp(obs_size, action_size, config.hidden_size, config.hidden_layers, 0.01)
        self.log_std = nn.Parameter(torch.full((action_size,), float(config.init_log_std)))

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(obs), self.log_std.exp())


@dataclass
class Rollout:
    """T steps of N episodes; tensors (T, N, ...). next_obs is the state after each step (the
    final state where an episode ended), so bootstrapping needs no special case."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    ended: torch.Tensor
    next_obs: torch.Tensor


@dataclass
class UpdateStats:
    actor_loss: float
    critic_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float


class PPO:
    """Actor, critic, their Adam optimizers and the update rule; ``seed`` fixes init and sampling."""

    def __init__(self, obs_size: int, action_size: int, config: PPOConfig, seed: int = 0) -> None:
        self.config = config
        self.obs_size, self.action_size = obs_size, action_size
        torch.manual_seed(seed)
        self.actor = Actor(obs_size, action_size, config)
        self.critic = mlp(obs_size, 1, config.hidden_size, config.hidden_layers, 1.0)
        # fused: one kernel per step instead of one per tensor, 2x faster for these small nets
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr,
                                                eps=1e-5, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr,
                                                 eps=1e-5, fused=True)
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample actions for obs (N, S): (actions numpy (N, A), obs, actions, logprobs) tensors."""
        x = torch.as_tensor(obs, dtype=torch.float32)
        mean = self.actor.mean(x)
        std = self.actor.log_std.exp()
        action = mean + std * torch.randn(mean.shape, generator=self.generator)
        logprob = torch.distributions.Normal(mean, std).log_prob(action).sum(-1)
        return action.numpy().astype(np.float64), x, action, logprob

    @torch.no_grad()
    def deterministic_action(self, obs: np.ndarray) -> np.ndarray:
        """The policy's mean action for obs (N, S), (N, A)."""
        return self.actor.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)

    def advantages(self, rollout: Rollout) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE (Eq. 13): returns (advantages, value targets), each (T, N)."""
        cfg = self.config
        with torch.no_grad():
            next_values = self.critic(rollout.next_obs).squeeze(-1) * (1.0 - rollout.terminated)
        delta = rollout.rewards + cfg.gamma * next_values - rollout.values
        advantages = torch.zeros_like(delta)
        running = torch.zeros(delta.shape[1])
        for t in reversed(range(delta.shape[0])):
            running = delta[t] + cfg.gamma * cfg.gae_lambda * (1.0 - rollout.ended[t]) * running
            advantages[t] = running
        return advantages, advantages + rollout.values

    def update(self, rollout: Rollout) -> UpdateStats:
        """Clipped surrogate (Eq. 12) for the actor, MSE to the GAE targets (Eq. 14) for the critic."""
        cfg = self.config
        advantages, targets = self.advantages(rollout)
        obs = rollout.obs.reshape(-1, self.obs_size)
        actions = rollout.actions.reshape(-1, self.action_size)
        old_logprobs = rollout.logprobs.reshape(-1)
        advantages, targets = advantages.reshape(-1), targets.reshape(-1)
        size = obs.shape[0]
        minibatch = max(size // cfg.minibatches, 1)
        stats = []
        for _ in range(cfg.update_epochs):
            order = torch.randperm(size, generator=self.generator)
            for first in range(0, size, minibatch):
                idx = order[first:first + minibatch]
                dist = self.actor.distribution(obs[idx])
                logprob = dist.log_prob(actions[idx]).sum(-1)
                log_ratio = logprob - old_logprobs[idx]
                ratio = log_ratio.exp()
                adv = advantages[idx]
                if cfg.normalize_advantages and idx.numel() > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                surrogate = torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg.clip, 1 + cfg.clip))
                entropy = dist.entropy().sum(-1).mean()
                actor_loss = surrogate.mean() - cfg.entropy_coef * entropy
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                self.actor_optimizer.step()

                critic_loss = (self.critic(obs[idx]).squeeze(-1) - targets[idx]).pow(2).mean()
                self.critic_optimizer.zero_grad()
                critic_loss.backward()
                nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.critic_optimizer.step()
                with torch.no_grad():
                    kl = ((ratio - 1) - log_ratio).mean()
                    clipped = ((ratio - 1).abs() > cfg.clip).float().mean()
                stats.append((actor_loss.item(), critic_loss.item(), entropy.item(), kl.item(), clipped.item()))
        if cfg.min_log_std is not None:
            with torch.no_grad():
                self.actor.log_std.clamp_(min=float(cfg.min_log_std))
        mean = np.mean(stats, axis=0)
        return UpdateStats(*map(float, mean))

    def set_learning_rate_fraction(self, fraction: float) -> None:
        """Scale both learning rates to fraction of their configured values (annealing)."""
        for optimizer, lr in ((self.actor_optimizer, self.config.actor_lr),
                              (self.critic_optimizer, self.config.critic_lr)):
            for group in optimizer.param_groups:
                group["lr"] = lr * fraction

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])


class Trainer:
    """Runs PPO on one batched environment: rollouts of ``rollout_steps`` and updates, until stop().

    on_step(result) sees every environment step (episode bookkeeping lives with the caller);
    on_update() is called after every update (progress reports); stop() is asked after every
    step, and a partial rollout is still used for a last update.
    """

    def __init__(self, ppo: PPO, env) -> None:
        self.ppo = ppo
        self.env = env
        self.obs = env.reset()
        self.steps = 0
        self.updates = 0
        self.last_stats: UpdateStats | None = None

    def run(self, stop: Callable[[], bool], on_step: Callable[[object], None],
            on_update: Callable[[], None] | None = None,
            progress_fraction: Callable[[], float] | None = None) -> None:
        cfg = self.ppo.config
        while not stop():
            if cfg.anneal_lr and progress_fraction is not None:
                self.ppo.set_learning_rate_fraction(max(1.0 - progress_fraction(), 0.05))
            rollout = self.collect(cfg.rollout_steps, stop, on_step)
            self.last_stats = self.ppo.update(rollout)
            self.updates += 1
            if on_update is not None:
                on_update()

    def collect(self, steps: int, stop: Callable[[], bool], on_step: Callable[[object], None]) -> Rollout:
        columns: dict[str, list] = {k: [] for k in Rollout.__dataclass_fields__}
        for _ in range(steps):
            actions, obs_t, actions_t, logprob = self.ppo.act(self.obs)
            with torch.no_grad():
                value = self.ppo.critic(obs_t).squeeze(-1)
            result = self.env.step(actions)
            ended = result.terminated | result.truncated
            columns["obs"].append(obs_t)
            columns["actions"].append(actions_t)
            columns["logprobs"].append(logprob)
            columns["values"].append(value)
            columns["rewards"].append(torch.as_tensor(result.reward, dtype=torch.float32))
            columns["terminated"].append(torch.as_tensor(result.terminated, dtype=torch.float32))
            columns["ended"].append(torch.as_tensor(ended, dtype=torch.float32))
            columns["next_obs"].append(torch.as_tensor(result.obs, dtype=torch.float32))
            self.steps += len(actions)
            on_step(result)
            self.obs = self.env.reset(ended) if ended.any() else result.obs
            if stop():
                break
        return Rollout(**{k: torch.stack(v) for k, v in columns.items()})
