"""Every export format re-imported: STL/GLB with trimesh, STEP with OCCT, CSV with numpy."""
import json
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from slpr_planner.bent_pipe import bent_curve
from slpr_planner.cli import main
from slpr_planner.export import export_route, tube_mesh
from slpr_planner.ports import route_curve
from slpr_planner.route import Route

DIAMETER = 19.0
TASK = SimpleNamespace(
    id="t", diameter=DIAMETER,
    start=SimpleNamespace(point=(500.0, 0.0, 100.0), direction=(1.0, 0.0, 0.0)),
    target=SimpleNamespace(point=(0.0, 520.0, 600.0), direction=(0.0, 1.0, 0.0)))
FREE = np.array([[620.0, 80.0, 250.0], [450.0, 400.0, 380.0], [150.0, 600.0, 500.0]])
CURVES = {
    "free-form": route_curve(TASK, FREE, [1.3, 0.7, 2.0]),
    "bent": bent_curve(np.array([[0, 0, 0], [120, 0, 0], [120, 150, 0], [120, 150, 200.0]]), 38.0),
}


def _pipe_volume(curve) -> float:
    return np.pi * (DIAMETER / 2) ** 2 * curve.length()


@pytest.mark.parametrize("name", CURVES)
@pytest.mark.parametrize("file_format", ["stl", "glb"])
def test_mesh_exports_are_watertight_tubes_of_the_right_volume(tmp_path, name, file_format):
    curve = CURVES[name]
    path = export_route(curve, DIAMETER, file_format, tmp_path / f"pipe.{file_format}")
    mesh = trimesh.load(path, force="mesh")
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(_pipe_volume(curve), rel=0.01)
    np.testing.assert_allclose(mesh.bounds[0], tube_mesh(curve, DIAMETER).bounds[0], atol=1e-3)


@pytest.mark.parametrize("name", CURVES)
def test_step_export_is_a_valid_solid_with_the_exact_centreline(tmp_path, name):
    from OCP.BRepAdaptor import BRepAdaptor_Curve
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    curve = CURVES[name]
    path = export_route(curve, DIAMETER, "step", tmp_path / "pipe.step")
    reader = STEPControl_Reader()
    reader.ReadFile(str(path))
    reader.TransferRoots()
    shape = reader.OneShape()
    solids = TopExp_Explorer(shape, TopAbs_SOLID)
    assert solids.More()
    solid = solids.Current()
    assert BRepCheck_Analyzer(solid).IsValid()
    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(solid, props)
    assert props.Mass() == pytest.approx(_pipe_volume(curve), rel=0.01)
    solids.Next()
    assert not solids.More()
    # the centreline edge: a rational B-spline through the curve's points
    lengths = []
    edges = TopExp_Explorer(shape, TopAbs_EDGE)
    while edges.More():
        adaptor = BRepAdaptor_Curve(TopoDS.Edge(edges.Current()))
        middle = adaptor.Value((adaptor.FirstParameter() + adaptor.LastParameter()) / 2)
        lengths.append(np.linalg.norm(np.array([middle.X(), middle.Y(), middle.Z()])
                                      - curve.evaluate([0.5])[0]))
        edges.Next()
    assert min(lengths) < 1e-6


def test_csv_lists_control_points_and_weights(tmp_path):
    curve = CURVES["free-form"]
    path = export_route(curve, DIAMETER, "csv", tmp_path / "pipe.csv")
    assert path.read_text().splitlines()[0] == "x,y,z,w"
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_allclose(data[:, :3], curve.control_points, rtol=1e-8)
    np.testing.assert_allclose(data[:, 3], curve.weights, rtol=1e-8)


def test_cli_export_writes_each_format_and_rejects_bad_input(tmp_path, capsys):
    route = Route(task="t", method="straight", scene="s", diameter=DIAMETER, success=True,
                  curve=CURVES["free-form"])
    route_path = tmp_path / "route.json"
    route.to_json(route_path)
    for file_format in ("stl", "csv"):
        assert main(["export", str(route_path), "--format", file_format]) == 0
        assert (tmp_path / f"route.{file_format}").stat().st_size > 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"task": "t"}))
    assert main(["export", str(bad), "--format", "stl"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing keys" in err[0] and "bad.json" in err[0]
