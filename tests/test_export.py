"""Every export format re-imported: STL/GLB with trimesh, STEP with OCCT, CSV with numpy, the
bending programs against hand-computed bend tables and closed-form curvature and torsion."""
import json
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from scipy.integrate import quad

from slpr_planner.bent_pipe import bent_curve
from slpr_planner.cli import main
from slpr_planner.export import export_route, tube_mesh
from slpr_planner.nurbs import NurbsCurve, clamped_uniform_knots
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


def _read_bending(path) -> tuple[list[str], list[str], list[list[str]]]:
    """(comment lines, column names, rows as strings) of a bending CSV."""
    lines = path.read_text().splitlines()
    comments = [line for line in lines if line.startswith("#")]
    header, *rows = [line.split(",") for line in lines if not line.startswith("#")]
    return comments, header, rows


def _free_bending(path) -> dict[str, np.ndarray]:
    """The free-bending columns as arrays (radius NaN where the file leaves it empty)."""
    _, header, rows = _read_bending(path)
    assert header == ["s_mm", "kappa_per_mm", "tau_per_mm", "radius_mm"]
    values = np.array([[float(v) if v else np.nan for v in row] for row in rows])
    return dict(zip(header, values.T))


def test_free_form_bending_gives_curvature_every_mm_matching_the_sampled_points(tmp_path):
    # a rational cubic that leaves its plane, radius >= 178 mm (not route_curve: the port
    # construction is not what this test is about)
    curve = NurbsCurve(3, clamped_uniform_knots(6),
                       [[0, 0, 0], [150, 0, 0], [300, 100, 50], [350, 250, 150],
                        [300, 400, 200], [200, 450, 300]], [1, 1, 1.4, 0.8, 1, 1])
    path = export_route(curve, DIAMETER, "bending", tmp_path / "pipe.bending.csv",
                        method="slpr", task="pipe-9")
    comments, _, _ = _read_bending(path)
    assert "task pipe-9" in comments[1] and "diameter 19.000 mm" in comments[1]
    assert f"minimum bend radius {curve.min_bend_radius():.3f} mm" in comments[1]
    data = _free_bending(path)
    s, kappa = data["s_mm"], data["kappa_per_mm"]
    assert s[0] == 0.0 and s[-1] == pytest.approx(curve.length(), abs=1e-3)
    np.testing.assert_allclose(np.diff(s[:-1]), 1.0)
    assert 0 < s[-1] - s[-2] <= 1.0
    u = curve.arc_length_parameters(s)
    # atol: the last station is the length rounded to 1 um
    np.testing.assert_allclose(kappa, curve.curvature(u), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(data["radius_mm"], 1 / kappa, rtol=1e-6, atol=5e-4)
    # independent of the derivatives: |second difference| / h^2 of the 1 mm-spaced points
    # (error ~ h^2 / 12 |C''''|, under 0.1 % here)
    points = curve.evaluate(u[:-1])
    estimate = np.linalg.norm(points[2:] - 2 * points[1:-1] + points[:-2], axis=1)
    np.testing.assert_allclose(kappa[1:-2], estimate, rtol=3e-3)
    assert np.ptp(data["tau_per_mm"]) > 1e-2  # the curve leaves its plane: torsion is not 0


def test_twisted_cubic_has_the_closed_form_curvature_and_torsion(tmp_path):
    """a (t, t^2, t^3), an exact cubic Bezier: kappa = |r' x r''| / |r'|^3,
    tau = 3 / (a (9 t^4 + 9 t^2 + 1))."""
    a = 200.0
    curve = NurbsCurve(3, clamped_uniform_knots(4),
                       a * np.array([[0, 0, 0], [1 / 3, 0, 0], [2 / 3, 1 / 3, 0], [1, 1, 1]]),
                       np.ones(4))
    data = _free_bending(export_route(curve, DIAMETER, "bending", tmp_path / "cubic.csv"))
    t = curve.arc_length_parameters(data["s_mm"])
    # the stations are at the arc lengths they claim: s(t) = a * integral |(1, 2t, 3t^2)| dt
    for k in (0, len(t) // 3, len(t) - 1):
        arc, _ = quad(lambda x: a * np.sqrt(1 + 4 * x ** 2 + 9 * x ** 4), 0, t[k])
        assert data["s_mm"][k] == pytest.approx(arc, abs=1e-3)
    speed_sq = 1 + 4 * t ** 2 + 9 * t ** 4
    kappa = np.sqrt(36 * t ** 4 + 36 * t ** 2 + 4) / (a * speed_sq ** 1.5)
    np.testing.assert_allclose(data["kappa_per_mm"], kappa, rtol=1e-6)
    np.testing.assert_allclose(data["tau_per_mm"], 3 / (a * (9 * t ** 4 + 9 * t ** 2 + 1)),
                               rtol=1e-6)


def test_rational_arc_is_constant_curvature_and_planar_curves_have_no_torsion(tmp_path):
    radius = 80.0
    arc = NurbsCurve(2, [0, 0, 0, 1, 1, 1], [[radius, 0, 50], [radius, radius, 50],
                                             [0, radius, 50]], [1, np.sqrt(0.5), 1])
    data = _free_bending(export_route(arc, DIAMETER, "bending", tmp_path / "arc.csv"))
    assert data["s_mm"][-1] == pytest.approx(np.pi / 2 * radius, abs=1e-3)
    np.testing.assert_allclose(data["kappa_per_mm"], 1 / radius, rtol=1e-9)
    np.testing.assert_allclose(data["radius_mm"], radius, atol=1e-3)
    np.testing.assert_allclose(data["tau_per_mm"], 0.0, atol=1e-12)
    planar = NurbsCurve(3, clamped_uniform_knots(5), [[0, 0, 10], [100, 40, 10], [150, -60, 10],
                                                      [260, 30, 10], [300, 0, 10]],
                        [1, 1.5, 0.6, 1, 1])
    data = _free_bending(export_route(planar, DIAMETER, "bending", tmp_path / "planar.csv"))
    assert data["kappa_per_mm"].max() > 1e-3
    np.testing.assert_allclose(data["tau_per_mm"], 0.0, atol=1e-12)


def test_straight_free_form_route_is_all_straight(tmp_path):
    curve = NurbsCurve(3, clamped_uniform_knots(4), [[0, 0, 0], [10, 20, 5], [30, 60, 15],
                                                     [40, 80, 20]], np.ones(4))
    path = export_route(curve, DIAMETER, "bending", tmp_path / "straight.csv")
    assert "minimum bend radius none (straight)" in _read_bending(path)[0][1]
    data = _free_bending(path)
    assert len(data["s_mm"]) == int(np.ceil(np.sqrt(40 ** 2 + 80 ** 2 + 20 ** 2))) + 1
    assert np.all(data["kappa_per_mm"] == 0) and np.all(data["tau_per_mm"] == 0)
    assert np.all(np.isnan(data["radius_mm"]))


def test_bent_l_pipe_gives_one_lra_row_and_the_last_straight(tmp_path):
    radius = 40.0
    curve = bent_curve(np.array([[0, 0, 0], [200, 0, 0], [200, 150, 0.0]]), radius)
    path = export_route(curve, DIAMETER, "bending", tmp_path / "l.csv", method="bent", task="t")
    comments, header, rows = _read_bending(path)
    assert "bend-die radius 40.000 mm" in comments[1]
    developed = 200 + 150 - 2 * radius + np.pi / 2 * radius
    assert f"developed length {developed:.3f} mm" in comments[1]
    assert header == ["bend", "length_mm", "rotation_deg", "angle_deg", "radius_mm"]
    # feed = leg - R tan(90 deg / 2)
    assert rows[0][0] == "1"
    np.testing.assert_allclose([float(v) for v in rows[0][1:]], [160.0, 0.0, 90.0, radius])
    assert rows[1][0] == "end" and float(rows[1][1]) == pytest.approx(110.0)
    assert rows[1][2:] == ["", "", ""] and len(rows) == 2


def test_straight_bent_route_is_only_its_cut_length(tmp_path):
    curve = bent_curve(np.array([[0, 0, 0], [90, 120, 0.0]]), 40.0)
    path = export_route(curve, DIAMETER, "bending", tmp_path / "s.csv", method="bent")
    comments, _, rows = _read_bending(path)
    assert "bend-die radius none (straight tube)" in comments[1]
    assert rows == [["end", "150.000", "", "", ""]]


def test_cli_bending_picks_lra_for_bent_routes_and_curvature_for_free_form(tmp_path, capsys):
    def write(name: str, method: str, curve) -> str:
        path = tmp_path / f"{name}.json"
        Route(task="t", method=method, scene="s", diameter=DIAMETER, success=True,
              curve=curve).to_json(path)
        return str(path)

    assert main(["export", write("bent", "bent", CURVES["bent"]), "--format", "bending"]) == 0
    _, header, rows = _read_bending(tmp_path / "bent.bending.csv")
    assert header[0] == "bend"
    # x -> y at (120, 0, 0), then y -> z at (120, 150, 0): bend plane normal z, then x, a
    # right-hand quarter turn about +y; feeds 120 - 38, 150 - 2 * 38, last 200 - 38
    table = [[float(v) for v in row[1:]] for row in rows[:-1]]
    np.testing.assert_allclose(table, [[82, 0, 90, 38], [74, 90, 90, 38]], atol=1e-6)
    assert rows[-1][:2] == ["end", "162.000"]
    out = tmp_path / "free.csv"
    assert main(["export", write("free", "slpr", CURVES["free-form"]), "--format", "bending",
                 "--out", str(out)]) == 0
    data = _free_bending(out)
    u = CURVES["free-form"].arc_length_parameters(data["s_mm"])
    np.testing.assert_allclose(data["kappa_per_mm"], CURVES["free-form"].curvature(u),
                               rtol=1e-6, atol=1e-6)
    capsys.readouterr()
    assert main(["export", write("wrong", "bent", CURVES["free-form"]),
                 "--format", "bending"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a bent pipe" in err[0]
