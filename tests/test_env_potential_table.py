"""Potential table: Eq. 11 indexing (theta seam, rho/z bounds), boundary rules, superposition, violations, rays."""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.layout_space import to_cartesian
from slpr_env_server.scene import load_scene, scene_from_dict
from table_truth import truly_violated

SMALL = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"


@pytest.fixture(scope="module")
def small():
    return EngineEnvironment.from_scene(load_scene(SMALL))


def _scene(obstacles, rules=None):
    raw = yaml.safe_load(SMALL.read_text())
    raw["obstacles"] = obstacles
    raw["tasks"] = []
    raw["scenarios"] = []
    if rules is not None:
        raw["rules"] = rules
    return scene_from_dict(raw, SMALL)


def test_theta_index_at_the_seam(small):
    table = small.table(19.0)
    n_theta = table.shape[2]
    assert n_theta == math.floor(2 * math.pi * 300.0 / 19.0)
    zrt = np.array([[200.0, 380.0, 0.0], [200.0, 380.0, -1e-9], [200.0, 380.0, math.pi], [200.0, 380.0, -math.pi + 1e-9]])
    _, raw = table.cell_index(to_cartesian(zrt))
    assert raw[0, 2] == 0
    assert raw[1, 2] == n_theta - 1
    assert raw[2, 2] == raw[3, 2] == math.floor(math.pi / table.theta_step)


def test_z_and_rho_bounds_clamp_into_partial_cells(small):
    table = small.table(19.0)
    n_z, n_rho, _ = table.shape
    points = to_cartesian(np.array([[0.0, 300.0, 0.5], [399.999, 449.999, 0.5]]))
    flat, raw = table.cell_index(points)
    assert raw[0, :2].tolist() == [0, 0]
    assert raw[1, :2].tolist() == [math.floor(399.999 / 19.0), math.floor(149.999 / 19.0)]
    iz, rest = np.divmod(flat, n_rho * table.shape[2])
    assert iz.max() <= n_z - 1 and rest.max() // table.shape[2] <= n_rho - 1


def test_cell_centres_query_their_own_cell():
    # Cell size 17 mm: with s = d the casing-side centres sit exactly on a zone edge (c = 0), a float coin toss.
    table = EngineEnvironment.from_scene(load_scene(SMALL), cell_size=17.0).table(19.0)
    centres = table.cell_centers()
    inside = table.layout.contains(centres)
    np.testing.assert_allclose(table.query(centres)[inside], table.data.ravel()[inside], atol=1e-6)
    violated, repulsive = table.violations(centres)[inside], table.repulsive.ravel()[inside]
    assert violated[repulsive].all()  # conservative: every repulsive centre is a violation
    # and at a centre (offset 0) it widens the zones only by the obstacle model's error (4 mm)
    assert (violated & ~repulsive).sum() < 0.1 * (~repulsive).sum()


def test_outside_the_layout_space_is_the_boundary_repulsive_value(small):
    table = small.table(19.0)
    outside = np.array([[0.0, 0.0, 200.0], [600.0, 0.0, 200.0], [350.0, 0.0, -5.0], [350.0, 0.0, 405.0]])
    assert np.all(table.query(outside) == -1.0)
    assert np.all(table.violations(outside))


def test_boundary_zone_is_analytic_not_per_cell(small):
    table = small.table(19.0)
    # Boundary rule: gap 2 mm; clearance = distance to casing - 9.5 mm. Same cell, different verdicts.
    near, far = to_cartesian(np.array([[60.0, 311.0, 0.1], [60.0, 312.0, 0.1]]))
    assert table.cell_index(np.array([near, far]))[0][0] == table.cell_index(np.array([near, far]))[0][1]
    assert table.violations(np.array([near, far])).tolist() == [True, False]


def test_violations_with_a_margin_cover_the_whole_ball(small):
    """A point the table calls clean with a margin has every point within the margin truly clean
    (the polish's one lookup per sample); the margin is what turns the boundary verdict, 1 mm off."""
    table = small.table(19.0)
    near = to_cartesian(np.array([[60.0, 312.0, 0.1]]))  # 0.5 mm outside the casing's zone
    assert not table.violations(near)[0] and table.violations(near, margin=1.0)[0]
    rng = np.random.default_rng(3)
    centres = rng.choice(table.cell_centers(), 4000, replace=False) + rng.uniform(-5.0, 5.0, (4000, 3))
    clean = centres[~table.violations(centres, margin=1.0)]
    assert 500 < len(clean) < 4000  # both verdicts occur
    directions = rng.standard_normal((len(clean), 3))
    offsets = directions / np.linalg.norm(directions, axis=1, keepdims=True) * rng.uniform(0.0, 1.0, (len(clean), 1))
    assert not truly_violated(table, small, clean + offsets).any()
    assert truly_violated(table, small, centres).any()  # the truth does flag points here
    assert np.array_equal(table.violations(centres, margin=0.0), table.violations(centres))


def test_the_estimated_verdict_is_near_the_truth_where_the_bound_is_cautious(small):
    """The bound flags points up to a cell diagonal outside the true zones; the estimate (the
    slack interpolated between cell centres, `polish.tighten_route`'s) disagrees with the truth
    far less often, and where it misses a violation, by a fraction of a cell."""
    table = small.table(19.0)
    rng = np.random.default_rng(3)
    points = rng.choice(table.cell_centers(), 6000, replace=False) + rng.uniform(-10.0, 10.0, (6000, 3))
    truth = truly_violated(table, small, points)
    bound, estimate = table.violations(points), table.violations(points, estimate=True)
    assert not (truth & ~bound).any() and (bound & ~truth).sum() > 50
    assert (estimate != truth).sum() < 0.2 * (bound & ~truth).sum()
    slack = np.full(len(points), np.inf)
    for component in small.components():
        slack = np.minimum(slack, table.rules.component_slack(component, component.distance(points))
                           - component.distance_error)
    assert np.all(slack[truth & ~estimate] > -0.25 * table.cell_size)


