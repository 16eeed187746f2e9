"""Layout routing: every pipe an obstacle for the next, the routing order, rip-up and re-route,
conflicts named, re-checking after a change, and `slpr layout` (configs/scenes/test-layout.yaml)."""
import json
from dataclasses import dataclass, replace

import numpy as np
import pytest
import yaml
from scipy.spatial import cKDTree

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import LEAD_IN_RADII, PortStraights, own_ids, pipe_id, straights_id
from slpr_env_server.scene import ObstacleSpec, load_scene
from slpr_planner.cli import main
from slpr_planner.layout import (CENTRELINE_STEP_MM, CLEARANCE_STEP_MM, Conflict, LayoutError, PipePair,
                                 PlannerRouter, default_order, make_room, pipe_gap, recheck_layout, route_layout,
                                 routing_order, straight_tasks)
from slpr_planner.ports import route_curve, straight_tube
from slpr_planner.validity import check_route

PIPE_GAP_MM = 5.0  # the scene's pipe-spacing rule


@pytest.fixture(scope="module")
def scene(repo):
    return load_scene(repo / "configs" / "scenes" / "test-layout.yaml")


@pytest.fixture(scope="module")
def small_scene(repo):
    return load_scene(repo / "configs" / "scenes" / "test-small.yaml")


def wall_gap(first, second) -> float:
    """Wall-to-wall distance (mm) of two routes, measured here on 0.5 mm centreline samples."""
    a, b = first.curve.sample_by_arc_length(0.5), second.curve.sample_by_arc_length(0.5)
    return float(cKDTree(b).query(a)[0].min() - 0.5 * (first.diameter + second.diameter))


def tasks_of(scene, *ids):
    return [scene.task(task_id) for task_id in ids]


def test_the_second_pipe_goes_around_the_first(scene):
    environment = EngineEnvironment.from_scene(scene)
    axial, crossing = tasks_of(scene, "axial", "crossing")
    straight = route_curve(crossing).sample_by_arc_length(0.5)
    on_axial = route_curve(axial).sample_by_arc_length(0.5)
    assert cKDTree(on_axial).query(straight)[0].min() < 19.0  # its straight line cuts the first
    result = route_layout(environment, PlannerRouter("bent"), tasks=[axial, crossing])
    assert result.order == ["axial", "crossing"] and result.success
    first, second = result.routes["axial"], result.routes["crossing"]
    assert first.success and second.success
    assert second.metrics.length > 400.5  # not its straight port-to-port line
    assert wall_gap(first, second) >= PIPE_GAP_MM
    assert result.closest_pair.clearance == pytest.approx(wall_gap(first, second), abs=1.0)
    assert sorted(environment.pipe_ids()) == [pipe_id("axial"), pipe_id("crossing")]
    too_close = replace(result, closest_pair=PipePair("axial", "crossing", PIPE_GAP_MM - 1.0))
    assert not too_close.success  # the layout's own measure of the gap also decides


def test_an_ompl_layout_keeps_the_gap_too(scene):
    environment = EngineEnvironment.from_scene(scene)
    result = route_layout(environment, PlannerRouter("ompl-bitstar", {"budget_s": 1.0, "seed": 1}),
                          tasks=tasks_of(scene, "axial", "crossing"))
    assert result.success, [v.message for v in result.verdicts]
    assert wall_gap(result.routes["axial"], result.routes["crossing"]) >= PIPE_GAP_MM


def test_default_order_is_larger_diameter_then_longer_distance(repo):
    default = load_scene(repo / "configs" / "scenes" / "engine-default.yaml")
    order = default_order(default.tasks)
    diameters = [default.task(t).diameter for t in order]
    assert diameters == sorted(diameters, reverse=True) and diameters[0] > diameters[-1]
    for a, b in zip(order, order[1:]):
        ta, tb = default.task(a), default.task(b)
        if ta.diameter == tb.diameter:
            da = np.linalg.norm(np.subtract(ta.target.point, ta.start.point))
            db = np.linalg.norm(np.subtract(tb.target.point, tb.start.point))
            assert da >= db


