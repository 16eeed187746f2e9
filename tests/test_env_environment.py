"""EngineEnvironment: incremental updates equal a full rebuild, versions, rejected changes, pipe ECs."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.pipes import RoutedPipe
from slpr_env_server.potential_table import PotentialTable
from slpr_env_server.scene import ObstacleSpec, load_scene

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"


def _rebuilt(environment: EngineEnvironment, diameter: float) -> PotentialTable:
    """A table built from scratch over the environment's current ECs."""
    table = environment.table(diameter)
    return PotentialTable(environment.layout, table.rules, table.cell_size, environment.components())


def _assert_same(a: PotentialTable, b: PotentialTable) -> None:
    assert np.array_equal(a.data, b.data)
    assert np.array_equal(a.repulsive, b.repulsive)
    assert np.array_equal(a._ec_potential, b._ec_potential)
    assert a.max_potential == b.max_potential


@pytest.fixture
def small():
    return EngineEnvironment.from_scene(load_scene(SCENES / "test-small.yaml"))


def test_add_modify_remove_equal_a_full_rebuild(small):
    table = small.table(19.0)
    before = table.data.copy()
    small.add_obstacle(ObstacleSpec(id="new", sphere={"center": [0.0, 400.0, 100.0], "radius": 20.0}))
    _assert_same(table, _rebuilt(small, 19.0))
    assert not np.array_equal(table.data, before)
    small.modify_obstacle(ObstacleSpec(id="block", box={"center": [0.0, 370.0, 230.0], "size": [60.0, 60.0, 60.0]}))
    _assert_same(table, _rebuilt(small, 19.0))
    small.remove_obstacle("post")
    _assert_same(table, _rebuilt(small, 19.0))
    assert small.version == table.version == 3
    assert small.obstacle_ids()[-1] == "new" and "post" not in small.obstacle_ids()


def test_default_scenarios_equal_a_full_rebuild():
    scene = load_scene(SCENES / "engine-default.yaml")
    environment = EngineEnvironment.from_scene(scene)
    table = environment.table(19.0)
    assert environment.apply_scenario("new-obstacle") == ["bracket-new"]
    _assert_same(table, _rebuilt(environment, 19.0))
    assert environment.apply_scenario("modified-obstacle") == ["fuel-filter"]
    _assert_same(table, _rebuilt(environment, 19.0))
    assert table.version == environment.version == 2
    # The new obstacle crosses pipe-9's straight route.
    task = scene.task("pipe-9")
    line = np.linspace(task.start.stub(19.0)[2], task.target.stub(19.0)[2], 100)
    assert table.violations(line).any()


def test_tables_built_after_changes_match_and_are_cached(small):
    small.remove_obstacle("block")
    assert small.table(19.0) is small.table(19.0)
    _assert_same(small.table(19.0), _rebuilt(small, 19.0))
    assert small.table(27.0).cell_size == 27.0
    fixed = EngineEnvironment.from_scene(small.scene, cell_size=10.0)
    assert fixed.table(27.0).cell_size == 10.0


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda e: e.add_obstacle(ObstacleSpec(id="block", sphere={"center": [0, 360, 100], "radius": 5})), "already exists"),
        (lambda e: e.modify_obstacle(ObstacleSpec(id="nope", sphere={"center": [0, 360, 100], "radius": 5})), "no such obstacle"),
        (lambda e: e.remove_obstacle("nope"), "no such obstacle"),
        (lambda e: e.add_obstacle(ObstacleSpec(id="far", sphere={"center": [0, 0, 5000], "radius": 5})), "entirely outside"),
        (lambda e: e.add_obstacle(ObstacleSpec(id="m", mesh="meshes/none.stl")), "mesh file not found"),
        (lambda e: e.add_obstacle(ObstacleSpec.from_trimesh("open", trimesh.Trimesh([[0, 360, 0], [1, 360, 0], [0, 361, 0]], [[0, 1, 2]]))), "not watertight"),
        (lambda e: e.add_pipe("p", np.array([[0.0, 0.0, np.nan], [1.0, 0.0, 0.0]]), 19.0), "non-finite"),
        (lambda e: e.remove_pipe("nope"), "no such pipe"),
    ],
)
def test_rejected_changes_leave_everything_as_it_was(small, change, message):
    table = small.table(19.0)
    data, ids = table.data.copy(), small.obstacle_ids()
    with pytest.raises(SceneError, match=message):
        change(small)
    assert small.version == 0 and table.version == 0
    assert np.array_equal(table.data, data) and small.obstacle_ids() == ids


def test_in_memory_mesh_obstacle(small):
    mesh = trimesh.creation.box(extents=(30.0, 30.0, 30.0))
    mesh.apply_translation((0.0, -400.0, 80.0))
    small.add_obstacle(ObstacleSpec.from_trimesh("msg-box", mesh))
    assert small.table(19.0).violations(np.array([[0.0, -400.0, 80.0]]))[0]


