"""Conversions between slpr_msgs (metres, REP 103) and the environment library (millimetres).

Everything a ROS peer can get wrong in an obstacle message is caught here and raised as a
``SceneError`` whose sentence names the field, so the node can answer with a rejection event.

Size limits of an update (each refused with a rejection event, before any geometry is built):
an id of at most MAX_ID_CHARS characters, a mesh of at most MAX_VERTICES vertices and
MAX_TRIANGLES triangles, a pipe centreline of at most MAX_CENTERLINE_POINTS points.
"""

from __future__ import annotations

import array
import hashlib
import math

import numpy as np
import trimesh
from geometry_msgs.msg import Point
from pydantic import ValidationError
from scipy.spatial.transform import Rotation
from shape_msgs.msg import Mesh, MeshTriangle, SolidPrimitive
from slpr_msgs.msg import Obstacle, ObstacleSet, ObstacleUpdate, PotentialTable

from slpr_env_server.changes import Change
from slpr_env_server.errors import SceneError
from slpr_env_server.potential_table import PotentialTable as Table
from slpr_env_server.scene import ObstacleSpec, format_loc
from slpr_env_server.shapes import MAX_VERTICES

MM_PER_M = 1000.0
MAX_ID_CHARS = 128  # obstacle and pipe ids (a planner's pipe is `pipe:<task id of at most 64>`)
MAX_TRIANGLES = 2 * MAX_VERTICES  # a closed mesh has about twice as many triangles as vertices
MAX_CENTERLINE_POINTS = 20_000  # a 10 m pipe sampled every 0.5 mm
OPERATIONS = {ObstacleUpdate.ADD: "ADD", ObstacleUpdate.MODIFY: "MODIFY", ObstacleUpdate.REMOVE: "REMOVE"}
SOURCE = "/slpr/obstacle_updates"


def _reject(key: str, reason: str) -> SceneError:
    return SceneError(SOURCE, key, reason)


def _finite(values: np.ndarray, key: str) -> np.ndarray:
    if not np.all(np.isfinite(values)):
        raise _reject(key, f"must be finite numbers, got {np.asarray(values).round(6).tolist()}")
    return values


def _xyz(p) -> np.ndarray:
    return np.array([p.x, p.y, p.z], dtype=float)


def _pose_mm(pose, key: str) -> tuple[np.ndarray, Rotation]:
    center = _finite(_xyz(pose.position), f"{key}.pose.position") * MM_PER_M
    q = _finite(np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]),
                f"{key}.pose.orientation")
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        raise _reject(f"{key}.pose.orientation", "quaternion is all zeros (use w=1 for no rotation)")
    return center, Rotation.from_quat(q / norm)


def _primitive_spec(msg: Obstacle, key: str) -> dict:
    prim: SolidPrimitive = msg.primitive
    dims = _finite(np.asarray(prim.dimensions, dtype=float), f"{key}.primitive.dimensions") * MM_PER_M
    center, rotation = _pose_mm(msg.pose, key)
    need = {SolidPrimitive.BOX: 3, SolidPrimitive.SPHERE: 1, SolidPrimitive.CYLINDER: 2}
    if prim.type not in need:
        raise _reject(f"{key}.primitive.type", f"supported: BOX=1, SPHERE=2, CYLINDER=3; got {prim.type}")
    if len(dims) != need[prim.type]:
        raise _reject(f"{key}.primitive.dimensions",
                      f"needs {need[prim.type]} values for primitive type {prim.type}, got {len(dims)}")
    if prim.type == SolidPrimitive.BOX:
        return {"box": {"center": center.tolist(), "size": dims.tolist(),
                        "rotation_deg": rotation.as_euler("xyz", degrees=True).tolist()}}
    if prim.type == SolidPrimitive.SPHERE:
        return {"sphere": {"center": center.tolist(), "radius": float(dims[0])}}
    height, radius = dims  # shape_msgs: CYLINDER_HEIGHT=0, CYLINDER_RADIUS=1
    return {"cylinder": {"center": center.tolist(), "axis": rotation.apply([0.0, 0.0, 1.0]).tolist(),
                         "radius": float(radius), "height": float(height)}}


