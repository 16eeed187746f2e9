"""The engine environment: layout space, ECs and the potential tables, kept up to date on design changes."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import trimesh

from slpr_env_server import table_cache
from slpr_env_server.components import ExternalComponent
from slpr_env_server.errors import SceneError
from slpr_env_server.manufacturing import ManufacturingRules, manufacturing_rules
from slpr_env_server.obstacles import DEFAULT_MAX_DEPTH, DEFAULT_SAMPLE_SPACING, Obstacle
from slpr_env_server.pipes import (LEAD_IN_RADII, PIPE_KINDS, STRAIGHTS_PREFIX, PortStraights, RoutedPipe,
                                   straights_id)
from slpr_env_server.potential_table import DEFAULT_RAY_RANGE, ComponentField, PotentialTable
from slpr_env_server.rules import RuleSet
from slpr_env_server.scene import ObstacleSpec, Scene

TOUCH_TOLERANCE = 1.0  # mm an obstacle may stay outside the layout space and still "touch" it


class EngineEnvironment:
    """Everything a planner knows about the engine; one potential table per pipe diameter.

    Every accepted change (obstacle added, modified, removed, pipe added or removed) bumps
    ``version`` and updates every cached table incrementally (at once, or when a table is next
    used after `defer_table_updates`); a rejected change raises SceneError and leaves everything
    as it was.
    """

    def __init__(
        self,
        scene: Scene,
        cell_size: float | None = None,
        sample_spacing: float = DEFAULT_SAMPLE_SPACING,
        max_depth: int = DEFAULT_MAX_DEPTH,
        ray_range: float = DEFAULT_RAY_RANGE,
        reserve_port_straights: bool = False,
    ):
        """reserve_port_straights: hold every scene task's port straights from the start, like the
        scene's obstacles, at version 0 (`reserve_port_straights` below; the env_server's)."""
        self.scene = scene
        self.layout = scene.layout.space()
        self.cell_size = cell_size
        self.sample_spacing = sample_spacing
        self.max_depth = max_depth
        self.ray_range = ray_range
        self.version = 0
        self._components: dict[str, ExternalComponent] = {}  # insertion order = summation order
        self._tables: dict[float, PotentialTable] = {}
        # the table work of the changes since `defer_table_updates`: (EC set, its kept fields) or (id removed, None)
        self._deferred: list[tuple[ExternalComponent | str, dict | None]] | None = None
        for spec in scene.obstacles:
            self._components[spec.id] = self._obstacle(spec, scene.obstacle_mesh(spec.id))
        for task in scene.tasks if reserve_port_straights else []:
            straights = self._port_straights(task)
            self._components[straights.id] = straights

    @classmethod
    def from_scene(cls, scene: Scene, cell_size: float | None = None, **options) -> EngineEnvironment:
        """Environment of a loaded scene; ``cell_size`` None: each table's cell size is its pipe diameter."""
        return cls(scene, cell_size=cell_size, **options)

    # ----- read access ------------------------------------------------------------------------
    def obstacle_ids(self) -> list[str]:
        return [c.id for c in self._components.values() if c.kind == "obstacle"]

    def pipe_ids(self) -> list[str]:
        return [c.id for c in self._components.values() if c.kind == "pipe"]

    def obstacle(self, obstacle_id: str) -> Obstacle:
        component = self._components.get(obstacle_id)
        if component is None or component.kind != "obstacle":
            raise SceneError("obstacle update", f"id {obstacle_id!r}", f"no such obstacle; known: {', '.join(self.obstacle_ids())}")
        return component

    def obstacle_mesh(self, obstacle_id: str) -> trimesh.Trimesh:
        return self.obstacle(obstacle_id).mesh

    def obstacle_meshes(self) -> dict[str, trimesh.Trimesh]:
        return {c.id: c.mesh for c in self._components.values() if c.kind == "obstacle"}

    def manufacturing(self, task) -> ManufacturingRules:
        """The scene's manufacturing rules (bend radius, port straights, bend spacing) for task, in mm."""
        return manufacturing_rules(self.scene.rules, task)

    def pipes(self) -> list[RoutedPipe]:
        return [c for c in self._components.values() if c.kind == "pipe"]

    def reserved_straights(self) -> list[PortStraights]:
        """The port straights reserved for a layout's tasks (`reserve_port_straights`)."""
        return [c for c in self._components.values() if c.kind == "straights"]

    def reserved_tasks(self) -> list[str]:
        return [c.id[len(STRAIGHTS_PREFIX):] for c in self.reserved_straights()]

    def components(self) -> list[ExternalComponent]:
        return list(self._components.values())

    def table(self, diameter: float) -> PotentialTable:
        """The potential table for pipes of ``diameter`` mm (built on first use, then kept up to date)."""
        key = float(diameter)
        self.update_tables()
        if key not in self._tables:
            if not key > 0.0:
                raise SceneError("table request", "diameter", f"must be positive, got {diameter}")
            self._tables[key] = self._new_table(key)
        return self._tables[key]

    def _new_table(self, diameter: float, fields: dict[str, ComponentField] | None = None) -> PotentialTable:
        """The table of the current state; ``fields``: its EC fields from the table cache."""
        return PotentialTable(
            self.layout,
            RuleSet(self.scene.rules, self.layout, diameter),
            self.cell_size or diameter,
            list(self._components.values()),
            version=self.version,
            ray_range=self.ray_range,
            fields=fields,
        )

    # ----- table cache (table_cache.py: what the key covers, the file format) ------------------
    def save_tables(self, directory: str | Path) -> list[Path]:
        """Write every table built (or loaded) so far into ``directory``, each under the key of the
        current state; returns the files."""
        self.update_tables()
        ids = [c.id for c in table_cache.cached_components(self)]
        return [table_cache.write_table(directory, table_cache.table_key(self, diameter), table, ids)
                for diameter, table in self._tables.items()]

    def load_tables(self, directory: str | Path, diameters: Iterable[float] | None = None) -> int:
        """Load the tables in ``directory`` whose key is this environment's current state (only
        those of ``diameters``, if given); returns how many were loaded. A file of another key is
        ignored, and a table already built is kept. ``table(d)`` then returns a loaded table
        without building it, and later changes update it like a built one."""
        if not Path(directory).is_dir():
            return 0
        self.update_tables()
        wanted = table_cache.cached_diameters(directory) if diameters is None else diameters
        missing = sorted({float(d) for d in wanted} - set(self._tables))
        if not missing:  # nothing to read: keying a table hashes every component
            return 0
        found = table_cache.read_tables(directory, self, missing)
        for diameter, fields in found.items():
            self._tables[diameter] = self._new_table(diameter, fields)
        return len(found)

    def tables_through_cache(self, directory: str | Path | None, diameters: Iterable[float]) -> None:
        """Load the tables of these pipe diameters (mm) from the table cache in directory (None:
        no cache), build the others and write them back, so the next process skips the build (0.3 s
        for a 19 mm table of the default scene). OSError when the folder cannot be written."""
        if directory is None:
            return
        wanted = {float(diameter) for diameter in diameters}
        if self.load_tables(directory, wanted) == len(wanted):
            return
        for diameter in wanted:
            self.table(diameter)
        self.save_tables(directory)

    def defer_table_updates(self) -> None:
        """Leave the tables as they are on the next changes, until a table is next used (`table`)
        or `update_tables` runs: whoever must answer a change before its tables are needed does
        the table work after the answer. Measured on the service benchmark: a registered pipe's
        table work took 30-130 ms for the default engine's two tables, in the env_server before
        it answered and in the planner before it sent the pipe, one after the other."""
        if self._deferred is None:
            self._deferred = []

    def update_tables(self) -> None:
        """Do the deferred table work (`defer_table_updates`) in the order of the changes."""
        work, self._deferred = self._deferred, None
        for change, fields in work or []:
            if isinstance(change, str):
                self._remove_from_tables(change)
            else:
                self._set_in_tables(change, fields)

    # ----- changes ----------------------------------------------------------------------------
    def add_obstacle(self, spec: ObstacleSpec) -> None:
        if spec.id in self._components:
            raise SceneError("obstacle update", f"add {spec.id!r}", "an obstacle or pipe with this id already exists")
        self._set(self._validated(spec))

    def modify_obstacle(self, spec: ObstacleSpec) -> None:
        self.obstacle(spec.id)
        self._set(self._validated(spec))

    def remove_obstacle(self, obstacle_id: str) -> None:
        self.obstacle(obstacle_id)
        self._remove(obstacle_id)

    def apply_scenario(self, scenario_id: str) -> list[str]:
        """Apply a scene scenario (adds, then modifications, then removals); returns the changed ids.

        All of its obstacles are validated before anything changes, so a bad scenario changes nothing.
        """
        scenario = self.scene.scenario(scenario_id)
        added = [self._validated(spec) for spec in scenario.add]
        modified = [self._validated(spec) for spec in scenario.modify]
        for spec in scenario.add:
            if spec.id in self._components:
                raise SceneError(str(self.scene.path), f"scenario {scenario_id!r}", f"obstacle {spec.id!r} already exists")
        known = set(self._components) | {spec.id for spec in scenario.add}
        for obstacle_id in [s.id for s in scenario.modify] + list(scenario.remove):
            if obstacle_id not in known:
                raise SceneError(str(self.scene.path), f"scenario {scenario_id!r}", f"no obstacle {obstacle_id!r}")
        for component in added + modified:
            self._set(component)
        for obstacle_id in scenario.remove:
            self._remove(obstacle_id)
        return [c.id for c in added + modified] + list(scenario.remove)

    def add_pipe(self, pipe_id: str, centerline: np.ndarray, diameter: float) -> None:
        """Register a routed pipe (centreline (N,3) mm, outer diameter mm) as an EC for rule target ``pipes``."""
        if pipe_id in self._components:
            raise SceneError("pipe update", f"add {pipe_id!r}", "an obstacle or pipe with this id already exists")
        try:
            pipe = RoutedPipe(pipe_id, centerline, diameter)
        except ValueError as error:
            raise SceneError("pipe update", f"add {pipe_id!r}", str(error)) from None
        self._set(pipe)

    def modify_pipe(self, pipe_id: str, centerline: np.ndarray, diameter: float) -> None:
        """Replace a registered pipe's centreline and diameter (one change, one version)."""
        self.pipe(pipe_id)
        try:
            pipe = RoutedPipe(pipe_id, centerline, diameter)
        except ValueError as error:
            raise SceneError("pipe update", f"modify {pipe_id!r}", str(error)) from None
        self._set(pipe)

    def pipe(self, pipe_id: str) -> RoutedPipe:
        component = self._components.get(pipe_id)
        if component is None or component.kind != "pipe":
            raise SceneError("pipe update", f"id {pipe_id!r}", f"no such pipe; known: {', '.join(self.pipe_ids()) or 'none'}")
        return component

    def remove_pipe(self, pipe_id: str) -> None:
        self.pipe(pipe_id)
        self._remove(pipe_id)

    def reserve_port_straights(self, tasks: Iterable, lead_ins: bool = True) -> list[str]:
        """Reserve the port straights of tasks (TaskSpecs) not reserved yet, as ECs of the `pipes`
        rules (`PortStraights`, id straights:<task id>): every other pipe keeps the gap from them,
        routed or not, until they are released. Exact for a layout of these tasks: each task's
        route runs along its straights, so a pipe laid across one must move before the layout can
        be complete. A task's own are lifted while it is planned (`pipes.own_ids`). lead_ins
        False: the straights alone, without the lead-ins a layout keeps clear. -> ids added."""
        added = []
        for task in tasks:
            key = straights_id(task.id)
            if key not in self._components:
                self._set(self._port_straights(task, lead_ins))
                added.append(key)
        return added

    def _port_straights(self, task, lead_ins: bool = True) -> PortStraights:
        """task's reserved port straights with their lead-ins (`pipes.LEAD_IN_RADII` bend radii;
        none when not lead_ins)."""
        rules = self.manufacturing(task)
        lead_in_mm = LEAD_IN_RADII * rules.min_bend_radius_mm if lead_ins else 0.0
        return PortStraights(task, rules.port_straight_mm, lead_in_mm)

    def release_port_straights(self, task_ids: Iterable[str]) -> None:
        """Drop the reservations of these tasks (those without one are skipped)."""
        for key in [straights_id(task_id) for task_id in task_ids]:
            if key in self._components and self._components[key].kind == "straights":
                self._remove(key)

    @contextmanager
    def lifted(self, pipe_ids: Iterable[str]) -> Iterator[None]:
        """Take the registered pipes and reserved port straights among pipe_ids out for a while,
        then put the same back (two versions each, as remove and add). Their table fields are kept
        and reused: computing a pipe's field again took 25 ms a table, on every judgement of a route
        with its own pipe lifted."""
        pipes = [self._components[key] for key in dict.fromkeys(pipe_ids)
                 if key in self._components and self._components[key].kind in PIPE_KINDS]
        self.update_tables()  # the fields to put back are those of the tables as they stand
        fields = [self._remove(pipe.id) for pipe in pipes]
        try:
            yield
        finally:
            for pipe, kept in zip(pipes, fields):
                self._set(pipe, kept)

    # ----- internals --------------------------------------------------------------------------
    def _obstacle(self, spec: ObstacleSpec, mesh: trimesh.Trimesh) -> Obstacle:
        return Obstacle(spec.id, mesh, spec.attractive, self.sample_spacing, self.max_depth)

    def _validated(self, spec: ObstacleSpec) -> Obstacle:
        """Build the obstacle of an update, or raise SceneError saying why it is refused."""
        source = "obstacle update"
        try:
            mesh = spec.to_mesh(self.scene.base_dir)
        except ValueError as error:
            raise SceneError(source, f"{spec.id!r}.{spec.kind}", str(error)) from None
        extent = float(np.max(mesh.extents))
        engine = max(2.0 * self.layout.rho_max, self.layout.z_max - self.layout.z_min)
        if extent > 2.0 * engine:  # refused before sampling its surface, which would take forever
            raise SceneError(source, f"{spec.id!r}.{spec.kind}",
                             f"the obstacle is {extent:.0f} mm across, more than twice the engine ({engine:.0f} mm); "
                             "scene files are in mm, ROS messages in m")
        obstacle = self._obstacle(spec, mesh)
        if not np.any(self.layout.boundary_clearance(obstacle.points) >= -TOUCH_TOLERANCE):
            raise SceneError(source, f"{spec.id!r}.{spec.kind}", "the obstacle lies entirely outside the layout space")
        return obstacle

    def _set(self, component: ExternalComponent,
             fields: dict[int, tuple[PotentialTable, ComponentField]] | None = None) -> None:
        """fields: what `_remove` returned for this very component (reused for the tables it covers)."""
        self._components[component.id] = component
        self.version += 1
        if self._deferred is not None:
            self._deferred.append((component, fields))
        else:
            self._set_in_tables(component, fields)

    def _remove(self, component_id: str) -> dict[int, tuple[PotentialTable, ComponentField]]:
        """Remove an EC; its field per table (by the table's id) for `_set` to put the same EC back
        (none while table updates are deferred)."""
        del self._components[component_id]
        self.version += 1
        if self._deferred is not None:
            self._deferred.append((component_id, None))
            return {}
        return self._remove_from_tables(component_id)

    def _set_in_tables(self, component: ExternalComponent,
                       fields: dict[int, tuple[PotentialTable, ComponentField]] | None) -> None:
        for table in self._tables.values():
            kept = (fields or {}).get(id(table))
            table.set_component(component, kept[1] if kept is not None and kept[0] is table else None)
            table.version = self.version

    def _remove_from_tables(self, component_id: str) -> dict[int, tuple[PotentialTable, ComponentField]]:
        fields = {}
        for table in self._tables.values():
            fields[id(table)] = (table, table.remove_component(component_id))
            table.version = self.version
        return fields
