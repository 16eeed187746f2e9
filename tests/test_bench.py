"""`slpr bench` on the small scene: rows, tables, plots, recordings; crashes and user errors."""
import csv

import pytest
from matplotlib.image import imread
from rerun.chunk import RrdReader
from slpr_env_server.scene import load_scene

from slpr_planner.bench.runner import BenchRow, BenchSettings, run_bench
from slpr_planner.cli import main
from slpr_planner.planners import base

METHODS = ["straight", "bent", "ompl-bitstar", "slpr"]
TASK, SCENARIO = "around-block", "moved-block"


@pytest.fixture(scope="module")
def scene_path(repo):
    return repo / "configs" / "scenes" / "test-small.yaml"


@pytest.fixture(scope="module")
def bench(scene_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    code = main(["bench", "--scene", str(scene_path), "--methods", *METHODS, "--tasks", TASK,
                 "--scenarios", SCENARIO, "--budget-s", "1", "--episodes", "600",
                 "--out", str(out)])
    assert code == 0
    return out


def _rows(out):
    with open(out / "results.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def _entities(path) -> set[str]:
    return {str(chunk.entity_path) for chunk in RrdReader(str(path)).stream()}


def test_results_have_a_row_per_run_with_every_column(bench):
    rows = _rows(bench)
    assert list(rows[0]) == BenchRow.columns()
    main_rows = {r["method"]: r for r in rows if r["variant"] == "main"}
    assert sorted(main_rows) == sorted(METHODS)
    scenario = sorted(r["method"] for r in rows if r["scenario"] == SCENARIO)
    assert scenario == ["slpr-fine-tuned", "slpr-old-policy", "slpr-retrained"]
    straight = main_rows["straight"]  # the straight line runs through the block
    assert straight["success"] == "False" and "clearance (obstacle block)" in straight["message"]
    assert main_rows["bent"]["success"] == "True"
    assert main_rows["ompl-bitstar"]["budget"] == "1 s"
    assert main_rows["slpr"]["budget"] == "600 episodes"
    for row in rows:
        if row["success"] == "True":  # no valid route undercuts the lower bound
            assert float(row["length_ratio"]) >= 1.0 - 1e-9
            assert float(row["lower_bound_mm"]) > 0


def test_report_has_the_papers_tables(bench):
    report = (bench / "report.md").read_text()
    for heading in ("Table 3 style", "Fig. 11 style", "Table 2 style", "Table 4 / Fig. 13 style"):
        assert f"## {heading}" in report
    assert "| ompl-bitstar | 1 s |" in report and "| slpr | 600 episodes |" in report
    assert "| slpr-fine-tuned | 100 episodes |" in report
    assert "| slpr-old-policy | 0 episodes |" in report
    assert "--budget-s 1 --episodes 600" in report  # the command that repeats it


def test_plots_are_images(bench):
    for name in ("methods.png", "per_task.png", f"scenario-{SCENARIO}.png"):
        image = imread(bench / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100


def test_recordings_hold_every_methods_route(bench):
    entities = _entities(bench / "bench.rrd")
    for method in METHODS:
        assert f"/routes/{TASK}/{method}/tube" in entities
    assert "/engine/obstacles/block" in entities
    changed = _entities(bench / f"scenario-{SCENARIO}.rrd")
    assert f"/routes/{TASK}/slpr-retrained/tube" in changed
    assert (bench / "models" / TASK / "seed-0").is_dir()
    assert (bench / "curves" / SCENARIO / TASK / "slpr-fine-tuned-seed0.csv").is_file()


class _Exploding:
    """A method with a bug: raises something that is not a RoutingError."""

    name = "exploding"

    def __init__(self, seed: int = 0) -> None:
        pass

    def create_plan(self, task, environment, *, cancel_checker=lambda: False, progress=None):
        raise RuntimeError("boom")


def test_a_crashing_method_is_a_failed_row(scene_path, tmp_path, monkeypatch):
    monkeypatch.setitem(base._FACTORIES, "exploding", _Exploding)
    scene = load_scene(scene_path)
    settings = BenchSettings.resolve(scene, methods=["exploding", "straight"],
                                     tasks=["free-short"], scenarios=[])
    result = run_bench(scene, settings, tmp_path, show_progress=False)
    crashed, straight = result.rows
    assert not crashed.success and crashed.message == "crashed: RuntimeError: boom"
    assert straight.success
    assert "boom" in (tmp_path / "errors.log").read_text()


def test_quick_mode_defaults(scene_path):
    settings = BenchSettings.resolve(load_scene(scene_path), quick=True)
    assert (settings.seeds, settings.budget_s, settings.episodes) == (1, 3.0, 300)
    assert settings.tasks == ("free-short", "around-block", "walled-in")
    assert settings.scenarios == ("blocked", "moved-block")
    assert settings.methods[0] == "slpr"


@pytest.mark.parametrize("argv, message", [
    (["--methods", "nope"], "--methods: unknown nope"),
    (["--tasks", "free-short", "--scenarios", SCENARIO], "add it to --tasks"),
    (["--seeds", "0"], "--seeds must be at least 1"),
])
def test_user_errors_exit_2(scene_path, tmp_path, capsys, argv, message):
    code = main(["bench", "--scene", str(scene_path), "--out", str(tmp_path), *argv])
    assert code == 2
    assert message in capsys.readouterr().err
