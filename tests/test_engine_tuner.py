"""Background fine-tuning of the engine model after a design change (issue 12), with real child
processes: a small model pretrained here, a change, the fine-tuned model that results."""
from __future__ import annotations

import logging

import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.engine_tuner import TUNED_SUFFIX, EngineTuner
from slpr_planner.rl.engine_model import ENGINE_FILE, EngineModel
from slpr_planner.rl.engine_routing import load_policy
from slpr_planner.rl.pretrain import PretrainConfig, pretrain

from conftest import REPO

SMALL = REPO / "configs" / "scenes" / "test-small.yaml"
# A few seconds of everything: small pools and held-out checks (the fine-tune takes them over).
SETTINGS = PretrainConfig(budget_s=4.0, pool_per_diameter=150, heldout_per_diameter=4, heldout_rollouts=8,
                          eval_every_s=2.0)
FINETUNE_S = 4.0


def small_environment(scenario: str | None = None) -> EngineEnvironment:
    environment = EngineEnvironment.from_scene(load_scene(SMALL))
    if scenario is not None:
        environment.apply_scenario(scenario)
    return environment


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    environment = small_environment()
    return pretrain(environment, settings=SETTINGS, seed=0).save(tmp_path_factory.mktemp("engine") / "small")


def test_a_change_is_fine_tuned_in_the_background_into_a_new_version(small_model, caplog):
    caplog.set_level(logging.INFO, logger="slpr_planner.engine_tuner")
    base_stamp = (small_model / ENGINE_FILE).stat().st_mtime_ns
    tuner = EngineTuner(small_model, SMALL, FINETUNE_S)
    tuner.on_change(small_environment())
    assert not tuner.running and tuner.model == small_model  # the obstacles it was pretrained on

    blocked, moved = small_environment("blocked"), small_environment("moved-block")
    tuner.on_change(blocked)
    assert tuner.running and tuner.model == small_model  # routes use the current model meanwhile
    (first,) = tuner.root.glob(".staging-*")
    tuner.on_change(moved)  # a newer change supersedes the fine-tune in flight
    assert not first.exists() and "stopped after" in caplog.text and "superseded by version 2" in caplog.text
    assert tuner.running and tuner.model == small_model
    assert tuner.wait(60.0)
    assert "engine fine-tune for version 2 done" in caplog.text and "held-out random tasks solved" in caplog.text

    tuned = tuner.model
    assert tuned.parent == tuner.root == small_model.with_name(small_model.name + TUNED_SUFFIX)
    assert tuned.name.startswith(f"v{moved.version}-")
    assert [p.name for p in tuned.parent.iterdir()] == [tuned.name]  # no staging folder left, no other version
    policy = load_policy(tuned)
    assert not policy.model.stale_for(moved) and policy.model.stale_for(blocked)
    assert policy.model.pretrain["fine_tuned_from_version"] == 0 and policy.model.heldout
    checks = policy.model.heldout  # the weights it started from are checked first and kept if never beaten
    chosen = checks[policy.model.chosen]
    assert checks[0]["episodes"] == 0 and checks[-1]["episodes"] > 0  # it did train
    assert chosen["solved"] == max(check["solved"] for check in checks)
    assert policy.model.episodes == EngineModel.load(small_model).episodes + chosen["episodes"]
    assert (small_model / ENGINE_FILE).stat().st_mtime_ns == base_stamp  # the user's model is never written

    tuner.on_change(small_environment())  # back to the original obstacles: the user's model at once
    assert not tuner.running and tuner.model == small_model
    restarted = EngineTuner(small_model, SMALL, FINETUNE_S)  # a new planner finds the version it made
    restarted.on_change(moved)
    assert not restarted.running and restarted.model == tuned
