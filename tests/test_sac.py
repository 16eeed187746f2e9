"""The `sac` baseline (Soft Actor-Critic on the SLPR routing MDP), small budgets."""
from pathlib import Path

import numpy as np
import pytest
import torch

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.planners.base import get_planner, run_planner
from slpr_planner.rl.batched_env import STATE_SIZE
from slpr_planner.rl.sac import SAC, ReplayBuffer, SACConfig

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"
SMALL = SACConfig(hidden_size=64, updates_per_step=1, learning_starts=500)  # seconds, not minutes


@pytest.fixture(scope="module")
def setup():
    scene = load_scene(SCENE)
    return scene, EngineEnvironment.from_scene(scene)


def test_sac_finds_the_short_route(setup):
    scene, environment = setup
    route = run_planner(get_planner("sac", episodes=150, seed=0, sac=SMALL),
                        scene.task("free-short"), environment)
    assert route.success, route.message
    assert route.method == "sac" and route.metrics.violation_points == 0
    assert route.metrics.exact_verdict


def test_sac_fails_cleanly_on_the_walled_in_task(setup):
    scene, environment = setup
    planner = get_planner("sac", episodes=100_000, seed=0, budget_s=2.0, sac=SMALL)
    route = run_planner(planner, scene.task("walled-in"), environment)
    assert not route.success
    if route.curve is None:  # nothing arrived: the budget ended the training
        assert route.message.startswith("PlannerTimedOut"), route.message
    else:  # the policy reached the target through the cage: judged invalid
        assert route.metrics.violation_points > 0 or not route.metrics.exact_verdict


def test_alpha_starts_at_the_papers_value_and_is_tuned():
    sac = SAC(STATE_SIZE, 4, SACConfig(), seed=0)
    assert sac.alpha == pytest.approx(0.12)
    buffer = ReplayBuffer(1000, STATE_SIZE, 4)
    rng = np.random.default_rng(0)
    buffer.add(rng.normal(size=(512, STATE_SIZE)), rng.uniform(-1, 1, (512, 4)), rng.normal(size=512),
               rng.normal(size=(512, STATE_SIZE)), np.zeros(512))
    for _ in range(5):
        sac.update(buffer.sample(64, sac.generator))
    assert sac.alpha != pytest.approx(0.12, abs=1e-6)
    actions = sac.act(rng.normal(size=(8, STATE_SIZE)))
    assert actions.shape == (8, 4) and np.all(np.abs(actions) <= 1.0)


def test_same_seed_same_actions():
    obs = np.random.default_rng(1).normal(size=(4, STATE_SIZE))
    a = SAC(STATE_SIZE, 4, SACConfig(), seed=3)
    b = SAC(STATE_SIZE, 4, SACConfig(), seed=3)
    assert np.array_equal(a.act(obs), b.act(obs))
    assert torch.equal(a.log_alpha, b.log_alpha)
