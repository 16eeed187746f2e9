"""Obstacles as ECs: mesh -> surface point cloud -> cylindrical octree (Section 4.1)."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from slpr_env_server.components import CylindricalBounds, ExternalComponent
from slpr_env_server.octree import CylindricalOctree

DEFAULT_SAMPLE_SPACING = 4.0  # mm between surface samples (about a quarter of a 19 mm cell)
DEFAULT_MAX_DEPTH = 6


class Obstacle(ExternalComponent):
    """An obstacle mesh (engine frame, mm) with its sampled surface and octree.

    Distance to the obstacle is the distance to the nearest occupied octree leaf, and 0 for
    points inside the mesh (the surface cloud alone would leave a big obstacle's interior free).
    Relative to the exact distance to the surface it errs by at most the leaf diagonal on the
    low side and by the largest gap between surface samples on the high side (about the sample
    spacing); tests/test_octree.py checks the bound.
    """

    kind = "obstacle"

    def __init__(
        self,
        obstacle_id: str,
        mesh: trimesh.Trimesh,
        attractive: bool = False,
        sample_spacing: float = DEFAULT_SAMPLE_SPACING,
        max_depth: int = DEFAULT_MAX_DEPTH,
    ):
        self.id = obstacle_id
        self.mesh = mesh
        self.attractive = attractive
        self.distance_error = float(sample_spacing)  # the high-side bound above
        count = max(64, math.ceil(mesh.area / sample_spacing**2))
        # Fixed seed: the same obstacle always gives the same cloud, so rebuilds are reproducible.
        samples, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
        self.points = np.vstack([np.asarray(mesh.vertices), samples])
        self.octree = CylindricalOctree(self.points, max_depth)
        z_lo, z_hi, rho_lo, rho_hi = self.octree.bounds_zr()
        start, width = self.octree.theta_interval()
        self.bounds = CylindricalBounds(z_lo, z_hi, rho_lo, rho_hi, start, width)

    def distance(self, points: np.ndarray, cutoff: float = np.inf) -> np.ndarray:
        points = np.asarray(points, dtype=float)
        distance = self.octree.distance(points, cutoff)
        lo, hi = self.mesh.bounds
        maybe_inside = np.all((points >= lo) & (points <= hi), axis=1)
        if maybe_inside.any():
            inside = np.zeros(len(points), dtype=bool)
            inside[maybe_inside] = self.mesh.contains(points[maybe_inside])
            distance[inside] = 0.0
        return distance
