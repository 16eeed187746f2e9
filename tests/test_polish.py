"""Route polishing: the batched objective and its gradient, the validity gate, the counted budget."""
import time
from dataclasses import replace

import numpy as np
import pytest
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner import polish
from slpr_planner.evaluation import judged_route
from slpr_planner.exact_check import axis_clearance
from slpr_planner.polish import (RESCUE_SHORTFALL_MM, PolishResult, _Polisher, polish_route, rescue_route,
                                 shortfall, tighten_route)
from slpr_planner.ports import route_curve
from slpr_planner.rl.config import EnvConfig, PolishConfig


@pytest.fixture(scope="module")
def environment(repo):
    return EngineEnvironment.from_scene(load_scene(repo / "configs/scenes/test-small.yaml"))


@pytest.fixture(scope="module")
def task(environment):
    return environment.scene.task("around-block")


def detour(k: int, side: float, rng: np.random.Generator) -> np.ndarray:
    """k free points (mm) round the block of test-small beside it (x = side), jittered."""
    z = np.linspace(90.0, 310.0, k)
    points = np.column_stack([np.full(k, side), np.full(k, 355.0), z])
    return points + rng.normal(0.0, 6.0, points.shape)


def judge(environment, task, points, weights=None):
    straight = environment.manufacturing(task).port_straight_mm
    return judged_route(environment, task, route_curve(task, points, weights, straight_mm=straight),
                        "test")


