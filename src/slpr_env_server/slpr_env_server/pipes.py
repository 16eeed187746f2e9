"""Previously routed pipes as ECs, so later pipes keep clearance from them (multi-pipe routing), the
port straights a layout reserves for its tasks, and the pipe-clearance check the env_server makes
when a pipe is registered.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from slpr_env_server.components import CylindricalBounds, ExternalComponent
from slpr_env_server.layout_space import to_cylindrical
from slpr_env_server.octree import theta_span

CENTERLINE_SPACING = 1.0  # mm between centreline samples: the distance errs high by at most half of it
# centreline samples per piece of a pipe's bounds (`RoutedPipe.pieces`): the bounding box of a 1.7 m
# pipe held 15 times the table cells its field reaches, the pieces' boxes about 2 times
PIECE_SAMPLES = 64
PIPE_PREFIX = "pipe:"  # the EC id of a task's routed pipe: pipe:<task id>
STRAIGHTS_PREFIX = "straights:"  # the EC id of a task's reserved port straights: straights:<task id>
PIPE_KINDS = ("pipe", "straights")  # the EC kinds the `pipes` rules keep their gap from
# A registered centreline is the route's curve sampled every 5 mm (chord error below 0.1 mm on the
# tightest 2 D bend), while planners judge the curve itself: a registration may measure this much
# closer than the route was judged and still be the same valid route.
REGISTRATION_TOLERANCE_MM = 0.1
# A layout reserves each port's straight and this many bend radii more along its axis: the room a
# route needs to turn off the straight (the planners' lead control point sits there,
# ``nurbs_fit.LEAD_RADII``). With the straight alone, pipe-1 of the default engine was laid across
# pipe-5's target approach, 77 mm from the port (21.7 mm into the gap), and pipe-5 waited for a
# probe and a rip-up in most layouts and service runs.
LEAD_IN_RADII = 1.5


def pipe_id(task_id: str) -> str:
    """The EC id under which the environment holds task_id's routed pipe."""
    return PIPE_PREFIX + task_id


def straights_id(task_id: str) -> str:
    """The EC id under which the environment holds task_id's reserved port straights."""
    return STRAIGHTS_PREFIX + task_id


def own_ids(task_id: str) -> list[str]:
    """The ECs that are task_id's own, never its obstacles: its routed pipe and its port straights."""
    return [pipe_id(task_id), straights_id(task_id)]


def task_of_pipe(component_id: str) -> str | None:
    """The task id of a routed pipe's EC id, None for any other id."""
    return component_id[len(PIPE_PREFIX):] if component_id.startswith(PIPE_PREFIX) else None


class RoutedPipe(ExternalComponent):
    """A routed pipe: centreline (N,3) mm and outer ``diameter`` mm; distance is to the pipe's outer wall."""

    kind = "pipe"

    def __init__(self, pipe_id: str, centerline: np.ndarray, diameter: float):
        centerline = np.asarray(centerline, dtype=float)
        if centerline.ndim != 2 or centerline.shape[1] != 3 or len(centerline) < 2:
            raise ValueError(f"centerline must be an (N,3) array with N >= 2, got shape {centerline.shape}")
        if not np.all(np.isfinite(centerline)):
            raise ValueError("centerline has non-finite coordinates")
        if not diameter > 0.0:
            raise ValueError(f"diameter must be positive, got {diameter}")
        self.id = pipe_id
        self.diameter = float(diameter)
        self.centerline = centerline
        self._index([_resample(centerline, CENTERLINE_SPACING)])

    def _index(self, runs: list[np.ndarray]) -> None:
        """Index the samples of the pipe's runs (polylines sampled CENTERLINE_SPACING apart)."""
        self.samples = np.vstack(runs)
        self._tree = cKDTree(self.samples)
        self._box = (self.samples.min(axis=0), self.samples.max(axis=0))
        self.margin = 0.5 * self.diameter
        self.distance_error = 0.5 * CENTERLINE_SPACING
        self.bounds = _bounds(to_cylindrical(self.samples))
        pieces = []
        for run in runs:
            zrt = to_cylindrical(run)
            pieces += [_bounds(zrt[i:i + PIECE_SAMPLES + 1]) for i in range(0, max(len(zrt) - 1, 1), PIECE_SAMPLES)]
        self._pieces = tuple(pieces)

    @property
    def pieces(self) -> tuple[CylindricalBounds, ...]:
        """The bounds of every PIECE_SAMPLES centreline samples of each run (neighbours share one)."""
        return self._pieces

    def distance(self, points: np.ndarray, cutoff: float = np.inf) -> np.ndarray:
        """Exact below cutoff, inf where the wall is farther: the tree then stops searching early
        (a table update of a 1.7 m pipe queries 10^5 cell centres, most of them far away), and
        points outside the samples' box grown by the cutoff are not searched at all (most of a
        new pipe's samples, against most registered pipes, when the env_server checks it)."""
        points = np.asarray(points, dtype=float)
        bound = cutoff + 0.5 * self.diameter
        if not np.isfinite(bound):
            return self._tree.query(points)[0] - 0.5 * self.diameter
        low, high = self._box
        near = np.flatnonzero(np.all((points >= low - bound) & (points <= high + bound), axis=1))
        axis_distance = np.full(len(points), np.inf)
        if near.size:
            axis_distance[near] = self._tree.query(points[near], distance_upper_bound=bound)[0]
        return axis_distance - 0.5 * self.diameter


