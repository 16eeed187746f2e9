"""Conversions between slpr_msgs (metres, frame `engine`) and planner types (millimetres)."""

from __future__ import annotations

import numpy as np
import trimesh
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path as PathMsg
from pydantic import ValidationError
from slpr_msgs.msg import Obstacle, ObstacleSet, ObstacleUpdate, PipeRoute, PipeTask, Port, PotentialTable
from visualization_msgs.msg import Marker, MarkerArray

from slpr_env_server.errors import SceneError
from slpr_env_server.messages import pipe_to_msg, repulsive_sha256
from slpr_env_server.potential_table import PotentialTable as Table
from slpr_env_server.scene import TaskSpec, format_loc
from slpr_planner.route import Route

MM_PER_M = 1000.0
PATH_STEP_MM = 5.0
GRID_MATCH_MM = 1e-6  # grid origins and cell sizes equal up to m <-> mm round trips
# Potentials equal up to float32 rounding: a mirror may add the same fields in another order.
POTENTIAL_RTOL = 1e-5
POTENTIAL_ATOL = 1e-6


def stamp_ns(stamp) -> int:
    """A builtin_interfaces/Time in nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _xyz_mm(v) -> list[float]:
    return [v.x * MM_PER_M, v.y * MM_PER_M, v.z * MM_PER_M]


def task_from_msg(msg: PipeTask) -> TaskSpec:
    """A TaskSpec (mm) from a PipeTask (m); SceneError naming the field when it is unusable."""
    raw = {"id": msg.id, "diameter": msg.diameter * MM_PER_M,
           "start": {"point": _xyz_mm(msg.start.position), "direction": [msg.start.direction.x,
                                                                         msg.start.direction.y,
                                                                         msg.start.direction.z]},
           "target": {"point": _xyz_mm(msg.target.position), "direction": [msg.target.direction.x,
                                                                           msg.target.direction.y,
                                                                           msg.target.direction.z]}}
    if not msg.id.strip():
        raise SceneError("RoutePipe goal", "task.id", "must not be empty")
    try:
        return TaskSpec.model_validate(raw)
    except ValidationError as error:
        first = error.errors()[0]
        raise SceneError("RoutePipe goal", f"task.{format_loc(first['loc'])}",
                         first["msg"].removeprefix("Value error, ")) from None


def task_to_msg(task: TaskSpec) -> PipeTask:
    def port(spec) -> Port:
        p = Port()
        p.position.x, p.position.y, p.position.z = (float(c) / MM_PER_M for c in spec.point)
        p.direction.x, p.direction.y, p.direction.z = (float(c) for c in spec.direction)
        return p

    return PipeTask(id=task.id, diameter=task.diameter / MM_PER_M, start=port(task.start), target=port(task.target))


def obstacles_from_msg(msg: ObstacleSet) -> dict[str, tuple[trimesh.Trimesh, bool]]:
    """The set's obstacles as id -> (mesh in mm, attractive), in the env_server's order."""
    out = {}
    for obstacle in msg.obstacles:
        if obstacle.geometry == Obstacle.PIPE:
            continue
        vertices = np.array([[v.x, v.y, v.z] for v in obstacle.mesh.vertices], dtype=float) * MM_PER_M
        faces = np.array([list(t.vertex_indices) for t in obstacle.mesh.triangles], dtype=np.int64)
        out[obstacle.id] = (trimesh.Trimesh(vertices, faces, process=False), bool(obstacle.attractive))
    return out


def pipes_from_msg(msg: ObstacleSet) -> dict[str, tuple[np.ndarray, float]]:
    """The set's registered pipes as id -> (centreline (N,3) mm, outer diameter mm)."""
    return {o.id: (np.array([[p.x, p.y, p.z] for p in o.centerline], dtype=float) * MM_PER_M, o.diameter * MM_PER_M)
            for o in msg.obstacles if o.geometry == Obstacle.PIPE}


def table_cell_size_mm(msg: ObstacleSet) -> float | None:
    """The cell size (mm) the env_server builds its tables with; None = each table's pipe diameter."""
    return msg.cell_size * MM_PER_M if msg.cell_size > 0.0 else None


def table_mismatch(table: Table, msg: PotentialTable) -> str:
    """Empty when `msg` carries `table` (same grid, same repulsive cells, potentials equal to float32
    rounding), else a sentence saying what differs."""
    name = f"the {table.diameter:g} mm table"
    if tuple(table.shape) != tuple(int(n) for n in msg.shape):
        return f"{name} has shape {list(table.shape)} here, {list(msg.shape)} on the env_server"
    ours = np.array([table.diameter, table.z_min, table.rho_min, table.cell_size])
    theirs = np.array([msg.diameter, msg.z_min, msg.rho_min, msg.cell_size]) * MM_PER_M
    if not np.allclose(ours, theirs, rtol=0.0, atol=GRID_MATCH_MM):
        return (f"{name}'s grid (diameter, z_min, rho_min, cell size) is {ours.round(6).tolist()} mm here, "
                f"{theirs.round(6).tolist()} mm on the env_server")
    if msg.repulsive_sha256 and msg.repulsive_sha256 != repulsive_sha256(table):
        return f"{name}'s repulsive cells differ from the env_server's"
    data = np.asarray(msg.data, dtype=np.float32)
    ours_data = table.data.ravel()
    if data.shape != ours_data.shape or not np.allclose(ours_data, data, rtol=POTENTIAL_RTOL, atol=POTENTIAL_ATOL):
        worst = float(np.max(np.abs(ours_data - data))) if data.shape == ours_data.shape else float("nan")
        return f"{name}'s potentials differ from the env_server's (by up to {worst:.3g})"
    return ""


