"""Scene files: the engine's layout space, obstacles, rules, routing tasks and design-change scenarios.

A scene is a YAML file in millimetres (schema in docs/scene.md). ``load_scene`` validates it
completely (schema, geometry, mesh files, ports) and turns every user mistake into a
``SceneError`` naming the file, the key path and the reason.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import trimesh
import yaml
from pydantic import (AfterValidator, BaseModel, BeforeValidator, ConfigDict, NonNegativeInt, PrivateAttr,
                      ValidationError, model_validator)

from slpr_env_server import shapes
from slpr_env_server.errors import SceneError
from slpr_env_server.layout_space import LayoutSpace

# libyaml's parser where PyYAML was built with it, 10x faster (40 -> 3 ms for the default scene, at
# every start): the same documents bar edge cases, the same error classes with line and column,
# though its messages leave out the source line
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _positive(value: float) -> float:
    if not value > 0.0:
        raise ValueError(f"must be a positive number, got {value}")
    return value


def _positive3(value: tuple[float, float, float]) -> tuple[float, float, float]:
    if not all(v > 0.0 for v in value):
        raise ValueError(f"must be three positive numbers, got {list(value)}")
    return value


def _unit3(value: tuple[float, float, float]) -> tuple[float, float, float]:
    norm = math.sqrt(sum(v * v for v in value))
    if norm < 1e-9:
        raise ValueError(f"must be a non-zero direction, got {list(value)}")
    return tuple(v / norm for v in value)


def _nonempty_coefficients(value: list[float]) -> list[float]:
    if not value:
        raise ValueError("must list at least one polynomial coefficient")
    return value


Vector3 = tuple[float, float, float]
Positive = Annotated[float, AfterValidator(_positive)]
Size3 = Annotated[Vector3, AfterValidator(_positive3)]
Direction3 = Annotated[Vector3, AfterValidator(_unit3)]
Polynomial = Annotated[list[float], AfterValidator(_nonempty_coefficients)]

TARGET_PATTERN = re.compile(r"^(obstacles|attractive|casing|nacelle|layout|pipes|obstacle:.+)$")
GEOMETRY_KINDS = ("mesh", "step", "box", "cylinder", "sphere")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class LayoutSpec(_Strict):
    """Layout space bounds (Eq. 6): z range and the casing / nacelle generatrix polynomials c0 + c1 z + ..."""

    z: tuple[float, float]
    casing: Polynomial
    nacelle: Polynomial

    def space(self) -> LayoutSpace:
        return LayoutSpace(self.z, self.casing, self.nacelle)


class BoxSpec(_Strict):
    center: Vector3
    size: Size3
    rotation_deg: Vector3 = (0.0, 0.0, 0.0)


class CylinderSpec(_Strict):
    center: Vector3
    axis: Direction3
    radius: Positive
    height: Positive


class SphereSpec(_Strict):
    center: Vector3
    radius: Positive


class StepSpec(_Strict):
    """A STEP file (path relative to the scene file), tessellated at ``tolerance_mm`` (see
    shapes.load_step_solids). ``solid`` picks one solid (file order, from 0): load_scene sets it
    when it splits a file into one obstacle per solid."""

    file: str
    tolerance_mm: Positive = shapes.STEP_TOLERANCE_MM
    solid: NonNegativeInt | None = None


def _step_file(value):
    return {"file": value} if isinstance(value, str) else value  # `step: file.step` is short for {file: ...}


class ObstacleSpec(_Strict):
    """An external component: exactly one geometry (mesh file, STEP file, box, cylinder or sphere).

    ``id`` may be left out for a STEP obstacle only (its ids come from the file, see ``solids``)."""

    id: str = ""
    attractive: bool = False
    mesh: str | None = None
    step: Annotated[StepSpec, BeforeValidator(_step_file)] | None = None
    box: BoxSpec | None = None
    cylinder: CylinderSpec | None = None
    sphere: SphereSpec | None = None
    _inline_mesh: trimesh.Trimesh | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _one_geometry(self) -> ObstacleSpec:
        given = [kind for kind in GEOMETRY_KINDS if getattr(self, kind) is not None]
        if len(given) != 1:
            raise ValueError(f"needs exactly one of {', '.join(GEOMETRY_KINDS)}, got {given or 'none'}")
        if not self.id.strip() and self.step is None:
            raise ValueError("id must not be empty")
        return self

    def solids(self, base_dir: Path | str = ".") -> list[ObstacleSpec]:
        """A STEP obstacle as one obstacle per solid of its file; any other obstacle as itself.

        Ids: a single solid takes ``id`` (else its part name, else the file stem); several take
        their part names (else ``<stem>-<k>``, k from 1), under ``<id>/`` when ``id`` is given.
        ValueError with the reason when the file cannot be read."""
        if self.step is None or self.step.solid is not None:
            return [self]
        named = shapes.load_step_solids(Path(base_dir) / self.step.file, self.step.tolerance_mm)
        stem = Path(self.step.file).stem
        if len(named) == 1:
            ids = [self.id or named[0][0] or stem]
        else:
            prefix = f"{self.id}/" if self.id else ""
            ids = [prefix + (name or f"{stem}-{k}") for k, (name, _) in enumerate(named, 1)]
        return [self.model_copy(update={"id": obstacle_id, "step": self.step.model_copy(update={"solid": k})})
                for k, obstacle_id in enumerate(ids)]

    @classmethod
    def from_trimesh(cls, obstacle_id: str, mesh: trimesh.Trimesh, attractive: bool = False) -> ObstacleSpec:
        """An obstacle from an in-memory mesh (engine frame, mm), e.g. one received in a ROS message."""
        spec = cls(id=obstacle_id, attractive=attractive, mesh=f"<in-memory mesh of {obstacle_id}>")
        spec._inline_mesh = mesh
        return spec

    @property
    def kind(self) -> str:
        return next(kind for kind in GEOMETRY_KINDS if getattr(self, kind) is not None)

    def to_mesh(self, base_dir: Path | str = ".") -> trimesh.Trimesh:
        """The obstacle as a watertight mesh in the engine frame (mm); ValueError with the reason if unusable."""
        if self._inline_mesh is not None:
            mesh = self._inline_mesh.copy()
        elif self.mesh is not None:
            mesh = shapes.load_mesh_file(Path(base_dir) / self.mesh)
        elif self.step is not None:
            solids = shapes.load_step_solids(Path(base_dir) / self.step.file, self.step.tolerance_mm)
            if self.step.solid is None and len(solids) != 1:
                raise ValueError(f"{self.step.file} holds {len(solids)} solids: give solid, or load it in a scene "
                                 "(one obstacle per solid)")
            if (self.step.solid or 0) >= len(solids):
                raise ValueError(f"{self.step.file} holds {len(solids)} solids, no solid {self.step.solid}")
            mesh = solids[self.step.solid or 0][1]
        elif self.box is not None:
            mesh = shapes.box_mesh(self.box.center, self.box.size, self.box.rotation_deg)
        elif self.cylinder is not None:
            c = self.cylinder
            mesh = shapes.cylinder_mesh(c.center, c.axis, c.radius, c.height)
        else:
            mesh = shapes.sphere_mesh(self.sphere.center, self.sphere.radius)
        shapes.check_mesh(mesh)
        return mesh


FIELD_KINDS = ("repulsive", "attractive")
MANUFACTURING_KINDS = ("bend-radius", "port-straight", "bend-spacing")


class RuleSpec(_Strict):
    """One rule of the unified rule framework.

    Field rules (repulsive / attractive, Eq. 7-10) are potential fields over a target.
    Manufacturing rules constrain the pipe's own shape, in pipe diameters (``diameters``):
    ``bend-radius`` the smallest centreline bend radius, ``port-straight`` the straight length on
    each port's axis, ``bend-spacing`` the straight between two bends of a bent pipe. A scene
    that does not declare one gets its default (``manufacturing.DEFAULT_DIAMETERS``).
    """

    name: str
    kind: Literal["repulsive", "attractive", "bend-radius", "port-straight", "bend-spacing"]
    target: str | None = None
    gain: float | None = None
    gap: float | None = None
    d_min: float | None = None
    d_max: float | None = None
    diameters: float | None = None

    @model_validator(mode="after")
    def _consistent(self) -> RuleSpec:
        if self.kind in MANUFACTURING_KINDS:
            if self.diameters is None or not self.diameters >= 0.0:
                raise ValueError(f"a {self.kind} rule takes diameters (a multiple of the pipe diameter, >= 0)")
            if any(v is not None for v in (self.target, self.gain, self.gap, self.d_min, self.d_max)):
                raise ValueError(f"a {self.kind} rule takes only name, kind and diameters")
            return self
        if self.diameters is not None:
            raise ValueError(f"a {self.kind} rule takes no diameters")
        if self.target is None or not TARGET_PATTERN.match(self.target):
            raise ValueError(
                f"target must be obstacles, obstacle:<id>, attractive, casing, nacelle, layout or pipes, got {self.target!r}"
            )
        if self.gain is None:
            raise ValueError(f"a {self.kind} rule takes a gain")
        if self.kind == "repulsive":
            if self.gap is None or self.d_min is not None or self.d_max is not None:
                raise ValueError("a repulsive rule takes gap (mm) and no d_min/d_max")
            if self.gain >= 0.0:
                raise ValueError(f"a repulsive gain must be negative, got {self.gain}")
            if self.gap < 0.0:
                raise ValueError(f"a repulsive gap must not be negative, got {self.gap}")
        else:
            if self.d_min is None or self.d_max is None or self.gap is not None:
                raise ValueError("an attractive rule takes d_min and d_max (mm) and no gap")
            if not self.d_min < self.d_max:
                raise ValueError(f"d_min must be below d_max, got {self.d_min} and {self.d_max}")
            if self.gain <= 0.0:
                raise ValueError(f"an attractive gain must be positive, got {self.gain}")
        return self

    @property
    def is_field(self) -> bool:
        return self.kind in FIELD_KINDS

    @property
    def reach(self) -> float:
        """Largest clearance (mm) at which the field is non-zero."""
        return self.gap if self.kind == "repulsive" else self.d_max


class PortSpec(_Strict):
    """A pipe end: ``point`` (mm) and unit ``direction`` (start: leaving direction; target: outward)."""

    point: Vector3
    direction: Direction3

    def stub(self, diameter: float) -> np.ndarray:
        """(3,3) port point and the control points at one and two diameters along the direction (mm)."""
        p, d = np.asarray(self.point), np.asarray(self.direction)
        return np.stack([p, p + diameter * d, p + 2.0 * diameter * d])


class TaskSpec(_Strict):
    """A pipe to route; ``min_bend_radius_d`` overrides the scene's bend-radius rule (diameters)."""

    id: str
    diameter: Positive
    start: PortSpec
    target: PortSpec
    min_bend_radius_d: Positive | None = None


