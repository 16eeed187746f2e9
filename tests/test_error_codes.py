"""Every failure of the shared planner skeleton carries a code from the one table (no message parsing)."""
from __future__ import annotations

from pathlib import Path

import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.error_codes import ErrorCode
from slpr_planner.planners import get_planner, run_planner
from slpr_planner.route import Route, RouteFileError

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"


@pytest.fixture(scope="module")
def environment() -> EngineEnvironment:
    return EngineEnvironment.from_scene(load_scene(SCENE))


def test_codes_of_the_skeleton_and_the_judgement(environment, tmp_path):
    task = environment.scene.task("around-block")
    ok = run_planner(get_planner("bent"), task, environment)
    assert ok.success and ok.code == ErrorCode.NONE and ok.metrics.time_s > 0.0

    # The straight route through the block is judged invalid by rule: RULE_VIOLATED, rules named.
    straight = run_planner(get_planner("straight"), task, environment)
    assert straight.code == ErrorCode.RULE_VIOLATED and straight.metrics.failed_rules

    # A port inside the block: the runner's port check fails it before any search.
    moved = task.model_copy(update={"target": task.target.model_copy(update={"point": (0.0, 360.0, 200.0)})})
    blocked = run_planner(get_planner("bent"), moved, environment)
    assert blocked.code in (ErrorCode.TARGET_INVALID, ErrorCode.START_INVALID) and blocked.curve is None

    cancelled = run_planner(get_planner("bent"), task, environment, cancel_checker=lambda: True)
    assert not cancelled.success and cancelled.code == ErrorCode.CANCELLED
    # The runner's own deadline reaches any method as a cancel and fails the route as TIMED_OUT.
    late = run_planner(get_planner("bent"), task, environment, budget_s=1e-9)
    assert not late.success and late.code == ErrorCode.TIMED_OUT

    timed = run_planner(get_planner("bsrrt", budget_s=0.01, seed=0), environment.scene.task("walled-in"),
                        environment)
    assert timed.code in (ErrorCode.TIMED_OUT, ErrorCode.START_INVALID, ErrorCode.TARGET_INVALID)

    # The route JSON carries the name and reads it back; an unknown name is refused.
    cancelled.to_json(tmp_path / "r.json")
    assert Route.from_json(tmp_path / "r.json").code == ErrorCode.CANCELLED
    (tmp_path / "bad.json").write_text((tmp_path / "r.json").read_text().replace("CANCELLED", "OOPS"))
    with pytest.raises(RouteFileError, match="error_code"):
        Route.from_json(tmp_path / "bad.json")
