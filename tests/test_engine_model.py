"""The engine-level model: a small real pretrain on the toy scene, its metadata, refusal of a
model for another engine, and routing tasks it never saw (issue 12)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.planners import get_planner, run_planner
from slpr_planner.planners.slpr import SHAPE_TRIES
from slpr_planner.polish import polish_route
from slpr_planner.rl.agent import CheckpointError
from slpr_planner.rl.batched_env import ACTION_SIZE, STATE_SIZE, RoutingTask
from slpr_planner.rl.engine_routing import load_policy
from slpr_planner.rl.engine_model import ENGINE_FILE, TABLES_DIR, EngineModel
from slpr_planner.rl.policy import POLICY_FILE, GaussianPolicy
from slpr_planner.rl.ppo import Actor
from slpr_planner.rl.pretrain import PretrainConfig, pretrain
from slpr_planner.rl.rollout_search import rollout_search
from slpr_planner.rl.task_sampler import TaskSampler
from slpr_planner.validity import check_route

from conftest import REPO

SMALL = REPO / "configs" / "scenes" / "test-small.yaml"
SETTINGS = PretrainConfig(budget_s=16.0, pool_per_diameter=300, heldout_per_diameter=8,
                          heldout_rollouts=16, eval_every_s=8.0)


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    environment = EngineEnvironment.from_scene(load_scene(SMALL))
    model = pretrain(environment, settings=SETTINGS, seed=0)
    directory = model.save(tmp_path_factory.mktemp("engine"), environment)
    return environment, model, directory


def _scene_with(tmp_path, change) -> EngineEnvironment:
    data = yaml.safe_load(SMALL.read_text())
    change(data)
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(data))
    return EngineEnvironment.from_scene(load_scene(path))


def test_saved_model_carries_its_engine_and_held_out_scores(small_model):
    environment, model, directory = small_model
    meta = json.loads((directory / ENGINE_FILE).read_text())
    assert meta["signature"]["scene"] == "test-small" and meta["diameters"] == [19.0]
    scores = [entry["solved"] for entry in meta["heldout"]]
    assert len(scores) >= 2 and scores[meta["chosen"]] == max(scores)  # the best, not the last
    assert any((directory / TABLES_DIR).iterdir())
    loaded = EngineModel.load(directory)
    loaded.check_compatible(environment)  # the same engine: no error
    assert loaded.checkpoint.episodes == model.checkpoint.episodes > 0
    assert not loaded.stale_for(environment)


def test_pretraining_tries_several_seeds_and_trains_on_the_best(small_model):
    """The heats: seeds 0, 1, 2 each scored once on the same held-out tasks, then only the
    best-scoring one trains on; the saved weights are of the seed they came from."""
    _, model, _ = small_model
    heats, rest = model.heldout[:SETTINGS.heats], model.heldout[SETTINGS.heats:]
    assert [entry["seed"] for entry in heats] == [0, 1, 2]
    best = max(range(len(heats)), key=lambda k: (heats[k]["solved"], k))  # a tie to the later, as every check
    assert rest and {entry["seed"] for entry in rest} == {heats[best]["seed"]} == {model.pretrain["seed"]}
    assert model.checkpoint.seed == model.heldout[model.chosen]["seed"] == heats[best]["seed"]


def test_model_for_another_scene_or_rule_set_is_refused(small_model, tmp_path):
    _, _, directory = small_model
    model = EngineModel.load(directory)
    other = EngineEnvironment.from_scene(load_scene(REPO / "configs" / "scenes" / "engine-default.yaml"))
    with pytest.raises(CheckpointError, match="pretrained for scene 'test-small'.*slpr pretrain"):
        model.check_compatible(other)
    stricter = _scene_with(tmp_path, lambda d: d["rules"][-1].update(diameters=2.0))
    with pytest.raises(CheckpointError, match="the rules differ"):
        model.check_compatible(stricter)
    planner = get_planner("slpr", engine_model=str(directory))
    task = stricter.scene.tasks[0]
    with pytest.raises(CheckpointError, match="rules differ"):
        planner.create_plan(task, stricter)


def test_a_design_change_keeps_the_model_but_marks_it_stale(small_model):
    _, _, directory = small_model
    changed = EngineEnvironment.from_scene(load_scene(SMALL))
    changed.apply_scenario("moved-block")
    model = EngineModel.load(directory)
    model.check_compatible(changed)
    assert model.stale_for(changed)


def test_loading_a_directory_that_is_not_an_engine_model_names_the_fix(tmp_path):
    with pytest.raises(CheckpointError, match="slpr pretrain --out DIR"):
        EngineModel.load(tmp_path)


def test_small_pretrain_routes_held_out_tasks(small_model):
    """Tasks it never trained on: the scene's own (kept out of the pool) and a fresh random one."""
    environment, _, directory = small_model
    fresh = TaskSampler(environment, 19.0, np.random.default_rng(12345)).sample(1, "unseen")[0]
    tasks = [environment.scene.tasks[0], environment.scene.tasks[1], fresh]
    for task in tasks:
        planner = get_planner("slpr", engine_model=str(directory), rollouts=128)
        route = run_planner(planner, task, environment)
        assert route.success, f"{task.id}: {route.message}"
        assert check_route(environment, task, route.curve).valid
        assert route.metrics.time_s > 0.0