def test_a_pipes_distance_is_exact_below_the_cutoff_and_beyond_it_past_it():
    """The table asks each EC only as far as its rules reach (the pipe's tree stops searching there)."""
    centerline = np.array([[375.0 * np.cos(t), 375.0 * np.sin(t), 200.0] for t in np.linspace(-0.5, 0.5, 20)])
    pipe = RoutedPipe("pipe:a", centerline, 19.0)
    points = np.random.default_rng(0).uniform([250.0, -250.0, 100.0], [450.0, 250.0, 300.0], (2000, 3))
    exact, cut = pipe.distance(points), pipe.distance(points, cutoff=30.0)
    near = exact < 30.0
    assert 0 < near.sum() < len(points)
    assert np.allclose(cut[near], exact[near]) and np.all(cut[~near] >= 30.0)


def test_a_lifted_pipe_comes_back_as_it_was(small):
    """`lifted` (a route judged or planned without its own pipe) puts the same pipe and field back."""
    table = small.table(19.0)
    centerline = np.array([[375.0 * np.cos(t), 375.0 * np.sin(t), 200.0] for t in np.linspace(-0.5, 0.5, 20)])
    small.add_pipe("pipe:a", centerline, 19.0)
    before, version, pipe = table.data.copy(), small.version, small.pipe("pipe:a")
    with small.lifted(["pipe:a", "pipe:absent"]):
        assert small.pipe_ids() == [] and not np.array_equal(table.data, before)
    assert small.pipe("pipe:a") is pipe and small.version == version + 2
    assert np.array_equal(table.data, before)
    _assert_same(table, _rebuilt(small, 19.0))


def test_routed_pipes_are_ecs_and_removing_them_restores_the_table(small):
    table = small.table(19.0)
    before = table.data.copy()
    centerline = np.array([[375.0 * np.cos(t), 375.0 * np.sin(t), 200.0] for t in np.linspace(-0.5, 0.5, 20)])
    small.add_pipe("pipe-a", centerline, 19.0)
    # Clearance from another 19 mm pipe: axis distance below 19 + 5 is a violation.
    # (the table is conservative: a probe counts as clean only where its cell centre's slack
    # covers its offset from that centre, up to about one cell)
    probe = np.array([[375.0, 0.0, 200.0 + 15.0], [375.0, 0.0, 200.0 + 60.0]])
    assert table.violations(probe).tolist() == [True, False]
    _assert_same(table, _rebuilt(small, 19.0))
    assert small.pipe_ids() == ["pipe-a"] and "pipe-a" not in small.obstacle_ids()
    small.remove_pipe("pipe-a")
    assert np.array_equal(table.data, before)
    assert small.version == 2


def test_deferred_table_updates_wait_for_the_next_use_and_equal_a_full_rebuild(small):
    """`defer_table_updates`: the changes are made (ids, versions) but the tables stay as they
    were until one is used; then they are the tables of the final state, like eager updates."""
    table = small.table(19.0)
    before = table.data.copy()
    arc = np.array([[375.0 * np.cos(t), 375.0 * np.sin(t), 200.0] for t in np.linspace(-0.5, 0.5, 20)])
    small.add_pipe("pipe:a", arc, 19.0)
    small.defer_table_updates()
    small.add_pipe("pipe:b", arc + [0.0, 0.0, 150.0], 19.0)
    small.modify_pipe("pipe:a", arc + [0.0, 0.0, -120.0], 19.0)
    small.remove_pipe("pipe:b")
    small.add_obstacle(ObstacleSpec(id="late", sphere={"center": [360, 0, 330], "radius": 15}))
    assert small.pipe_ids() == ["pipe:a"] and "late" in small.obstacle_ids()
    assert table.version < small.version and not np.array_equal(table.data, before)  # only pipe:a's add
    with_a_only = table.data.copy()
    small.remove_obstacle("late")
    assert np.array_equal(table.data, with_a_only)
    assert small.table(19.0) is table and table.version == small.version
    _assert_same(table, _rebuilt(small, 19.0))
    small.add_pipe("pipe:c", arc + [0.0, 0.0, 150.0], 19.0)  # no longer deferred
    assert table.version == small.version
    _assert_same(table, _rebuilt(small, 19.0))


def test_a_lift_while_updates_are_deferred_puts_the_same_back(small):
    table = small.table(19.0)
    arc = np.array([[375.0 * np.cos(t), 375.0 * np.sin(t), 200.0] for t in np.linspace(-0.5, 0.5, 20)])
    small.defer_table_updates()
    small.add_pipe("pipe:a", arc, 19.0)
    with small.lifted(["pipe:a"]):
        assert small.pipe_ids() == []
        _assert_same(small.table(19.0), _rebuilt(small, 19.0))
    _assert_same(table, _rebuilt(small, 19.0))
    assert small.pipe_ids() == ["pipe:a"]
