"""Reward terms of the routing MDP: Eq. 17-22 of the paper, plus R6 (bend excess, beyond the
paper), on arrays of N episodes.

Every function is vectorized over episodes; the potentials of one step's Delta l samples arrive as
a flat array with the index of the episode that owns each sample (episodes have different sample
counts per step), so the sums and means are ``np.bincount`` reductions.
"""
from __future__ import annotations

import numpy as np

from slpr_planner.rl.config import RewardWeights


def progress(distance_before_mm: np.ndarray, distance_after_mm: np.ndarray) -> np.ndarray:
    """R1 (Eq. 17): ||P_{t-2} - P_{a,i}|| - ||P_{t-2} - P_{a,i+1}||, mm; (N,)."""
    return distance_before_mm - distance_after_mm


def segment_length(length_mm: np.ndarray) -> np.ndarray:
    """R2 (Eq. 18): minus the length of the curve added this step (mm); (N,)."""
    return -length_mm


def potential_terms(
    potentials: np.ndarray, owner: np.ndarray, num_episodes: int, max_potential: float
) -> tuple[np.ndarray, np.ndarray]:
    """R3 and R4 (Eq. 19-20) from the potentials of this step's Delta l samples.

    potentials: (M,) sample potentials; owner: (M,) episode index of each sample.
    R3 = sum of the negative potentials; R4 = mean of the non-negative potentials - max(P_e), or 0
    when the episode has no non-negative sample this step. Returns (R3 (N,), R4 (N,)).
    """
    negative = potentials < 0.0
    r3 = np.bincount(owner, weights=np.where(negative, potentials, 0.0), minlength=num_episodes)
    count = np.bincount(owner, weights=(~negative).astype(np.float64), minlength=num_episodes)
    total = np.bincount(owner, weights=np.where(negative, 0.0, potentials), minlength=num_episodes)
    mean = np.divide(total, count, out=np.zeros(num_episodes), where=count > 0)
    r4 = np.where(count > 0, mean - max_potential, 0.0)
    return r3, r4


def arrival(distance_after_mm: np.ndarray, arrival_mm: float) -> np.ndarray:
    """R5 (Eq. 21): 1 where ||P_{t-2} - P_{a,i+1}|| <= d_max, else 0; (N,)."""
    return (distance_after_mm <= arrival_mm).astype(np.float64)


def discrete_curvature(dense: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kappa 1/mm, arc mm) at the inner points of dense polylines (..., K, 3), each (..., K - 2):
    the circle through three consecutive points, and half the two chords beside the point.
    |a x b| as sqrt(|a|^2 |b|^2 - (a.b)^2) and norms by einsum: 2.5x faster than np.cross and
    np.linalg.norm (a third of the rollouts' time went here), equal to 1e-10."""
    a, b = dense[..., 1:-1, :] - dense[..., :-2, :], dense[..., 2:, :] - dense[..., 1:-1, :]
    c = dense[..., 2:, :] - dense[..., :-2, :]
    aa, bb = np.einsum("...i,...i->...", a, a), np.einsum("...i,...i->...", b, b)
    ab, cc = np.einsum("...i,...i->...", a, b), np.einsum("...i,...i->...", c, c)
    la, lb = np.sqrt(aa), np.sqrt(bb)
    cross = np.sqrt(np.maximum(aa * bb - ab * ab, 0.0))
    kappa = 2.0 * cross / np.maximum(la * lb * np.sqrt(cc), 1e-12)
    return kappa, 0.5 * (la + lb)


def bend_excess(dense: np.ndarray, owner: np.ndarray, num_episodes: int,
                min_radius_mm: np.ndarray, curvature: tuple[np.ndarray, np.ndarray] | None = None
                ) -> np.ndarray:
    """R6: minus the sum over each episode's new segments (dense points (M, K, 3), owner (M,))
    of (kappa * R_min - 1) x arc wherever the discrete curvature kappa passes 1 / R_min
    (min_radius_mm (N,)); mm, (N,). curvature: `discrete_curvature(dense)` when already known."""
    kappa, arc = discrete_curvature(dense) if curvature is None else curvature
    excess = np.maximum(kappa * min_radius_mm[owner][:, None] - 1.0, 0.0) * arc
    return -np.bincount(owner, weights=excess.sum(axis=1), minlength=num_episodes)


def total_reward(terms: np.ndarray, weights: RewardWeights) -> np.ndarray:
    """R = sum_k mu_k R_k (Eq. 22, with R6); terms (N, 6) ordered R1..R6 -> (N,)."""
    return terms @ np.asarray(weights.as_array())
