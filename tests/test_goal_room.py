"""A goal that the planner's own pipes block: they are ripped up and routed around it, as in a
layout (routing_service.RoutingService.route, layout.make_room; no ROS; configs/scenes/test-layout.yaml)."""
from pathlib import Path

import pytest
from scipy.spatial import cKDTree

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.pipes import pipe_id
from slpr_env_server.scene import load_scene
from slpr_planner.error_codes import ErrorCode
from slpr_planner.routing_service import RoutingService
from slpr_planner.validity import check_route

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"
PIPE_GAP_MM = 5.0


def _routed(service: RoutingService, task):
    route = service.route(task)
    if route.success:
        service.hold_pipe(task.id)  # what the node does before sending the pipe to the env_server
    return route


def test_a_goal_blocked_by_an_own_pipe_moves_it_and_every_route_stays_valid():
    scene = load_scene(SCENES / "test-layout.yaml")
    service = RoutingService(EngineEnvironment.from_scene(scene), method="bent")
    axial = _routed(service, scene.task("axial"))
    assert axial.success and axial.metrics.length == pytest.approx(740.0, abs=0.5)  # straight along the engine
    steps, sent = [], []

    def step(report):  # as the node does: before each plan, what the mirror holds goes to the env_server
        steps.append(report)
        if report.route is None:
            sent.append((report.task, report.stage, [(u.operation, u.pipe_id) for u in service.pipe_updates()]))

    route = service.route(scene.task("short-stub"), layout_progress=step)
    assert route.success, route.message
    # the goal's pipe reaches the env_server before axial is re-routed round it (else the state that
    # answers drops it from the mirror, and axial is re-routed through it)
    assert ("ADD", pipe_id("short-stub")) in next(updates for task, stage, updates in sent if stage == "re-route")
    assert route.metrics.length == pytest.approx(140.0, abs=0.5)  # its straight line, where axial was
    moved = service.routes["axial"]
    assert moved is not axial and moved.success and moved.metrics.length > 740.5  # around it now
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [
        ("short-stub", "probe"), ("axial", "re-route")]  # the probe's straight line is taken
    # the goal's planning time is every plan it made, axial's re-route included, not the probe's alone
    plans = [s.route.metrics.time_s for s in steps if s.route is not None]
    assert route.metrics.time_s >= sum(plans) > max(plans)
    service.hold_pipe("short-stub")
    environment = service.environment
    assert sorted(environment.pipe_ids()) == [pipe_id("axial"), pipe_id("short-stub")]
    for task_id in ("axial", "short-stub"):  # each judged again against the other's registered pipe
        with environment.lifted([pipe_id(task_id)]):
            assert check_route(environment, scene.task(task_id), service.routes[task_id].curve).valid
    a = moved.curve.sample_by_arc_length(0.5)
    b = route.curve.sample_by_arc_length(0.5)
    assert cKDTree(a).query(b)[0].min() - 0.5 * (moved.diameter + route.diameter) >= PIPE_GAP_MM


def test_with_move_pipes_for_goals_off_the_blocked_goal_fails_and_nothing_moves():
    scene = load_scene(SCENES / "test-layout.yaml")
    service = RoutingService(EngineEnvironment.from_scene(scene), method="bent", move_pipes_for_goals=False)
    axial = _routed(service, scene.task("axial"))
    route = service.route(scene.task("short-stub"))
    assert not route.success and "pipe:axial" in route.message
    assert service.routes["axial"] is axial and service.environment.pipe_ids() == [pipe_id("axial")]


def test_a_goal_that_no_pipe_blocks_fails_as_before_and_moves_nothing():
    scene = load_scene(SCENES / "test-small.yaml")
    service = RoutingService(EngineEnvironment.from_scene(scene), method="bent")
    free = _routed(service, scene.task("free-short"))
    assert free.success
    route = service.route(scene.task("walled-in"))  # its target port sits in a sealed cage
    assert not route.success and route.code in (ErrorCode.NO_VALID_ROUTE, ErrorCode.TARGET_INVALID)
    assert service.routes["free-short"] is free and "walled-in" not in service.routes
    assert service.environment.pipe_ids() == [pipe_id("free-short")]


