"""Octree of an obstacle point cloud in cylindrical coordinates (z, rho, theta), Fig. 3-4 of the paper.

The root is the cloud's cylindrical bounding box; an occupied node (one holding at least one
point) is split into 2^3 children down to ``max_depth``, free nodes stay whole. Every occupied
node is split to the bottom, so the occupied leaves are exactly the occupied cells of the
2^max_depth grid over the root; we compute them directly with one ``np.unique`` instead of
recursing. Leaves are annular sectors [z0,z1] x [rho0,rho1] x [theta0,theta1].

The theta wrap-around at +-pi is handled by starting the root's theta interval after the
largest angular gap of the cloud, so a cloud straddling the seam gets a tight root.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from slpr_env_server.layout_space import to_cartesian, to_cylindrical

TWO_PI = 2.0 * np.pi
_MIN_EXTENT = 1e-6  # mm or rad: a flat cloud still gets a root of non-zero size


def theta_span(theta: np.ndarray) -> tuple[float, float]:
    """Smallest angular interval holding all ``theta`` (rad): (start, width), start after the largest gap."""
    t = np.sort(np.mod(theta, TWO_PI))
    gaps = np.diff(np.concatenate([t, [t[0] + TWO_PI]]))
    largest = int(np.argmax(gaps))
    start = t[(largest + 1) % len(t)]
    return float(start), float(TWO_PI - gaps[largest])


def sector_distance(zrt: np.ndarray, sectors: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (mm) from points to annular sectors, broadcast over leading axes.

    ``zrt``: (..., 3) [z, rho, theta]; ``sectors``: (..., 6) [z0, z1, rho0, rho1, theta_mid, half_width]
    with half_width < pi/2. Zero inside the sector.
    """
    z, rho, theta = zrt[..., 0], zrt[..., 1], zrt[..., 2]
    z0, z1, r0, r1, tm, hw = (sectors[..., i] for i in range(6))
    dz = np.maximum(np.maximum(z0 - z, z - z1), 0.0)
    delta = np.abs(np.mod(theta - tm + np.pi, TWO_PI) - np.pi)
    # Angle to the nearer radial edge; inside the angular span the radial gap alone counts.
    off = np.maximum(delta - hw, 0.0)
    along = rho * np.cos(off)
    across = rho * np.sin(off)
    radial = along - np.clip(along, r0, r1)
    return np.sqrt(dz * dz + radial * radial + across * across)


class CylindricalOctree:
    """Occupied leaves of a cylindrical octree over a point cloud (N,3) xyz mm."""

    def __init__(self, points: np.ndarray, max_depth: int):
        if not 0 <= max_depth <= 21:  # a leaf's (z, r, theta) index must fit one int64 key
            raise ValueError(f"octree depth must be 0..21, got {max_depth}")
        zrt = to_cylindrical(points)
        start, width = theta_span(zrt[:, 2])
        local = np.column_stack([zrt[:, 0], zrt[:, 1], np.mod(zrt[:, 2] - start, TWO_PI)])
        # Points at the very start of the span can land at ~2pi after the modulo: fold back.
        local[local[:, 2] > width + 1e-9, 2] = 0.0
        self.max_depth = max_depth
        self.theta_start = start
        self.root_lo = np.array([zrt[:, 0].min(), zrt[:, 1].min(), 0.0])
        self.root_extent = np.maximum(np.array([np.ptp(zrt[:, 0]), np.ptp(zrt[:, 1]), width]), _MIN_EXTENT)
        n = 2**max_depth
        cells = np.floor((local - self.root_lo) / self.root_extent * n).astype(np.int64)
        np.clip(cells, 0, n - 1, out=cells)
        # unique rows in lexicographic order, as np.unique(cells, axis=0) gives them, through
        # one int64 key per row (5x faster than the row-wise unique)
        keys = np.unique((cells[:, 0] * n + cells[:, 1]) * n + cells[:, 2])
        self._cells = np.column_stack([keys // (n * n), keys // n % n, keys % n])
        self.leaf_size = self.root_extent / n  # (3,) mm, mm, rad
        lo = self.root_lo + self._cells * self.leaf_size
        hi = lo + self.leaf_size
        half_width = 0.5 * self.leaf_size[2]
        self.leaves = np.column_stack(
            [lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1], start + lo[:, 2] + half_width, np.full(len(lo), half_width)]
        )
        centres = np.column_stack([0.5 * (lo[:, 0] + hi[:, 0]), 0.5 * (lo[:, 1] + hi[:, 1]), self.leaves[:, 4]])
        self.leaf_centres = to_cartesian(centres)
        # Bound on the distance from a leaf's centre point to any point of the leaf (see sector_distance).
        self.leaf_radius = float(
            np.sqrt((0.5 * self.leaf_size[0]) ** 2 + (0.5 * self.leaf_size[1]) ** 2 + (hi[:, 1].max() * half_width) ** 2)
        )
        self._tree = cKDTree(self.leaf_centres)

    @property
    def n_leaves(self) -> int:
        return len(self.leaves)

    def theta_interval(self) -> tuple[float, float]:
        """(start, width) of the root's theta range, rad."""
        return self.theta_start, float(self.root_extent[2])

    def bounds_zr(self) -> tuple[float, float, float, float]:
        """(z_lo, z_hi, rho_lo, rho_hi) of the root, mm."""
        return (
            float(self.root_lo[0]),
            float(self.root_lo[0] + self.root_extent[0]),
            float(self.root_lo[1]),
            float(self.root_lo[1] + self.root_extent[1]),
        )

    def node_counts(self) -> list[int]:
        """Occupied nodes per depth 0..max_depth (the tree's shape, e.g. for logging)."""
        return [len(np.unique(self._cells >> (self.max_depth - d), axis=0)) for d in range(self.max_depth + 1)]

    def distance(self, points: np.ndarray, cutoff: float = np.inf) -> np.ndarray:
        """(N,3) xyz -> (N,) distance (mm) to the nearest occupied leaf; exact where below ``cutoff``.

        Where the true distance is at least ``cutoff`` the result is only guaranteed to be
        >= cutoff (callers use the cutoff as the reach of their rules). Candidate leaves come
        from the nearest leaf centres; the candidate set grows until no unseen leaf can be nearer.
        """
        points = np.asarray(points, dtype=float)
        zrt = to_cylindrical(points)
        result = np.empty(len(points))
        todo = np.arange(len(points))
        k = min(16, self.n_leaves)
        while len(todo):
            centre_dist, nearest = self._tree.query(points[todo], k=k)
            centre_dist = centre_dist.reshape(len(todo), k)
            nearest = nearest.reshape(len(todo), k)
            best = sector_distance(zrt[todo, None, :], self.leaves[nearest]).min(axis=1)
            result[todo] = best
            if k == self.n_leaves:
                break
            unseen_bound = centre_dist[:, -1] - self.leaf_radius
            todo = todo[unseen_bound < np.minimum(best, cutoff)]
            k = min(4 * k, self.n_leaves)
        return result
