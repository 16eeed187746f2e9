"""The batched routing environment: curve exactness, closing, termination, state layout, gym door."""
import copy
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.ports import STUB_POINTS as S, port_control_points, route_curve
from slpr_planner.rl.batched_env import (STATE_SIZE, BatchedRoutingEnv, RoutingTask,
                                         cylindrical_frame, segment_basis, segment_parameters)
from slpr_planner.rl import rewards
from slpr_planner.rl.config import EnvConfig
from slpr_planner.rl.gym_env import RoutingEnv

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"


@pytest.fixture(scope="module")
def world():
    scene = load_scene(SCENE)
    return scene, EngineEnvironment.from_scene(scene)


def _env(world, task_id, num_envs, **config):
    scene, environment = world
    task = scene.task(task_id)
    env = BatchedRoutingEnv(environment.table(task.diameter), environment.layout,
                            [RoutingTask.from_spec(task)], num_envs, EnvConfig(**config))
    return task, env


ENGINE = {"arrival_lead_mm": 100.0, "closable_arrival": True, "cylindrical_frame": True}


def _towards_goal(env, rng, noise=0.4):
    g = env.goal - env.current_point()
    if env.config.cylindrical_frame:  # the action's axes are the local radial, tangential, axial
        g = np.einsum("nij,nj->ni", cylindrical_frame(env.current_point()), g)
    a = 0.8 * g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
    a = np.concatenate([a, np.zeros((env.num_envs, 1))], axis=1)
    return a + rng.uniform(-noise, noise, a.shape)


@pytest.mark.parametrize("engine", [{}, ENGINE], ids=["paper", "engine"])
def test_segments_equal_route_curve_and_closing_is_exact(world, engine):
    """Also with the engine policy's MDP: the lead-in point is a free point of the route, and
    every arrival closes within the bend rule."""
    task, env = _env(world, "around-block", 6, max_step_mm=60.0, **engine)
    env.reset()
    rng = np.random.default_rng(0)
    segments = {e: [] for e in range(6)}
    checked = 0
    for _ in range(25):
        result = env.step(_towards_goal(env, rng))
        for owner, j, dense in zip(*env.last_segments):
            segments[owner].append((j, dense))
        for e in np.flatnonzero(result.terminated):
            n = env.count[e]
            curve = route_curve(task, env.points[e, S:n - S], env.weights[e, S:n - S])
            assert len(segments[e]) == n - 3 - (S - 3)  # every segment once, but the fixed start straight
            for j, dense in segments[e]:
                u = segment_parameters(j, n, dense.shape[0]) / (n - 3)
                np.testing.assert_allclose(dense, curve.evaluate(u), atol=1e-6)
            assert env.arc_mm[e] == pytest.approx(curve.length(), rel=1e-4)
            if engine:
                lead = env.points[e, n - S - 1]
                np.testing.assert_allclose(lead, env.goal[e])
                closing = np.stack([dense for _, dense in segments[e][-env.end_points:]])
                kappa = rewards.discrete_curvature(closing)[0].max()
                assert kappa * env.min_bend_radius[e] <= 1.0  # the closing bends within the rule
            checked += 1
        ended = result.terminated | result.truncated
        for e in np.flatnonzero(ended):
            segments[e] = []
        env.reset(ended)
    assert checked >= 3


def test_uniform_segment_basis_is_the_classic_matrix():
    expected = np.array([[1, 4, 1, 0], [1, 23, 23, 1], [0, 1, 4, 1]]) / np.array([[6], [48], [6]])
    np.testing.assert_allclose(segment_basis(3, None, 3), expected, atol=1e-12)
    assert np.allclose(segment_basis(0, 0, 5).sum(axis=1), 1.0)  # partition of unity


def test_arrival_closes_route_and_gives_r5(world):
    task, env = _env(world, "free-short", 1)
    env.reset()
    start3, end3 = port_control_points(task)
    for _ in range(10):
        result = env.step(_towards_goal(env, np.random.default_rng(1), noise=0.0))
        if result.terminated[0]:
            break
    assert result.terminated[0] and not result.truncated[0]
    assert result.terms[0, 4] == 1.0
    n = env.count[0]
    np.testing.assert_array_equal(env.points[0, n - S:n], end3)
    np.testing.assert_array_equal(env.weights[0, n - S:n], 1.0)
    assert np.linalg.norm(env.points[0, n - S - 1] - end3[0]) <= 100.0
    assert result.ends.arrived[0] and result.ends.violations[0] == 0
    assert len(result.ends.routes) == 1