def test_batched_objective_matches_each_shape_and_its_gradient(environment, task):
    polisher = _Polisher(environment, task, PolishConfig(), EnvConfig(), "test")
    batch = polisher.batch(5)
    rng = np.random.default_rng(0)
    shapes = np.stack([batch.pack(detour(5, side, rng), rng.uniform(0.7, 1.4, 5))
                       for side in (95.0, -95.0, 0.0)])  # the last one runs through the block
    together = batch.evaluate(shapes, gradient=True)
    for i, x in enumerate(shapes):
        alone = batch.evaluate(x[None])
        assert alone.value[0] == pytest.approx(together.value[i])
        curve = polisher.curve(*batch.unpack(x))
        assert together.length[i] == pytest.approx(curve.length(), rel=1e-4)
    assert together.violations[2] > 0 and not together.violations[:2].any()
    # the smooth part's gradient (length + bend penalty) against central differences
    x = shapes[0]
    smooth = lambda xs: (lambda e: e.length + PolishConfig().bend_penalty * e.excess)(batch.evaluate(xs))
    h, eye = 1e-6, np.eye(len(x))
    numeric = (smooth(x + h * eye) - smooth(x - h * eye)) / (2 * h)
    np.testing.assert_allclose(together.gradient[0], numeric, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_polished_route_is_valid_and_no_longer_than_a_valid_start(environment, task, seed):
    rng = np.random.default_rng(seed)
    points = detour(6, 100.0 if seed % 2 else -100.0, rng)
    start = judge(environment, task, points)
    assert start.success, start.message
    result = polish_route(environment, task, points, config=PolishConfig(budget_ms=200.0))
    assert result.route.success, result.route.message
    assert judge(environment, task, result.free_points, result.free_weights).success
    assert result.route.metrics.length <= start.metrics.length + 1e-6
    assert result.improved and len(result.free_points) < 6  # shorter, and fewer bends


def test_a_polish_that_must_beat_a_route_judges_only_what_could(environment, task):
    """shorter_than: the same polish; judged when shorter, an unjudged failure when nothing is."""
    points = detour(6, 100.0, np.random.default_rng(0))
    counted = PolishConfig(budget_ms=60_000.0, max_evaluations=400)
    alone = polish_route(environment, task, points, config=counted).route
    assert alone.success
    beaten = polish_route(environment, task, points, config=counted, shorter_than=alone.metrics.length + 1.0).route
    assert beaten.success and abs(beaten.metrics.length - alone.metrics.length) < 1.0
    unbeaten = polish_route(environment, task, points, config=counted, shorter_than=alone.metrics.length / 2).route
    assert not unbeaten.success and unbeaten.metrics is None and "not judged" in unbeaten.message


def test_a_polish_that_must_beat_a_route_judges_no_failure_in_full(environment, task, monkeypatch):
    """shorter_than, with a zigzag start the descent cannot change (its three shapes and the start
    itself shorter than the route to beat, all breaking the bend rule): turned down by their shape,
    and the failure is not judged in full either, since it can only lose."""
    judged = []
    monkeypatch.setattr(polish, "_descend", lambda batch, clock, x0, deadline, max_evaluations: (x0, -np.inf))
    monkeypatch.setattr(polish, "judged_route", lambda *a, **k: judged.append(a[2]) or judged_route(*a, **k))
    start = detour(5, 100.0, np.random.default_rng(3))
    start[1::2, 0] -= 120.0
    config = PolishConfig(budget_ms=200.0, drop_points=False)
    result = polish_route(environment, task, start, config=config, shorter_than=10_000.0).route
    assert not result.success and result.metrics is None and "bend-radius" in result.message
    assert judged == []


def test_the_gate_rejects_a_search_result_that_breaks_the_rules(environment, task, monkeypatch):
    # a search that ends in the block every time: the exact check turns it down, and what comes
    # back is valid (the start, or the search pulled back towards it far enough to clear the block)
    def through_the_block(batch, clock, x0, deadline, max_evaluations):
        points, weights = batch.unpack(x0)
        points = points.copy()
        points[:, 0] = 0.0
        return batch.pack(points, weights), 0.0

    monkeypatch.setattr(polish, "_descend", through_the_block)
    points = detour(5, 100.0, np.random.default_rng(3))
    result = polish_route(environment, task, points, config=PolishConfig(budget_ms=200.0))
    assert result.route.success, result.route.message
    assert np.all(result.free_points[:, 0] > 40.0)  # beside the block, not through it
    assert judge(environment, task, result.free_points, result.free_weights).success


def test_shapes_that_break_the_bend_rule_are_screened_and_only_the_result_is_judged(environment, task,
                                                                                     monkeypatch):
    """A zigzag start that the descent cannot change: every shape the gate sees (three, and the
    start) is turned down by its shape (`validity.check_shape`) without a judgement, and only
    the failure returned is judged in full, with every rule it breaks."""
    def stuck(batch, clock, x0, deadline, max_evaluations):
        return x0, -np.inf

    judged = []
    monkeypatch.setattr(polish, "_descend", stuck)
    monkeypatch.setattr(polish, "judged_route", lambda *a, **k: judged.append(a[2]) or judged_route(*a, **k))
    start = detour(5, 100.0, np.random.default_rng(3))
    start[1::2, 0] -= 120.0  # a zigzag itself
    result = polish_route(environment, task, start, config=PolishConfig(budget_ms=200.0, drop_points=False))
    assert not result.route.success and "bend-radius" in result.route.metrics.failed_rules
    assert len(judged) == 1 and judged[0] is result.route.curve
    full = judged_route(environment, task, result.route.curve, "slpr")
    assert result.route.violations == full.violations and result.route.message == full.message


@pytest.mark.parametrize("seed", [0, 1])
def test_tightening_takes_a_polished_route_from_the_tables_bound_to_the_true_gap(environment, task, seed):
    """The polish stops where the table's conservative zone round the block begins (20-30 mm of
    wall clearance); against the table's estimated zones the route comes within a few mm of the
    5 mm gap, and the exact check passes it. Budgets long enough that the evaluations bound the
    search."""
    config = PolishConfig(budget_ms=1e5, tighten_ms=1e5)
    polished = polish_route(environment, task, detour(6, 100.0 if seed else -100.0, np.random.default_rng(seed)),
                            config=config).route
    tightened = tighten_route(environment, task, polished, config)

    def block_clearance(route):
        samples = route.curve.sample_by_arc_length(1.0)
        return axis_clearance(environment, samples, task.diameter).per_surface["obstacle block"]

    assert polished.success and tightened.success, tightened.message
    assert judge(environment, task, *_free(tightened)).success
    assert tightened.metrics.length < polished.metrics.length - 10.0
    assert block_clearance(polished) > 20.0 and 5.0 <= block_clearance(tightened) < 12.0


def test_a_tightened_route_that_breaks_a_rule_is_not_taken(environment, task, monkeypatch):
    def through_the_block(batch, clock, x0, deadline, max_evaluations):
        points, weights = batch.unpack(x0)
        return batch.pack(np.where([True, False, False], 0.0, points), weights), 0.0

    config = PolishConfig(budget_ms=1e5)
    polished = polish_route(environment, task, detour(5, 100.0, np.random.default_rng(3)), config=config).route
    monkeypatch.setattr(polish, "_descend", through_the_block)
    assert tighten_route(environment, task, polished, config) is polished
    assert tighten_route(environment, task, polished, replace(config, tighten_ms=0.0)) is polished


def test_a_failed_polish_a_few_mm_short_of_the_gap_is_rescued_past_the_tables_bounds(environment, task):
    """A route pushed towards the block until it breaks the 5 mm gap by a few mm (as a polish
    stopped by the table's bounds beside a neighbour leaves it) descends valid against the
    estimated zones; one pushed in deeper than RESCUE_SHORTFALL_MM is not tried."""
    config = PolishConfig(budget_ms=1e5, tighten_ms=1e5)
    tightened = tighten_route(environment, task, polish_route(
        environment, task, detour(6, 100.0, np.random.default_rng(0)), config=config).route, config)
    points, weights = _free(tightened)

    def pushed(mm: float) -> PolishResult:
        closer = points - np.array([mm, 0.0, 0.0])  # the block is at x = 0, the detour at x = 100
        route = judge(environment, task, closer, weights)
        return PolishResult(route, closer, weights, route.metrics.length, False, 0)

    near, deep = pushed(8.0), pushed(30.0)
    assert not near.route.success and 0.0 < shortfall(near.route) <= RESCUE_SHORTFALL_MM, near.route.message
    rescued = rescue_route(environment, task, near, config)
    assert rescued is not None and rescued.success, near.route.message
    assert judge(environment, task, *_free(rescued)).success
    assert shortfall(deep.route) > RESCUE_SHORTFALL_MM and rescue_route(environment, task, deep, config) is None


def test_the_budget_is_counted_in_work_so_a_slower_machine_gives_the_same_route(environment, task,
                                                                                monkeypatch):
    """The same start polished on a machine four times slower (each evaluation delayed) comes
    out the same route after the same evaluations: a budget in wall time made routes differ run
    to run with the machine's load."""
    points = detour(8, -100.0, np.random.default_rng(5))  # far from done in 60 ms
    config = PolishConfig(budget_ms=60.0)
    fast = polish_route(environment, task, points, config=config)
    evaluate = polish.RouteBatch.evaluate

    def slow(batch, x, gradient=False):
        started = time.perf_counter()
        result = evaluate(batch, x, gradient)
        time.sleep(3.0 * (time.perf_counter() - started))
        return result

    monkeypatch.setattr(polish.RouteBatch, "evaluate", slow)
    slowed = polish_route(environment, task, points, config=config)
    assert slowed.evaluations == fast.evaluations
    np.testing.assert_array_equal(slowed.free_points, fast.free_points)
    assert slowed.route.metrics.length == fast.route.metrics.length


def _free(route):
    return route.curve.control_points[4:-4], route.curve.weights[4:-4]


def test_the_budget_bounds_the_polish(environment, task):
    """A start far from done in 200 ms (of counted work) is still polished valid, and the budget,
    not the evaluation cap or convergence, ends it: ten times the budget evaluates more."""
    points = detour(12, -100.0, np.random.default_rng(4))  # many points: far from done in 200 ms
    result = polish_route(environment, task, points, config=PolishConfig(budget_ms=200.0))
    longer = polish_route(environment, task, points, config=PolishConfig(budget_ms=2000.0))
    assert result.route.success, result.route.message
    assert result.evaluations < longer.evaluations


def test_polishing_off_judges_the_start_as_it_is(environment, task):
    points = detour(4, 100.0, np.random.default_rng(5))
    result = polish_route(environment, task, points, config=PolishConfig(enabled=False))
    assert not result.improved and result.evaluations == 0
    assert result.route.metrics.length == pytest.approx(judge(environment, task, points).metrics.length)


def test_ranking_puts_first_the_start_that_polishes_shorter_not_the_shorter_one(environment, task):
    """Round the block beside it (a jittered, longer start) or squeezed over it under the nacelle (a
    shorter start that breaks the table): the polish makes the first one the shorter route, and
    the successive halving on the polish objective says so before polishing either in full.
    The two polish to within a few mm of each other, so the budgets here are ones no machine
    spends: the evaluation counts bound every descent, and the outcome is the same everywhere."""
    counted = PolishConfig(budget_ms=60_000.0, screen_ms=60_000.0, max_evaluations=400)
    rng = np.random.default_rng(0)
    z = np.linspace(90.0, 310.0, 6)
    beside = np.column_stack([np.full(6, 100.0), np.full(6, 355.0), z]) + rng.normal(0.0, 12.0, (6, 3)) * [1, 0.3, 1]
    over = np.column_stack([np.zeros(6), np.full(6, 431.0), z])
    raw = {name: route_curve(task, points, straight_mm=environment.manufacturing(task).port_straight_mm).length()
           for name, points in (("beside", beside), ("over", over))}
    assert raw["over"] < raw["beside"]
    polished = {name: polish_route(environment, task, points, config=counted).route
                for name, points in (("beside", beside), ("over", over))}
    assert polished["beside"].success and polished["beside"].metrics.length < polished["over"].metrics.length

    # the ranking alone: a start's shortcut is a start of its own (the next test)
    ranked = polish.rank_starts(environment, task, [(over, None), (beside, None)],
                                replace(counted, shortcuts=0))
    assert [start.raw_length_mm for start in ranked] == pytest.approx([raw["beside"], raw["over"]])
    first = polish_route(environment, task, ranked[0].free_points, ranked[0].free_weights,
                         raw_length_mm=ranked[0].raw_length_mm, config=counted).route
    assert first.success and first.metrics.raw_length == pytest.approx(raw["beside"])
    assert first.metrics.length < polished["over"].metrics.length
    kept = polish.rank_starts(environment, task, [(over, None), (beside, None)], PolishConfig(screen_ms=0.0))
    assert [start.raw_length_mm for start in kept] == pytest.approx([raw["over"], raw["beside"]])
    np.testing.assert_allclose(kept[0].free_points, over)  # no screening: the starts as given


def test_a_start_that_loops_back_is_screened_with_the_loop_cut_out(environment, task):
    """A detour beside the block that overshoots past the target and turns back (the way an engine
    policy's arrivals may come in): no descent leaves that local minimum, a cut of the loop's
    control points does. The cut shape is better by the objective, breaks the table no more, and
    the screening ranks it before the start it came from (whose raw length it reports)."""
    rng = np.random.default_rng(0)
    beside = detour(6, 100.0, rng)
    loop = np.array([[160.0, 355.0, 420.0], [230.0, 355.0, 460.0], [260.0, 355.0, 380.0], [180.0, 355.0, 320.0]])
    looped = np.vstack([beside[:5], loop, beside[5:]])
    config = PolishConfig(screen_ms=100.0)
    polisher = _Polisher(environment, task, config, EnvConfig(), "test")
    x = polisher.batch(len(looped)).pack(looped, np.ones(len(looped)))
    cut, none = polish._shortcuts(polisher, [x, polisher.batch(1).pack(beside[:1], np.ones(1))])
    assert none is None  # one free point: nothing to cut
    k = len(cut) // 4
    assert k < len(looped)
    before, after = polisher.batch(len(looped)).evaluate(x[None]), polisher.batch(k).evaluate(cut[None])
    assert after.value[0] < before.value[0] and after.violations[0] <= before.violations[0]
    assert after.length[0] < 0.8 * before.length[0]
    off = _Polisher(environment, task, PolishConfig(shortcuts=0), EnvConfig(), "test")
    assert polish._shortcuts(off, [x]) == [None]

    ranked = polish.rank_starts(environment, task, [(looped, None)], config)
    raw = polisher.curve(looped, np.ones(len(looped))).length()
    assert len(ranked) == 2 and len(ranked[0].free_points) < len(looped)
    assert [start.raw_length_mm for start in ranked] == pytest.approx([raw, raw])



def test_a_valid_start_that_the_screening_breaks_still_gives_a_valid_route(repo, tmp_path):
    """On test-small with a 2 D bend rule and no bend penalty, the screening's descent pulls a
    valid detour round the block tighter than the rule, and its polish cannot mend it; the planner
    then polishes the start as it was given, whose gate falls back to it."""
    import yaml

    from slpr_planner.planners.slpr import SlprPlanner
    from slpr_planner.rl.agent import Candidate, TrainingCurve, TrainResult

    data = yaml.safe_load((repo / "configs/scenes/test-small.yaml").read_text())
    for rule in data["rules"]:
        if rule.get("kind") == "bend-radius":
            rule["diameters"] = 2.0
    (tmp_path / "strict.yaml").write_text(yaml.safe_dump(data))
    environment = EngineEnvironment.from_scene(load_scene(tmp_path / "strict.yaml"))
    task = environment.scene.task("around-block")
    wide = np.column_stack([np.full(5, 130.0), np.full(5, 360.0), np.linspace(100.0, 300.0, 5)])
    # its evaluations bound it, not the clock; a few hundred leave it a wide detour that the screening
    # cuts short (polished for 3000 it came out 447 mm on one machine of ours, with no shortcut
    # left to screen, and the screened start was the start itself)
    start = polish_route(environment, task, wide, None,
                         PolishConfig(budget_ms=60_000.0, max_evaluations=300, drop_points=False))
    assert start.route.success, start.route.message
    planner = SlprPlanner(overrides={"polish.bend_penalty": 0.0, "polish.screen_ms": 1000.0})
    config = planner.config
    [screened, *_] = polish.rank_starts(environment, task, [(start.free_points, start.free_weights)],
                                        config.polish, config.env)
    broken = polish_route(environment, task, screened.free_points, screened.free_weights, config.polish, config.env)
    assert not broken.route.success and "bend-radius" in broken.route.metrics.failed_rules
    result = TrainResult(None, None, None, None, [Candidate(start.route.metrics.length, start.free_points,
                                                            start.free_weights, 0)],
                         TrainingCurve(), None, 0, 0, 0.0, 0.0)
    with planner._geometric_starts(task, environment) as geometric:
        route = planner._finish(result, task, environment, lambda: False, geometric, required=False)
    assert route is not None and route.success, route and route.message
