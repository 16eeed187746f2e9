"""The on-disk potential-table cache (slpr_env_server/table_cache.py): a loaded table equals a
built one and is updated like one; a file of any other key is never used; `slpr route` uses the
per-user cache. Real scenes, real files in tmp_path."""

import json
from pathlib import Path

import numpy as np
import pytest

from slpr_env_server import table_cache
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.potential_table import PotentialTable
from slpr_env_server.scene import ObstacleSpec, load_scene
from slpr_planner.cli import main
from slpr_planner.routing_service import RoutingService

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"
SMALL = SCENES / "test-small.yaml"


def _same(a: PotentialTable, b: PotentialTable) -> None:
    """Every array a table holds, bit for bit, and its version."""
    for name in ("data", "repulsive", "_ec_potential", "_ec_repulsive", "_ec_slack",
                 "_boundary_potential", "_boundary_repulsive", "_centre_inside"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.max_potential == b.max_potential
    assert a.version == b.version
    assert list(a.component_fields()) == list(b.component_fields())
    for x, y in zip(a.component_fields().values(), b.component_fields().values()):
        for name in ("cells", "potential", "repulsive", "slack"):
            assert np.array_equal(getattr(x, name), getattr(y, name))
            assert getattr(x, name).dtype == getattr(y, name).dtype


def _fresh(scene_path: Path = SMALL, **options) -> EngineEnvironment:
    return EngineEnvironment.from_scene(load_scene(scene_path), **options)


@pytest.fixture
def saved(tmp_path) -> tuple[EngineEnvironment, list[Path]]:
    """An environment with its 19 and 27 mm tables built and saved into tmp_path/cache."""
    environment = _fresh()
    environment.table(19.0)
    environment.table(27.0)
    return environment, environment.save_tables(tmp_path / "cache")


def test_one_file_serves_any_reserved_port_straights(saved, monkeypatch):
    """A layout's reserved port straights are not in the key: a file saved without them loads
    into an environment that holds them, only their fields computed, and equals a build; one saved
    with them loads without them."""
    _, paths = saved
    reserving = _fresh()
    tasks = reserving.scene.tasks
    reserving.reserve_port_straights(tasks)
    computed = []
    original = PotentialTable._component_field

    def counted(table, component):
        computed.append(component.id)
        return original(table, component)

    monkeypatch.setattr(PotentialTable, "_component_field", counted)
    assert reserving.load_tables(paths[0].parent, [19.0]) == 1
    assert sorted(computed) == sorted(f"straights:{task.id}" for task in tasks)
    reference = _fresh()
    reference.reserve_port_straights(tasks)
    _same(reserving.table(19.0), reference.table(19.0))
    later = paths[0].parent.parent / "with-reservations"
    reserving.save_tables(later)
    computed.clear()
    assert _fresh().load_tables(later, [19.0]) == 1 and computed == []


def test_saved_tables_load_without_a_build_and_equal_the_built_ones(saved, monkeypatch):
    built, paths = saved
    assert len(paths) == 2 and all(path.is_file() for path in paths)
    assert {path.name.split("mm-")[0] for path in paths} == {"table-19.0", "table-27.0"}
    assert not [p for p in paths[0].parent.iterdir() if p.suffix != ".npz"]  # no temporary left

    loaded = _fresh()

    def no_build(*_):
        raise AssertionError("a loaded table computed an EC field")

    monkeypatch.setattr(PotentialTable, "_component_field", no_build)
    assert loaded.load_tables(paths[0].parent) == 2
    for diameter in (19.0, 27.0):
        _same(loaded.table(diameter), built.table(diameter))
    points = built.table(19.0).cell_centers()[::7] + 3.0
    np.testing.assert_array_equal(loaded.table(19.0).sample(points)[0], built.table(19.0).sample(points)[0])
    np.testing.assert_array_equal(loaded.table(19.0).rays(points[:50]), built.table(19.0).rays(points[:50]))


def test_a_loaded_table_is_updated_like_a_built_one(saved):
    """Scenario, obstacle and pipe changes after a load give the arrays of a fresh environment
    that made the same changes (and of a table built from scratch after them)."""
    _, paths = saved
    loaded, fresh = _fresh(), _fresh()
    assert loaded.load_tables(paths[0].parent, diameters=[19.0]) == 1
    centerline = np.column_stack([np.zeros(50), np.full(50, 380.0), np.linspace(20.0, 380.0, 50)])
    for environment in (loaded, fresh):
        environment.apply_scenario("moved-block")
        environment.add_obstacle(ObstacleSpec(id="new", sphere={"center": [0.0, 400.0, 100.0],
                                                                "radius": 20.0}))
        environment.add_pipe("pipe:around-block", centerline, 19.0)
    _same(loaded.table(19.0), fresh.table(19.0))
    rebuilt = PotentialTable(fresh.layout, fresh.table(19.0).rules, 19.0, fresh.components(),
                             version=fresh.version)
    _same(loaded.table(19.0), rebuilt)


def test_default_scene_scenario_after_a_load_equals_a_fresh_build(tmp_path):
    default = SCENES / "engine-default.yaml"
    built = _fresh(default)
    built.table(19.0)
    built.save_tables(tmp_path)
    loaded, fresh = _fresh(default), _fresh(default)
    assert loaded.load_tables(tmp_path) == 1
    for environment in (loaded, fresh):
        environment.apply_scenario("new-obstacle")
    _same(loaded.table(19.0), fresh.table(19.0))


def _scene_with(tmp_path: Path, old: str, new: str) -> Path:
    text = SMALL.read_text()
    assert old in text
    path = tmp_path / "changed.yaml"
    path.write_text(text.replace(old, new))
    return path


def test_a_table_of_any_other_key_is_ignored(saved, tmp_path):
    _, paths = saved
    cache = paths[0].parent
    assert _fresh(cell_size=20.0).load_tables(cache) == 0  # cell size
    assert _fresh(sample_spacing=3.0).load_tables(cache) == 0  # obstacle model
    gap = _scene_with(tmp_path, "kind: repulsive, gain: -1.0, gap: 5.0}", "kind: repulsive, gain: -1.0, gap: 6.0}")
    assert _fresh(gap).load_tables(cache) == 0  # a rule
    block = _scene_with(tmp_path, "size: [80.0, 100.0, 60.0]", "size: [80.0, 100.0, 61.0]")
    assert _fresh(block).load_tables(cache) == 0  # an obstacle's mesh
    changed = _fresh()
    changed.apply_scenario("blocked")  # the obstacle set
    assert changed.load_tables(cache) == 0
    piped = _fresh()
    piped.add_pipe("pipe:x", np.array([[0.0, 380.0, 20.0], [0.0, 380.0, 380.0]]), 19.0)
    assert piped.load_tables(cache) == 0
    assert _fresh().load_tables(cache, diameters=[12.0]) == 0  # a diameter never saved
    assert _fresh().load_tables(tmp_path / "missing") == 0
    # A renamed scene file with the same content is the same key.
    same = _scene_with(tmp_path, "name: test-small", "name: test-small")
    assert _fresh(same).load_tables(cache) == 2


def test_a_damaged_or_mislabelled_file_is_ignored(saved):
    environment, paths = saved
    cache = paths[0].parent
    by_diameter = {float(p.name.split("mm-")[0][len("table-"):]): p for p in paths}
    # the 19 mm file's contents under the 27 mm name: its stored key is not the name's
    by_diameter[27.0].write_bytes(by_diameter[19.0].read_bytes())
    whole = by_diameter[19.0].read_bytes()
    for cut in (0, 100, 1000, len(whole) // 2, len(whole) - 10):  # truncated anywhere
        by_diameter[19.0].write_bytes(whole[:cut])
        assert _fresh().load_tables(cache) == 0, cut
    fresh = _fresh()
    _same(fresh.table(19.0), environment.table(19.0))  # built, as without a cache


def test_an_already_built_table_is_kept_and_saving_overwrites_atomically(saved):
    environment, paths = saved
    assert environment.load_tables(paths[0].parent) == 0  # both tables exist already
    again = environment.save_tables(paths[0].parent)
    assert sorted(again) == sorted(paths)
    assert sorted(paths[0].parent.iterdir()) == sorted(paths)


def test_default_directory_follows_the_environment_variables(monkeypatch, tmp_path):
    monkeypatch.delenv(table_cache.DISABLE_VARIABLE, raising=False)
    monkeypatch.delenv(table_cache.CACHE_DIR_VARIABLE, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert table_cache.default_directory() == tmp_path / "xdg" / "slpr" / "tables"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert table_cache.default_directory() == Path.home() / ".cache" / "slpr" / "tables"
    monkeypatch.setenv(table_cache.CACHE_DIR_VARIABLE, str(tmp_path / "mine"))
    assert table_cache.default_directory() == tmp_path / "mine" / "tables"
    monkeypatch.setenv(table_cache.DISABLE_VARIABLE, "0")
    assert table_cache.default_directory() == tmp_path / "mine" / "tables"
    monkeypatch.setenv(table_cache.DISABLE_VARIABLE, "1")
    assert table_cache.default_directory() is None


def test_slpr_route_fills_the_user_cache_and_reuses_it(monkeypatch, tmp_path, capsys):
    monkeypatch.delenv(table_cache.DISABLE_VARIABLE, raising=False)
    monkeypatch.setenv(table_cache.CACHE_DIR_VARIABLE, str(tmp_path / "cache"))
    tables = tmp_path / "cache" / "tables"
    argv = ["route", "--scene", str(SMALL), "--task", "free-short", "--method", "straight"]

    assert main(argv + ["--no-table-cache", "--out", str(tmp_path / "none.json")]) == 0
    assert not tables.exists()
    assert main(argv + ["--out", str(tmp_path / "cold.json")]) == 0
    [path] = tables.iterdir()
    written = path.stat().st_mtime_ns
    assert main(argv + ["--out", str(tmp_path / "warm.json")]) == 0
    assert path.stat().st_mtime_ns == written  # read, not rewritten
    routes = [json.loads((tmp_path / f"{name}.json").read_text()) for name in ("none", "cold", "warm")]
    for route in routes:
        route["metrics"].pop("time_s")
    assert routes[0] == routes[1] == routes[2]
    capsys.readouterr()


def test_tables_through_the_cache_build_once_then_load(tmp_path, monkeypatch):
    """What env_server and `slpr` do at start: the first process builds and writes, the next loads."""
    first = _fresh()
    first.tables_through_cache(tmp_path / "cache", [19.0, 27.0])
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2

    def no_build(*_):
        raise AssertionError("a cached table computed an EC field")

    monkeypatch.setattr(PotentialTable, "_component_field", no_build)
    second = _fresh()
    second.tables_through_cache(tmp_path / "cache", [19.0, 27.0])
    for diameter in (19.0, 27.0):
        _same(second.table(diameter), first.table(diameter))
    _fresh().tables_through_cache(None, [19.0])  # no cache: nothing is built or read


def test_a_planners_mirror_loads_the_tables_env_server_cached(tmp_path, monkeypatch):
    """The planner's table check needs its mirror's tables: they come from the user's cache that
    the env_server fills at its start, or from an engine model's tables, not from a build."""
    monkeypatch.setenv(table_cache.CACHE_DIR_VARIABLE, str(tmp_path / "user"))
    server = _fresh()
    server.tables_through_cache(table_cache.default_directory(), [19.0])  # the env_server's start
    model_tables = tmp_path / "model" / "tables"
    server.table(27.0)
    server.save_tables(model_tables)
    (model_tables / next(p.name for p in model_tables.glob("table-19.0*"))).unlink()

    def no_build(*_):
        raise AssertionError("the mirror computed an EC field")

    monkeypatch.setattr(PotentialTable, "_component_field", no_build)
    service = RoutingService(_fresh(), method="bent",
                             method_options={"slpr": {"engine_model": str(tmp_path / "model")}})
    assert service.table_caches() == [model_tables, table_cache.default_directory()]
    assert service.load_cached_tables([19.0, 27.0]) == 2  # 27 mm from the model, 19 mm from the user's
    for diameter in (19.0, 27.0):
        _same(service.environment.table(diameter), server.table(diameter))
    assert service.load_cached_tables([19.0, 27.0]) == 0  # held already: nothing read again