class ScenarioSpec(_Strict):
    """A design change applied on top of the scene (Section 5.4)."""

    id: str
    task: str | None = None
    add: list[ObstacleSpec] = []
    modify: list[ObstacleSpec] = []
    remove: list[str] = []


class Scene(_Strict):
    name: str
    units: Literal["mm"] = "mm"
    layout: LayoutSpec
    obstacles: list[ObstacleSpec] = []
    rules: list[RuleSpec]
    tasks: list[TaskSpec] = []
    scenarios: list[ScenarioSpec] = []
    _path: Path = PrivateAttr(default=Path("<memory>"))
    _meshes: dict[str, trimesh.Trimesh] = PrivateAttr(default_factory=dict)

    @property
    def path(self) -> Path:
        return self._path

    @property
    def base_dir(self) -> Path:
        return self._path.parent

    def task(self, task_id: str) -> TaskSpec:
        for task in self.tasks:
            if task.id == task_id:
                return task
        raise SceneError(str(self._path), "tasks", f"no task {task_id!r}; known: {', '.join(t.id for t in self.tasks)}")

    def scenario(self, scenario_id: str) -> ScenarioSpec:
        for scenario in self.scenarios:
            if scenario.id == scenario_id:
                return scenario
        known = ", ".join(s.id for s in self.scenarios) or "none"
        raise SceneError(str(self._path), "scenarios", f"no scenario {scenario_id!r}; known: {known}")

    def obstacle_mesh(self, obstacle_id: str) -> trimesh.Trimesh:
        """The mesh of one of the scene's own obstacles (loaded once at validation)."""
        return self._meshes[obstacle_id]


