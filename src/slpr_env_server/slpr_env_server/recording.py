"""Rerun logging of the engine: casing and nacelle, obstacles, ports, octree leaves, potential table (Fig. 6c).

Entity paths: ``engine/casing``, ``engine/nacelle``, ``engine/obstacles/<id>``,
``engine/octree/<id>`` (optional), ``engine/ports/<task>``, ``engine/labels/<task>``,
``engine/reserved`` (the reserved port straights and lead-ins), ``engine/potential``, ``legend``.
What never changes within a recording (casing, nacelle, ports, labels, legend) is static, so it
shows on every timeline; obstacles, registered pipes and reservations change with the
environment and are logged at the ``env_version`` sequence timeline, the one the
recording opens on. ``log_scene`` also sends the default blueprint (``blueprint``), so a recording
opens on the 3D engine view. The planner's recording reuses these functions.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.layout_space import LayoutSpace
from slpr_env_server.pipes import STRAIGHTS_PREFIX, task_of_pipe
from slpr_env_server.potential_table import PotentialTable
from slpr_env_server.scene import TaskSpec

SURFACE_Z_STEPS = 60
SURFACE_THETA_STEPS = 96
NACELLE_RINGS = 7  # the nacelle as rings and generatrices: it encloses everything, a surface would hide it
NACELLE_GENERATRICES = 16
# Red is kept for trouble (rule violations, closest approaches); obstacles are neutral so pipes stand out.
CASING_COLOR = (150, 150, 160, 70)  # see-through: pipes on the far side stay visible
NACELLE_COLOR = (120, 160, 200, 90)
OBSTACLE_COLOR = (165, 150, 135, 255)
ATTRACTIVE_COLOR = (120, 175, 125, 255)
PIPE_COLOR = (90, 90, 220, 255)
RESERVED_COLOR = (200, 200, 200, 80)  # faint: room held for a task's ports, not a part
VIOLATION_COLOR = (235, 20, 20, 255)
# Distinct on the dark background, neither red nor green (mostly Kelly's colours); pipe i of a scene gets colour i.
PIPE_PALETTE = (
    (0, 103, 165), (243, 132, 0), (135, 86, 146), (23, 190, 207), (230, 143, 172), (243, 195, 0), (140, 86, 50),
    (161, 202, 241), (220, 0, 220), (245, 245, 245), (30, 40, 140), (0, 128, 128), (249, 150, 121), (128, 128, 0),
)
TRAINING_PLOTS = (  # (title, series under train/<task>/) of the SLPR agent's curves (rl/agent.py)
    ("return", ("return", "running_max_return")),
    ("success rate (last 100 episodes)", ("success_rate", "clean_success_rate")),
    ("length (mm)", ("length_mm",)),
)


def pipe_color(task_ids: Sequence[str], task_id: str) -> tuple[int, int, int]:
    """The colour of a task's pipe: its place in the scene's task list (a stable hash for a task the
    scene does not list), so the same pipe has the same colour in every recording of that scene."""
    index = list(task_ids).index(task_id) if task_id in task_ids else zlib.crc32(task_id.encode())
    return PIPE_PALETTE[index % len(PIPE_PALETTE)]


def engine_camera(layout: LayoutSpace) -> rrb.EyeControls3D:
    """A camera that frames the whole nacelle: from +x, a little above (+y) and ahead (-z) of the
    engine's middle, y up, at a distance that fits the nacelle into the view (tried with the viewer)."""
    z_mid = 0.5 * (layout.z_min + layout.z_max)
    radius = float(layout.nacelle_radius(np.linspace(layout.z_min, layout.z_max, 50)).max())
    distance = 1.9 * float(np.hypot(radius, 0.5 * (layout.z_max - layout.z_min)))
    direction = np.array([1.0, 0.45, -0.5]) / np.linalg.norm([1.0, 0.45, -0.5])
    return rrb.EyeControls3D(position=np.array([0.0, 0.0, z_mid]) + distance * direction,
                             look_target=(0.0, 0.0, z_mid), eye_up=(0.0, 1.0, 0.0))