def test_an_explicit_order_goes_first_and_decides_who_goes_around(scene):
    assert routing_order(scene.tasks, ["short-stub"]) == ["short-stub", "axial", "crossing"]
    with pytest.raises(LayoutError, match="nope"):
        routing_order(scene.tasks, ["nope"])
    with pytest.raises(LayoutError, match="twice"):
        routing_order(scene.tasks, ["axial", "axial"])
    environment = EngineEnvironment.from_scene(scene)
    result = route_layout(environment, PlannerRouter("bent"),
                          tasks=tasks_of(scene, "axial", "crossing"), order=["crossing"])
    assert result.order == ["crossing", "axial"] and result.success
    assert result.routes["crossing"].metrics.length == pytest.approx(400.0, abs=0.5)
    assert result.routes["axial"].metrics.length > 740.5  # now the first one goes around
    assert wall_gap(result.routes["axial"], result.routes["crossing"]) >= PIPE_GAP_MM


def test_a_fresh_layout_routes_the_tasks_with_a_valid_straight_tube_first(repo, tmp_path):
    """A box on axial's line: crossing and short-stub still have their straight tubes, so they go
    before axial (the default order's first, the longest) and keep them; axial must go round."""
    data = yaml.safe_load((repo / "configs" / "scenes" / "test-layout.yaml").read_text())
    data["obstacles"].append({"id": "on-axial", "box": {"center": [390.0, 0.0, 150.0], "size": [30.0, 30.0, 30.0]}})
    path = tmp_path / "blocked-axial.yaml"
    path.write_text(yaml.safe_dump(data))
    blocked = load_scene(path)
    environment = EngineEnvironment.from_scene(blocked)
    assert default_order(blocked.tasks) == ["axial", "crossing", "short-stub"]
    assert straight_tasks(environment, blocked.tasks) == ["crossing", "short-stub"]
    result = route_layout(environment, PlannerRouter("bent"))
    assert result.order == ["crossing", "short-stub", "axial"]
    assert result.routes["crossing"].metrics.length == pytest.approx(400.0, abs=0.5)
    assert result.routes["short-stub"].metrics.length == pytest.approx(140.0, abs=0.5)
    attempts = {verdict.task: verdict.attempts for verdict in result.verdicts}
    assert attempts["crossing"] == attempts["short-stub"] == 1


def test_reserved_port_straights_send_the_first_pipe_around_a_later_tasks_straights(scene):
    """axial's straight line runs 10 mm from short-stub's port straights: reserved from the start,
    they make axial go round them at once (short-stub, now a straight task, goes first), so no
    pipe is ripped up and every task is planned once."""
    environment = EngineEnvironment.from_scene(scene)
    steps = []
    result = route_layout(environment, PlannerRouter("bent"), tasks=tasks_of(scene, "axial", "short-stub"),
                          progress=steps.append)
    assert result.success and result.rounds == 0 and result.order == ["short-stub", "axial"]
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [("short-stub", "layout"), ("axial", "layout")]
    assert result.routes["short-stub"].metrics.length == pytest.approx(140.0, abs=0.5)
    assert wall_gap(result.routes["axial"], result.routes["short-stub"]) >= PIPE_GAP_MM
    assert sorted(environment.reserved_tasks()) == ["axial", "short-stub"]


