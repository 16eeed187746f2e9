"""The slpr_msgs contract and the ROS plumbing, exercised between real processes over DDS."""
from __future__ import annotations

import json
import os

import pytest
from geometry_msgs.msg import Point
from rclpy.action import ActionClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from shape_msgs.msg import Mesh, MeshTriangle

from ros_support import peer, process, ros_node, spin_until


def test_every_interface_imports_with_its_constants_and_fields():
    from slpr_msgs.action import RoutePipe
    from slpr_msgs.msg import (EnvironmentEvent, Obstacle, ObstacleUpdate, PipeRoute, PipeTask,
                               PotentialTable, Port)

    assert (Obstacle.MESH, Obstacle.PRIMITIVE) == (1, 2)
    assert (ObstacleUpdate.ADD, ObstacleUpdate.MODIFY, ObstacleUpdate.REMOVE) == (1, 2, 3)
    assert ObstacleUpdate().operation == 0, "an unset operation must be 0 so it can be rejected"
    assert Obstacle().geometry == 0
    assert set(Port.get_fields_and_field_types()) == {"position", "direction"}
    assert set(PipeTask.get_fields_and_field_types()) == {"id", "diameter", "start", "target"}
    assert {"version", "changed_ids", "accepted", "message"} <= set(
        EnvironmentEvent.get_fields_and_field_types())
    assert {"version", "z_min", "rho_min", "cell_size", "shape", "data"} <= set(
        PotentialTable.get_fields_and_field_types())
    route_fields = PipeRoute.get_fields_and_field_types()
    assert route_fields["path"] == "nav_msgs/Path"
    for name in ("task_id", "success", "message", "degree", "knots", "control_points", "weights",
                 "length", "violation_points", "mean_potential", "min_bend_radius",
                 "environment_version"):
        assert name in route_fields, name
    assert set(RoutePipe.Goal.get_fields_and_field_types()) == {"task", "method", "episodes", "fresh_start"}
    assert set(RoutePipe.Feedback.get_fields_and_field_types()) == {
        "episode", "total_episodes", "best_return", "best_length"}
    assert set(RoutePipe.Result.get_fields_and_field_types()) == {"route", "error_code", "error_msg"}
    assert route_fields["error_code"] == "uint16"


def test_error_code_constants_are_the_planners_table():
    """Every ErrorCode is a constant of PipeRoute and of the RoutePipe result, with the same value,
    and every typed routing error maps to one of them."""
    from slpr_msgs.action import RoutePipe
    from slpr_msgs.msg import PipeRoute

    from slpr_planner import error_codes
    from slpr_planner.error_codes import ErrorCode

    for code in ErrorCode:
        assert getattr(PipeRoute, code.name) == code.value, code.name
        assert getattr(RoutePipe.Result, code.name) == code.value, code.name
    typed = [c for c in vars(error_codes).values() if isinstance(c, type) and issubclass(c, Exception)]
    assert len(typed) >= 10 and all(isinstance(c.code, ErrorCode) for c in typed)
    assert error_codes.code_of_exception(KeyError("x")) == ErrorCode.INTERNAL
    assert error_codes.code_of_exception(error_codes.GoalOccupied("x")) == ErrorCode.TARGET_INVALID


def test_obstacle_update_crosses_process_boundary():
    from slpr_msgs.msg import Obstacle, ObstacleUpdate

    update = ObstacleUpdate(operation=ObstacleUpdate.ADD)
    update.header.frame_id = "engine"
    update.obstacle.id = "bracket"
    update.obstacle.geometry = Obstacle.MESH
    update.obstacle.mesh = Mesh(
        vertices=[Point(x=0.5, y=0.0, z=0.1), Point(x=0.6, y=0.0, z=0.1), Point(x=0.5, y=0.1, z=0.2)],
        triangles=[MeshTriangle(vertex_indices=[0, 1, 2])])
    with process(peer("obstacle_listener.py")) as listener, ros_node("publisher") as (node, ex):
        assert listener.wait_for_line("ready", 30.0)
        pub = node.create_publisher(ObstacleUpdate, "/slpr/obstacle_updates", 10)
        assert spin_until(ex, lambda: listener.poll() is not None, 30.0,
                          on_tick=lambda: pub.publish(update))
        out = listener.output().strip().splitlines()
    assert listener.returncode == 0, out
    got = json.loads(out[-1])
    assert got["operation"] == ObstacleUpdate.ADD and got["id"] == "bracket"
    assert got["geometry"] == Obstacle.MESH and got["frame_id"] == "engine"
    assert got["vertices"][2] == pytest.approx([0.5, 0.1, 0.2])
    assert got["triangles"] == [[0, 1, 2]]


