"""slpr evaluate takes a centreline made elsewhere: a route file with a curve and metrics {} or none."""
import json

import pytest

from slpr_planner.cli import main
from test_cli import SCENE, own_table_cache  # noqa: F401  (the autouse fixture: a test's own cache)


@pytest.mark.parametrize("metrics", [{}, None])
def test_a_route_without_metrics_evaluates(tmp_path, capsys, metrics):
    scene = tmp_path / "scene.yaml"
    scene.write_text(SCENE)
    route = {"task": "clear", "method": "cad", "scene": "cli-scene", "scenario": None,
             "success": False, "message": "", "diameter": 19.0, "metrics": metrics,
             "curve": {"degree": 1, "knots": [0, 0, 1, 1],
                       "control_points": [[-480, 0, 100], [-480, 0, 400]], "weights": [1, 1]}}
    path, out = tmp_path / "cad.json", tmp_path / "judged.json"
    path.write_text(json.dumps(route))
    assert main(["evaluate", "--scene", str(scene), str(path), "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["length"] == pytest.approx(300.0)
    judged = json.loads(out.read_text())
    assert judged["success"] and judged["metrics"]["violation_points"] == 0
