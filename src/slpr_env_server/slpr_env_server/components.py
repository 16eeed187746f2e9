"""External components (ECs): anything a rule measures a distance to (obstacles, routed pipes)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CylindricalBounds:
    """Cylindrical bounding region of an EC: z and rho in mm, theta interval [start, start + width] in rad."""

    z_lo: float
    z_hi: float
    rho_lo: float
    rho_hi: float
    theta_start: float
    theta_width: float


class ExternalComponent:
    """Base of the ECs the rules act on.

    ``kind`` is "obstacle", "pipe" or "straights" (a layout task's reserved port straights);
    ``attractive`` flags accessories pipes should run close to.
    """

    id: str
    kind: str
    attractive: bool = False
    bounds: CylindricalBounds
    margin: float = 0.0  # mm the EC's surface may extend beyond ``bounds`` (a pipe's radius)
    distance_error: float = 0.0  # mm ``distance`` may exceed the exact distance to the surface

    @property
    def pieces(self) -> tuple[CylindricalBounds, ...]:
        """Bounds whose union holds the EC as ``bounds`` does, tighter where it is long and thin
        (a table computes the EC's field only in the cells near one of them)."""
        return (self.bounds,)

    def distance(self, points: np.ndarray, cutoff: float = np.inf) -> np.ndarray:
        """(N,3) xyz mm -> (N,) distance from the points to the EC's surface, <= 0 inside; exact below cutoff."""
        raise NotImplementedError