def test_when_moving_the_pipes_cannot_route_them_all_every_route_stays_as_it_was(tmp_path):
    """Two straight pipes that cross: the goal's route takes the other's room and the other then
    has none, so both take back what they had, on disk too."""
    scene = load_scene(SCENES / "test-layout.yaml")
    service = RoutingService(EngineEnvironment.from_scene(scene), method="straight", model_dir=tmp_path)
    axial = _routed(service, scene.task("axial"))
    centreline = service.environment.pipe(pipe_id("axial")).centerline.copy()
    route = service.route(scene.task("crossing"))
    assert not route.success and route.code == ErrorCode.RULE_VIOLATED and "pipe:axial" in route.message
    kept = service.routes["axial"]
    assert kept.success and kept.metrics.length == pytest.approx(axial.metrics.length)
    assert service.environment.pipe_ids() == [pipe_id("axial")]
    assert (service.environment.pipe(pipe_id("axial")).centerline == centreline).all()
    assert "crossing" not in service.routes and service.store.load("crossing") is None
    assert service.store.load("axial").metrics.length == pytest.approx(axial.metrics.length)


@pytest.fixture(scope="module")
def layout_model(tmp_path_factory):
    """A small engine model of test-layout.yaml (14 s of pretraining)."""
    from slpr_planner.rl.pretrain import PretrainConfig, pretrain

    environment = EngineEnvironment.from_scene(load_scene(SCENES / "test-layout.yaml"))
    settings = PretrainConfig(budget_s=14.0, pool_per_diameter=300, heldout_per_diameter=8, heldout_rollouts=16,
                              eval_every_s=8.0)
    return pretrain(environment, settings=settings, seed=0).save(tmp_path_factory.mktemp("layout-model"), environment)


def test_with_an_engine_model_a_blocked_goal_moves_the_pipe_by_the_search_alone(layout_model):
    """Through the engine model's search: short-stub's port straight runs beside axial, axial is
    moved round it by the search alone (no fine-tune, no training) and grows by less than the
    early move's bound (the same outcome as the last-resort move here: the port check refuses the
    goal before any search, so both take the same steps; test_layout checks the quick-only rule)."""
    from slpr_planner.routing_service import EARLY_ROOM_MAX_ADDED

    scene = load_scene(SCENES / "test-layout.yaml")
    service = RoutingService(EngineEnvironment.from_scene(scene), method="slpr",
                             method_options={"slpr": {"engine_model": str(layout_model)}})
    axial = _routed(service, scene.task("axial"))
    assert axial.success and axial.metrics.length == pytest.approx(740.0, abs=0.5)
    steps, messages = [], []
    route = service.route(scene.task("short-stub"), layout_progress=steps.append,
                          progress=lambda message, fraction: messages.append(message))
    assert route.success and route.metrics.length == pytest.approx(140.0, abs=0.5), route.message
    assert [(s.task, s.stage) for s in steps if s.route is not None] == [
        ("short-stub", "probe"), ("axial", "re-route")]  # the probe's straight line is taken
    assert not [m for m in messages if "fine-tun" in m or "training" in m]  # the slow chain never ran
    moved = service.routes["axial"]
    assert 740.5 < moved.metrics.length <= (1.0 + EARLY_ROOM_MAX_ADDED) * axial.metrics.length
    service.hold_pipe("short-stub")
    with service.environment.lifted([pipe_id("axial")]):
        assert check_route(service.environment, scene.task("axial"), moved.curve).valid


