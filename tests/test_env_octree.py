"""Cylindrical octree: distance to occupied leaves against the exact mesh distance, the theta seam, sectors."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from slpr_env_server.layout_space import to_cartesian
from slpr_env_server.obstacles import DEFAULT_SAMPLE_SPACING, Obstacle
from slpr_env_server.octree import CylindricalOctree, sector_distance, theta_span
from slpr_env_server.scene import load_scene
from slpr_env_server.shapes import box_mesh

DEFAULT = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "engine-default.yaml"


def _leaf_diagonal(octree: CylindricalOctree) -> float:
    dz, drho, dtheta = octree.leaf_size
    return float(np.sqrt(dz**2 + drho**2 + (octree.leaves[:, 3].max() * dtheta) ** 2))


@pytest.mark.parametrize("obstacle_id", ["fuel-pump", "bracket"])
def test_leaf_distance_within_leaf_size_of_exact_distance(obstacle_id):
    mesh = load_scene(DEFAULT).obstacle_mesh(obstacle_id)
    obstacle = Obstacle(obstacle_id, mesh)
    lo, hi = mesh.bounds
    points = np.random.default_rng(0).uniform(lo - 60.0, hi + 60.0, (1500, 3))
    exact = np.maximum(-trimesh.proximity.ProximityQuery(mesh).signed_distance(points), 0.0)
    error = obstacle.distance(points) - exact
    # Low side: a leaf reaches at most its diagonal beyond the surface; high side: gaps between samples.
    assert error.min() >= -_leaf_diagonal(obstacle.octree)
    assert error.max() <= DEFAULT_SAMPLE_SPACING
    assert np.all(obstacle.distance(mesh.centroid[None]) == 0.0)  # interior is not free space


def test_cloud_across_the_theta_seam_gets_a_tight_root():
    mesh = box_mesh(center=(-500.0, 0.0, 100.0), size=(60.0, 80.0, 40.0))  # straddles theta = +-pi
    obstacle = Obstacle("seam", mesh)
    start, width = theta_span(np.arctan2(obstacle.points[:, 1], obstacle.points[:, 0]))
    assert width < 0.2
    assert obstacle.octree.root_extent[2] == pytest.approx(width)
    exact = np.maximum(-trimesh.proximity.ProximityQuery(mesh).signed_distance(np.array([[-500.0, 70.0, 100.0], [-500.0, -70.0, 100.0]])), 0)
    got = obstacle.distance(np.array([[-500.0, 70.0, 100.0], [-500.0, -70.0, 100.0]]))
    np.testing.assert_allclose(got, exact, atol=DEFAULT_SAMPLE_SPACING)


def test_tree_shape_subdivides_occupied_nodes_only():
    points = np.random.default_rng(1).uniform([-50, 400, 0], [50, 500, 100], (2000, 3))
    octree = CylindricalOctree(points, max_depth=4)
    counts = octree.node_counts()
    assert counts[0] == 1
    assert all(b <= 8 * a for a, b in zip(counts, counts[1:]))
    assert counts[-1] == octree.n_leaves


def test_sector_distance_matches_brute_force():
    rng = np.random.default_rng(2)
    sector = np.array([10.0, 30.0, 400.0, 420.0, 0.3, 0.05])  # z0, z1, rho0, rho1, theta_mid, half width
    grid = np.stack(
        np.meshgrid(np.linspace(10, 30, 21), np.linspace(400, 420, 21), np.linspace(0.25, 0.35, 41), indexing="ij"), -1
    ).reshape(-1, 3)
    inside = to_cartesian(grid)
    queries = np.column_stack([rng.uniform(-20, 60, 300), rng.uniform(350, 470, 300), rng.uniform(0.0, 0.6, 300)])
    brute = np.linalg.norm(to_cartesian(queries)[:, None, :] - inside[None, :, :], axis=2).min(axis=1)
    got = sector_distance(queries, np.broadcast_to(sector, (300, 6)))
    assert np.all(got <= brute + 1e-9)
    assert np.all(got >= brute - 0.6)  # brute force grid spacing is about 1 mm


def test_octree_leaves_are_the_unique_occupied_cells_at_every_depth():
    # the leaves come from one int64 key per (z, r, theta) cell: the cells np.unique finds row by
    # row, in its order, up to the deepest tree whose keys fit (21); deeper is refused
    rng = np.random.default_rng(5)
    zrt = np.column_stack([rng.uniform(0, 500, 3000), rng.uniform(400, 700, 3000), rng.uniform(0.2, 1.4, 3000)])
    points = to_cartesian(zrt)
    for depth in (0, 3, 6, 21):
        octree = CylindricalOctree(points, depth)
        n = 2 ** depth
        local = np.column_stack([zrt[:, :2], zrt[:, 2] - octree.theta_start])
        occupied = np.clip(np.floor((local - octree.root_lo) / octree.root_extent * n), 0, n - 1)
        expected = np.unique(occupied.astype(np.int64), axis=0)
        np.testing.assert_allclose(octree.leaves[:, 0], octree.root_lo[0] + expected[:, 0] * octree.leaf_size[0])
        np.testing.assert_allclose(octree.leaves[:, 2], octree.root_lo[1] + expected[:, 1] * octree.leaf_size[1])
        np.testing.assert_allclose(octree.leaves[:, 4] - octree.leaves[:, 5] - octree.theta_start,
                                   expected[:, 2] * octree.leaf_size[2], atol=1e-12)
    with pytest.raises(ValueError, match="depth"):
        CylindricalOctree(points, 22)