def test_a_long_pipes_field_from_its_pieces_equals_the_one_from_its_bounding_box(small, monkeypatch):
    """A table computes a pipe's field only near its pieces' bounds (a 1.7 m pipe's box held 15
    times the cells it reaches): the same field as over the whole box, cell for cell."""
    theta = np.linspace(-0.6, 1.9, 400)
    zrt = np.column_stack([60.0 + 250.0 * (theta + 0.6) / 2.5, 360.0 + 40.0 * np.sin(3.0 * theta), theta])
    environment = EngineEnvironment.from_scene(load_scene(SMALL))
    environment.add_pipe("pipe:arc", to_cartesian(zrt), 19.0)
    pipe = environment.pipe("pipe:arc")
    table = environment.table(27.0)
    pieced = table.component_fields()["pipe:arc"]
    assert len(pipe.pieces) > 10
    monkeypatch.setattr(type(pipe), "pieces", property(lambda self: (self.bounds,)))
    boxed = table._component_field(pipe)
    assert len(table._influence_cells(pipe, 50.0)) > 3 * len(pieced.cells)
    for name in ("cells", "potential", "repulsive", "slack"):
        assert np.array_equal(getattr(pieced, name), getattr(boxed, name)), name


def test_fields_superpose_and_violations_do_not_cancel():
    a = {"id": "a", "box": {"center": [0.0, 380.0, 180.0], "size": [40.0, 40.0, 40.0]}, "attractive": True}
    b = {"id": "b", "box": {"center": [0.0, 380.0, 240.0], "size": [40.0, 40.0, 40.0]}, "attractive": True}
    rules = [
        {"name": "clearance", "target": "obstacles", "kind": "repulsive", "gain": -1.0, "gap": 5.0},
        {"name": "strong-pull", "target": "attractive", "kind": "attractive", "gain": 1.5, "d_min": 0.0, "d_max": 60.0},
    ]
    tables = {
        key: EngineEnvironment.from_scene(_scene(obs, rules)).table(19.0)
        for key, obs in {"none": [], "a": [a], "b": [b], "ab": [a, b]}.items()
    }
    base = tables["none"].data.astype(float)
    summed = tables["a"].data - base + tables["b"].data - base + base
    np.testing.assert_allclose(tables["ab"].data, summed, atol=1e-6)
    assert np.any((tables["a"].data != base) & (tables["b"].data != base))  # the fields really overlap
    assert np.array_equal(tables["ab"].repulsive, tables["a"].repulsive | tables["b"].repulsive)
    # Just inside the gap of an attractive box the pull outweighs the repulsion, yet those are violations.
    table = tables["a"]
    pulled = (table.data.ravel() > 0.0) & table.repulsive.ravel()
    assert pulled.any()
    centres = table.cell_centers()[pulled]
    assert np.all(table.query(centres) > 0.0) and np.all(table.violations(centres))


def test_rays_measure_distance_to_impassable_cells(small):
    table = small.table(19.0)
    point = np.array([[375.0, 0.0, 100.0]])  # theta = 0, free space between casing 300 and nacelle 450
    rays = table.rays(point)[0]
    s = table.cell_size
    # +rho: nacelle repulsive zone starts at rho = 450 - 9.5 - 2 (resolved to one cell); -rho: casing side.
    assert 438.5 - 375.0 - 2 * s <= rays[0] <= 438.5 - 375.0 + s
    assert 375.0 - 311.5 - 2 * s <= rays[1] <= 375.0 - 311.5 + s
    assert 100.0 - 11.5 - 2 * s <= rays[3] <= 100.0 - 11.5 + s
    assert rays.shape == (10,) and np.all(rays <= table.ray_range)
    inside_block = np.array([[0.0, 360.0, 200.0]])
    assert np.all(table.rays(inside_block) == 0.0)
    toward_block = np.array([[0.0, 360.0, 100.0]])  # block spans z 160-240: blocked at about 160 - 14.5
    assert 145.5 - 100.0 - 2 * s <= table.rays(toward_block)[0, 2] <= 145.5 - 100.0 + s


def test_ray_range_caps_long_rays():
    environment = EngineEnvironment.from_scene(load_scene(SMALL), ray_range=30.0)
    rays = environment.table(19.0).rays(np.array([[375.0, 0.0, 200.0]]))
    assert rays.max() <= 30.0
    assert rays[0, 4] == 30.0  # along +theta nothing is within 30 mm


def test_sample_equals_query_and_violations_together():
    from pathlib import Path

    from slpr_env_server.environment import EngineEnvironment
    from slpr_env_server.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml")
    table = EngineEnvironment.from_scene(scene).table(19.0)
    rng = np.random.default_rng(3)
    points = rng.uniform([-480, -480, -20], [480, 480, 420], size=(5000, 3))
    potential, violated = table.sample(points)
    assert np.array_equal(potential, table.query(points))
    assert np.array_equal(violated, table.violations(points))
    assert violated.any() and (~violated).any()