def format_loc(loc: tuple) -> str:
    """('obstacles', 3, 'box', 'size') -> 'obstacles[3].box.size'."""
    text = ""
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text


_LIST_KINDS = {"obstacles": "obstacle", "add": "obstacle", "modify": "obstacle", "tasks": "task",
               "scenarios": "scenario", "rules": "rule"}


def describe(raw: dict, loc: tuple) -> str:
    """The objects a key path runs through, by the names the user gave them:
    ('scenarios', 0, 'add', 1, 'mesh') -> "scenario 'new-obstacle', obstacle 'bracket-new' (meshes/b.stl)".

    Entries without a usable id are left out (the key path still locates them), except those
    named by their file (a STEP obstacle without id)."""
    names, node, parent = [], raw, None
    for part in loc:
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            break
        if isinstance(part, int) and parent in _LIST_KINDS and isinstance(node, dict):
            name = node.get("name" if parent == "rules" else "id")
            source_file = node.get("mesh") or node.get("step")
            if isinstance(source_file, dict):
                source_file = source_file.get("file")
            in_file = f" ({source_file})" if isinstance(source_file, str) else ""
            if isinstance(name, str) and name.strip():
                names.append(f"{_LIST_KINDS[parent]} {name!r}{in_file}")
            elif in_file:  # a STEP obstacle's ids come from its file
                names.append(f"{_LIST_KINDS[parent]} from {source_file}")
        parent = part
    return ", ".join(names)