def test_a_rollout_that_broke_the_table_is_polished_into_a_valid_route(small_model):
    """The search keeps arrivals through an obstacle's zone, fewest violations first, after the
    clean ones; the shaping polish makes a valid route of one of the first such starts."""
    environment, model, directory = small_model
    task = environment.scene.task("around-block")
    policy = load_policy(directory)
    search = rollout_search(policy.model.policy, environment.table(task.diameter), environment.layout,
                            [RoutingTask.for_environment(environment, task)], 256, policy.config,
                            model.scales, np.random.default_rng(0), 0.8)
    arrivals = search.arrivals[0]
    keys = [(a.violations, not a.bendable, a.length_mm) for a in arrivals]
    assert keys == sorted(keys)
    misses = [a for a in arrivals if a.violations > 0]
    assert misses and not any(a.clean for a in misses)
    assert search.solved()[0] == any(a.clean for a in arrivals)
    tries = [polish_route(environment, task, miss.free_points, miss.free_weights, policy.config.polish,
                          policy.config.env).route for miss in misses[:SHAPE_TRIES]]  # as the planner tries them
    assert any(route.success for route in tries), [route.message for route in tries]
    assert all(check_route(environment, task, route.curve).valid for route in tries if route.success)


def test_a_ladder_of_spreads_widens_only_the_later_rollouts(small_model):
    """rollout_search's floors run from min_std to max_std over a task's rollouts: a ladder whose
    ends meet is one floor, and the wide end draws farther from the policy's mean."""
    environment, model, directory = small_model
    task = environment.scene.task("free-short")
    policy = load_policy(directory)

    def search(*spread, rollouts=64):
        return rollout_search(policy.model.policy, environment.table(task.diameter), environment.layout,
                              [RoutingTask.for_environment(environment, task)], rollouts, policy.config,
                              model.scales, np.random.default_rng(3), *spread)

    one, ladder = search(0.5), search(0.5, 0.5)
    assert [(a.length_mm, a.violations) for a in one.arrivals[0]] == \
        [(a.length_mm, a.violations) for a in ladder.arrivals[0]]
    narrow, wide = search(0.3, rollouts=128).clean_rate[0], search(0.3, 3.0, rollouts=128).clean_rate[0]
    assert wide < narrow  # the wide rollouts wander off: fewer of them arrive clean


def test_the_numpy_policy_is_the_actor_and_an_older_model_without_it_still_loads(small_model, tmp_path):
    """policy.npz holds the actor the checkpoint's tensors hold: the same mean actions and spread;
    a model directory saved before it existed gets its policy from model.pt."""
    environment, model, directory = small_model
    actor = Actor(STATE_SIZE, ACTION_SIZE, model.config.ppo)
    actor.load_state_dict(model.checkpoint.ppo_state["actor"])
    obs = np.random.default_rng(0).normal(size=(64, STATE_SIZE))
    with torch.no_grad():
        expected = actor.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    saved = EngineModel.load(directory).policy
    assert np.allclose(saved.mean(obs), expected, atol=1e-5)
    assert np.allclose(saved.std, actor.log_std.exp().detach().numpy(), atol=1e-6)
    older = tmp_path / "older"
    shutil.copytree(directory, older)
    (older / POLICY_FILE).unlink()
    assert GaussianPolicy.load(older) is None
    assert np.allclose(EngineModel.load(older).policy.mean(obs), expected, atol=1e-5)


