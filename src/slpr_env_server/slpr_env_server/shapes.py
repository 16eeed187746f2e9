"""Obstacle geometry as triangle meshes: primitives (box, cylinder, sphere), mesh files and STEP files.

All meshes are in the Cartesian engine frame, millimetres, watertight (the volume fill and
inside tests of the environment need a closed surface).
"""

from __future__ import annotations

from collections import Counter
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

CYLINDER_SECTIONS = 48
SPHERE_SUBDIVISIONS = 3
MAX_VERTICES = 200_000  # beyond this a mesh is refused (memory and build time), see check_mesh
STEP_TOLERANCE_MM = 0.1  # default chord tolerance of a STEP tessellation: no mesh point is farther from the CAD surface
STEP_ANGULAR_DEFLECTION_RAD = 0.25  # also bounds the angle between neighbouring facets (finer on large, gentle curves)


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


def load_step_solids(path: Path, tolerance_mm: float = STEP_TOLERANCE_MM) -> list[tuple[str | None, trimesh.Trimesh]]:
    """Every solid of a STEP file or assembly, in file order, as (name, mesh in mm of the engine frame).

    OCCT reads the file's declared length unit and converts to millimetres; assembly placements are
    applied. A solid is named after its part (repeated names get ``-1``, ``-2``, ...), None when the
    file names none. Tessellated with BRepMesh at ``tolerance_mm`` (linear deflection) and
    STEP_ANGULAR_DEFLECTION_RAD. Raises ValueError with a user-facing reason."""
    if not path.is_file():
        raise ValueError(f"STEP file not found: {path}")
    solids = _step_solids(str(path.resolve()), path.stat().st_mtime_ns, float(tolerance_mm))
    return [(name, mesh.copy()) for name, mesh in solids]


@lru_cache(maxsize=8)
def _step_solids(path: str, _mtime_ns: int, tolerance_mm: float) -> tuple[tuple[str | None, trimesh.Trimesh], ...]:
    """load_step_solids, cached: an assembly is read once for all of its solids (the mtime renews it)."""
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.STEPCAFControl import STEPCAFControl_Reader
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDocStd import TDocStd_Document
    from OCP.TopLoc import TopLoc_Location
    from OCP.XCAFDoc import XCAFDoc_DocumentTool
    from OCP.collections import Sequence_TDF_Label

    document = TDocStd_Document(TCollection_ExtendedString("XmlOcaf"))
    reader = STEPCAFControl_Reader()
    reader.SetNameMode(True)
    if reader.ReadFile(path) != IFSelect_RetDone or not reader.Transfer(document):
        raise ValueError(f"cannot read STEP file {path}")
    tool = XCAFDoc_DocumentTool.ShapeTool_s(document.Main())
    roots = Sequence_TDF_Label()
    tool.GetFreeShapes(roots)
    found: list[tuple[str | None, object]] = []
    for i in range(1, roots.Length() + 1):
        _collect_solids(roots.Value(i), TopLoc_Location(), None, found)
    if not found:
        raise ValueError(f"STEP file {path} holds no solid (surfaces alone cannot tell inside from outside)")
    counts = Counter(name for name, _ in found)
    seen: Counter = Counter()
    named = []
    for name, solid in found:
        if name is not None and counts[name] > 1:
            seen[name] += 1
            name = f"{name}-{seen[name]}"
        named.append((name, _tessellate(solid, tolerance_mm)))
    return tuple(named)


_UNNAMED = {"SOLID", "COMPOUND", "COMPSOLID", "SHELL", "SHAPE"}


def _label_name(label) -> str | None:
    from OCP.TDataStd import TDataStd_Name

    attribute = TDataStd_Name()
    if not label.FindAttribute(TDataStd_Name.GetID_s(), attribute):
        return None
    name = attribute.Get().ToExtString().strip()
    # "=>[0:1:1:2]" is OCCT's name of a reference, SOLID etc. what it writes for an unnamed part
    return None if not name or name.startswith("=>") or name in _UNNAMED else name


def _collect_solids(label, location, name: str | None, found: list) -> None:
    """Walk an XCAF assembly tree, appending (part name, placed solid) for every solid."""
    from OCP.TDF import TDF_Label
    from OCP.TopAbs import TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.XCAFDoc import XCAFDoc_ShapeTool
    from OCP.collections import Sequence_TDF_Label

    if XCAFDoc_ShapeTool.IsAssembly_s(label):
        components = Sequence_TDF_Label()
        XCAFDoc_ShapeTool.GetComponents_s(label, components)
        for i in range(1, components.Length() + 1):
            component, part = components.Value(i), TDF_Label()
            XCAFDoc_ShapeTool.GetReferredShape_s(component, part)
            placed = location.Multiplied(XCAFDoc_ShapeTool.GetLocation_s(component))
            _collect_solids(part, placed, _label_name(part) or _label_name(component), found)
        return
    name = name or _label_name(label)
    explorer = TopExp_Explorer(XCAFDoc_ShapeTool.GetShape_s(label).Moved(location), TopAbs_SOLID)
    while explorer.More():
        found.append((name, TopoDS.Solid(explorer.Current())))
        explorer.Next()


def _tessellate(solid, tolerance_mm: float) -> trimesh.Trimesh:
    """Triangles of a solid's faces, outward (reversed faces flipped), shared edge nodes merged."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.TopAbs import TopAbs_FACE, TopAbs_REVERSED
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS

    BRepMesh_IncrementalMesh(solid, tolerance_mm, False, STEP_ANGULAR_DEFLECTION_RAD, True)
    vertices, faces, offset = [], [], 0
    explorer = TopExp_Explorer(solid, TopAbs_FACE)
    while explorer.More():
        face, location = TopoDS.Face(explorer.Current()), TopLoc_Location()
        triangulation = BRep_Tool.Triangulation_s(face, location)
        explorer.Next()
        if triangulation is None:
            continue
        transform = location.Transformation()
        nodes = np.array([[p.X(), p.Y(), p.Z()] for p in (
            triangulation.Node(i).Transformed(transform) for i in range(1, triangulation.NbNodes() + 1))])
        triangles = np.array([triangulation.Triangle(i).Get() for i in range(1, triangulation.NbTriangles() + 1)]) - 1
        if face.Orientation() == TopAbs_REVERSED:
            triangles = triangles[:, ::-1]
        vertices.append(nodes)
        faces.append(triangles + offset)
        offset += len(nodes)
    if not faces:
        return trimesh.Trimesh()
    return trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces))  # merges the shared edge nodes
