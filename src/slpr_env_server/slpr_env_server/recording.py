"""Rerun logging of the engine: casing and nacelle, obstacles, ports, octree leaves, potential table (Fig. 6c).

Entity paths: ``engine/casing``, ``engine/nacelle``, ``engine/obstacles/<id>``,
``engine/octree/<id>`` (optional), ``engine/ports/<task>``, ``engine/potential``. Everything that
changes with the environment is logged at the ``env_version`` sequence timeline. The planner's
recording reuses these functions.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.layout_space import LayoutSpace
from slpr_env_server.potential_table import PotentialTable
from slpr_env_server.scene import TaskSpec

SURFACE_Z_STEPS = 60
SURFACE_THETA_STEPS = 96
CASING_COLOR = (150, 150, 160, 255)
NACELLE_COLOR = (120, 160, 200, 60)
OBSTACLE_COLOR = (200, 90, 60, 255)
ATTRACTIVE_COLOR = (80, 170, 90, 255)
PIPE_COLOR = (90, 90, 220, 255)


def revolution_surface(layout: LayoutSpace, radius) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (K,3) and triangles (T,3) of the surface rho = radius(z) over the layout's z range."""
    z = np.linspace(layout.z_min, layout.z_max, SURFACE_Z_STEPS)
    theta = np.linspace(0.0, 2.0 * np.pi, SURFACE_THETA_STEPS, endpoint=False)
    zz, tt = np.meshgrid(z, theta, indexing="ij")
    rr_ = radius(zz)
    vertices = np.stack([rr_ * np.cos(tt), rr_ * np.sin(tt), zz], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(SURFACE_Z_STEPS - 1), np.arange(SURFACE_THETA_STEPS), indexing="ij")
    a = i * SURFACE_THETA_STEPS + j
    b = i * SURFACE_THETA_STEPS + (j + 1) % SURFACE_THETA_STEPS
    c, d = a + SURFACE_THETA_STEPS, b + SURFACE_THETA_STEPS
    triangles = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return vertices, triangles


def potential_colors(values: np.ndarray, outside_value: float) -> np.ndarray:
    """(N,) potentials -> (N,4) uint8: red for repulsive (< 0), white to green for attraction."""
    colors = np.zeros((len(values), 4), dtype=np.uint8)
    negative = values < 0.0
    colors[negative] = (220, 40, 40, 200)
    top = max(float(values.max(initial=0.0)), 1e-9)
    share = np.clip(values[~negative] / top, 0.0, 1.0)
    colors[~negative, 0] = (230 * (1 - share)).astype(np.uint8)
    colors[~negative, 1] = (200 + 30 * share).astype(np.uint8)
    colors[~negative, 2] = (230 * (1 - share)).astype(np.uint8)
    colors[~negative, 3] = 160
    return colors


def log_scene(
    rec: rr.RecordingStream,
    environment: EngineEnvironment,
    tasks: list[TaskSpec] | None = None,
    octree: bool = False,
) -> None:
    """Log casing, nacelle, every obstacle mesh and the task ports (default: all scene tasks) at the current version."""
    rec.set_time("env_version", sequence=environment.version)
    layout = environment.layout
    for name, radius, color in (
        ("casing", layout.casing_radius, CASING_COLOR),
        ("nacelle", layout.nacelle_radius, NACELLE_COLOR),
    ):
        vertices, triangles = revolution_surface(layout, radius)
        rec.log(f"engine/{name}", rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, albedo_factor=color))
    for obstacle_id in environment.obstacle_ids():
        log_obstacle(rec, environment, obstacle_id, octree=octree)
    for task in environment.scene.tasks if tasks is None else tasks:
        log_ports(rec, task)


def open_recording(application_id: str, path) -> rr.RecordingStream:
    """A recording stream that writes to the .rrd file at path (parent folders created)."""
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id)
    rec.save(path)
    return rec


