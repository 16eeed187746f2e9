"""Random routing tasks over one engine: the training distribution of an engine-level policy.

A real task joins two ports a few centimetres above the casing or on an accessory's face,
leaving along the engine axis, tangentially or radially. The sampler draws port pairs of that
kind (beyond the paper, whose agent learns one pipe at a time):

- a port on the casing: theta uniform, z uniform, 1 diameter + the boundary gap to ~90 mm above
  the casing, leaving axially (+-z, 60%), tangentially (25%) or radially outward (15%);
- a port on an accessory face (``accessory_fraction``): a point on an obstacle mesh, off its
  face by the clearance gap and the pipe radius plus a margin, leaving along the face normal;
- a local pair (``local_fraction``): the target within ~600 mm of the start along the casing,
  so short obstructed pipes, the ones that need detours next to a port, are drawn often;
- an obstructed pair (``obstructed_fraction``): redrawn until the path that follows the annulus
  from one port to the other (linear in rho, theta, z) runs into a repulsive zone, so the policy
  learns detours round accessories and not only the way round the engine (the issue's
  experiment: weighting training toward obstructed ports restored the success it had lost).

A port is kept only when its straight (the port-straight rule, `ports.py`) and the stub beyond
it are clean in the potential table, so every task can be routed by the rules. The scene's own
tasks are left out unless asked: held-out evaluation means new tasks of the same engine.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slpr_env_server.scene import PortSpec, TaskSpec
from slpr_planner.ports import STUB_POINTS, port_control_points

_AXIAL, _TANGENTIAL = 0.60, 0.25  # the rest radial
_CASING_OFFSET_MAX_MM = 90.0
_LOCAL_REACH_MM = 600.0
_MIN_PORT_DISTANCE_MM = 150.0  # between the inner stub ends of a pair
_STUB_SAMPLE_MM = 5.0
_TRIES_PER_TASK = 50


class TaskSamplingError(RuntimeError):
    """The engine leaves too little free space to draw ports (str() says where it failed)."""


@dataclass(frozen=True)
class TaskDistribution:
    """What random tasks look like: the fractions of the module docstring."""

    local_fraction: float = 0.6
    accessory_fraction: float = 0.2
    obstructed_fraction: float = 0.0


class TaskSampler:
    """Draws valid random tasks of one diameter on an environment (its table and meshes)."""

    def __init__(self, environment, diameter: float, rng: np.random.Generator,
                 distribution: TaskDistribution = TaskDistribution()) -> None:
        self.environment = environment
        self.diameter = float(diameter)
        self.rng = rng
        self.distribution = distribution
        self.table = environment.table(self.diameter)
        self.layout = environment.layout
        probe = TaskSpec(id="probe", diameter=self.diameter,
                         start=PortSpec(point=(0, 0, 0), direction=(0, 0, 1)),
                         target=PortSpec(point=(0, 0, 1), direction=(0, 0, 1)))
        self.straight_mm = float(environment.manufacturing(probe).port_straight_mm)
        self._faces = self._accessory_faces()
        self._count = 0

    def sample(self, count: int, prefix: str = "random") -> list[TaskSpec]:
        """count tasks with ids prefix-0, prefix-1, ...; raises TaskSamplingError when the
        engine leaves no room for ports."""
        return [self._task(f"{prefix}-{self._next()}") for _ in range(count)]

    def _next(self) -> int:
        self._count += 1
        return self._count - 1

    def _task(self, task_id: str) -> TaskSpec:
        obstructed = self.rng.random() < self.distribution.obstructed_fraction
        for attempt in range(_TRIES_PER_TASK):
            start = self._port()
            if start is None:
                continue
            local = self.rng.random() < self.distribution.local_fraction
            target = self._port(near=start[0] if local else None)
            if target is None:
                continue
            task = TaskSpec(id=task_id, diameter=self.diameter,
                            start=PortSpec(point=tuple(start[0]), direction=tuple(start[1])),
                            target=PortSpec(point=tuple(target[0]), direction=tuple(target[1])))
            a, b = port_control_points(task, self.straight_mm)
            if np.linalg.norm(a[-1] - b[0]) < _MIN_PORT_DISTANCE_MM:
                continue
            # an obstructed pair is wanted for the first half of the tries, then any pair
            if not obstructed or attempt >= _TRIES_PER_TASK // 2 or self._blocked(a[-1], b[0]):
                return task
        raise TaskSamplingError(
            f"no valid port pair of diameter {self.diameter:g} mm in {_TRIES_PER_TASK} tries: "
            f"the layout space of '{self.environment.scene.name}' leaves too little free room")

    def _port(self, near: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """(point, unit direction) of one port whose stub is clean, or None for this try."""
        if self._faces is not None and self.rng.random() < self.distribution.accessory_fraction:
            port = self._accessory_port(near)
        else:
            port = self._casing_port(near)
        if port is None or not self._stub_clean(*port):
            return None
        return port

    def _casing_port(self, near: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        layout, rng = self.layout, self.rng
        margin = self.straight_mm + self.diameter
        if near is None:
            theta = rng.uniform(-np.pi, np.pi)
            z = rng.uniform(layout.z_min + margin, layout.z_max - margin)
        else:
            rho0 = np.hypot(near[0], near[1])
            theta = np.arctan2(near[1], near[0]) + rng.uniform(-1, 1) * _LOCAL_REACH_MM / rho0
            z = float(np.clip(near[2] + rng.uniform(-1, 1) * _LOCAL_REACH_MM,
                              layout.z_min + margin, layout.z_max - margin))
        low = self.diameter + 2.0 * self._boundary_gap()
        offset = rng.uniform(low, max(_CASING_OFFSET_MAX_MM, low + 1.0))
        rho = float(layout.casing_radius(z)) + offset
        point = np.array([rho * np.cos(theta), rho * np.sin(theta), z])
        radial = np.array([np.cos(theta), np.sin(theta), 0.0])
        tangential = np.array([-np.sin(theta), np.cos(theta), 0.0])
        pick = rng.random()
        if pick < _AXIAL:
            direction = np.array([0.0, 0.0, rng.choice([-1.0, 1.0])])
        elif pick < _AXIAL + _TANGENTIAL:
            direction = rng.choice([-1.0, 1.0]) * tangential
        else:
            direction = radial
        return point, direction

    def _accessory_port(self, near: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
        points, normals = self._faces
        if near is not None:
            close = np.flatnonzero(np.linalg.norm(points - near, axis=1) <= _LOCAL_REACH_MM)
            if close.size == 0:
                return None
            i = int(self.rng.choice(close))
        else:
            i = int(self.rng.integers(len(points)))
        off = self._clearance_gap() + 0.5 * self.diameter + 2.0
        return points[i] + off * normals[i], normals[i].copy()

    def _accessory_faces(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Points and outward normals on the obstacle meshes, area-weighted, or None without
        obstacles."""
        meshes = list(self.environment.obstacle_meshes().values())
        if not meshes:
            return None
        import trimesh

        points, normals = [], []
        for mesh in meshes:
            p, faces = trimesh.sample.sample_surface(mesh, 400, seed=int(self.rng.integers(2**31)))
            points.append(p)
            normals.append(mesh.face_normals[faces])
        return np.concatenate(points), np.concatenate(normals)

    def _blocked(self, a: np.ndarray, b: np.ndarray) -> bool:
        """The annulus-following path from a to b (linear in rho, theta, z) is not clean."""
        ra, rb = np.hypot(a[0], a[1]), np.hypot(b[0], b[1])
        ta = np.arctan2(a[1], a[0])
        turn = np.angle(np.exp(1j * (np.arctan2(b[1], b[0]) - ta)))
        t = np.linspace(0.0, 1.0, max(8, int(np.linalg.norm(b - a) / _STUB_SAMPLE_MM)))
        rho, theta, z = ra + t * (rb - ra), ta + t * turn, a[2] + t * (b[2] - a[2])
        path = np.column_stack([rho * np.cos(theta), rho * np.sin(theta), z])
        return bool(self.table.violations(path).any())

    def _stub_clean(self, point: np.ndarray, direction: np.ndarray) -> bool:
        """The port's stub (all STUB_POINTS control points, the straight and beyond) is clean."""
        reach = (STUB_POINTS - 1) * self.straight_mm * 12.0 / 23.0 + self.diameter
        t = np.arange(0.0, reach + 1e-9, _STUB_SAMPLE_MM)
        samples = point[None, :] + t[:, None] * direction[None, :]
        return not bool(self.table.violations(samples).any())

    def _gap(self, target_kind: str) -> float:
        gaps = [float(r.gap) for r in self.environment.scene.rules
                if r.kind == "repulsive" and r.target == target_kind and r.gap is not None]
        return max(gaps, default=0.0)

    def _boundary_gap(self) -> float:
        return self._gap("layout")

    def _clearance_gap(self) -> float:
        return self._gap("obstacles")
