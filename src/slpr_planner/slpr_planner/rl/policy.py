"""A trained actor as numpy arrays: what a best-of-K search needs, without importing torch.

Routing a task with an engine model is rollouts of the policy's Gaussian (`rollout_search`), the
polish and the exact check; only training (pretraining, a fine-tune, per-pipe training) needs
torch. Torch takes about 1.1 s of CPU to import, which every planner process paid at start-up
and every one-shot `slpr route --engine-model` before its first step. The actor (``ppo.Actor``:
a tanh MLP for the mean, a state-independent log std) is therefore kept beside the checkpoint as
``policy.npz`` and evaluated here; the arithmetic is the same as torch's, in float32 as torch's is
(the outputs agree with torch's within 1e-5). float32 matters here: the mean of a rollout step of
256 episodes took 4.2-4.7 ms in float64, 11% of a plan's time, most of it in tanh (4.5x slower in
float64); in float32 it takes 1.0 ms.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

POLICY_FILE = "policy.npz"


@dataclass(frozen=True)
class GaussianPolicy:
    """mean(obs) = the MLP's output (tanh between layers, linear last); std = exp(log_std)."""

    weights: tuple[np.ndarray, ...]  # (out, in) per layer, as torch.nn.Linear keeps them
    biases: tuple[np.ndarray, ...]
    log_std: np.ndarray

    @classmethod
    def from_actor_state(cls, state: dict) -> GaussianPolicy:
        """From an Actor's state_dict (keys mean.<i>.weight / mean.<i>.bias, log_std)."""
        layers = sorted({int(key.split(".")[1]) for key in state if key.startswith("mean.")})
        return cls(tuple(_array(state[f"mean.{i}.weight"]) for i in layers),
                   tuple(_array(state[f"mean.{i}.bias"]) for i in layers), _array(state["log_std"]))

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """(N, state) -> (N, action) mean actions (float64; computed in float32)."""
        x = np.asarray(obs, dtype=np.float32)
        last = len(self._layers) - 1
        for i, (weight, bias) in enumerate(self._layers):
            x = x @ weight
            x += bias
            if i < last:
                np.tanh(x, out=x)
        return x.astype(np.float64)

    @cached_property
    def _layers(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """Each layer's (in, out) weight and its bias in float32, contiguous for the products."""
        return tuple((np.ascontiguousarray(w.T, dtype=np.float32), b.astype(np.float32))
                     for w, b in zip(self.weights, self.biases))

    @property
    def std(self) -> np.ndarray:
        return np.exp(self.log_std)

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / POLICY_FILE
        arrays = {f"weight_{i}": w for i, w in enumerate(self.weights)}
        arrays |= {f"bias_{i}": b for i, b in enumerate(self.biases)}
        np.savez(path, log_std=self.log_std, **arrays)
        return path

    @classmethod
    def load(cls, directory: str | Path) -> GaussianPolicy | None:
        """The policy saved in directory; None when there is none (a model of an earlier version)."""
        path = Path(directory) / POLICY_FILE
        if not path.is_file():
            return None
        with np.load(path) as data:
            count = sum(key.startswith("weight_") for key in data.files)
            return cls(tuple(data[f"weight_{i}"] for i in range(count)),
                       tuple(data[f"bias_{i}"] for i in range(count)), data["log_std"])


def _array(value) -> np.ndarray:
    """A torch tensor (or anything array-like) as a float64 array."""
    return np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value, dtype=np.float64)
