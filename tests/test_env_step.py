"""STEP obstacles: tessellated with OCP at the documented tolerance, units read from the file, one
obstacle per solid of an assembly, each usable like any mesh obstacle."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.scene import load_scene
from slpr_env_server.shapes import STEP_TOLERANCE_MM
from slpr_planner.exact_check import mesh_signed_distance

SMALL = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"
POST = {"base": (0.0, -290.0, 200.0), "axis": (0.0, -1.0, 0.0), "radius": 25.0, "height": 120.0}  # test-small's post


def _cylinder(base, axis, radius, height):
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

    return BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(*base), gp_Dir(*axis)), radius, height).Shape()


def _box(corner, size):
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    return BRepPrimAPI_MakeBox(gp_Pnt(*corner), *size).Shape()


def _write_step(path: Path, parts: list[tuple[str | None, object, tuple]], unit: str = "MM") -> Path:
    """A STEP file as CAD writes one: an XCAF assembly of named parts, each placed by a translation
    (mm), lengths written in ``unit``."""
    from OCP.gp import gp_Trsf, gp_Vec
    from OCP.Interface import Interface_Static
    from OCP.STEPCAFControl import STEPCAFControl_Writer
    from OCP.STEPControl import STEPControl_AsIs
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDataStd import TDataStd_Name
    from OCP.TDocStd import TDocStd_Document
    from OCP.TopLoc import TopLoc_Location
    from OCP.XCAFDoc import XCAFDoc_DocumentTool

    document = TDocStd_Document(TCollection_ExtendedString("XmlOcaf"))
    tool = XCAFDoc_DocumentTool.ShapeTool_s(document.Main())
    if len(parts) == 1:
        name, shape, _ = parts[0]
        label = tool.AddShape(shape, False)
        if name:
            TDataStd_Name.Set_s(label, TCollection_ExtendedString(name))
    else:
        assembly = tool.NewShape()
        for name, shape, offset in parts:
            label = tool.AddShape(shape, False)
            if name:
                TDataStd_Name.Set_s(label, TCollection_ExtendedString(name))
            move = gp_Trsf()
            move.SetTranslation(gp_Vec(*offset))
            tool.AddComponent(assembly, label, TopLoc_Location(move))
        tool.UpdateAssemblies()
    Interface_Static.SetCVal_s("write.step.unit", unit)
    try:
        writer = STEPCAFControl_Writer()
        writer.SetNameMode(True)
        writer.Transfer(document, STEPControl_AsIs)
        writer.Write(str(path))
    finally:
        Interface_Static.SetCVal_s("write.step.unit", "MM")
    return path


def _scene(tmp_path: Path, edit) -> Path:
    raw = yaml.safe_load(SMALL.read_text())
    edit(raw)
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _replace_post(geometry: dict):
    def edit(raw):
        raw["obstacles"][1] = {"id": "post", "attractive": True, **geometry}

    return edit


def test_a_step_obstacle_gives_the_clearances_of_the_stl_of_the_same_shape(tmp_path):
    _write_step(tmp_path / "post.step", [("post", _cylinder(**POST), (0, 0, 0))], unit="M")  # read back in mm
    stl_mesh = trimesh.creation.cylinder(radius=POST["radius"], height=POST["height"], sections=1024)
    stl_mesh.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], POST["axis"]))
    stl_mesh.apply_translation(np.add(POST["base"], np.multiply(POST["axis"], POST["height"] / 2)))
    stl_mesh.export(tmp_path / "post.stl")
    chord_stl = POST["radius"] * (1 - np.cos(np.pi / 1024))  # the STL's own error against the true cylinder

    step_env = EngineEnvironment.from_scene(load_scene(_scene(tmp_path, _replace_post({"step": "post.step"}))))
    stl_env = EngineEnvironment.from_scene(load_scene(_scene(tmp_path, _replace_post({"mesh": "post.stl"}))))
    step_mesh, stl_mesh = step_env.obstacle_mesh("post"), stl_env.obstacle_mesh("post")
    assert step_mesh.is_watertight
    np.testing.assert_allclose(step_mesh.bounds, stl_mesh.bounds, atol=STEP_TOLERANCE_MM + chord_stl)

    rng = np.random.default_rng(0)
    points = rng.uniform([-60, -440, 140], [60, -260, 260], size=(4000, 3))  # inside, outside, around the edges
    gap = np.abs(mesh_signed_distance(points, step_mesh.vertices, step_mesh.faces)
                 - mesh_signed_distance(points, stl_mesh.vertices, stl_mesh.faces))
    assert gap.max() <= STEP_TOLERANCE_MM + chord_stl + 1e-9, gap.max()
    assert gap.max() > 0.0  # a tessellation, not the STL itself
    # the potential tables the planners use agree too (cells are far coarser than the tolerance)
    assert np.array_equal(step_env.table(19.0).repulsive, stl_env.table(19.0).repulsive)


def test_a_finer_tolerance_gives_a_closer_tessellation(tmp_path):
    _write_step(tmp_path / "post.step", [(None, _cylinder(**POST), (0, 0, 0))])
    coarse = load_scene(_scene(tmp_path, _replace_post({"step": {"file": "post.step", "tolerance_mm": 1.0}})))
    fine = load_scene(_scene(tmp_path, _replace_post({"step": {"file": "post.step", "tolerance_mm": 0.01}})))
    assert len(fine.obstacle_mesh("post").vertices) > 3 * len(coarse.obstacle_mesh("post").vertices)
    true_volume = np.pi * POST["radius"] ** 2 * POST["height"]
    assert abs(fine.obstacle_mesh("post").volume - true_volume) < abs(coarse.obstacle_mesh("post").volume - true_volume)


def test_a_two_solid_assembly_loads_as_two_obstacles_usable_in_updates(tmp_path):
    from slpr_env_server.messages import obstacle_from_msg, obstacle_to_msg

    _write_step(tmp_path / "accessories.step", [
        ("bracket", _box((0, 0, 0), (40, 20, 30)), (-20, -380, 100)),  # placed by the assembly
        ("sensor", _cylinder((0, 0, 0), (0, 0, 1), 10.0, 40.0), (-350, 100, 180)),
    ])
    path = _scene(tmp_path, lambda raw: raw["obstacles"].append({"step": "accessories.step"}))
    scene = load_scene(path)
    ids = [o.id for o in scene.obstacles]
    assert ids[-2:] == ["bracket", "sensor"]
    np.testing.assert_allclose(scene.obstacle_mesh("bracket").bounds, [[-20, -380, 100], [20, -360, 130]], atol=1e-6)
    assert scene.obstacle_mesh("sensor").bounds[:, 2] == pytest.approx([180, 220])

    environment = EngineEnvironment.from_scene(scene)
    assert {"bracket", "sensor"} <= set(environment.obstacle_ids())
    moved = scene.obstacle_mesh("bracket").copy()
    moved.apply_translation([0, 0, 50])  # MODIFY as the env_server receives it: an Obstacle message, metres
    environment.modify_obstacle(obstacle_from_msg(obstacle_to_msg("bracket", moved, False)))
    assert environment.obstacle_mesh("bracket").bounds[0, 2] == pytest.approx(150.0)
    environment.remove_obstacle("sensor")
    assert "sensor" not in environment.obstacle_ids()

    prefixed = load_scene(_scene(tmp_path, lambda raw: raw["obstacles"].append(
        {"id": "acc", "step": "accessories.step"})))
    assert [o.id for o in prefixed.obstacles][-2:] == ["acc/bracket", "acc/sensor"]


def test_unnamed_solids_take_the_file_stem_and_an_index(tmp_path):
    _write_step(tmp_path / "clamps.step", [(None, _box((0, 0, 0), (10, 10, 10)), (-5, -400, 50)),
                                           (None, _box((0, 0, 0), (10, 10, 10)), (-5, -400, 300))])
    scene = load_scene(_scene(tmp_path, lambda raw: raw["obstacles"].append({"step": "clamps.step"})))
    assert [o.id for o in scene.obstacles][-2:] == ["clamps-1", "clamps-2"]


def test_step_errors_name_the_obstacle_and_the_file(tmp_path):
    (tmp_path / "broken.step").write_text("ISO-10303-21;\nthis is no STEP\n")
    for geometry, reason in (({"step": "missing.step"}, "STEP file not found"),
                             ({"step": "broken.step"}, "cannot read STEP file")):
        path = _scene(tmp_path, lambda raw: raw["obstacles"].append({"id": "pump", **geometry}))
        with pytest.raises(SceneError) as caught:
            load_scene(path)
        assert f"obstacle 'pump' ({geometry['step']}) at obstacles[7].step: {reason}" in str(caught.value)
    _write_step(tmp_path / "post.step", [("post", _cylinder(**POST), (0, 0, 0))])
    path = _scene(tmp_path, lambda raw: raw["obstacles"].append({"step": "post.step"}))  # id from the part: a clash
    with pytest.raises(SceneError, match=r"obstacle from post.step at obstacles\[7\]\.id: duplicate id 'post'"):
        load_scene(path)


def test_a_scenario_adds_the_solids_of_a_step_file(tmp_path):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.gp import gp_Trsf, gp_Vec

    move = gp_Trsf()
    move.SetTranslation(gp_Vec(330.0, -60.0, 190.0))  # the wall of scenario "blocked", moved in the part itself
    placed = BRepBuilderAPI_Transform(_box((0, 0, 0), (60, 120, 20)), move).Shape()
    _write_step(tmp_path / "wall.step", [("wall", placed, (0, 0, 0))])

    def edit(raw):
        raw["scenarios"][0]["add"] = [{"step": "wall.step"}]  # id from the part's name

    environment = EngineEnvironment.from_scene(load_scene(_scene(tmp_path, edit)))
    assert environment.apply_scenario("blocked") == ["wall"]
    np.testing.assert_allclose(environment.obstacle_mesh("wall").bounds, [[330, -60, 190], [390, 60, 210]], atol=1e-6)