def parse_loc(key: str) -> tuple:
    """'obstacles[3].box.size' -> ('obstacles', 3, 'box', 'size'): the inverse of format_loc."""
    return tuple(int(p) if p.isdigit() else p for p in re.findall(r"[^.\[\]]+", key))


def _error(raw: dict, source: str, key: str, reason: str) -> SceneError:
    """A SceneError at ``key`` naming the objects on its path (see describe)."""
    return SceneError(source, key, reason, describe(raw, parse_loc(key)))


def _translate(error: ValidationError, source: str, raw: dict) -> SceneError:
    first = error.errors()[0]
    reason = first["msg"].removeprefix("Value error, ")
    if "got" not in reason and first["type"] not in ("missing", "extra_forbidden"):
        reason += f", got {first.get('input')!r}"
    if first["type"] == "extra_forbidden":
        reason = "unknown key (check the spelling against docs/scene.md)"
    return SceneError(source, format_loc(first["loc"]), reason, describe(raw, tuple(first["loc"])))


def load_scene(path: str | Path) -> Scene:
    """Read and fully validate a scene file; SceneError names file, key path and reason."""
    path = Path(path)
    source = str(path)
    try:
        raw = yaml.load(path.read_text(), Loader=_SAFE_LOADER)
    except FileNotFoundError:
        raise SceneError(source, "", "scene file not found") from None
    except yaml.YAMLError as error:
        raise SceneError(source, "", f"not valid YAML: {error}") from None
    if not isinstance(raw, dict):
        raise SceneError(source, "", "must be a YAML mapping with name, layout, obstacles, rules, tasks")
    return scene_from_dict(raw, path)