def test_truncation_at_the_step_limit(world):
    _, env = _env(world, "free-short", 2, max_steps=7)
    env.reset()
    for step in range(7):
        result = env.step(np.zeros((2, 4)))  # standing still never arrives
        assert not result.terminated.any()
        assert result.truncated.all() == (step == 6)
    assert result.ends.env.tolist() == [0, 1] and not result.ends.arrived.any()


def test_kept_slots_go_on_exactly_as_in_the_whole_batch(world):
    """keep(rows): the kept episodes' states, rewards and ends are those they have in the batch
    they came from (a search drops ended and hopeless slots this way)."""
    _, whole = _env(world, "free-short", 6, **ENGINE)
    whole.reset()
    rng = np.random.default_rng(3)
    for _ in range(2):
        whole.step(_towards_goal(whole, rng))
    part = copy.deepcopy(whole)
    rows = np.array([4, 1, 3])
    part.keep(rows)
    for _ in range(6):
        actions = _towards_goal(whole, rng)
        a, b = whole.step(actions), part.step(actions[rows])
        np.testing.assert_array_equal(b.obs, a.obs[rows])
        np.testing.assert_array_equal(b.reward, a.reward[rows])
        np.testing.assert_array_equal(b.terminated, a.terminated[rows])
        np.testing.assert_array_equal(part.arc_mm, whole.arc_mm[rows])
        np.testing.assert_array_equal(part.violations, whole.violations[rows])
        if a.terminated[rows].any() or a.truncated[rows].any():
            break
    assert part.num_envs == 3 and part.current_point().shape == (3, 3)


def test_state_layout_at_reset(world):
    task, env = _env(world, "free-short", 3)
    obs = env.reset()
    start3, end3 = port_control_points(task)
    scale = env.scales.position_mm
    assert obs.shape == (3, STATE_SIZE) and scale == world[1].layout.rho_max
    np.testing.assert_allclose(obs[:, :3], np.broadcast_to(start3[-1] / scale, (3, 3)))
    np.testing.assert_allclose(obs[:, 3:6], np.broadcast_to((end3[0] - start3[-1]) / scale, (3, 3)))
    approach = (end3[1] - end3[0]) / np.linalg.norm(end3[1] - end3[0])
    np.testing.assert_allclose(obs[:, 6:9], np.broadcast_to(approach, (3, 3)))
    rays = env.table.rays(start3[-1:])[0] / env.table.ray_range
    np.testing.assert_allclose(obs[:, 9:], np.broadcast_to(rays, (3, 10)))


def test_engine_frame_state_and_step_follow_the_annulus(world):
    task, env = _env(world, "free-short", 2, **ENGINE)
    obs = env.reset()
    start3, end3 = port_control_points(task)
    p, goal = start3[-1], env.goal[0]
    rho = np.hypot(p[0], p[1])
    turn = np.arctan2(goal[1], goal[0]) - np.arctan2(p[1], p[0])
    expected = np.array([np.hypot(goal[0], goal[1]) - rho, rho * turn, goal[2] - p[2]])
    np.testing.assert_allclose(obs[0, 3:6] * env.scales.position_mm, expected, atol=1e-9)
    np.testing.assert_allclose(goal, end3[0] - 100.0 * (end3[1] - end3[0]) / np.linalg.norm(end3[1] - end3[0]))
    step, _ = env.action_to_step(np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]))
    radial = np.array([p[0], p[1], 0.0]) / rho
    np.testing.assert_allclose(step[1], 100.0 * radial, atol=1e-9)
    np.testing.assert_allclose(step[0], 100.0 * np.cross([0.0, 0.0, 1.0], radial), atol=1e-9)


def test_the_lead_in_stops_short_of_an_obstacle(world):
    """around-block's target axis runs into the block's clearance zone 100 mm out: a shorter lead."""
    task, env = _env(world, "around-block", 1, **ENGINE)
    _, end3 = port_control_points(task)
    lead = np.linalg.norm(env.goal[0] - end3[0])
    assert np.linalg.norm(end3[1] - end3[0]) <= lead < 100.0
    axis = np.linspace(end3[0], env.goal[0], 20)
    assert not env.table.violations(axis).any()


def test_an_arrival_that_cannot_close_bendably_goes_on(world):
    """Into the arrival sphere from the far side of the end stub: no arrival, no R5."""
    task, env = _env(world, "free-short", 1, closable_arrival=True, max_step_mm=200.0)
    env.reset()
    start3, end3 = port_control_points(task)
    beyond = end3[0] + 0.5 * (end3[-1] - end3[0]) + np.array([0.0, 60.0, 0.0])  # beside the stub
    action = np.append((beyond - env.current_point()[0]) / 200.0, 0.0)[None]
    result = env.step(action)
    assert np.linalg.norm(env.goal[0] - env.current_point()[0]) <= 100.0
    assert not result.terminated[0] and result.terms[0, 4] == 0.0