@pytest.mark.parametrize("early_move", ["fails", "grows"])
def test_a_failed_early_move_is_followed_by_the_full_move_a_grown_one_by_the_slow_chain(layout_model, monkeypatch,
                                                                                        early_move):
    """fails: axial's quick re-route round short-stub finds nothing (as in a congested engine), so
    own pipes are known to block the goal: the move with full plans comes next (axial's re-route
    planned in full) and routes it, and the goal's own slow chain never runs. grows: the early
    move's bound set to no growth, so the move round short-stub is refused for axial's growth;
    the goal's wider search goes first for GROWN_CHAIN_S (another way may need no move), then
    the refused move is made as it was planned."""
    from slpr_planner import routing_service
    from slpr_planner.route import Route

    scene = load_scene(SCENES / "test-layout.yaml")
    service = RoutingService(EngineEnvironment.from_scene(scene), method="slpr",
                             method_options={"slpr": {"engine_model": str(layout_model)}})
    axial = _routed(service, scene.task("axial"))
    steps, own_plans = [], []
    report = lambda message, fraction: None
    plan = service._plan

    def recorded(task, method, **options):  # the goal's own plans get its progress; a layout's do not
        if options.get("progress") is report:
            own_plans.append((task.id, options.get("quick", False), options.get("budget_s"),
                              options.get("searched", False)))
        if early_move == "fails" and task.id == "axial" and options.get("quick"):
            return Route(task="axial", method=method, scene=scene.name, diameter=task.diameter, success=False,
                         message="NoValidRouteFound: nothing quick", error_code="NO_VALID_ROUTE")
        return plan(task, method, **options)

    monkeypatch.setattr(service, "_plan", recorded)
    if early_move == "grows":
        monkeypatch.setattr(routing_service, "EARLY_ROOM_MAX_ADDED", 0.0)
    route = service.route(scene.task("short-stub"), layout_progress=steps.append, progress=report)
    assert route.success and route.metrics.length == pytest.approx(140.0, abs=0.5), route.message
    stages = [(s.task, s.stage) for s in steps if s.route is not None]
    rip_up = [("short-stub", "probe"), ("axial", "re-route")]  # the probe's straight line is taken
    if early_move == "fails":
        # the early move (axial's quick plans, its probe among them, fail), then the full move,
        # which takes the goal's probe from the early one (the same obstacles and straights)
        assert stages[:2] == rip_up and stages.count(("short-stub", "probe")) == 1
        assert stages[-1] == ("axial", "full")
        assert own_plans == [("short-stub", True, None, False)]  # its quick plan alone: no slow chain
    else:
        assert stages == rip_up  # the refused move is made as it was planned, not planned again
        # the wider search alone, for GROWN_CHAIN_S (a move is known to work), then the move: a quick
        # plan that does not repeat the quick plan's search (searched: it found nothing here)
        assert own_plans == [("short-stub", True, None, False),
                             ("short-stub", True, routing_service.GROWN_CHAIN_S, True)]
        assert service.routes["axial"] is next(s.route for s in steps if s.stage == "re-route" and s.route is not None)
        assert pipe_id("axial") in service.environment.pipe_ids()
    assert service.routes["axial"].metrics.length > axial.metrics.length
    assert check_route(service.environment, scene.task("short-stub"), route.curve).valid


def test_a_plan_told_its_search_found_nothing_starts_at_the_wider_search(layout_model, monkeypatch):
    """searched=True (what the service passes when the goal's quick plan, the same search, failed
    on this environment): the plan's first search is the wider one (WIDER_SEARCH times the
    rollouts), not the quick plan's again."""
    from slpr_planner.layout import PlannerRouter, route_layout
    from slpr_planner.planners import get_planner, run_planner
    from slpr_planner.planners.slpr import WIDER_SEARCH
    from slpr_planner.rl.engine_routing import EnginePolicy

    scene = load_scene(SCENES / "test-layout.yaml")
    environment = EngineEnvironment.from_scene(scene)
    assert route_layout(environment, PlannerRouter("bent"), tasks=[scene.task("axial")]).success
    searches = []
    search = EnginePolicy.search_route

    def counted(self, environment, task, rollouts, *args, **kwargs):
        searches.append(rollouts)
        return search(self, environment, task, rollouts, *args, **kwargs)

    monkeypatch.setattr(EnginePolicy, "search_route", counted)
    firsts = {}
    for searched in (False, True):
        searches.clear()
        planner = get_planner("slpr", engine_model=str(layout_model), searched=searched, rollouts=64,
                              finetune_episodes=20, episodes=20)
        run_planner(planner, scene.task("crossing"), environment)  # round axial's pipe
        firsts[searched] = searches[0]
    assert firsts == {False: 64, True: WIDER_SEARCH * 64}
    # searched and fallbacks off (a move refused for growth waits for this alone): the wider
    # search, and no fine-tune whatever it finds (over-block's straight line runs through the block)
    axial = scene.task("axial")
    over = axial.model_copy(update={"id": "over-block",
                                    "start": axial.start.model_copy(update={"point": (0.0, 390.0, 150.0)}),
                                    "target": axial.target.model_copy(update={"point": (0.0, 390.0, 450.0)})})
    tunes = []
    monkeypatch.setattr(EnginePolicy, "finetune_route", lambda *args, **kwargs: tunes.append(1))
    searches.clear()
    run_planner(get_planner("slpr", engine_model=str(layout_model), searched=True, fallbacks=False, rollouts=64),
                over, environment)
    assert searches == [WIDER_SEARCH * 64] and tunes == []