def test_a_reservation_holds_the_lead_in_beyond_the_straight(scene):
    """The room a route needs to turn off its straight is reserved too: a pipe across crossing's
    start axis past the straight's end but within LEAD_IN_RADII bend radii of it clashes; one
    just beyond does not."""
    environment = EngineEnvironment.from_scene(scene)
    crossing, = tasks_of(scene, "crossing")
    rules = environment.manufacturing(crossing)
    environment.reserve_port_straights([crossing])
    reserved, = environment.reserved_straights()
    port, direction = np.array(crossing.start.point), np.array(crossing.start.direction, float)
    reach = rules.port_straight_mm + LEAD_IN_RADII * rules.min_bend_radius_mm
    np.testing.assert_allclose(reserved.centerline[1], port + reach * direction)

    def clearance_at(along_mm: float) -> float:
        """Wall clearance of a 19 mm pipe crossing the axis (along z) along_mm from the port."""
        across = port + along_mm * direction + np.outer(np.linspace(-50.0, 50.0, 101), [0.0, 0.0, 1.0])
        return float(reserved.distance(across).min()) - 19.0 / 2

    gap = pipe_gap(environment)
    assert clearance_at(rules.port_straight_mm + 40.0) < gap  # in the lead-in: 21 mm clear of the straight alone
    assert clearance_at(reach + 19.0 + gap + 1.0) > gap


def test_a_route_across_another_tasks_reserved_straights_breaks_the_pipes_rule(scene):
    """The reservation is an EC of the `pipes` rules for every task but its own, in the table and
    in the exact check alike."""
    environment = EngineEnvironment.from_scene(scene)
    axial, stub = tasks_of(scene, "axial", "short-stub")
    line = straight_tube(axial, environment)
    assert check_route(environment, axial, line).valid
    table = environment.table(axial.diameter)
    free = int(table.repulsive.sum())
    assert environment.reserve_port_straights([axial, stub]) == [straights_id("axial"), straights_id("short-stub")]
    assert environment.reserve_port_straights([stub]) == []  # reserved once
    assert table.repulsive.sum() > free and environment.pipe_ids() == []
    verdict = check_route(environment, axial, line)
    assert not verdict.valid and {v.detail for v in verdict.violations} == {straights_id("short-stub")}
    assert verdict.closest_pipe is None  # a reservation is no routed pipe
    assert check_route(environment, stub, straight_tube(stub, environment)).valid  # its own are no obstacle
    with environment.lifted(own_ids("short-stub")):
        assert check_route(environment, axial, line).valid
    environment.release_port_straights(["axial", "short-stub"])
    assert environment.reserved_tasks() == [] and int(table.repulsive.sum()) == free


def test_a_blocking_pipe_is_ripped_up_and_routed_around_the_blocked_one(scene):
    """The conflict here is a port straight (axial's line across short-stub's), which a layout's
    reservation avoids (above): without it, the rip-up moves axial. short-stub takes its probe
    route (planned with axial lifted) instead of being planned again."""
    tasks = tasks_of(scene, "axial", "short-stub")
    steps = []
    result = route_layout(EngineEnvironment.from_scene(scene), PlannerRouter("bent"),
                          tasks=tasks, progress=steps.append, reserve_straights=False)
    assert result.success and result.rounds == 1 and not result.conflicts
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [
        ("axial", "layout"), ("short-stub", "layout"), ("short-stub", "probe"), ("axial", "re-route")]
    assert all(s.total == 2 for s in steps)
    assert result.routes["short-stub"].metrics.length == pytest.approx(140.0, abs=0.5)
    assert wall_gap(result.routes["axial"], result.routes["short-stub"]) >= PIPE_GAP_MM

    without = route_layout(EngineEnvironment.from_scene(scene), PlannerRouter("bent"),
                           tasks=tasks, max_rounds=0, reserve_straights=False)
    assert not without.success and without.rounds == 0
    assert [(c.task, c.blocking) for c in without.conflicts] == [("short-stub", ["axial"])]
    assert "axial" in without.conflicts[0].message


@dataclass
class StraightThenBent:
    """A router with a quick try, as the engine model's is: the straight line quickly, in full the
    bent planner (which goes around what the straight line cannot)."""

    method: str = "straight-then-bent"
    quick_try: bool = True

    def __call__(self, task, environment, *, quick=False):
        return PlannerRouter("straight" if quick else "bent")(task, environment)