def _mesh_mm(mesh: Mesh, key: str) -> trimesh.Trimesh:
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        raise _reject(f"{key}.mesh", "mesh is empty (no vertices or triangles)")
    if len(mesh.triangles) > MAX_TRIANGLES:
        raise _reject(f"{key}.mesh", f"mesh has {len(mesh.triangles)} triangles, more than the limit of "
                                     f"{MAX_TRIANGLES}; decimate it")
    if len(mesh.vertices) > MAX_VERTICES:
        raise _reject(f"{key}.mesh", f"mesh has {len(mesh.vertices)} vertices, more than the limit of "
                                     f"{MAX_VERTICES}; decimate it")
    vertices = _finite(np.array([[v.x, v.y, v.z] for v in mesh.vertices], dtype=float), f"{key}.mesh.vertices")
    faces = np.array([list(t.vertex_indices) for t in mesh.triangles], dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise _reject(f"{key}.mesh.triangles", f"vertex index out of range 0..{len(vertices) - 1}")
    return trimesh.Trimesh(vertices * MM_PER_M, faces, process=True)


def obstacle_from_msg(msg: Obstacle, key: str = "obstacle") -> ObstacleSpec:
    """An ObstacleSpec (mm) from an Obstacle message (m); SceneError with the field and reason."""
    if not msg.id.strip():
        raise _reject(f"{key}.id", "must not be empty")
    if msg.geometry == Obstacle.MESH:
        spec = ObstacleSpec.from_trimesh(msg.id, _mesh_mm(msg.mesh, key), attractive=msg.attractive)
    elif msg.geometry == Obstacle.PRIMITIVE:
        try:
            spec = ObstacleSpec.model_validate({"id": msg.id, "attractive": msg.attractive,
                                                **_primitive_spec(msg, key)})
        except ValidationError as error:
            first = error.errors()[0]
            raise _reject(f"{key}.{format_loc(first['loc'])}", first["msg"].removeprefix("Value error, ")) from None
    else:
        raise _reject(f"{key}.geometry", f"must be MESH=1, PRIMITIVE=2 or PIPE=3, got {msg.geometry}")
    try:
        spec.to_mesh()
    except ValueError as error:
        raise _reject(f"{key}.{spec.kind}", str(error)) from None
    return spec


def pipe_from_msg(msg: Obstacle, key: str = "obstacle") -> tuple[np.ndarray, float]:
    """(centreline (N,3) mm, outer diameter mm) of a PIPE obstacle; SceneError naming the field."""
    if not msg.id.strip():
        raise _reject(f"{key}.id", "must not be empty")
    if not 2 <= len(msg.centerline) <= MAX_CENTERLINE_POINTS:
        raise _reject(f"{key}.centerline", f"needs 2 to {MAX_CENTERLINE_POINTS} points, got {len(msg.centerline)}")
    centerline = _finite(np.array([[p.x, p.y, p.z] for p in msg.centerline], dtype=float), f"{key}.centerline")
    if not (math.isfinite(msg.diameter) and msg.diameter > 0.0):
        raise _reject(f"{key}.diameter", f"must be a positive number of metres, got {msg.diameter}")
    return centerline * MM_PER_M, msg.diameter * MM_PER_M


def pipe_to_msg(pipe_id: str, centerline: np.ndarray, diameter: float) -> Obstacle:
    """A PIPE obstacle message from a centreline (N,3) mm and a diameter mm."""
    points = np.asarray(centerline, dtype=float) / MM_PER_M
    return Obstacle(id=pipe_id, geometry=Obstacle.PIPE, diameter=float(diameter) / MM_PER_M,
                    centerline=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points])


def shown_id(obstacle_id: str) -> str:
    """The id as logs and events show it: as is within MAX_ID_CHARS, else cut to it and marked."""
    return obstacle_id if len(obstacle_id) <= MAX_ID_CHARS else f"{obstacle_id[:MAX_ID_CHARS - 3]}..."