def pipe_update(operation: str, pipe_id: str, centerline_mm: np.ndarray | None, diameter_mm: float,
                frame_id: str, source: str = "") -> ObstacleUpdate:
    """The ObstacleUpdate that registers (ADD/MODIFY) or removes (REMOVE) a routed pipe at the env_server;
    source: the sending planner's node name (the layout queue's holder of the pipe's task)."""
    if operation == "REMOVE":
        update = ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id=pipe_id))
    else:
        update = ObstacleUpdate(operation=getattr(ObstacleUpdate, operation),
                                obstacle=pipe_to_msg(pipe_id, centerline_mm, diameter_mm))
    update.header.frame_id, update.source = frame_id, source
    return update


def _path_points(route: Route) -> list[Point]:
    """The centreline (m) every PATH_STEP_MM, none for a route without a curve."""
    if route.curve is None:
        return []
    return [Point(x=float(x), y=float(y), z=float(z))
            for x, y, z in route.curve.sample_by_arc_length(PATH_STEP_MM) / MM_PER_M]


def path_msg(route: Route, frame_id: str, stamp) -> PathMsg:
    path = PathMsg()
    path.header.frame_id, path.header.stamp = frame_id, stamp
    for point in _path_points(route):
        pose = PoseStamped()
        pose.header = path.header
        pose.pose.position = point
        pose.pose.orientation.w = 1.0
        path.poses.append(pose)
    return path


def route_recency(msg: PipeRoute) -> tuple[int, int, int]:
    """The order of a task's routes: the environment version it was checked against, then its stamp.
    Arrival order is not it: a subscriber that joins late receives each planner's latched history
    one publisher after the other, so an old route of one planner can arrive after the new route
    of another."""
    return int(msg.environment_version), int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)


def route_to_msg(route: Route, version: int, frame_id: str, stamp) -> PipeRoute:
    """A PipeRoute (m) for a route (mm), checked against environment `version`."""
    msg = PipeRoute(task_id=route.task, method=route.method, success=bool(route.success), message=route.message,
                    diameter=route.diameter / MM_PER_M, environment_version=int(version), error_code=int(route.code))
    msg.header.frame_id, msg.header.stamp = frame_id, stamp
    msg.path = path_msg(route, frame_id, stamp)
    if route.curve is not None:
        curve = route.curve
        msg.degree = int(curve.degree)
        msg.knots = [float(k) for k in curve.knots]
        msg.control_points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in curve.control_points / MM_PER_M]
        msg.weights = [float(w) for w in curve.weights]
    if route.metrics is not None:
        m = route.metrics
        msg.length = m.length / MM_PER_M
        msg.violation_points = int(m.violation_points)
        msg.mean_potential = float(m.mean_potential)
        msg.min_bend_radius = float(m.min_bend_radius) / MM_PER_M if np.isfinite(m.min_bend_radius) else float("inf")
        msg.min_clearance = float(m.min_clearance) / MM_PER_M
        msg.planning_time = float(m.time_s)
        msg.min_bend_radius_d = float(m.min_bend_radius) / route.diameter  # inf when straight
        msg.closest_pipe = m.closest_pipe or ""
        msg.closest_pipe_clearance = (float("nan") if m.closest_pipe_clearance is None
                                      else float(m.closest_pipe_clearance) / MM_PER_M)
        msg.failed_rules = [str(rule) for rule in m.failed_rules]
    else:
        msg.min_bend_radius_d = msg.closest_pipe_clearance = float("nan")
    return msg


def tube_marker(route: Route, marker_id: int, frame_id: str, stamp) -> Marker:
    """The route as a LINE_STRIP as wide as the pipe, green when valid, red otherwise (RViz)."""
    marker = Marker(ns=route.task, id=marker_id, type=Marker.LINE_STRIP, action=Marker.ADD)
    marker.header.frame_id, marker.header.stamp = frame_id, stamp
    marker.scale.x = route.diameter / MM_PER_M
    marker.color.a = 1.0
    marker.color.r, marker.color.g, marker.color.b = (0.1, 0.8, 0.2) if route.success else (0.9, 0.1, 0.1)
    marker.pose.orientation.w = 1.0
    marker.points = _path_points(route)
    return marker


class TubeMarkers:
    """Every route's tube (`tube_marker`) as one MarkerArray, each tube built once per route: the
    planner publishes them all after every goal, and building 23 tubes' points each time took
    40-190 ms of the worker, which the next goal waited for (measured through the service)."""

    def __init__(self) -> None:
        self._built: dict[str, tuple[Route, Marker]] = {}  # task id -> the route its tube shows

    def message(self, routes: list[Route], frame_id: str, stamp) -> MarkerArray:
        markers = []
        for marker_id, route in enumerate(routes):
            built = self._built.get(route.task)
            if built is None or built[0] is not route:
                built = self._built[route.task] = (route, tube_marker(route, marker_id, frame_id, stamp))
            marker = built[1]
            marker.id, marker.header.frame_id, marker.header.stamp = marker_id, frame_id, stamp
            markers.append(marker)
        shown = {route.task for route in routes}
        self._built = {task: built for task, built in self._built.items() if task in shown}
        return MarkerArray(markers=markers)


def topic_name(task_id: str) -> str:
    """A ROS-legal topic segment for a task id ('pipe-1' -> 'pipe_1')."""
    cleaned = "".join(c if c.isalnum() or c == "_" else "_" for c in task_id)
    return cleaned if cleaned[:1].isalpha() else f"t_{cleaned}"