def test_routing_with_the_engine_model_imports_no_torch(small_model, tmp_path):
    """`slpr route --engine-model` searches with the numpy actor; torch stays out of the process
    (1.1 s of start-up), and the task dir gets no copy of the engine checkpoint."""
    _, _, directory = small_model
    out = tmp_path / "route.json"
    code = ("import sys\nfrom slpr_planner.cli import main\ntry:\n    main(sys.argv[1:])\n"
            "except SystemExit as stop:\n    assert not stop.code, stop.code\n"
            "print('torch' in sys.modules, file=sys.stderr)")
    result = subprocess.run([sys.executable, "-c", code, "route", "--scene", str(SMALL), "--task", "around-block",
                             "--method", "slpr", "--engine-model", str(directory), "--param", "fallbacks=false",
                             "--out", str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip().splitlines()[-1] == "False", result.stderr
    route = json.loads(out.read_text())
    assert route["success"] and route["metrics"]["control_points"] > 0  # searched, not the straight tube


def test_a_task_whose_ports_face_on_a_free_line_gets_the_straight_tube_without_a_search(small_model):
    """free-short's ports face each other 300 mm apart with nothing between: the engine route is
    that straight tube, with no free control point and no rollout (the search could miss it)."""
    environment, _, directory = small_model
    task = environment.scene.task("free-short")
    planner = get_planner("slpr", engine_model=str(directory), rollouts=128)
    route = run_planner(planner, task, environment)
    assert route.success and route.metrics.control_points == 0
    assert route.metrics.length == pytest.approx(300.0, abs=0.01)
    assert planner.last_result is None  # nothing was searched
    assert check_route(environment, task, route.curve).valid


def test_a_search_with_too_few_clean_arrivals_runs_more_batches(small_model):
    """Fewer clean arrivals than min_clean: another batch of rollouts, SEARCH_MAX_BATCHES at most,
    the arrivals of all batches ranked together."""
    from slpr_planner.rl.engine_routing import SEARCH_MAX_BATCHES

    environment, _, directory = small_model
    task = environment.scene.task("around-block")
    policy = load_policy(directory)
    one = policy.search_route(environment, task, 64, seed=5, check=False, min_clean=0)
    every = policy.search_route(environment, task, 64, seed=5, check=False, min_clean=10 ** 6)
    assert every.steps > (SEARCH_MAX_BATCHES - 0.5) * one.steps
    assert 0 < len(every.candidates) <= policy.config.candidates
    assert len(every.curve) >= len(one.curve)  # the candidates come from all batches' arrivals


def test_a_search_that_keeps_the_best_arrivals_drops_the_others_early_and_keeps_the_same(small_model):
    """`keep`: the episodes that can no longer be among a task's keep best arrivals stop early;
    the keep best are those of the full search, from the same random numbers."""
    environment, model, directory = small_model
    policy = load_policy(directory)
    for task in environment.scene.tasks:
        def search(keep):
            return rollout_search(policy.model.policy, environment.table(task.diameter), environment.layout,
                                  [RoutingTask.for_environment(environment, task)], 128, policy.config,
                                  model.scales, np.random.default_rng(5), 0.3, 1.2, keep)

        full, kept = search(None), search(4)
        best, got = full.arrivals[0][:4], kept.arrivals[0][:4]  # lengths to float rounding (batch sizes differ)
        assert [(a.violations, a.bendable) for a in got] == [(a.violations, a.bendable) for a in best], task.id
        assert [a.length_mm for a in got] == pytest.approx([a.length_mm for a in best], abs=1e-3), task.id
        assert kept.steps <= full.steps
        if len(full.arrivals[0]) > 4:
            assert kept.steps < full.steps, task.id