def test_action_maps_to_bounded_step_and_log_uniform_weight(world):
    _, env = _env(world, "free-short", 3)
    step, weight = env.action_to_step(np.array([[1, -1, 0.5, -1], [0, 0, 0, 0], [3, 0, 0, 7]]))
    np.testing.assert_allclose(step, [[100, -100, 50], [0, 0, 0], [100, 0, 0]])
    np.testing.assert_allclose(weight, [0.5, 1.0, 2.0])


def test_violations_match_the_evaluation_samples(world):
    """Straight through the block: the environment's count equals the table verdict of the
    evaluation's samples up to the sample phase (both sample every 5 mm from P_s)."""
    scene, environment = world
    task, env = _env(world, "around-block", 1)
    env.reset()
    for _ in range(10):
        result = env.step(_towards_goal(env, np.random.default_rng(2), noise=0.0))
        if result.terminated[0]:
            break
    n = env.count[0]
    curve = route_curve(task, env.points[0, S:n - S], env.weights[0, S:n - S])
    samples = curve.sample_by_arc_length(5.0)
    table_count = int(np.count_nonzero(env.table.violations(samples)))
    assert table_count > 10
    assert abs(int(env.violations[0]) - table_count) <= 2


@pytest.mark.filterwarnings("ignore:.*Box observation space:UserWarning")
def test_gym_wrapper_passes_the_env_checker(world):
    scene, environment = world
    env = RoutingEnv(environment, scene.task("free-short"))
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert isinstance(env.action_space, gym.spaces.Box) and env.action_space.shape == (4,)


def test_rays_equal_a_cartesian_march(world):
    """The table's index-space rays (the state's D) equal marching the Cartesian directions of
    ``ray_directions`` sample by sample, before and after an incremental change."""
    from slpr_env_server.potential_table import ray_directions

    scene, environment = world
    environment = copy.deepcopy(environment)
    table = environment.table(19.0)
    rng = np.random.default_rng(3)
    zrt = np.column_stack([rng.uniform(-20, 420, 300), rng.uniform(280, 470, 300),
                           rng.uniform(-np.pi, np.pi, 300)])
    points = np.column_stack([zrt[:, 1] * np.cos(zrt[:, 2]), zrt[:, 1] * np.sin(zrt[:, 2]), zrt[:, 0]])

    def march(p):
        t = np.arange(0, int(np.ceil(table.ray_range / table.cell_size)) + 1) * table.cell_size
        samples = p[:, None, None, :] + ray_directions(p)[:, :, None, :] * t[None, None, :, None]
        flat, raw = table.cell_index(samples.reshape(-1, 3))
        outside = ((raw[:, 0] < 0) | (raw[:, 0] >= table.shape[0]) | (raw[:, 1] < 0)
                   | (raw[:, 1] >= table.shape[1]))
        blocked = (table.repulsive.ravel()[flat] | outside).reshape(samples.shape[:3])
        return np.where(blocked.any(2), np.minimum(t[blocked.argmax(2)], table.ray_range), table.ray_range)

    np.testing.assert_array_equal(table.rays(points), march(points))
    environment.apply_scenario("blocked")
    np.testing.assert_array_equal(table.rays(points), march(points))


@pytest.mark.parametrize("record", [False, True])
def test_an_arrival_through_an_obstacle_is_a_miss_when_recorded(world, record):
    """Straight at the target through the block: an arrival that broke the table is no route, and
    only an environment that records misses returns its free points (the shaping polish's start)."""
    scene, environment = world
    task = scene.task("around-block")
    env = BatchedRoutingEnv(environment.table(task.diameter), environment.layout, [RoutingTask.from_spec(task)],
                            1, EnvConfig(), record_misses=record)
    env.reset()
    for _ in range(env.config.max_steps):
        result = env.step(_towards_goal(env, np.random.default_rng(1), noise=0.0))
        if result.terminated[0]:
            break
    ends = result.ends
    assert ends.arrived[0] and ends.violations[0] > 0 and ends.routes == []
    if not record:
        assert ends.misses == []
        return
    (slot, points, weights, violations), = ends.misses
    assert slot == 0 and violations == ends.violations[0]
    n = env.count[0]
    np.testing.assert_array_equal(points, env.points[0, S:n - S])  # the free points, stubs left out
    np.testing.assert_array_equal(weights, env.weights[0, S:n - S])