def test_pipes_in_a_quick_trys_way_are_ripped_up_before_any_full_plan(scene):
    steps = []
    result = route_layout(EngineEnvironment.from_scene(scene), StraightThenBent(),
                          tasks=tasks_of(scene, "axial", "short-stub"), progress=steps.append,
                          reserve_straights=False)  # the conflict is a port straight, as above
    assert result.success and result.rounds == 1
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [
        ("axial", "layout"), ("short-stub", "layout"),
        ("short-stub", "probe"),  # its straight line with axial lifted, taken as it holds once axial is
        ("axial", "re-route"), ("axial", "probe"), ("axial", "full")]  # axial goes around it in full
    assert result.routes["short-stub"].metrics.length == pytest.approx(140.0, abs=0.5)
    assert result.routes["axial"].metrics.length > 740.5
    assert wall_gap(result.routes["axial"], result.routes["short-stub"]) >= PIPE_GAP_MM


def test_a_quick_try_that_pipes_do_not_block_takes_its_probe_or_is_a_conflict(small_scene):
    steps = []
    result = route_layout(EngineEnvironment.from_scene(small_scene), StraightThenBent(),
                          tasks=[small_scene.task("around-block"), small_scene.task("walled-in")],
                          progress=steps.append)
    planned = {task: [(s.stage, s.route) for s in steps if s.task == task and s.route is not None]
               for task in ("around-block", "walled-in")}
    # around-block: the straight line hits the block, so does the quick probe; the full probe goes
    # around it and, with no pipe near, is the route (no second full plan)
    assert [stage for stage, _ in planned["around-block"]] == ["layout", "probe", "probe"]
    full_probe = planned["around-block"][-1][1]
    assert full_probe.success and result.routes["around-block"].success
    assert result.routes["around-block"].metrics.length == pytest.approx(full_probe.metrics.length)
    # walled-in: its full probe failed too: obstacles alone block it, and nothing more is tried
    assert [stage for stage, _ in planned["walled-in"]] == ["layout", "probe", "probe"]
    assert [(c.task, c.blocking) for c in result.conflicts] == [("walled-in", [])]
    assert "even without the other pipes" in result.conflicts[0].message


def test_a_task_rip_up_cannot_help_is_planned_in_full_at_the_end(scene):
    steps = []
    result = route_layout(EngineEnvironment.from_scene(scene), StraightThenBent(),
                          tasks=tasks_of(scene, "axial", "crossing"), max_rounds=0, progress=steps.append)
    planned = [(s.task, s.stage) for s in steps if s.route is not None]
    assert planned[-1] == ("crossing", "full") and result.rounds == 0
    assert result.success and result.routes["crossing"].metrics.length > 400.5  # bent, around axial


def test_pipes_that_cannot_both_exist_are_named_after_the_bounded_rounds(scene):
    """Two straight pipes that cross: each rip-up only swaps which one fails."""
    result = route_layout(EngineEnvironment.from_scene(scene), PlannerRouter("straight"),
                          tasks=tasks_of(scene, "axial", "crossing"), max_rounds=3)
    assert not result.success and result.rounds == 3
    (conflict,) = result.conflicts
    assert {conflict.task, *conflict.blocking} == {"axial", "crossing"}
    assert len(conflict.blocking) == 1


def test_a_task_with_no_route_even_alone_is_a_conflict_without_pipes(small_scene):
    environment = EngineEnvironment.from_scene(small_scene)
    result = route_layout(environment, PlannerRouter("bent"))
    assert not result.success and result.rounds == 0  # no pipe to rip up
    verdicts = {v.task: v for v in result.verdicts}
    assert not verdicts["walled-in"].success
    assert verdicts["free-short"].success and verdicts["around-block"].success
    assert result.conflicts == [Conflict("walled-in", [], result.conflicts[0].message)]
    assert "even without the other pipes" in result.conflicts[0].message
    assert pipe_id("walled-in") not in environment.pipe_ids()


