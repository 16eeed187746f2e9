"""The planner's fallback method: a task its own method cannot route is routed by another, and
the route names the method that made it (routing_service, no ROS)."""
from pathlib import Path

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.error_codes import ErrorCode
from slpr_planner.routing_service import RoutingService

SMALL = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"


def _service(**options) -> tuple[RoutingService, object]:
    scene = load_scene(SMALL)
    return RoutingService(EngineEnvironment.from_scene(scene), method="straight", **options), scene


def test_a_goal_its_method_cannot_route_is_routed_by_the_fallback():
    plain, scene = _service()
    blocked = plain.route(scene.task("around-block"))  # the straight line runs through the block
    assert not blocked.success and blocked.code == ErrorCode.RULE_VIOLATED
    service, _ = _service(fallback_method="bent")
    route = service.route(scene.task("around-block"))
    assert route.success and route.method == "bent", route.message
    assert service.methods["around-block"] == "bent"


def test_the_layout_falls_back_per_task_and_keeps_the_method_that_routes():
    service, scene = _service(fallback_method="bent")
    tasks = [scene.task("free-short"), scene.task("around-block")]
    result = service.route_layout(tasks)
    assert result.routes["free-short"].success and result.routes["free-short"].method == "straight"
    assert result.routes["around-block"].success and result.routes["around-block"].method == "bent"


def test_when_the_fallback_fails_too_the_task_keeps_no_route():
    service, scene = _service(fallback_method="bent")
    route = service.route(scene.task("walled-in"))  # its target port sits in a sealed cage
    assert not route.success and route.method == "bent" and route.code == ErrorCode.NO_VALID_ROUTE
    assert "walled-in" not in service.routes
