"""The annular layout space between casing and nacelle (Eq. 6), and cylindrical coordinates.

Cylindrical coordinates are ``[z, rho, theta]`` with theta measured from +x toward +y in (-pi, pi].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

_CHECK_SAMPLES = 2001  # z samples used to verify casing < nacelle over the whole range
BOUNDARY_LIPSCHITZ = 1.02  # the first-order boundary distances change by at most this per mm moved


def to_cylindrical(xyz: np.ndarray) -> np.ndarray:
    """(N,3) Cartesian mm -> (N,3) [z, rho, theta]."""
    xyz = np.asarray(xyz, dtype=float)
    return np.stack([xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]), np.arctan2(xyz[:, 1], xyz[:, 0])], axis=1)


def to_cartesian(zrt: np.ndarray) -> np.ndarray:
    """(N,3) [z, rho, theta] -> (N,3) Cartesian mm."""
    zrt = np.asarray(zrt, dtype=float)
    return np.stack([zrt[:, 1] * np.cos(zrt[:, 2]), zrt[:, 1] * np.sin(zrt[:, 2]), zrt[:, 0]], axis=1)


class BoundaryDistances:
    """Signed distances (mm) of (z, rho) arrays to the casing, nacelle, z ends and all of them, each computed once."""

    def __init__(self, layout: LayoutSpace, z: np.ndarray, rho: np.ndarray):
        self._layout, self.z, self.rho = layout, z, rho
        self._cache: dict[str, np.ndarray] = {}

    def _get(self, name: str, compute) -> np.ndarray:
        if name not in self._cache:
            self._cache[name] = compute()
        return self._cache[name]

    @property
    def casing(self) -> np.ndarray:
        return self._get("casing", lambda: self._layout.casing_clearance(self.z, self.rho))

    @property
    def nacelle(self) -> np.ndarray:
        return self._get("nacelle", lambda: self._layout.nacelle_clearance(self.z, self.rho))

    @property
    def ends(self) -> np.ndarray:
        return self._get("ends", lambda: self._layout.end_clearance(self.z))

    @property
    def layout(self) -> np.ndarray:
        return self._get("layout", lambda: np.minimum(np.minimum(self.casing, self.nacelle), self.ends))

    @property
    def inside(self) -> np.ndarray:
        """Eq. 6 membership: casing <= rho < nacelle, z_min <= z < z_max."""
        z = self.z
        return (self.casing >= 0.0) & (self.nacelle > 0.0) & (z >= self._layout.z_min) & (z < self._layout.z_max)


class ShiftedDistances:
    """BoundaryDistances with every clearance moved by shift x BOUNDARY_LIPSCHITZ mm: with shift > 0
    the best clearances any point within shift mm of (z, rho) can have, with shift < 0 the worst."""

    def __init__(self, distances: BoundaryDistances, shift: float) -> None:
        slack = shift * BOUNDARY_LIPSCHITZ
        self.z = distances.z
        self.casing = distances.casing + slack
        self.nacelle = distances.nacelle + slack
        self.ends = distances.ends + slack
        self.layout = np.minimum(np.minimum(self.casing, self.nacelle), self.ends)
        self.inside = (self.casing >= 0.0) & (self.nacelle > 0.0) & (self.ends >= 0.0)


class LayoutSpace:
    """Casing f_c(z) <= rho < nacelle f_n(z), z_min <= z < z_max (mm).

    ``rho_min``/``rho_max`` are the smallest casing and largest nacelle radius over the z range:
    the radial extent of the potential table.
    """

    def __init__(self, z: Sequence[float], casing: Sequence[float], nacelle: Sequence[float]):
        self.z_min, self.z_max = float(z[0]), float(z[1])
        if not self.z_min < self.z_max:
            raise ValueError(f"z must be [z_min, z_max] with z_min < z_max, got {list(z)}")
        # numpy.polyval wants the highest power first; scene files list c0 first.
        self._casing = np.asarray(casing, dtype=float)[::-1]
        self._nacelle = np.asarray(nacelle, dtype=float)[::-1]
        self._casing_slope = np.polyder(self._casing) if len(self._casing) > 1 else np.zeros(1)
        self._nacelle_slope = np.polyder(self._nacelle) if len(self._nacelle) > 1 else np.zeros(1)
        zs = np.linspace(self.z_min, self.z_max, _CHECK_SAMPLES)
        rc, rn = self.casing_radius(zs), self.nacelle_radius(zs)
        if np.any(rc <= 0.0):
            bad = zs[np.argmax(rc <= 0.0)]
            raise ValueError(f"casing radius must be positive, but it is {self.casing_radius(bad):.2f} mm at z = {bad:.1f}")
        if np.any(rc >= rn):
            bad = zs[np.argmax(rc >= rn)]
            raise ValueError(
                f"casing must lie below the nacelle, but at z = {bad:.1f} casing is {self.casing_radius(bad):.2f} mm "
                f"and nacelle {self.nacelle_radius(bad):.2f} mm"
            )
        self.rho_min = float(rc.min())
        self.rho_max = float(rn.max())

    def casing_radius(self, z: np.ndarray) -> np.ndarray:
        """f_c(z) in mm for any array of z (mm)."""
        return np.polyval(self._casing, z)

    def nacelle_radius(self, z: np.ndarray) -> np.ndarray:
        """f_n(z) in mm for any array of z (mm)."""
        return np.polyval(self._nacelle, z)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,3) xyz mm -> (N,) bool, True inside the layout space (Eq. 6)."""
        points = np.asarray(points, dtype=float)
        z = points[:, 2]
        rho = np.hypot(points[:, 0], points[:, 1])
        return (z >= self.z_min) & (z < self.z_max) & (rho >= self.casing_radius(z)) & (rho < self.nacelle_radius(z))

    def casing_clearance(self, z: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Signed distance (mm) from (z, rho) to the casing surface, positive on the layout side.

        First-order normal distance (rho - f_c) / sqrt(1 + f_c'^2): exact for a conical
        generatrix, within a fraction of a millimetre for the gentle curvature of real casings.
        """
        if not self._casing_slope.any():
            return rho - self._casing[-1]
        slope = np.polyval(self._casing_slope, z)
        return (rho - self.casing_radius(z)) / np.sqrt(1.0 + slope * slope)

    def nacelle_clearance(self, z: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Signed distance (mm) from (z, rho) to the nacelle surface, positive on the layout side."""
        if not self._nacelle_slope.any():
            return self._nacelle[-1] - rho
        slope = np.polyval(self._nacelle_slope, z)
        return (self.nacelle_radius(z) - rho) / np.sqrt(1.0 + slope * slope)

    def end_clearance(self, z: np.ndarray) -> np.ndarray:
        """Signed distance (mm) to the nearer z end plane, positive inside."""
        return np.minimum(z - self.z_min, self.z_max - z)

    def boundary_clearance(self, points: np.ndarray) -> np.ndarray:
        """(N,3) xyz -> (N,) signed distance (mm) to the nearest boundary (casing, nacelle, z ends); negative outside."""
        points = np.asarray(points, dtype=float)
        z = points[:, 2]
        rho = np.hypot(points[:, 0], points[:, 1])
        return self.boundary_clearance_zr(z, rho)

    def boundary_clearance_zr(self, z: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Same as boundary_clearance for cylindrical (z, rho) arrays."""
        return BoundaryDistances(self, z, rho).layout