def layout_with_change(scene, lug: dict):
    """The axial + crossing layout (crossing goes around axial), then a box added."""
    environment = EngineEnvironment.from_scene(scene)
    tasks = tasks_of(scene, "axial", "crossing")
    before = route_layout(environment, PlannerRouter("bent"), tasks=tasks)
    assert before.success and before.routes["crossing"].metrics.length > 400.5
    environment.add_obstacle(ObstacleSpec.model_validate({"id": "lug", "box": lug}))
    after = recheck_layout(environment, PlannerRouter("bent"), before.routes, tasks=tasks)
    return environment, before, after


def test_a_pipe_invalid_after_a_change_is_rerouted_around_its_neighbour(scene):
    lug = {"center": [390.0, 0.0, 200.0], "size": [20.0, 40.0, 20.0]}  # on axial's straight line
    environment, before, after = layout_with_change(scene, lug)
    axial, crossing = after.routes["axial"], after.routes["crossing"]
    assert before.routes["axial"] is not axial and axial.metrics.length > 740.5
    assert after.success and axial.success and crossing.success
    assert wall_gap(axial, crossing) >= PIPE_GAP_MM
    assert crossing.metrics.length <= before.routes["crossing"].metrics.length
    registered = environment.pipe(pipe_id("axial")).centerline
    assert np.allclose(registered, axial.curve.sample_by_arc_length(5.0))


def test_a_pipe_that_goes_away_frees_its_neighbour_to_get_shorter(scene):
    lug = {"center": [390.0, 0.0, 60.0], "size": [40.0, 40.0, 40.0]}  # over axial's start port
    environment, before, after = layout_with_change(scene, lug)
    assert [(c.task, c.blocking) for c in after.conflicts] == [("axial", [])]
    assert pipe_id("axial") not in environment.pipe_ids()
    crossing = after.routes["crossing"]
    assert crossing.success and crossing.metrics.length == pytest.approx(400.0, abs=0.5)


def test_cli_writes_every_route_and_the_layout(repo, tmp_path, capsys):
    out, rrd = tmp_path / "layout", tmp_path / "layout.rrd"
    code = main(["layout", "--scene", str(repo / "configs/scenes/test-layout.yaml"),
                 "--out", str(out), "--rrd", str(rrd)])
    assert code == 0
    layout = json.loads((out / "layout.json").read_text())
    assert layout["order"] == ["crossing", "short-stub", "axial"] and layout["success"]  # the straight ones first
    assert [v["task"] for v in layout["verdicts"]] == layout["order"]
    assert layout["closest_pair"]["clearance"] >= PIPE_GAP_MM and layout["rounds"] == 0
    for task in layout["order"]:
        route = json.loads((out / f"{task}.json").read_text())
        assert route["task"] == task and route["success"] and route["curve"] is not None
    assert rrd.stat().st_size > 0
    assert "closest pipes:" in capsys.readouterr().out


def test_cli_exits_1_on_a_conflict_and_2_on_a_bad_order(repo, tmp_path, capsys):
    scene = str(repo / "configs/scenes/test-small.yaml")
    assert main(["layout", "--scene", scene, "--out", str(tmp_path / "a")]) == 1
    layout = json.loads((tmp_path / "a" / "layout.json").read_text())
    assert [c["task"] for c in layout["conflicts"]] == ["walled-in"] and not layout["success"]
    assert not json.loads((tmp_path / "a" / "walled-in.json").read_text())["success"]
    assert main(["layout", "--scene", scene, "--out", str(tmp_path / "b"),
                 "--order", "nope"]) == 2
    assert "no task 'nope'" in capsys.readouterr().err


