"""The one validity definition: a route is valid only when the real geometry meets every rule.

Every method, `slpr evaluate`, both nodes, the bench, the layout and the demo call
`check_route`; the potential table guides learning and search but never decides validity.
Measured on the real geometry, not the table:

- the route closes at both ports, along their directions (rule "ports");
- every repulsive rule's gap (scene rules with kind repulsive): to the obstacle meshes (libigl
  signed distance, `exact_check`), to the casing / nacelle / z ends (the layout space's analytic
  surfaces) and to the other routed pipes registered in the environment (their centrelines);
  besides the declared gaps, nothing may be touched at all (the built-in rule "interference",
  gap 0, for obstacles, the layout boundary and pipes);
- the manufacturing rules (`slpr_env_server.manufacturing`): the smallest centreline bend radius
  (curvature of the NURBS), and the straight on each port's axis.

The centreline is sampled every `EXACT_STEP_MM` of arc length; each broken rule is reported once
per surface it is broken against, at its worst sample, with the shortfall in mm.
`check_shape` is check_route's own measure of the rules a shape breaks by itself (ports, bend
radius, port straights): a screen that can only turn a route down, never pass it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from slpr_env_server.layout_space import BoundaryDistances, to_cylindrical
from slpr_env_server.pipes import own_ids, pipes_gap, task_of_pipe
from slpr_planner.exact_check import mesh_signed_distance
from slpr_planner.nurbs import NurbsCurve
from slpr_planner.route import RuleViolation

EXACT_STEP_MM = 1.0
COARSE_EVERY = 16  # `_pipe_clearances`: the samples that bound the smallest pipe clearance first
STRAIGHT_STEP_MM = 0.1       # resolution of the port-straight measurement
STRAIGHT_TOLERANCE_MM = 0.01  # the centreline counts as on the port axis within this distance
GAP_TOLERANCE_MM = 1e-6
PORT_TOLERANCE_MM = 1e-3
PORT_TOLERANCE_DEG = 0.1
INTERFERENCE = "interference"
BOUNDARY_TARGETS = ("casing", "nacelle", "layout")


@dataclass
class Verdict:
    """What `check_route` found: the broken rules and the figures the metrics report (mm)."""

    violations: list[RuleViolation]
    min_clearance: float            # wall to the nearest obstacle or boundary surface
    nearest: str                    # that surface ("obstacle <id>" or "layout boundary")
    min_bend_radius: float          # inf when straight
    start_straight: float
    target_straight: float
    closest_pipe: str | None = None          # task id of the nearest other routed pipe
    closest_pipe_clearance: float | None = None  # wall to wall
    failed_rules: list[str] = field(default_factory=list)

    @property
    def valid(self) -> bool:
        return not self.violations

    def describe(self) -> str:
        return "; ".join(v.describe() for v in self.violations)


@dataclass
class _Samples:
    points: np.ndarray   # (N, 3) mm
    s: np.ndarray        # (N,) arc length from the start port, mm
    radius: float        # pipe radius, mm

    def violation(self, rule: str, margin: np.ndarray, detail: str) -> RuleViolation | None:
        """The worst sample where margin (clearance - gap, (N,)) is negative, as a violation."""
        worst = int(np.argmin(margin))
        if margin[worst] >= -GAP_TOLERANCE_MM:
            return None
        return RuleViolation(rule, float(self.s[worst]), tuple(self.points[worst].tolist()),
                             float(-margin[worst]), detail)


@dataclass
class Shape:
    """What `check_route` measures of a centreline before any clearance (`check_shape`): its
    exact samples, the "ports" rule, the smallest bend radius and the port straights, with the
    violations among them. A judgement given it (`check_route(..., shape=)`) does not measure
    them again."""

    samples: _Samples
    port: RuleViolation | None
    min_radius: float
    bend: RuleViolation | None
    straights: list[float]
    straight_violations: list[RuleViolation]

    @property
    def violations(self) -> list[RuleViolation]:
        return [v for v in [self.port, self.bend] if v is not None] + self.straight_violations


def check_route(environment, task, curve: NurbsCurve, shape: Shape | None = None) -> Verdict:
    """Judge a centreline for task on environment against every rule of its scene (shape: what
    `check_shape` measured of this very curve)."""
    shape = check_shape(environment, task, curve) if shape is None else shape
    samples = shape.samples
    surfaces = _surface_clearances(environment, samples)
    pipes = _pipe_clearances(environment, task, samples)
    violations = [v for v in [shape.port] if v is not None]
    violations += _gap_violations(environment, samples, surfaces, pipes)
    violations += [v for v in [shape.bend] if v is not None] + shape.straight_violations
    min_radius, straights = shape.min_radius, shape.straights

    boundary = {k: v for k, v in surfaces.items() if k == "layout boundary" or k.startswith("obstacle ")}
    nearest = min(boundary, key=lambda k: boundary[k].min())
    closest_pipe, closest_clearance = None, None
    routed = [key for key in pipes if task_of_pipe(key) is not None]  # not the reserved straights
    if routed:
        closest = min(routed, key=lambda k: pipes[k].min())
        closest_pipe, closest_clearance = task_of_pipe(closest), float(pipes[closest].min())
    return Verdict(violations, float(boundary[nearest].min()), nearest, min_radius, straights[0],
                   straights[1], closest_pipe, closest_clearance,
                   list(dict.fromkeys(v.rule for v in violations)))


def check_shape(environment, task, curve: NurbsCurve) -> Shape:
    """The rules a centreline breaks by its shape alone (the ports, the bend radius and the port
    straights), measured exactly as `check_route` measures them, without the clearances: a few ms
    where a whole judgement takes 20-40. A shape that breaks one is invalid whatever the geometry
    around it; none broken says nothing about validity (the polish gate screens with it, then
    hands it to `check_route`)."""
    total = curve.length()
    count = max(int(np.ceil(total / EXACT_STEP_MM - 1e-9)), 1)
    s = np.linspace(0.0, total, count + 1)
    u = curve.arc_length_parameters(s)
    samples = _Samples(curve.evaluate(u), s, task.diameter / 2)
    rules = environment.manufacturing(task)
    kappa = curve.curvature(u)
    worst = int(np.argmax(kappa))
    min_radius = float(np.inf) if kappa[worst] < 1e-12 else float(1.0 / kappa[worst])
    bend = None
    if min_radius < rules.min_bend_radius_mm * (1.0 - 1e-9):
        bend = RuleViolation(rules.bend_radius_rule, float(s[worst]), tuple(samples.points[worst].tolist()),
                             rules.min_bend_radius_mm - min_radius,
                             f"bend radius {min_radius:.1f} mm < {rules.min_bend_radius_mm:.1f} mm")
    straights, straight_violations = [], []
    for end in ("start", "target"):
        straight, where = _port_straight(curve, task, end, total, rules.port_straight_mm)
        straights.append(straight)
        if straight < rules.port_straight_mm - 1e-6:
            straight_violations.append(RuleViolation(
                rules.port_straight_rule, float(where), tuple(curve.evaluate(
                    curve.arc_length_parameters(np.array([where])))[0].tolist()),
                rules.port_straight_mm - straight,
                f"{end} straight {straight:.1f} mm < {rules.port_straight_mm:.1f} mm"))
    return Shape(samples, _port_violation(task, curve), min_radius, bend, straights, straight_violations)


def port_straight_violations(environment, task) -> dict[str, list[RuleViolation]]:
    """The gap rules broken on each port's straight ("start", "target"): the fixed part of every
    route of the task (the port-straight rule's length along the port axis), so no search can
    mend them. Arc lengths are measured from that port."""
    straight = environment.manufacturing(task).port_straight_mm
    d = np.linspace(0.0, straight, max(int(np.ceil(straight / EXACT_STEP_MM)), 1) + 1)
    out = {}
    for end in ("start", "target"):
        port = getattr(task, end)
        direction = np.asarray(port.direction, float)
        points = np.asarray(port.point, float) + d[:, None] * direction / np.linalg.norm(direction)
        samples = _Samples(points, d, task.diameter / 2)
        out[end] = _gap_violations(environment, samples, _surface_clearances(environment, samples),
                                   _pipe_clearances(environment, task, samples))
    return out


def _gap_violations(environment, samples: _Samples, surfaces: dict[str, np.ndarray],
                    pipes: dict[str, np.ndarray]) -> list[RuleViolation]:
    """Every gap rule broken at the samples, given their clearances to surfaces and pipes."""
    found = []
    for name, target, gap in _gap_rules(environment.scene.rules):
        for detail, clearance in _selected(target, surfaces, pipes, environment):
            violation = samples.violation(name, clearance - gap, detail)
            if violation is not None:
                found.append(violation)
    return found


def _gap_rules(specs) -> list[tuple[str, str, float]]:
    """(rule name, target, gap mm) of every repulsive rule, plus the built-in no-touching ones."""
    declared = [(r.name, r.target, float(r.gap)) for r in specs if r.kind == "repulsive"]
    return declared + [(INTERFERENCE, "obstacles", 0.0), (INTERFERENCE, "layout", 0.0),
                       (INTERFERENCE, "pipes", 0.0)]


def _selected(target: str, surfaces: dict[str, np.ndarray], pipes: dict[str, np.ndarray],
              environment) -> list[tuple[str, np.ndarray]]:
    """(detail, wall clearance (N,)) of the surfaces a rule's target picks."""
    if target == "pipes":
        return list(pipes.items())
    if target in BOUNDARY_TARGETS:
        return [(target, surfaces[target])]
    if target.startswith("obstacle:"):
        key = f"obstacle {target.split(':', 1)[1]}"
        return [(key, surfaces[key])] if key in surfaces else []
    attractive_only = target == "attractive"
    return [(f"obstacle {c.id}", surfaces[f"obstacle {c.id}"]) for c in environment.components()
            if c.kind == "obstacle" and (c.attractive or not attractive_only)]


def _surface_clearances(environment, samples: _Samples) -> dict[str, np.ndarray]:
    """Pipe-wall clearance (N,) mm to each obstacle mesh and to each boundary surface.

    Exact for every mesh that can matter; a mesh whose bounding box is farther from every sample
    than both the largest declared gap and the nearest surface measured gets that lower bound
    instead (a route passes near two or three of the scene's meshes: the libigl signed distance
    of the others was 40% of a judgement). Outside its box a point is outside the mesh, and the
    box is nearer than the mesh, so no rule broken and no nearest surface changes."""
    zrt = to_cylindrical(samples.points)
    distances = BoundaryDistances(environment.layout, zrt[:, 0], zrt[:, 1])
    out = {"casing": distances.casing - samples.radius, "nacelle": distances.nacelle - samples.radius,
           "layout": distances.layout - samples.radius}
    out["layout boundary"] = out["layout"]
    largest_gap = max([float(r.gap) for r in environment.scene.rules if r.kind == "repulsive"] + [0.0])
    nearest = float(out["layout"].min())
    meshes = environment.obstacle_meshes()
    bounds = {obstacle_id: _box_distance(samples.points, mesh.bounds) - samples.radius
              for obstacle_id, mesh in meshes.items()}
    for obstacle_id in sorted(meshes, key=lambda key: bounds[key]):
        key = f"obstacle {obstacle_id}"
        if bounds[obstacle_id] > max(largest_gap, nearest) + GAP_TOLERANCE_MM:
            out[key] = np.full(len(samples.points), bounds[obstacle_id])
            continue
        mesh = meshes[obstacle_id]
        out[key] = mesh_signed_distance(samples.points, mesh.vertices, mesh.faces) - samples.radius
        nearest = min(nearest, float(out[key].min()))
    return out


def _box_distance(points: np.ndarray, box: np.ndarray) -> float:
    """The smallest distance (mm) from points (N, 3) to the axis-aligned box [[lo], [hi]]."""
    outside = np.maximum(np.maximum(box[0] - points, points - box[1]), 0.0)
    return float(np.sqrt((outside ** 2).sum(axis=1)).min())


def _pipe_clearances(environment, task, samples: _Samples) -> dict[str, np.ndarray]:
    """Wall-to-wall clearance (N,) mm to every routed pipe and reserved port straight but the
    task's own, by EC id: exact wherever it is below the pipes gap or is the smallest, inf (or a
    lower bound, below) elsewhere. Every COARSE_EVERY-th sample first bounds the smallest from above, and the search
    for the others stops beyond that bound (each of 12 pipes cost 20 ms a judgement at 1 mm
    samples; the verdict is the same). A pipe whose centreline's bounding box is farther from
    every sample than the pipes gap (and, for a routed pipe, than the closest routed pipe measured)
    gets that lower bound instead: it breaks no rule and is not the closest (25 pipes and
    reservations of the default layout were 64% of a judgement)."""
    own = own_ids(task.id)
    gap = pipes_gap(environment.scene.rules)
    others = [pipe for pipe in [*environment.pipes(), *environment.reserved_straights()] if pipe.id not in own]
    low = {pipe.id: _box_distance(samples.points, np.array([pipe.centerline.min(axis=0),
                                                            pipe.centerline.max(axis=0)]))
           - pipe.diameter / 2 - samples.radius for pipe in others}
    out, closest = {}, np.inf  # closest: the least clearance to a routed pipe measured so far
    for pipe in sorted(others, key=lambda p: low[p.id]):
        routed = task_of_pipe(pipe.id) is not None
        if low[pipe.id] > (max(gap, closest) if routed else gap) + GAP_TOLERANCE_MM:
            out[pipe.id] = np.full(len(samples.points), low[pipe.id])
            continue
        bound = float(pipe.distance(samples.points[::COARSE_EVERY]).min())
        cutoff = max(bound, gap + samples.radius) + 1.0
        out[pipe.id] = pipe.distance(samples.points, cutoff=cutoff) - samples.radius
        if routed:
            closest = min(closest, float(out[pipe.id].min()))
    return {pipe.id: out[pipe.id] for pipe in others}  # in the environment's order, as the violations are


def _port_violation(task, curve: NurbsCurve) -> RuleViolation | None:
    """The "ports" rule: the curve starts and ends at the ports, along their directions."""
    u0, u1 = curve.domain
    ends = curve.evaluate([u0, u1])
    tangents = curve.derivative([u0, u1])
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-300)
    length = curve.length()
    expected = [(task.start, np.asarray(task.start.direction, float), "start", 0.0),
                (task.target, -np.asarray(task.target.direction, float), "target", length)]
    for (port, direction, name, s), end, tangent in zip(expected, ends, tangents):
        gap = float(np.linalg.norm(end - np.asarray(port.point, float)))
        if gap > PORT_TOLERANCE_MM:
            return RuleViolation("ports", s, tuple(end.tolist()), gap,
                                 f"the route does not reach the {name} port")
        angle = float(np.degrees(np.arccos(np.clip(
            tangent @ (direction / np.linalg.norm(direction)), -1.0, 1.0))))
        if angle > PORT_TOLERANCE_DEG:
            return RuleViolation("ports", s, tuple(end.tolist()), 0.0,
                                 f"the route leaves the {name} port direction by {angle:.2f} deg")
    return None


def _port_straight(curve: NurbsCurve, task, end: str, total: float, required: float
                   ) -> tuple[float, float]:
    """(length mm of centreline on the port's axis from the port, arc length where it leaves)."""
    port = task.start if end == "start" else task.target
    point = np.asarray(port.point, float)
    direction = np.asarray(port.direction, float)
    direction /= np.linalg.norm(direction)
    reach = min(total, max(2.0 * required, required + 10.0))
    d = np.arange(0.0, reach + STRAIGHT_STEP_MM, STRAIGHT_STEP_MM)
    d = d[d <= reach]
    s = d if end == "start" else total - d
    points = curve.evaluate(curve.arc_length_parameters(s))
    off_axis = np.linalg.norm(np.cross(points - point, direction), axis=1)
    ahead = (points - point) @ direction >= -STRAIGHT_TOLERANCE_MM
    on_axis = (off_axis <= STRAIGHT_TOLERANCE_MM) & ahead
    leaves = np.flatnonzero(~on_axis)
    straight = float(d[leaves[0] - 1]) if len(leaves) and leaves[0] > 0 else (0.0 if len(leaves) else float(d[-1]))
    return straight, float(s[min(leaves[0], len(s) - 1)] if len(leaves) else s[-1])