def test_route_pipe_action_with_feedback_between_processes():
    from slpr_msgs.action import RoutePipe

    with process(peer("route_pipe_server.py")) as server, ros_node("client") as (node, ex):
        assert server.wait_for_line("ready", 30.0)
        client = ActionClient(node, RoutePipe, "/slpr/route_pipe")
        assert client.wait_for_server(timeout_sec=20.0)
        goal = RoutePipe.Goal(method="slpr", episodes=4)
        goal.task.id = "pipe-1"
        goal.task.diameter = 0.019
        goal.task.start.position = Point(x=0.45, y=0.0, z=0.1)
        goal.task.target.position = Point(x=0.0, y=0.45, z=0.9)
        feedback: list[int] = []
        send = client.send_goal_async(goal, feedback_callback=lambda f: feedback.append(f.feedback.episode))
        assert spin_until(ex, send.done, 20.0)
        handle = send.result()
        assert handle.accepted
        result = handle.get_result_async()
        assert spin_until(ex, result.done, 20.0)
    route = result.result().result.route
    assert route.task_id == "pipe-1" and route.success and route.method == "slpr"
    assert route.path.poses[-1].pose.position.y == pytest.approx(0.45)
    assert feedback and feedback[-1] == 4 and feedback == sorted(feedback)


def test_latched_potential_table_reaches_a_late_subscriber():
    from slpr_msgs.msg import PotentialTable

    with process(peer("table_latcher.py")) as latcher:
        assert latcher.wait_for_line("published", 30.0)
        with ros_node("late_subscriber") as (node, ex):
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
            got: list[PotentialTable] = []
            node.create_subscription(PotentialTable, "/slpr/potential_table", got.append, qos)
            assert spin_until(ex, lambda: bool(got), 20.0)
    assert got[0].version == 7 and list(got[0].shape) == [2, 3, 4]
    assert list(got[0].data)[-1] == pytest.approx(23.0)


@pytest.mark.parametrize("package, executable", [("slpr_env_server", "env_server"),
                                                 ("slpr_planner", "planner")])
def test_ament_index_finds_node_executables_like_ros2_run(package, executable):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    prefix = get_package_prefix(package)
    path = os.path.join(prefix, "lib", package, executable)
    assert os.path.isfile(path) and os.access(path, os.X_OK), path
    assert os.path.isfile(os.path.join(get_package_share_directory(package), "package.xml"))
    with open(os.path.realpath(path)) as script:
        assert f"{package}.node" in script.read()


def test_a_late_subscriber_keeps_each_tasks_newest_route_whatever_the_arrival_order():
    """A subscriber that joins after two planners published receives each planner's latched history
    one publisher after the other: planner B's old route of a task can arrive after planner A's new
    one (CI: a two-planner layout never settled in the test's eyes). The newest is by environment
    version, then stamp."""
    from slpr_msgs.msg import PipeRoute

    from slpr_planner.demo import DemoClient

    def route(version: int, sec: int, method: str) -> PipeRoute:
        msg = PipeRoute(task_id="axial", method=method, environment_version=version)
        msg.header.stamp.sec = sec
        return msg

    client = DemoClient()
    try:
        for msg in (route(5, 20, "taken-over"), route(4, 19, "re-route"), route(0, 10, "first")):
            client._on_route(msg)
        assert client.routes["axial"].method == "taken-over"
        client._on_route(route(5, 21, "republished"))  # the same version, published later
        assert client.routes["axial"].method == "republished"
    finally:
        client.close()


def test_the_shipped_discovery_profile_loads_and_a_users_own_is_kept(tmp_path):
    """Fast DDS parses the nodes' participant profile (an element it does not know is an
    XMLPARSER error on stderr, and the participant falls back to its defaults), and
    use_discovery_profile leaves a profile the user set alone."""
    import subprocess
    import sys

    from slpr_env_server.discovery import PROFILE, PROFILE_VARIABLE

    script = ("import os, rclpy; from slpr_env_server.discovery import use_discovery_profile; "
              "use_discovery_profile(); rclpy.init(); node = rclpy.create_node('profile_probe'); "
              f"print(os.environ[{PROFILE_VARIABLE!r}]); node.destroy_node(); rclpy.shutdown()")
    env = {k: v for k, v in os.environ.items() if k not in (PROFILE_VARIABLE, "RMW_IMPLEMENTATION")}
    shipped = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    output = shipped.stdout + shipped.stderr  # Fast DDS logs its errors on stdout
    assert shipped.returncode == 0, output
    assert shipped.stdout.splitlines()[-1] == str(PROFILE) and "XMLPARSER" not in output, output
    broken = tmp_path / "broken.xml"
    broken.write_text(PROFILE.read_text().replace("<count>10</count>", "<count>ten</count>"))
    own = subprocess.run([sys.executable, "-c", script], env=env | {PROFILE_VARIABLE: str(broken)},
                         capture_output=True, text=True, timeout=60)
    # the user's profile is the one read (and this one refused)
    assert own.stdout.splitlines()[-1] == str(broken) and "XMLPARSER" in own.stdout + own.stderr
