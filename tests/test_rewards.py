"""Reward terms of Eq. 17-22 on hand-built cases."""
import numpy as np
import pytest

from slpr_planner.rl import rewards
from slpr_planner.rl.config import RewardWeights


def test_progress_is_distance_gained_towards_p_t_minus_2():
    np.testing.assert_allclose(rewards.progress(np.array([300.0, 100.0]), np.array([200.0, 150.0])),
                               [100.0, -50.0])


def test_length_term_is_minus_the_new_segment_length():
    np.testing.assert_allclose(rewards.segment_length(np.array([87.5])), [-87.5])


def test_r3_sums_negative_potentials_and_r4_averages_the_rest_minus_max():
    # episode 0: samples -1, -1, 0.2, 0.0; episode 1: only 0.1, 0.3; episode 2: only -2.
    potentials = np.array([-1.0, 0.2, -1.0, 0.0, 0.1, 0.3, -2.0])
    owner = np.array([0, 0, 0, 0, 1, 1, 2])
    r3, r4 = rewards.potential_terms(potentials, owner, 3, max_potential=0.4)
    np.testing.assert_allclose(r3, [-2.0, 0.0, -2.0])
    np.testing.assert_allclose(r4, [0.1 - 0.4, 0.2 - 0.4, 0.0])  # no non-negative sample: 0


def test_r4_never_positive_and_zero_for_episode_without_samples():
    r3, r4 = rewards.potential_terms(np.array([0.4]), np.array([0]), 2, max_potential=0.4)
    np.testing.assert_allclose(r4, [0.0, 0.0])
    np.testing.assert_allclose(r3, [0.0, 0.0])


def test_arrival_inside_threshold_inclusive():
    np.testing.assert_array_equal(rewards.arrival(np.array([99.0, 100.0, 100.5]), 100.0), [1, 1, 0])


def test_total_is_weighted_sum_with_mu():
    terms = np.array([[100.0, -120.0, -3.0, -0.25, 1.0, -30.0]])
    mu = RewardWeights(0.01, 0.002, 0.05, 1.0, 10.0, 0.0)  # the paper's Table 1 (no bend term)
    assert rewards.total_reward(terms, mu)[0] == pytest.approx(1.0 - 0.24 - 0.15 - 0.25 + 10.0)
    assert rewards.total_reward(terms, RewardWeights(0.01, 0.002, 0.05, 1.0, 10.0, 0.05))[0] == \
        pytest.approx(1.0 - 0.24 - 0.15 - 0.25 + 10.0 - 1.5)


def test_shipped_violation_weight_outweighs_arrival_for_a_crossing():
    """The measured trap: with the paper's mu_3 = 0.05, crossing an obstacle for 100 mm (20
    samples at -1) costs 1, far below the arrival reward of 10; the default mu_3 makes it cost 10."""
    crossing = np.array([[0.0, 0.0, -20.0, 0.0, 0.0, 0.0]])
    assert -rewards.total_reward(crossing, RewardWeights())[0] >= 10.0
    assert -rewards.total_reward(crossing, RewardWeights(violation=0.05))[0] == pytest.approx(1.0)


def test_bend_excess_is_zero_for_gentle_bends_and_grows_past_the_rule():
    """R6 on a quarter circle of radius 50 mm sampled densely: nothing against a 38 mm rule,
    (R_min / R - 1) x arc = (76/50 - 1) x 78.5 mm against a 76 mm rule."""
    t = np.linspace(0.0, np.pi / 2, 200)
    arc = np.column_stack([50 * np.cos(t), 50 * np.sin(t), np.zeros_like(t)])[None]
    owner = np.array([0])
    assert rewards.bend_excess(arc, owner, 1, np.array([38.0]))[0] == 0.0
    expected = -(76.0 / 50.0 - 1.0) * 50 * np.pi / 2
    assert rewards.bend_excess(arc, owner, 1, np.array([76.0]))[0] == pytest.approx(expected, rel=1e-2)
