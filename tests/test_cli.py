"""The slpr command line: route, evaluate (a hand-written JSON), user errors without tracebacks,
and what `slpr --help` and `slpr evaluate` import (never torch or OMPL)."""
import json
import os
import subprocess
import sys

import pytest

from slpr_planner.cli import main

SCENE = """
name: cli-scene
units: mm
layout: {z: [0.0, 600.0], casing: [400.0], nacelle: [700.0]}
obstacles:
  - {id: block, box: {center: [0.0, 560.0, 300.0], size: [80.0, 80.0, 80.0]}}
rules:
  - {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 2.0}
tasks:
  - id: clear
    diameter: 19.0
    start: {point: [-480.0, 0.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [-480.0, 0.0, 400.0], direction: [0.0, 0.0, -1.0]}
  - id: blocked
    diameter: 19.0
    start: {point: [0.0, 560.0, 100.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [0.0, 560.0, 500.0], direction: [0.0, 0.0, -1.0]}
  - id: crossing
    diameter: 19.0
    start: {point: [-480.0, -150.0, 250.0], direction: [0.0, 1.0, 0.0]}
    target: {point: [-480.0, 150.0, 250.0], direction: [0.0, -1.0, 0.0]}
"""


@pytest.fixture(autouse=True)
def own_table_cache(tmp_path, monkeypatch):
    """Each test its own table cache ($SLPR_CACHE_DIR, inherited by the slpr processes it
    starts), so a test neither reads nor fills the user's ~/.cache/slpr."""
    monkeypatch.setenv("SLPR_CACHE_DIR", str(tmp_path / "slpr-cache"))


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "scene.yaml"
    path.write_text(SCENE)
    return path


def test_route_writes_the_json_and_a_recording(scene, tmp_path, capsys):
    out, rrd = tmp_path / "r.json", tmp_path / "r.rrd"
    code = main(["route", "--scene", str(scene), "--task", "blocked", "--method", "bent",
                 "--out", str(out), "--rrd", str(rrd)])
    data = json.loads(out.read_text())
    assert code == 0 and data["success"] and data["method"] == "bent"
    assert data["metrics"]["violation_points"] == 0
    assert rrd.stat().st_size > 0
    assert "bend: feed" in capsys.readouterr().err


def test_straight_route_through_an_obstacle_fails_with_a_reason(scene, tmp_path):
    out = tmp_path / "r.json"
    code = main(["route", "--scene", str(scene), "--task", "blocked", "--method", "straight",
                 "--out", str(out)])
    data = json.loads(out.read_text())
    assert code == 1 and not data["success"] and "obstacle block" in data["message"]


def test_evaluate_a_hand_written_route(scene, tmp_path, capsys):
    route = {"task": "clear", "method": "by-hand", "scene": "cli-scene", "scenario": None,
             "success": True, "message": "", "diameter": 19.0,
             "curve": {"degree": 1, "knots": [0, 0, 1, 1],
                       "control_points": [[-480, 0, 100], [-480, 0, 400]], "weights": [1, 1]}}
    path = tmp_path / "hand.json"
    path.write_text(json.dumps(route))
    assert main(["evaluate", "--scene", str(scene), str(path)]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["length"] == pytest.approx(300.0)
    assert metrics["violation_points"] == 0 and metrics["control_points"] == 0
    assert metrics["min_bend_radius"] is None
    assert metrics["min_clearance"] == pytest.approx(80.0 - 9.5, abs=1e-6)
    assert metrics["mean_potential"] == 0.0 and metrics["success"]


def _line(task: str, a: list[float], b: list[float]) -> dict:
    return {"task": task, "method": "by-hand", "scene": "cli-scene", "success": True, "diameter": 19.0,
            "metrics": {}, "curve": {"degree": 1, "knots": [0, 0, 1, 1], "control_points": [a, b],
                                     "weights": [1, 1]}}


def test_evaluate_reports_rule_by_rule_with_place_and_amount(scene, tmp_path, capsys):
    clear, crossing = tmp_path / "clear.json", tmp_path / "crossing.json"
    clear.write_text(json.dumps(_line("clear", [-480, 0, 100], [-480, 0, 400])))
    crossing.write_text(json.dumps(_line("crossing", [-480, -150, 250], [-480, 150, 250])))
    assert main(["evaluate", "--scene", str(scene), str(crossing)]) == 0  # alone it is valid
    capsys.readouterr()
    assert main(["evaluate", "--scene", str(scene), str(crossing), "--pipes", str(clear)]) == 1
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    rules = {v["rule"]: v for v in report["violations"]}
    assert set(rules) == {"interference"} and report["failed_rules"] == ["interference"]
    hit = rules["interference"]
    assert hit["detail"] == "pipe:clear" and hit["amount"] == pytest.approx(19.0, abs=0.6)
    assert hit["arc_length"] == pytest.approx(150.0, abs=1.0) and hit["point"][1] == pytest.approx(0.0, abs=1.0)
    assert "interference (pipe:clear) broken by" in captured.err and "INVALID" in captured.err


@pytest.mark.parametrize("argv, needle", [
    (["route", "--scene", "{scene}", "--task", "nope"], "nope"),
    (["route", "--scene", "{scene}", "--task", "clear", "--method", "teleport"], "unknown method"),
    (["route", "--scene", "{scene}", "--task", "clear", "--param", "radius=3"], "settings"),
    (["route", "--scene", "{tmp}/missing.yaml", "--task", "clear"], "missing.yaml"),
    (["evaluate", "--scene", "{scene}", "{tmp}/none.json"], "no such route file"),
])
def test_user_errors_are_one_line_and_exit_2(scene, tmp_path, capsys, argv, needle):
    argv = [a.format(scene=scene, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0]


def test_the_module_runs_as_a_command(scene):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if "src/slpr" in p))
    result = subprocess.run([sys.executable, "-m", "slpr_planner.cli", "route", "--scene",
                             str(scene), "--task", "clear", "--method", "straight"],
                            capture_output=True, text=True, env=env, timeout=60)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["success"]