class PortStraights(RoutedPipe):
    """The two port straights of a layout task (each ``straight_mm`` along its port's direction)
    and their lead-ins (``lead_in_mm`` more along it): every route of the task runs along the
    straights and turns off them there, so no other pipe of the layout may come within the pipes
    gap of them, routed or not yet. A layout reserves them from its start (a pipe laid across one
    would be ripped up later); ``centerline`` is the two segments' four end points."""

    kind = "straights"

    def __init__(self, task, straight_mm: float, lead_in_mm: float = 0.0):
        ends = []
        reach = float(straight_mm) + float(lead_in_mm)
        for port in (task.start, task.target):
            point, direction = np.asarray(port.point, float), np.asarray(port.direction, float)
            ends.append(np.vstack([point, point + reach * direction / np.linalg.norm(direction)]))
        self.id = straights_id(task.id)
        self.diameter = float(task.diameter)
        self.centerline = np.vstack(ends)
        self._index([_resample(segment, CENTERLINE_SPACING) for segment in ends])


def pipes_gap(rules: Sequence) -> float:
    """The wall-to-wall gap (mm) the scene's repulsive `pipes` rules ask (0: pipes may only not touch)."""
    return max([float(rule.gap) for rule in rules if rule.target == "pipes" and rule.kind == "repulsive"] + [0.0])


@dataclass(frozen=True)
class PipeClash:
    """A registered pipe that a new pipe comes closer to than the gap: its EC id, the wall-to-wall
    clearance and the gap (mm)."""

    pipe_id: str
    clearance: float
    gap: float

    def describe(self) -> str:
        return f"{self.clearance:.1f} mm from {self.pipe_id} (pipes gap {self.gap:g} mm)"


def clashing_pipes(candidate: RoutedPipe, registered: Iterable[RoutedPipe], gap_mm: float) -> list[PipeClash]:
    """The registered pipes and reserved port straights (other than the candidate's own) that the
    candidate's wall comes closer to than gap_mm, less REGISTRATION_TOLERANCE_MM. The same measure
    as validity.check_route's pipes rule (RoutedPipe.distance from the route's samples, minus its
    radius), on the env_server's pipes."""
    task = task_of_pipe(candidate.id)
    own = own_ids(task) if task is not None else [candidate.id]
    clashes = []
    for pipe in registered:
        if pipe.id in own:
            continue
        # a clash is closer than the gap: the search may stop there (inf when no sample is)
        clearance = float(pipe.distance(candidate.samples, cutoff=gap_mm + candidate.margin).min()) - candidate.margin
        if clearance < gap_mm - REGISTRATION_TOLERANCE_MM:
            clashes.append(PipeClash(pipe.id, clearance, gap_mm))
    return clashes


def _bounds(zrt: np.ndarray) -> CylindricalBounds:
    start, width = theta_span(zrt[:, 2])
    return CylindricalBounds(zrt[:, 0].min(), zrt[:, 0].max(), zrt[:, 1].min(), zrt[:, 1].max(), start, width)


def _resample(polyline: np.ndarray, spacing: float) -> np.ndarray:
    """Points along a polyline no more than ``spacing`` mm apart, including every vertex."""
    a, b = polyline[:-1], polyline[1:]
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / spacing).astype(np.int64))
    segment = np.repeat(np.arange(len(a)), n)
    step = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n) + 1  # 1..n along each segment
    t = (step / n[segment])[:, None]
    return np.vstack([polyline[:1], a[segment] + t * (b - a)[segment]])
