"""Obstacle geometry as triangle meshes: primitives (box, cylinder, sphere) and mesh files.

All meshes are in the Cartesian engine frame, millimetres, watertight (the volume fill and
inside tests of the environment need a closed surface).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

CYLINDER_SECTIONS = 48
SPHERE_SUBDIVISIONS = 3
MAX_VERTICES = 200_000  # beyond this a mesh is refused (memory and build time), see check_mesh


def box_mesh(center, size, rotation_deg=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Box of edge lengths ``size`` (mm), rotated by extrinsic XYZ angles (degrees), then moved to ``center``."""
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("xyz", rotation_deg, degrees=True).as_matrix()
    transform[:3, 3] = center
    return trimesh.creation.box(extents=size, transform=transform)


def cylinder_mesh(center, axis, radius: float, height: float) -> trimesh.Trimesh:
    """Cylinder of ``radius`` and ``height`` (mm) centred on ``center`` along unit ``axis``."""
    transform = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], np.asarray(axis, float))
    transform[:3, 3] = center
    return trimesh.creation.cylinder(radius=radius, height=height, sections=CYLINDER_SECTIONS, transform=transform)


def sphere_mesh(center, radius: float) -> trimesh.Trimesh:
    """Icosphere of ``radius`` (mm) around ``center``."""
    mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=radius)
    mesh.apply_translation(center)
    return mesh


def load_mesh_file(path: Path) -> trimesh.Trimesh:
    """Load any format trimesh reads as one mesh; raises ValueError with a user-facing reason."""
    if not path.is_file():
        raise ValueError(f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as error:  # trimesh raises many types for unreadable files
        raise ValueError(f"cannot read mesh file {path}: {error}") from error
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"mesh file {path} holds no triangle mesh")
    return mesh


def check_mesh(mesh: trimesh.Trimesh) -> None:
    """Raise ValueError when a mesh cannot serve as an obstacle (empty, huge, non-finite, open)."""
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise ValueError("mesh is empty (no vertices or faces)")
    if len(mesh.vertices) > MAX_VERTICES:
        raise ValueError(f"mesh has {len(mesh.vertices)} vertices, more than the limit of {MAX_VERTICES}; decimate it")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("mesh has non-finite vertex coordinates")
    if not mesh.is_watertight:
        raise ValueError("mesh is not watertight (a closed surface is needed to tell inside from outside)")
    if mesh.area <= 0.0 or abs(mesh.volume) <= 0.0:
        raise ValueError("mesh is degenerate (zero area or volume)")