# Imported only by the commands that need them: torch (methods that train), OMPL (ompl-*), OCCT
# (STEP), rclpy (nodes), rerun (--rrd). The geometry stack is fine for evaluate, not for --help.
HEAVY = {"torch", "ompl", "OCP", "rclpy", "rerun"}


def _imported_by(argv: list[str], tmp_path) -> set[str]:
    """The top-level packages a fresh interpreter has imported after one `slpr` command."""
    listing = tmp_path / "modules.txt"
    code = ("import sys\nfrom slpr_planner.cli import main\ntry:\n    main(sys.argv[2:])\n"
            "except SystemExit:\n    pass\n"
            "open(sys.argv[1], 'w').write(' '.join({m.split('.')[0] for m in sys.modules}))")
    result = subprocess.run([sys.executable, "-c", code, str(listing), *argv],
                            capture_output=True, text=True, timeout=120)
    assert listing.exists(), result.stderr
    return set(listing.read_text().split())


def test_help_and_evaluate_never_import_torch_or_ompl(scene, tmp_path):
    route = tmp_path / "line.json"
    route.write_text(json.dumps(_line("clear", [-480, 0, 100], [-480, 0, 400])))
    modules = _imported_by(["evaluate", "--scene", str(scene), str(route)], tmp_path)
    assert "slpr_env_server" in modules and not modules & HEAVY
    for argv in (["--help"], ["route", "--help"], ["export", "--help"]):
        modules = _imported_by(argv, tmp_path)
        assert "slpr_planner" in modules and not modules & (HEAVY | {"scipy", "trimesh"}), argv


SMALL = os.path.join(os.path.dirname(__file__), "..", "configs", "scenes", "test-small.yaml")
SLPR = os.path.join(os.path.dirname(sys.executable), "slpr")


def _slpr(*argv, timeout=120):
    return subprocess.run([SLPR, *argv], capture_output=True, text=True, timeout=timeout)


