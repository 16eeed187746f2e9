"""CAD exports of a route: swept pipe solid (STL / GLB / STEP) and control points (CSV).

STL/GLB: a watertight triangle tube (a circle of the pipe diameter swept along the arc-length
samples with rotation-minimizing frames, capped at both ends). STEP: the exact NURBS centreline
(Geom_BSplineCurve with weights) and the solid swept along it (BRepOffsetAPI_MakePipe), written
by OCCT with its console chatter silenced.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import trimesh

from slpr_planner.nurbs import NurbsCurve

FORMATS = ("stl", "glb", "step", "csv")
TUBE_SIDES = 64      # polygon sides: area within 0.16 % of the circle
TUBE_STEP_MM = 2.0   # axial sample spacing of the triangle tube


class ExportError(ValueError):
    """A route that cannot be exported; str() says why."""


def rotation_minimizing_frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangents and normals (K, 3) along a polyline (double reflection, Wang et al. 2008)."""
    tangents = np.gradient(points, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    helper = np.eye(3)[np.argmin(np.abs(tangents[0]))]
    normals = np.empty_like(points)
    normals[0] = np.cross(tangents[0], helper)
    normals[0] /= np.linalg.norm(normals[0])
    for i in range(len(points) - 1):
        v1 = points[i + 1] - points[i]
        c1 = v1 @ v1
        r_l = normals[i] - (2 / c1) * (v1 @ normals[i]) * v1
        t_l = tangents[i] - (2 / c1) * (v1 @ tangents[i]) * v1
        v2 = tangents[i + 1] - t_l
        c2 = v2 @ v2
        normals[i + 1] = r_l - (2 / c2) * (v2 @ r_l) * v2 if c2 > 1e-18 else r_l
    return tangents, normals


def tube_mesh(curve: NurbsCurve, diameter: float, sides: int = TUBE_SIDES,
              step_mm: float = TUBE_STEP_MM) -> trimesh.Trimesh:
    """Watertight tube of the pipe (mm) around the centreline, with flat end caps."""
    axis = curve.sample_by_arc_length(step_mm)
    tangents, normals = rotation_minimizing_frames(axis)
    binormals = np.cross(tangents, normals)
    angle = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = (np.cos(angle)[None, :, None] * normals[:, None]
            + np.sin(angle)[None, :, None] * binormals[:, None])
    vertices = (axis[:, None] + diameter / 2 * ring).reshape(-1, 3)
    k, j = np.meshgrid(np.arange(len(axis) - 1), np.arange(sides), indexing="ij")
    a, b = k * sides + j, k * sides + (j + 1) % sides
    c, d = a + sides, b + sides
    wall = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])
    first, last = len(vertices), len(vertices) + 1
    j = np.arange(sides)
    start_cap = np.stack([np.full(sides, first), (j + 1) % sides, j], -1)
    end_offset = (len(axis) - 1) * sides
    end_cap = np.stack([np.full(sides, last), end_offset + j, end_offset + (j + 1) % sides], -1)
    mesh = trimesh.Trimesh(np.vstack([vertices, axis[0], axis[-1]]),
                           np.vstack([wall, start_cap, end_cap]), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def write_mesh(curve: NurbsCurve, diameter: float, path: Path, file_type: str) -> None:
    tube_mesh(curve, diameter).export(str(path), file_type=file_type)


def write_csv(curve: NurbsCurve, path: Path) -> None:
    """Control points with weights: header x,y,z,w, mm."""
    data = np.column_stack([curve.control_points, curve.weights])
    np.savetxt(path, data, delimiter=",", header="x,y,z,w", comments="", fmt="%.9g")


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level stdout (OCCT prints transfer statistics there)."""
    import sys
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def occ_curve(curve: NurbsCurve):
    """The centreline as an OCCT Geom_BSplineCurve (exact: same poles, weights and knots)."""
    from OCP.collections import Array1_double, Array1_gp_Pnt, Array1_int
    from OCP.Geom import Geom_BSplineCurve
    from OCP.gp import gp_Pnt

    n = len(curve.control_points)
    poles, weights = Array1_gp_Pnt(1, n), Array1_double(1, n)
    for i, (p, w) in enumerate(zip(curve.control_points, curve.weights), start=1):
        poles.SetValue(i, gp_Pnt(*map(float, p)))
        weights.SetValue(i, float(w))
    values, counts = np.unique(curve.knots, return_counts=True)
    knots, mults = Array1_double(1, len(values)), Array1_int(1, len(values))
    for i, (v, m) in enumerate(zip(values, counts), start=1):
        knots.SetValue(i, float(v))
        mults.SetValue(i, int(m))
    return Geom_BSplineCurve(poles, weights, knots, mults, curve.degree, False, True)


def pipe_solid(curve: NurbsCurve, diameter: float):
    """(solid, spine edge): the pipe swept along the exact centreline in OCCT."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge, BRepBuilderAPI_MakeFace, \
        BRepBuilderAPI_MakeWire
    from OCP.BRepOffsetAPI import BRepOffsetAPI_MakePipe
    from OCP.gp import gp_Ax2, gp_Circ, gp_Dir, gp_Pnt

    spine_edge = BRepBuilderAPI_MakeEdge(occ_curve(curve)).Edge()
    spine = BRepBuilderAPI_MakeWire(spine_edge).Wire()
    u0 = curve.domain[0]
    start, tangent = curve.evaluate([u0])[0], curve.derivative([u0])[0]
    circle = gp_Circ(gp_Ax2(gp_Pnt(*map(float, start)), gp_Dir(*map(float, tangent))), diameter / 2)
    profile = BRepBuilderAPI_MakeFace(
        BRepBuilderAPI_MakeWire(BRepBuilderAPI_MakeEdge(circle).Edge()).Wire()).Face()
    pipe = BRepOffsetAPI_MakePipe(spine, profile)
    pipe.Build()
    if not pipe.IsDone():
        raise ExportError("OCCT could not sweep the pipe along the centreline")
    return pipe.Shape(), spine_edge


def write_step(curve: NurbsCurve, diameter: float, path: Path) -> None:
    """STEP file with the swept solid and the exact centreline edge."""
    from OCP.BRep import BRep_Builder
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer
    from OCP.TopoDS import TopoDS_Compound

    solid, spine_edge = pipe_solid(curve, diameter)
    compound, builder = TopoDS_Compound(), BRep_Builder()
    builder.MakeCompound(compound)
    builder.Add(compound, solid)
    builder.Add(compound, spine_edge)
    with _quiet_stdout():
        writer = STEPControl_Writer()
        writer.Transfer(compound, STEPControl_AsIs)
        status = writer.Write(str(path))
    if status != IFSelect_RetDone:
        raise ExportError(f"{path}: OCCT could not write the STEP file")


def export_route(curve: NurbsCurve, diameter: float, file_format: str, path: str | Path) -> Path:
    """Write the route in one of FORMATS to path; returns the path."""
    path = Path(path)
    if file_format in ("stl", "glb"):
        write_mesh(curve, diameter, path, file_format)
    elif file_format == "step":
        write_step(curve, diameter, path)
    elif file_format == "csv":
        write_csv(curve, path)
    else:
        raise ExportError(f"unknown export format '{file_format}'; use one of {', '.join(FORMATS)}")
    return path