def log_environment_version(
    rec: rr.RecordingStream, environment: EngineEnvironment, changed_ids, version: int | None = None
) -> None:
    """Log the ECs a change touched at ``version`` (default the environment's own): the new
    geometry of each obstacle or registered pipe that still exists, a clear for each removed one."""
    obstacles, pipes = set(environment.obstacle_ids()), set(environment.pipe_ids())
    for component_id in changed_ids:
        if component_id in obstacles:
            log_obstacle(rec, environment, component_id, version=version)
        elif component_id in pipes:
            log_pipe(rec, environment, component_id, version=version)
        else:
            log_removed_obstacle(rec, environment, component_id, version=version)


def log_pipe(rec: rr.RecordingStream, environment: EngineEnvironment, pipe_id: str, version: int | None = None) -> None:
    """A registered pipe (rule target ``pipes``) as a tube of its diameter at ``engine/pipes/<id>``."""
    rec.set_time("env_version", sequence=environment.version if version is None else version)
    pipe = environment.pipe(pipe_id)
    rec.log(f"engine/pipes/{pipe_id}", rr.LineStrips3D([pipe.centerline], radii=[pipe.diameter / 2], colors=[PIPE_COLOR]))


def log_obstacle(
    rec: rr.RecordingStream, environment: EngineEnvironment, obstacle_id: str, octree: bool = False,
    version: int | None = None,
) -> None:
    """Log one obstacle's mesh (and optionally its octree leaf centres) at ``version`` (default: current)."""
    rec.set_time("env_version", sequence=environment.version if version is None else version)
    obstacle = environment.obstacle(obstacle_id)
    mesh = obstacle.mesh
    rec.log(
        f"engine/obstacles/{obstacle_id}",
        rr.Mesh3D(
            vertex_positions=mesh.vertices,
            triangle_indices=mesh.faces,
            vertex_normals=mesh.vertex_normals,
            albedo_factor=ATTRACTIVE_COLOR if obstacle.attractive else OBSTACLE_COLOR,
        ),
    )
    if octree:
        rec.log(f"engine/octree/{obstacle_id}", rr.Points3D(obstacle.octree.leaf_centres, radii=1.0))


def log_removed_obstacle(
    rec: rr.RecordingStream, environment: EngineEnvironment, obstacle_id: str, version: int | None = None
) -> None:
    """Clear a removed obstacle (or registered pipe) from ``version`` (default: the current one) on."""
    rec.set_time("env_version", sequence=environment.version if version is None else version)
    rec.log(f"engine/obstacles/{obstacle_id}", rr.Clear(recursive=True))
    rec.log(f"engine/pipes/{obstacle_id}", rr.Clear(recursive=True))


def log_ports(rec: rr.RecordingStream, task: TaskSpec) -> None:
    """Ports of a task as arrows: start along its direction, target along its outward direction (length 2 d)."""
    origins = np.array([task.start.point, task.target.point])
    vectors = 2.0 * task.diameter * np.array([task.start.direction, task.target.direction])
    rec.log(
        f"engine/ports/{task.id}",
        rr.Arrows3D(
            origins=origins,
            vectors=vectors,
            radii=0.25 * task.diameter,
            colors=[(40, 120, 230, 255), (230, 160, 30, 255)],
            labels=[f"{task.id} start", f"{task.id} target"],
        ),
    )


def log_potential_table(rec: rr.RecordingStream, table: PotentialTable, include_zero: bool = False) -> None:
    """The table as a point cloud of cell centres coloured by potential (Fig. 6c), at the table's version.

    Cells outside the layout space are left out; zero cells too unless ``include_zero``.
    """
    rec.set_time("env_version", sequence=table.version)
    values = table.data.ravel()
    centres = table.cell_centers()
    keep = table.layout.contains(centres) & ((values != 0.0) | include_zero)
    rec.log(
        "engine/potential",
        rr.Points3D(
            centres[keep], colors=potential_colors(values[keep], table.outside_value), radii=0.15 * table.cell_size
        ),
    )