def test_slpr_training_flags_then_fine_tuning_from_the_model(tmp_path):
    """The real command: train with every training flag, then apply the old policy and
    fine-tune it after a scenario, from the saved model."""
    out, model, curve, rrd = (tmp_path / n for n in ("r.json", "model", "curve.csv", "r.rrd"))
    result = _slpr("route", "--scene", SMALL, "--task", "free-short", "--method", "slpr",
                   "--episodes", "200", "--seed", "1", "--set", "ppo.num_envs=16",
                   "--save-model", str(model), "--training-csv", str(curve), "--rrd", str(rrd),
                   "--out", str(out))
    assert result.returncode == 0, result.stderr
    route = json.loads(out.read_text())
    assert route["success"] and route["method"] == "slpr" and route["metrics"]["raw_length"]
    assert "best clean" in result.stderr and "200/200" in result.stderr  # the progress bar
    assert len(curve.read_text().splitlines()) == 201
    assert (model / "model.pt").is_file() and json.loads((model / "model.json").read_text())[
        "config"]["ppo"]["num_envs"] == 16
    assert rrd.stat().st_size > 0
    tuned = tmp_path / "tuned.json"
    result = _slpr("route", "--scene", SMALL, "--task", "free-short", "--method", "slpr",
                   "--scenario", "blocked", "--from-model", str(model), "--episodes", "50",
                   "--config", os.path.join(os.path.dirname(SMALL), "..", "slpr-paper.yaml"),
                   "--out", str(tuned))
    route = json.loads(tuned.read_text())
    assert route["scenario"] == "blocked" and route["method"] == "slpr", result.stderr
    assert "50/50" in result.stderr


def test_pretrain_then_route_with_the_engine_model(tmp_path):
    """The real commands: a small pretrain writes an engine model; a route uses it; a scene
    with other rules refuses it in one line."""
    model = tmp_path / "engine"
    result = _slpr("pretrain", "--scene", SMALL, "--out", str(model), "--budget-min", "0.05",
                   timeout=300)
    assert result.returncode == 0, result.stderr
    assert "held-out random tasks solved" in result.stdout and "episodes, clean" in result.stderr
    assert json.loads((model / "engine.json").read_text())["signature"]["scene"] == "test-small"
    out = tmp_path / "r.json"
    result = _slpr("route", "--scene", SMALL, "--task", "free-short", "--method", "slpr",
                   "--engine-model", str(model), "--out", str(out), timeout=300)
    assert result.returncode == 0, result.stderr
    route = json.loads(out.read_text())
    assert route["success"] and route["method"] == "slpr" and route["metrics"]["time_s"] > 0
    other = tmp_path / "other.yaml"
    other.write_text(open(SMALL).read().replace("diameters: 0.5}", "diameters: 1.0}"))
    result = _slpr("route", "--scene", str(other), "--task", "free-short", "--method", "slpr",
                   "--engine-model", str(model), timeout=300)
    assert result.returncode == 2 and "the rules differ" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1

    # --tables-only: the tables written again, a file of another key (an older code's) gone
    (tables,) = {path.parent for path in (model / "tables").glob("table-*.npz")}
    current = sorted(tables.glob("table-*.npz"))
    stale = tables / ("table-19.0mm-" + "0" * 64 + ".npz")
    stale.write_bytes(current[0].read_bytes())
    for path in current:
        path.unlink()
    result = _slpr("pretrain", "--scene", SMALL, "--out", str(model), "--tables-only", timeout=120)
    assert result.returncode == 0 and "(1 table)" in result.stdout, result.stderr
    assert not stale.exists() and [p.name for p in tables.glob("table-*.npz")] == [p.name for p in current]
    refused = _slpr("pretrain", "--scene", str(other), "--out", str(model), "--tables-only", timeout=120)
    assert refused.returncode == 2 and "the rules differ" in refused.stderr


@pytest.mark.parametrize("argv, needle", [
    (["--method", "slpr", "--engine-model", "{tmp}", "--episodes", "5"], "leave out --from-model"),
    (["--method", "slpr", "--from-model", "{tmp}"], "--save-model"),
    (["--method", "slpr", "--set", "ppo.gama=1"], "unknown key 'gama'"),
    (["--method", "slpr", "--set", "ppo.num_envs"], "--set expects KEY=VALUE"),
    (["--method", "slpr", "--config", "{tmp}/none.yaml"], "none.yaml"),
    (["--method", "bent", "--episodes", "5"], "does not take these settings"),
])
def test_training_flag_errors_are_one_line(tmp_path, capsys, argv, needle):
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main(["route", "--scene", SMALL, "--task", "free-short", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_demo_defaults_to_the_repository_scene():
    from slpr_planner.cli import build_parser

    args = build_parser().parse_args(["demo", "--tasks", "pipe-1", "pipe-2"])
    assert os.path.isfile(args.scene) and args.scene.endswith("engine-default.yaml")
    assert (args.out, args.tasks, args.episodes, args.finetune_episodes) == (
        "results/demo", ["pipe-1", "pipe-2"], 0, 100)