def blueprint(layout: LayoutSpace, task_ids: Sequence[str], training: bool = True) -> rrb.Blueprint:
    """The default layout: the 3D engine view first and largest with the pipe legend beside it, then
    (``training``) one tab per task with its training curves, on the ``env_version`` timeline."""
    engine = rrb.Horizontal(
        rrb.Spatial3DView(name="Engine", origin="/", contents=["+ /engine/**", "+ /routes/**"],
                          line_grid=rrb.LineGrid3D(visible=False), eye_controls=engine_camera(layout)),
        rrb.TextDocumentView(name="Legend", origin="/legend"),
        column_shares=[5, 1], name="Engine",
    )
    tabs: list = [engine]
    if training:
        tabs.append(rrb.Tabs(
            *(rrb.Vertical(*(rrb.TimeSeriesView(
                name=f"{task_id}: {title}", origin=f"/train/{task_id}",
                contents=[f"+ /train/{task_id}/{series}" for series in names])
                for title, names in TRAINING_PLOTS), name=task_id) for task_id in task_ids),
            name="Training (episode timeline)",
        ))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.TimePanel(timeline="env_version", state="collapsed", play_state="following"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def log_legend(rec: rr.RecordingStream, title: str, entries: dict[str, tuple[int, int, int]], notes: str = "") -> None:
    """A markdown legend at ``legend`` (static): one row per name with its colour's hex code."""
    rows = "\n".join(f"| {name} | `#{r:02x}{g:02x}{b:02x}` |" for name, (r, g, b) in entries.items())
    text = f"### {title}\n\n| | colour |\n|---|---|\n{rows}\n\n{notes}"
    rec.log("legend", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)


READING_NOTES = (
    "Each pipe's id is labelled at its start port (entities `engine/labels/<task>`; hide them there). "
    "Red: rule violations along a route (large) and its closest approach to the engine (small; select it "
    "for the clearance). Grey: obstacles, green: attractive ones. The `env_version` timeline steps "
    "through the design changes; the training tabs need the `episode` timeline."
)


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


def nacelle_lines(layout: LayoutSpace) -> list[np.ndarray]:
    """Rings at a few z stations and generatrices of the nacelle rho = nacelle_radius(z), (K,3) mm each."""
    theta = np.linspace(0.0, 2.0 * np.pi, SURFACE_THETA_STEPS + 1)
    rings = []
    for z in np.linspace(layout.z_min, layout.z_max, NACELLE_RINGS):
        rho = float(layout.nacelle_radius(np.array([z]))[0])
        rings.append(np.stack([rho * np.cos(theta), rho * np.sin(theta), np.full_like(theta, z)], axis=-1))
    z = np.linspace(layout.z_min, layout.z_max, SURFACE_Z_STEPS)
    rho = layout.nacelle_radius(z)
    lines = [np.stack([rho * np.cos(t), rho * np.sin(t), z], axis=-1)
             for t in np.linspace(0.0, 2.0 * np.pi, NACELLE_GENERATRICES, endpoint=False)]
    return rings + lines


def log_scene(
    rec: rr.RecordingStream,
    environment: EngineEnvironment,
    tasks: list[TaskSpec] | None = None,
    octree: bool = False,
    training: bool = True,
) -> None:
    """Send the default blueprint (with training tabs when ``training``), log casing, nacelle, ports,
    labels and legend as static, and every obstacle mesh at the current version. ``tasks`` defaults
    to all scene tasks."""
    tasks = environment.scene.tasks if tasks is None else tasks
    task_ids = [task.id for task in environment.scene.tasks]
    layout = environment.layout
    rec.send_blueprint(blueprint(layout, [task.id for task in tasks], training=training),
                       make_active=True, make_default=True)
    vertices, triangles = revolution_surface(layout, layout.casing_radius)
    rec.log("engine/casing", rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                       albedo_factor=CASING_COLOR), static=True)
    rec.log("engine/nacelle", rr.LineStrips3D(nacelle_lines(layout), radii=1.5, colors=[NACELLE_COLOR]), static=True)
    rec.set_time("env_version", sequence=environment.version)
    for obstacle_id in environment.obstacle_ids():
        log_obstacle(rec, environment, obstacle_id, octree=octree)
    log_reservations(rec, environment)
    for task in tasks:
        log_ports(rec, task, pipe_color(task_ids, task.id))
    log_legend(rec, f"Pipes of {environment.scene.name}",
               {f"{t.id} ({t.diameter:g} mm)": pipe_color(task_ids, t.id) for t in tasks}, READING_NOTES)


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
    geometry of each obstacle or registered pipe that still exists, a clear for each removed one,
    and the reservations as they are now (a mirror gets them with a state, not as a change)."""
    log_reservations(rec, environment, version)
    obstacles, pipes = set(environment.obstacle_ids()), set(environment.pipe_ids())
    for component_id in changed_ids:
        if component_id in obstacles:
            log_obstacle(rec, environment, component_id, version=version)
        elif component_id in pipes:
            log_pipe(rec, environment, component_id, version=version)
        else:
            log_removed_obstacle(rec, environment, component_id, version=version)


def log_reservations(rec: rr.RecordingStream, environment: EngineEnvironment, version: int | None = None) -> None:
    """Every reserved port straight with its lead-in (`EngineEnvironment.reserve_port_straights`) as
    one faint tube per port at ``engine/reserved``, labelled with its task: the room that other
    pipes keep the gap from. Logged whole at each version, so a released one disappears (none
    reserved: a clear)."""
    rec.set_time("env_version", sequence=environment.version if version is None else version)
    reserved = environment.reserved_straights()
    if not reserved:
        rec.log("engine/reserved", rr.Clear(recursive=False))
        return
    strips = [ends for straights in reserved for ends in (straights.centerline[:2], straights.centerline[2:])]
    rec.log("engine/reserved", rr.LineStrips3D(
        strips, radii=[s.diameter / 2 for s in reserved for _ in range(2)], colors=[RESERVED_COLOR],
        labels=[s.id[len(STRAIGHTS_PREFIX):] for s in reserved for _ in range(2)], show_labels=False))


def log_pipe(rec: rr.RecordingStream, environment: EngineEnvironment, pipe_id: str, version: int | None = None) -> None:
    """A registered pipe (rule target ``pipes``) as a tube of its diameter at ``engine/pipes/<id>``, in
    its task's colour (it lies where that task's route is drawn)."""
    rec.set_time("env_version", sequence=environment.version if version is None else version)
    pipe = environment.pipe(pipe_id)
    task_id = task_of_pipe(pipe_id)
    color = PIPE_COLOR[:3] if task_id is None else pipe_color([t.id for t in environment.scene.tasks], task_id)
    rec.log(f"engine/pipes/{pipe_id}", rr.LineStrips3D([pipe.centerline], radii=[pipe.diameter / 2], colors=[color]))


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


def log_ports(rec: rr.RecordingStream, task: TaskSpec, color: tuple[int, int, int] = PIPE_COLOR[:3]) -> None:
    """Ports of a task (static) as arrows in its pipe's colour: start along its direction, target
    along its outward direction (length 2 d); the task id labelled once, at the start port, as its
    own entity ``engine/labels/<task>`` so labels can be hidden without hiding the ports."""
    origins = np.array([task.start.point, task.target.point])
    vectors = 2.0 * task.diameter * np.array([task.start.direction, task.target.direction])
    rec.log(f"engine/ports/{task.id}", rr.Arrows3D(origins=origins, vectors=vectors, radii=0.25 * task.diameter,
                                                   colors=[color]), static=True)
    rec.log(f"engine/labels/{task.id}", rr.Points3D([task.start.point], radii=0.3 * task.diameter, colors=[color],
                                                    labels=[task.id], show_labels=True), static=True)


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