def test_making_room_with_quick_plans_only_never_plans_in_full(scene):
    """A goal's early move (make_room quick_only): axial, ripped up for short-stub, gets only its
    quick try (the straight line, which short-stub now blocks), so it fails and nothing is kept;
    allowed to plan in full, it goes round short-stub (bent) and the move succeeds."""
    axial, stub = tasks_of(scene, "axial", "short-stub")
    outcomes = {}
    for quick_only in (True, False):
        environment = EngineEnvironment.from_scene(scene)
        placed = route_layout(environment, PlannerRouter("bent"), tasks=[axial])
        failed = PlannerRouter("straight")(stub, environment)
        assert not failed.success
        result = make_room(environment, StraightThenBent(), stub, failed, held={"axial": axial},
                           routes=placed.routes, quick_only=quick_only)
        outcomes[quick_only] = (result.routes["short-stub"].success, result.routes["axial"].success)
    assert outcomes == {True: (True, False), False: (True, True)}


def test_a_goals_later_move_takes_its_probe_until_an_obstacle_changes(scene):
    """The quick-only move fails (axial's quick re-route is blocked); the full move after it, given
    the goal's probes, plans no probe of short-stub again and routes both. After an obstacle is
    added, the probe is planned again."""
    axial, stub = tasks_of(scene, "axial", "short-stub")
    environment = EngineEnvironment.from_scene(scene)
    placed = route_layout(environment, PlannerRouter("bent"), tasks=[axial])
    failed = PlannerRouter("straight")(stub, environment)
    probes, probed = {}, []

    def move(quick_only: bool):
        for task_id in ("axial", "short-stub"):  # as before the move (what the routing service puts back)
            if pipe_id(task_id) in environment.pipe_ids():
                environment.remove_pipe(pipe_id(task_id))
        environment.add_pipe(pipe_id("axial"), placed.routes["axial"].curve.sample_by_arc_length(5.0), axial.diameter)
        steps = []
        result = make_room(environment, StraightThenBent(), stub, failed, held={"axial": axial},
                           routes=placed.routes, quick_only=quick_only, progress=steps.append, probes=probes)
        probed.append(sum((s.task, s.stage) == ("short-stub", "probe") for s in steps if s.route is not None))
        return result.routes["short-stub"].success, result.routes["axial"].success

    assert move(quick_only=True) == (True, False) and set(probes) == {"short-stub"}
    early = probes["short-stub"][1]
    assert move(quick_only=False) == (True, True) and probes["short-stub"][1] is early
    environment.add_obstacle(ObstacleSpec.model_validate(
        {"id": "far", "box": {"center": [-390.0, 0.0, 200.0], "size": [10.0, 10.0, 10.0]}}))
    move(quick_only=False)
    assert probed == [1, 0, 1] and probes["short-stub"][1] is not early


def test_making_room_never_rips_up_the_goal_for_a_pipe_it_moved(scene):
    """crossing's straight line cuts axial's: axial is ripped up for it and its quick re-route (its
    straight line, with every pipe lifted a valid probe) is blocked by crossing alone. The quick-only
    move then fails at once; it used to rip crossing up for axial, swap them back and forth for
    three rounds and fail the same (new-9 and new-7 of the service benchmark, 4 s)."""
    axial, crossing = tasks_of(scene, "axial", "crossing")
    environment = EngineEnvironment.from_scene(scene)
    placed = route_layout(environment, PlannerRouter("straight"), tasks=[axial])
    failed = PlannerRouter("straight")(crossing, environment)
    assert not failed.success
    steps = []
    result = make_room(environment, StraightThenBent(), crossing, failed, held={"axial": axial},
                       routes=placed.routes, quick_only=True, progress=steps.append)
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [
        ("crossing", "probe"), ("axial", "re-route"), ("axial", "probe")]
    assert result.rounds == 1 and result.routes["crossing"].success and not result.routes["axial"].success


def _goal(scene, task_id, start, start_direction, target, target_direction):
    """A task that is not the scene's (as a goal's is), of short-stub's diameter."""
    stub = scene.task("short-stub")
    return stub.model_copy(update={
        "id": task_id, "start": stub.start.model_copy(update={"point": start, "direction": start_direction}),
        "target": stub.target.model_copy(update={"point": target, "direction": target_direction})})