def scene_from_dict(raw: dict, path: Path) -> Scene:
    """Validate an already parsed scene mapping; ``path`` names the source and anchors mesh paths."""
    try:
        scene = Scene.model_validate(raw)
    except ValidationError as error:
        raise _translate(error, str(path), raw) from None
    scene._path = path
    return _check_semantics(scene, raw)


def _split_steps(
    specs: list[ObstacleSpec], base_dir: Path, raw: dict, source: str, key: str
) -> tuple[list[ObstacleSpec], list[str]]:
    """The obstacles with every STEP file split into one obstacle per solid, and the key of each
    in the scene file (a file's solids share its entry's key)."""
    out, keys = [], []
    for j, spec in enumerate(specs):
        try:
            parts = spec.solids(base_dir)
        except ValueError as error:
            raise _error(raw, source, f"{key}[{j}].step", str(error)) from None
        out += parts
        keys += [f"{key}[{j}]"] * len(parts)
    return out, keys


def _check_semantics(scene: Scene, raw: dict) -> Scene:
    """The validated scene with STEP files split into solids; SceneError for what the schema cannot see."""
    source = str(scene.path)
    try:
        layout = scene.layout.space()
    except ValueError as error:
        raise SceneError(source, "layout", str(error)) from None

    obstacles, obstacle_keys = _split_steps(scene.obstacles, scene.base_dir, raw, source, "obstacles")
    scenarios, scenario_keys = [], []
    for i, scenario in enumerate(scene.scenarios):
        add, add_keys = _split_steps(scenario.add, scene.base_dir, raw, source, f"scenarios[{i}].add")
        modify, modify_keys = _split_steps(scenario.modify, scene.base_dir, raw, source, f"scenarios[{i}].modify")
        scenarios.append(scenario.model_copy(update={"add": add, "modify": modify}))
        scenario_keys.append((add_keys, modify_keys))
    scene = scene.model_copy(update={"obstacles": obstacles, "scenarios": scenarios})
    scene._meshes = {}

    _check_unique([o.id for o in scene.obstacles], obstacle_keys, raw, source)
    for key, items in (("tasks", scene.tasks), ("scenarios", scene.scenarios)):
        _check_unique([item.id for item in items], [f"{key}[{i}]" for i in range(len(items))], raw, source)

    for obstacle, key in zip(scene.obstacles, obstacle_keys):
        scene._meshes[obstacle.id] = _mesh_or_error(obstacle, scene.base_dir, raw, source, key)

    ids = set(scene._meshes)
    for i, rule in enumerate(scene.rules):
        if rule.target is not None and rule.target.startswith("obstacle:") and rule.target.split(":", 1)[1] not in ids:
            raise _error(raw, source, f"rules[{i}].target", f"no obstacle {rule.target.split(':', 1)[1]!r}")

    for i, task in enumerate(scene.tasks):
        for end in ("start", "target"):
            port: PortSpec = getattr(task, end)
            _check_port(port, task.diameter, layout, scene._meshes, raw, source, f"tasks[{i}].{end}")

    _check_port_clashes(scene, source)

    task_ids = {t.id for t in scene.tasks}
    for i, (scenario, (add_keys, modify_keys)) in enumerate(zip(scene.scenarios, scenario_keys)):
        key = f"scenarios[{i}]"
        if scenario.task is not None and scenario.task not in task_ids:
            raise _error(raw, source, f"{key}.task", f"no task {scenario.task!r}")
        current = set(ids)
        for spec, spec_key in zip(scenario.add, add_keys):
            if spec.id in current:
                raise _error(raw, source, f"{spec_key}.id", f"obstacle {spec.id!r} already exists")
            _mesh_or_error(spec, scene.base_dir, raw, source, spec_key)
            current.add(spec.id)
        for spec, spec_key in zip(scenario.modify, modify_keys):
            if spec.id not in current:
                raise _error(raw, source, f"{spec_key}.id", f"no obstacle {spec.id!r} to modify")
            _mesh_or_error(spec, scene.base_dir, raw, source, spec_key)
        for j, obstacle_id in enumerate(scenario.remove):
            if obstacle_id not in current:
                raise _error(raw, source, f"{key}.remove[{j}]", f"no obstacle {obstacle_id!r} to remove")
            current.discard(obstacle_id)  # so removing it twice is an error here, not half-way through applying
    return scene


