"""Exports of a route: swept pipe solid (STL / GLB / STEP), control points (CSV) and the
bending-machine program (bending CSV).

STL/GLB: a watertight triangle tube (a circle of the pipe diameter swept along the arc-length
samples with rotation-minimizing frames, capped at both ends). STEP: the exact NURBS centreline
(Geom_BSplineCurve with weights) and the solid swept along it (BRepOffsetAPI_MakePipe), written
by OCCT with its console chatter silenced. Bending: what the shop programs the bender from -
for a bent pipe (method `bent`) the LRA table of a rotary-draw bender, for a free-form centreline
curvature and torsion every 1 mm of arc length for a 6-axis free-bending machine.

The module itself imports only numpy: trimesh, OCCT and the NURBS stack (scipy.interpolate) are
imported by the functions that use them, so `slpr --help` can list FORMATS in milliseconds.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

    from slpr_planner.nurbs import NurbsCurve

FORMATS = ("stl", "glb", "step", "csv", "bending")
SUFFIXES = {"bending": ".bending.csv"}  # default file suffix where it is not ".<format>"
TUBE_SIDES = 64      # polygon sides: area within 0.16 % of the circle
TUBE_STEP_MM = 2.0   # axial sample spacing of the triangle tube
BENDING_STEP_MM = 1.0  # arc-length spacing of the free-bending program
# below this curvature (radius 100 km) a section is straight: torsion is undefined there and
# written as 0, the radius left empty
STRAIGHT_KAPPA_PER_MM = 1e-8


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
    import trimesh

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


def curvature_torsion(curve: NurbsCurve, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Curvature and torsion (1/mm, each (K,)) at parameters u, from the exact rational
    derivatives; torsion is 0 where the curve is straight (C' x C'' ~ 0)."""
    d1, d2, d3 = (curve.derivative(u, order) for order in (1, 2, 3))
    cross = np.cross(d1, d2)
    cross_sq = np.einsum("ij,ij->i", cross, cross)
    kappa = np.sqrt(cross_sq) / np.linalg.norm(d1, axis=1) ** 3
    straight = kappa < STRAIGHT_KAPPA_PER_MM
    tau = np.einsum("ij,ij->i", cross, d3) / np.where(straight, 1.0, cross_sq)
    return np.where(straight, 0.0, kappa), np.where(straight, 0.0, tau)


def _radius_text(radius_mm: float) -> str:
    return "none (straight)" if np.isinf(radius_mm) else f"{radius_mm:.3f} mm"


def write_free_bending(curve: NurbsCurve, diameter: float, task: str, path: Path) -> None:
    """s_mm, kappa_per_mm, tau_per_mm, radius_mm at every whole mm of arc length and the end.

    Whole-mm stations (0, 1, ..., then the exact length) rather than L / ceil(L) spacing, so the
    machine's feed positions are round numbers; radius is 1/kappa, empty where straight.
    """
    total = curve.length()
    s = np.append(np.arange(0.0, total - 1e-6, BENDING_STEP_MM), total)
    kappa, tau = curvature_torsion(curve, curve.arc_length_parameters(s))
    lines = [
        "# slpr bending program: free-form centreline, curvature and torsion along arc length "
        "(6-axis free bending)",
        f"# task {task}, diameter {diameter:.3f} mm, length {total:.3f} mm, "
        f"minimum bend radius {_radius_text(curve.min_bend_radius())}",
        "s_mm,kappa_per_mm,tau_per_mm,radius_mm"]
    lines += [f"{si:.3f},{ki:.9g},{ti:.9g},{'' if ki == 0 else f'{1 / ki:.3f}'}"
              for si, ki, ti in zip(s, kappa, tau)]
    path.write_text("\n".join(lines) + "\n")


def _bent_pipe_points(curve: NurbsCurve) -> tuple[np.ndarray, float | None]:
    """(bend points (M, 3), die radius mm or None) of a bent route; a straight tube has no
    arcs to recover the radius from, and needs none."""
    from slpr_planner.bent_pipe import BendGeometryError, bend_points_from_curve

    try:
        return bend_points_from_curve(curve)
    except BendGeometryError as exc:
        if np.isinf(curve.min_bend_radius()):
            return curve.control_points[[0, -1]], None
        raise ExportError(f"the route's method is 'bent' but its curve is not a bent pipe "
                          f"({exc})") from exc


def write_lra(curve: NurbsCurve, diameter: float, task: str, path: Path) -> None:
    """The LRA table of a rotary-draw bender: per bend the straight length fed before it, the
    rotation of its plane and its angle, then an `end` row with the last straight length."""
    from slpr_planner.bent_pipe import bend_table

    vertices, radius = _bent_pipe_points(curve)
    bends, last_mm = ([], curve.length()) if radius is None else bend_table(vertices, radius)
    die = "none (straight tube)" if radius is None else f"{radius:.3f} mm"
    lines = [
        "# slpr bending program: bent pipe, LRA table (rotary-draw bending); length = straight "
        "feed before the bend, rotation = right-hand about the feed direction from the previous "
        "bend plane",
        f"# task {task}, diameter {diameter:.3f} mm, bend-die radius {die}, "
        f"developed length {curve.length():.3f} mm",
        "bend,length_mm,rotation_deg,angle_deg,radius_mm"]
    lines += [f"{i},{b.feed_mm:.3f},{b.rotation_deg:.3f},{b.angle_deg:.3f},{radius:.3f}"
              for i, b in enumerate(bends, start=1)]
    lines.append(f"end,{last_mm:.3f},,,")
    path.write_text("\n".join(lines) + "\n")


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


def export_route(curve: NurbsCurve, diameter: float, file_format: str, path: str | Path, *,
                 method: str | None = None, task: str = "unnamed") -> Path:
    """Write the route in one of FORMATS to path; returns the path.

    method (the route's) picks the bending program: LRA for `bent`, else curvature/torsion;
    task names the route in the bending file's header.
    """
    path = Path(path)
    if file_format in ("stl", "glb"):
        write_mesh(curve, diameter, path, file_format)
    elif file_format == "step":
        write_step(curve, diameter, path)
    elif file_format == "csv":
        write_csv(curve, path)
    elif file_format == "bending" and method == "bent":
        write_lra(curve, diameter, task, path)
    elif file_format == "bending":
        write_free_bending(curve, diameter, task, path)
    else:
        raise ExportError(f"unknown export format '{file_format}'; use one of {', '.join(FORMATS)}")
    return path
