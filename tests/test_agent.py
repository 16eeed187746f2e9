"""Training a route per task, checkpoints, fine-tuning, and the `slpr` planner (small budgets)."""
import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.planners.base import PlanningCancelled, get_planner, run_planner
from slpr_planner.planners.slpr import SlprPlanner
from slpr_planner.rl.agent import Checkpoint, CheckpointError, train_route
from slpr_planner.rl.batched_env import STATE_SIZE
from slpr_planner.rl.config import AgentConfig, ConfigError, load_config
from slpr_planner.rl.ppo import PPO

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "configs" / "scenes" / "test-small.yaml"


@pytest.fixture(scope="module")
def scene():
    return load_scene(SCENE)


@pytest.fixture(scope="module")
def trained(scene):
    environment = EngineEnvironment.from_scene(scene)
    result = train_route(environment, scene.task("free-short"), AgentConfig(), seed=0, episodes=300)
    return environment, result


def test_train_route_finds_a_clean_route_on_a_short_task(scene, trained):
    _, result = trained
    assert result.episodes == 300 == len(result.curve)
    assert result.chosen is not None and result.chosen.success
    assert result.chosen.method == "slpr" and result.chosen.metrics.violation_points == 0
    assert result.chosen.metrics.exact_verdict
    assert result.curve.running_max == list(np.maximum.accumulate(result.curve.returns))
    # it learns: arrivals and returns rise (with the 2 D port straights this task arrives in one or two
    # steps, so the clean share starts high and the attraction to the casing costs some of it)
    # (seeds 0-3: +0.06 to +0.14 in arrivals, +10 to +18 in mean return)
    assert np.mean(result.curve.success[-100:]) > np.mean(result.curve.success[:100]) + 0.05
    assert np.mean(result.curve.returns[-100:]) > np.mean(result.curve.returns[:100])


def test_training_curve_csv(trained, tmp_path):
    _, result = trained
    path = tmp_path / "curve.csv"
    result.curve.to_csv(path)
    lines = path.read_text().splitlines()
    assert lines[0] == "episode,return,running_max_return,success,clean_success,length_mm"
    assert len(lines) == 301


def test_checkpoint_round_trip_gives_same_actions(scene, trained, tmp_path):
    environment, result = trained
    result.checkpoint.save(tmp_path / "model")
    loaded = Checkpoint.load(tmp_path / "model")
    assert (loaded.scene, loaded.task, loaded.episodes) == ("test-small", "free-short", 300)
    assert loaded.table_version == environment.version and loaded.scales == result.checkpoint.scales
    assert loaded.config == AgentConfig()
    a, b = PPO(STATE_SIZE, 4, loaded.config.ppo, 1), PPO(STATE_SIZE, 4, loaded.config.ppo, 2)
    a.load_state_dict(result.checkpoint.ppo_state)
    b.load_state_dict(loaded.ppo_state)
    obs = np.random.default_rng(0).normal(size=(8, STATE_SIZE))
    np.testing.assert_array_equal(a.deterministic_action(obs), b.deterministic_action(obs))


def test_fine_tuning_starts_from_the_loaded_weights(scene, trained, tmp_path):
    environment, result = trained
    result.checkpoint.save(tmp_path / "model")
    # episodes=0 applies the old policy as is: same weights, same deterministic route.
    old = train_route(environment, scene.task("free-short"), AgentConfig(), seed=7, episodes=0,
                      init_from=tmp_path / "model")
    for key, value in result.checkpoint.ppo_state["actor"].items():
        torch.testing.assert_close(old.checkpoint.ppo_state["actor"][key], value)
    assert old.final is not None and result.final is not None
    np.testing.assert_allclose(old.final.curve.control_points, result.final.curve.control_points)
    # Fine-tuning on the changed scene continues from there and counts the episodes.
    changed = copy.deepcopy(environment)
    changed.apply_scenario("blocked")
    tuned = train_route(changed, scene.task("free-short"), AgentConfig(), seed=7, episodes=50,
                        init_from=tmp_path / "model")
    assert tuned.checkpoint.episodes == 350 and tuned.checkpoint.table_version == changed.version


def test_cancel_raises_planning_cancelled(scene, trained):
    environment, _ = trained
    with pytest.raises(PlanningCancelled):
        train_route(environment, scene.task("free-short"), AgentConfig(), episodes=100,
                    cancel_checker=lambda: True)


def test_missing_model_directory_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="--save-model"):
        Checkpoint.load(tmp_path)


def test_slpr_planner_registered_and_routes(scene, trained, tmp_path):
    environment, _ = trained
    messages = []
    planner = get_planner("slpr", episodes=200, seed=1, save_model=tmp_path / "m",
                          training_csv=tmp_path / "c.csv")
    route = planner.create_plan(scene.task("free-short"), environment,
                                progress=lambda text, fraction: messages.append(fraction))
    assert route.success and route.method == "slpr"
    assert route.metrics.raw_length is not None and route.metrics.length <= route.metrics.raw_length + 1e-9
    assert (tmp_path / "m" / "model.pt").is_file() and (tmp_path / "c.csv").is_file()
    assert messages and messages[-1] == 1.0


def test_start_port_in_a_wall_is_start_occupied(scene, trained):
    environment, _ = trained
    changed = copy.deepcopy(environment)
    changed.apply_scenario("blocked")
    task = scene.task("free-short").model_copy(
        update={"start": scene.task("free-short").start.model_copy(update={"point": (360.0, 0.0, 195.0)})})
    route = run_planner(SlprPlanner(episodes=10), task, changed)  # the runner checks the ports
    assert not route.success and route.error_code == "START_INVALID" and route.curve is None


def test_shipped_config_files(tmp_path):
    assert load_config(ROOT / "configs" / "slpr.yaml") == AgentConfig()
    paper = load_config(ROOT / "configs" / "slpr-paper.yaml")
    assert paper.reward.violation == 0.05 and paper.env.max_steps == 20
    assert paper.ppo.gamma == 0.9 and paper.ppo.actor_lr == 1e-4 and paper.episodes == 5000
    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo: {gama: 0.9}\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: ppo: unknown key 'gama'"):
        load_config(bad)


def test_training_stops_once_no_shorter_clean_route_comes(scene):
    from dataclasses import replace

    environment = EngineEnvironment.from_scene(scene)
    config = replace(AgentConfig(), patience=150)
    result = train_route(environment, scene.task("free-short"), config, seed=0, episodes=3000)
    assert result.chosen is not None and result.chosen.success
    assert 150 <= result.episodes < 3000  # settled long before the budget
    clean_at = [i for i, c in enumerate(result.curve.clean_success) if c]
    assert clean_at and result.episodes - clean_at[0] >= 150