def test_making_room_keeps_the_port_straights_of_goals_that_are_not_the_scenes(scene):
    """Goals' port straights are reserved nowhere (only the scene's are): without them held, the
    probe of `late` (pipes lifted) took the straight line through `held`'s start straight, `held`
    was ripped up and could not be routed again, and the rip-up swapped the two before it planned
    `late` in full (six plans; new-8 and new-7 of the service benchmark swapped for minutes). Held
    for the rip-up, the probe goes round them at once, `held` keeps its route, and the reservations
    are the environment's own again after."""
    held = _goal(scene, "held", (390.0, 10.0, 300.0), (0.0, 0.0, 1.0), (390.0, 10.0, 440.0), (0.0, 0.0, -1.0))
    late = _goal(scene, "late", (390.0, -200.0, 320.0), (0.0, 1.0, 0.0), (390.0, 200.0, 320.0), (0.0, -1.0, 0.0))
    environment = EngineEnvironment.from_scene(scene)
    first = PlannerRouter("bent")(held, environment)
    assert first.success and first.metrics.length == pytest.approx(140.0, abs=0.5)
    environment.add_pipe(pipe_id("held"), first.curve.sample_by_arc_length(CENTRELINE_STEP_MM), held.diameter)
    failed = PlannerRouter("straight")(late, environment)
    assert not failed.success and "pipe:held" in failed.message
    steps = []
    result = make_room(environment, StraightThenBent(), late, failed, held={"held": held},
                       routes={"held": first}, progress=steps.append)
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [("late", "probe"), ("late", "probe")]
    assert result.success and "held" not in result.routes  # judged again, never planned
    route = result.routes["late"]
    straights = PortStraights(held, environment.manufacturing(held).port_straight_mm)
    points = route.curve.sample_by_arc_length(CLEARANCE_STEP_MM)
    assert straights.distance(points).min() - late.diameter / 2 >= PIPE_GAP_MM
    assert wall_gap(first, route) >= PIPE_GAP_MM
    assert environment.reserved_tasks() == []


def test_a_blocker_that_still_holds_round_the_new_route_keeps_it(scene):
    """Both held pipes are within blocker reach of short-stub's probe (axial 10 mm off its axis,
    beside 30 mm): both are lifted, short-stub takes its probe's straight line, and only axial,
    which that line cuts, is planned again. beside keeps its route, judged again (11 mm clear)."""
    axial, stub = tasks_of(scene, "axial", "short-stub")
    beside = stub.model_copy(update={"id": "beside",
                                     "start": stub.start.model_copy(update={"point": (390.0, 40.0, 250.0)}),
                                     "target": stub.target.model_copy(update={"point": (390.0, 40.0, 500.0)})})
    environment = EngineEnvironment.from_scene(scene)
    placed = route_layout(environment, PlannerRouter("bent"), tasks=[axial, beside])
    assert placed.success
    before = environment.pipe(pipe_id("beside")).centerline.copy()
    failed = PlannerRouter("straight")(stub, environment)
    steps = []
    result = make_room(environment, StraightThenBent(), stub, failed, held={"axial": axial, "beside": beside},
                       routes=placed.routes, progress=steps.append)
    # axial's quick probe (the straight line, every pipe lifted) meets short-stub's port straight,
    # which make_room holds for the rip-up: its probe is planned in full (bent) too
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [
        ("short-stub", "probe"), ("axial", "re-route"), ("axial", "probe"), ("axial", "probe"), ("axial", "full")]
    assert result.order == ["axial", "short-stub"] and result.success
    assert result.routes["short-stub"].metrics.length == pytest.approx(140.0, abs=0.5)
    np.testing.assert_array_equal(environment.pipe(pipe_id("beside")).centerline, before)
    assert wall_gap(placed.routes["beside"], result.routes["short-stub"]) == pytest.approx(11.0, abs=0.5)