def change_from_msg(update: ObstacleUpdate) -> Change:
    """The Change (mm) an ObstacleUpdate (m) asks for; SceneError naming the field when it is unusable."""
    operation = check_operation(update)
    obstacle = update.obstacle
    if not obstacle.id.strip() or len(obstacle.id) > MAX_ID_CHARS:
        raise _reject("obstacle.id", f"must be 1 to {MAX_ID_CHARS} characters, got {len(obstacle.id)} "
                                     f"({shown_id(obstacle.id)[:40]!r})")
    if operation == "REMOVE":
        return Change(operation, obstacle.id)
    if obstacle.geometry == Obstacle.PIPE:
        return Change(operation, obstacle.id, pipe=pipe_from_msg(obstacle))
    return Change(operation, obstacle.id, obstacle=obstacle_from_msg(obstacle))


def check_operation(update: ObstacleUpdate) -> str:
    """The operation's name; SceneError for 0 (unset) or an unknown value."""
    if update.operation not in OPERATIONS:
        raise _reject("operation", f"must be ADD=1, MODIFY=2 or REMOVE=3, got {update.operation}"
                                   + (" (unset)" if update.operation == 0 else ""))
    return OPERATIONS[update.operation]


def obstacle_to_msg(obstacle_id: str, mesh: trimesh.Trimesh, attractive: bool) -> Obstacle:
    """An Obstacle message carrying the exact mesh the environment uses (engine frame, metres)."""
    vertices = np.asarray(mesh.vertices, dtype=float) / MM_PER_M
    return Obstacle(
        id=obstacle_id, geometry=Obstacle.MESH, attractive=attractive,
        mesh=Mesh(vertices=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in vertices],
                  triangles=[MeshTriangle(vertex_indices=[int(i) for i in f]) for f in mesh.faces]))


def obstacle_set_to_msg(version: int, obstacles: list[Obstacle], frame_id: str, stamp, *, scene: str = "",
                        cell_size_mm: float | None = None, reserved_tasks: list[str] = ()) -> ObstacleSet:
    """The state message; scene, cell_size_mm (None = per pipe diameter) and the tasks whose port
    straights are reserved say how its tables are built."""
    msg = ObstacleSet(version=version, obstacles=obstacles, scene=scene, cell_size=(cell_size_mm or 0.0) / MM_PER_M,
                      reserved_tasks=list(reserved_tasks))
    msg.header.frame_id, msg.header.stamp = frame_id, stamp
    return msg


def table_to_msg(table: Table, version: int, frame_id: str, stamp) -> PotentialTable:
    """The table (mm) as a PotentialTable message (m); data row-major over (z, rho, theta)."""
    msg = PotentialTable(version=version, diameter=table.diameter / MM_PER_M, z_min=table.z_min / MM_PER_M,
                         rho_min=table.rho_min / MM_PER_M, cell_size=table.cell_size / MM_PER_M,
                         shape=[int(n) for n in table.shape])
    # As an array.array, which rosidl's setter takes as it is: a numpy array it copies element by
    # element in Python (25-30 ms of the env_server's every state for the default engine's tables).
    msg.data = array.array("f", np.ascontiguousarray(table.data, dtype=np.float32).tobytes())
    msg.repulsive_sha256 = repulsive_sha256(table)
    msg.header.frame_id, msg.header.stamp = frame_id, stamp
    return msg


def repulsive_sha256(table: Table) -> str:
    """SHA-256 (hex) of the table's repulsive grid, one byte per cell in the order of ``data``."""
    return hashlib.sha256(np.ascontiguousarray(table.repulsive, dtype=np.uint8).tobytes()).hexdigest()


def scenario_updates(scene, scenario_id: str, frame_id: str = "engine") -> list[ObstacleUpdate]:
    """A scene scenario as the ObstacleUpdate messages a user would publish (adds, modifies, removes)."""
    scenario = scene.scenario(scenario_id)
    updates = []
    for operation, specs in ((ObstacleUpdate.ADD, scenario.add), (ObstacleUpdate.MODIFY, scenario.modify)):
        for spec in specs:
            updates.append(ObstacleUpdate(operation=operation, obstacle=obstacle_to_msg(
                spec.id, spec.to_mesh(scene.base_dir), spec.attractive)))
    updates += [ObstacleUpdate(operation=ObstacleUpdate.REMOVE, obstacle=Obstacle(id=i)) for i in scenario.remove]
    for update in updates:
        update.header.frame_id = frame_id
    return updates