def _port_straights(scene: Scene) -> list[tuple[int, str, str, np.ndarray, float]]:
    """(task index, task id, end, axis samples (K, 3) mm every <= 0.5 mm, diameter) of every port's
    straight: the fixed part of every route of that task."""
    from slpr_env_server.manufacturing import manufacturing_rules

    out = []
    for i, task in enumerate(scene.tasks):
        length = manufacturing_rules(scene.rules, task).port_straight_mm
        t = np.linspace(0.0, max(length, 0.0), max(int(np.ceil(length / 0.5)), 1) + 1)[:, None]
        for end in ("start", "target"):
            port: PortSpec = getattr(task, end)
            axis = np.asarray(port.point) + t * np.asarray(port.direction)
            out.append((i, task.id, end, axis, task.diameter))
    return out


def _check_port_clashes(scene: Scene, source: str) -> None:
    """Two tasks whose port straights come closer than their radii plus the pipes gap can never
    both be routed: refuse the scene, naming both tasks."""
    from scipy.spatial import cKDTree

    gap = max((r.gap for r in scene.rules if r.kind == "repulsive" and r.target == "pipes"), default=0.0)
    straights = _port_straights(scene)
    trees = [cKDTree(axis) for *_, axis, _ in straights]
    for a in range(len(straights)):
        for b in range(a + 1, len(straights)):
            ia, id_a, end_a, axis_a, d_a = straights[a]
            ib, id_b, end_b, axis_b, d_b = straights[b]
            if ia == ib:
                continue
            needed = 0.5 * (d_a + d_b) + gap
            distance = float(trees[b].query(axis_a, distance_upper_bound=needed)[0].min())
            if distance < needed:
                raise SceneError(
                    source, f"tasks[{ib}].{end_b}.point",
                    f"task {id_b!r} {end_b} port clashes with task {id_a!r} {end_a} port: their straights are "
                    f"{distance:.1f} mm apart (axis to axis), the pipes need {needed:.1f} mm "
                    f"(half of each diameter plus the {gap:g} mm pipes gap)",
                    subject=f"task {id_b!r}")


def _check_unique(ids: list[str], keys: list[str], raw: dict, source: str) -> None:
    seen: set[str] = set()
    for item, key in zip(ids, keys):
        if item in seen:
            raise _error(raw, source, f"{key}.id", f"duplicate id {item!r}")
        seen.add(item)


def _mesh_or_error(spec: ObstacleSpec, base_dir: Path, raw: dict, source: str, key: str) -> trimesh.Trimesh:
    try:
        return spec.to_mesh(base_dir)
    except ValueError as error:
        reason = f"solid {spec.id!r}: {error}" if spec.step is not None and spec.step.solid is not None else str(error)
        raise _error(raw, source, f"{key}.{spec.kind}", reason) from None


def _check_port(
    port: PortSpec, diameter: float, layout: LayoutSpace, meshes: dict[str, trimesh.Trimesh], raw: dict,
    source: str, key: str,
) -> None:
    stub = port.stub(diameter)
    names = ("point", "stub at one diameter", "stub at two diameters")
    inside_layout = layout.contains(stub)
    for name, ok, point in zip(names, inside_layout, stub):
        if not ok:
            raise _error(raw, source, f"{key}.point",
                         f"port {name} {point.round(1).tolist()} is outside the layout space")
    for obstacle_id, mesh in meshes.items():
        inside = mesh.contains(stub)
        for name, hit, point in zip(names, inside, stub):
            if hit:
                raise _error(raw, source, f"{key}.point",
                             f"port {name} {point.round(1).tolist()} is inside obstacle {obstacle_id!r}")
