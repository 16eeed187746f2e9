"""Exact distances to the true obstacle meshes and boundaries (the geometry `validity` judges on).

libigl gives the signed distance of axis samples to every obstacle mesh (winding-number sign,
robust for meshes that are not perfectly closed), and the layout space the analytic distance to
the casing, the nacelle and the z ends. Clearance is that distance minus the pipe radius:
negative means the pipe wall cuts into the surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np



@dataclass
class Clearance:
    """Minimum pipe-wall clearance (mm) and where it occurs."""

    min_clearance: float
    nearest: str             # "obstacle <id>" or "layout boundary"
    location: np.ndarray     # (3,) mm, the axis sample with the minimum clearance
    per_surface: dict[str, float]

    def describe(self) -> str:
        x, y, z = self.location
        return (f"pipe hits {self.nearest} at ({x:.1f}, {y:.1f}, {z:.1f}) mm "
                f"(clearance {self.min_clearance:.2f} mm)")


def mesh_signed_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed distance (mm, negative inside) from points (N, 3) to a triangle mesh, (N,)."""
    distance, *_ = igl.signed_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
        sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER)
    return distance


def axis_clearance(environment, points: np.ndarray, diameter: float) -> Clearance:
    """Exact clearance of a pipe of `diameter` mm whose axis passes through points (N, 3)."""
    radius = diameter / 2
    per_point = {"layout boundary": environment.layout.boundary_clearance(points) - radius}
    for obstacle_id, mesh in environment.obstacle_meshes().items():
        per_point[f"obstacle {obstacle_id}"] = (
            mesh_signed_distance(points, mesh.vertices, mesh.faces) - radius)
    per_surface = {name: float(values.min()) for name, values in per_point.items()}
    nearest = min(per_surface, key=per_surface.get)
    location = points[int(np.argmin(per_point[nearest]))]
    return Clearance(per_surface[nearest], nearest, location, per_surface)
