"""The route JSON: the one result format every method writes and outside tools read.

Millimetres throughout. `curve` fully defines the centreline (full control polygon including the
six port points, knot vector of length n + degree + 1). A failed search has success false, a
message saying why, and `curve`/`metrics` null when it produced no closed route.
`metrics.min_bend_radius` is null for a route without any bend (a straight line).
Extra metrics beyond the contract: `raw_length` (length before polishing, null if none),
`table_verdict` (zero violation points on the table's conservative zones: false for a route
slpr tightened towards the true gap, `polish.tighten_route`; it guides, never judges),
`exact_verdict` (every rule holds on the real geometry: `slpr_planner.validity`),
`min_bend_radius_d` (the tightest bend in pipe diameters), `start_straight` / `target_straight`
(mm of centreline on each port's axis), `closest_pipe` and `closest_pipe_clearance` (the nearest
other routed pipe and the wall-to-wall gap, mm, when the route was judged: a pipe registered later
is not counted) and `failed_rules` (names of the rules the route breaks). `violations` lists each broken rule once: its name, where (arc length from the start
port and the point, mm) and by how much (mm).
`error_code` is the name of the failure's code (`slpr_planner.error_codes.ErrorCode`: NONE for a
valid route, RULE_VIOLATED when `failed_rules` names what broke, ...); files written before it
existed read as the code their other fields imply.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from slpr_planner.error_codes import ErrorCode, code_of
from slpr_planner.nurbs import NurbsCurve


class RouteFileError(ValueError):
    """A route JSON that cannot be read; str() names the file, the field and the fix."""


@dataclass
class RuleViolation:
    """One rule a route breaks, at its worst place: arc length (mm from the start port), the
    centreline point (mm), and the shortfall (mm: gap missing, bend radius missing, straight
    missing)."""

    rule: str
    arc_length: float
    point: tuple[float, float, float]
    amount: float
    detail: str = ""

    def describe(self) -> str:
        x, y, z = self.point
        what = f"{self.rule} ({self.detail})" if self.detail else self.rule
        return (f"{what} broken by {self.amount:.2f} mm at s = {self.arc_length:.1f} mm "
                f"({x:.1f}, {y:.1f}, {z:.1f})")

    def to_dict(self) -> dict:
        return {"rule": self.rule, "arc_length": float(self.arc_length),
                "point": [float(v) for v in self.point], "amount": float(self.amount),
                "detail": self.detail}

    @classmethod
    def from_dict(cls, data: dict, where: str) -> "RuleViolation":
        try:
            return cls(str(data["rule"]), float(data["arc_length"]),
                       tuple(float(v) for v in data["point"]), float(data["amount"]),
                       str(data.get("detail", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise RouteFileError(f"{where}: bad violation entry {data!r}: {exc}") from None


@dataclass
class RouteMetrics:
    """Figures every method is judged by (evaluation.evaluate_route)."""

    length: float                 # mm
    mean_potential: float         # mean table potential of the 5 mm samples
    violation_points: int         # samples in any repulsive zone
    control_points: int           # free control points the method chose
    min_bend_radius: float        # mm; inf when straight (null in JSON)
    min_clearance: float          # mm, exact pipe-wall clearance to meshes and boundaries
    time_s: float = 0.0
    raw_length: float | None = None
    table_verdict: bool = False
    exact_verdict: bool = False
    min_bend_radius_d: float | None = None   # min_bend_radius / diameter; None when straight
    start_straight: float = 0.0              # mm on the start port's axis
    target_straight: float = 0.0             # mm on the target port's axis
    closest_pipe: str | None = None          # task id of the nearest other routed pipe
    closest_pipe_clearance: float | None = None  # mm, wall to wall
    failed_rules: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["min_bend_radius"] = None if math.isinf(self.min_bend_radius) else self.min_bend_radius
        return out

    @classmethod
    def from_dict(cls, data: dict, where: str) -> "RouteMetrics":
        names = {f.name for f in fields(cls)}
        required = {"length", "mean_potential", "violation_points", "control_points",
                    "min_bend_radius", "min_clearance", "time_s"}
        missing = required - set(data)
        if missing:
            raise RouteFileError(f"{where}: metrics is missing {sorted(missing)}")
        values = {k: v for k, v in data.items() if k in names}
        values["failed_rules"] = list(values.get("failed_rules") or [])
        if values["min_bend_radius"] is None:
            values["min_bend_radius"] = math.inf
        try:
            return cls(**values)
        except TypeError as exc:
            raise RouteFileError(f"{where}: bad metrics: {exc}") from None


@dataclass
class Route:
    """One routing result (the route JSON contract)."""

    task: str
    method: str
    scene: str
    diameter: float
    success: bool
    message: str = ""
    scenario: str | None = None
    curve: NurbsCurve | None = None
    metrics: RouteMetrics | None = None
    violations: list[RuleViolation] = field(default_factory=list)
    extras: dict = field(default_factory=dict)  # in-memory only (e.g. the bend table)
    error_code: str = ""  # an ErrorCode name; empty: implied by success and failed_rules (see `code`)

    @property
    def code(self) -> ErrorCode:
        """Why the route failed (NONE when it is valid)."""
        return code_of(self.success, "" if self.success else self.error_code,
                       self.metrics.failed_rules if self.metrics is not None else None)

    def to_dict(self) -> dict:
        return {
            "task": self.task, "method": self.method, "scene": self.scene,
            "scenario": self.scenario, "success": bool(self.success), "message": self.message,
            "diameter": float(self.diameter),
            "curve": None if self.curve is None else self.curve.to_dict(),
            "metrics": None if self.metrics is None else self.metrics.to_dict(),
            "violations": [v.to_dict() for v in self.violations],
            "error_code": self.code.name,
        }

    def to_json(self, path: str | Path | None = None) -> str:
        """The JSON text; also written to path when given."""
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, data: dict, where: str = "route") -> "Route":
        if not isinstance(data, dict):
            raise RouteFileError(f"{where}: expected a JSON object")
        missing = {"task", "method", "scene", "success", "diameter", "curve"} - set(data)
        if missing:
            raise RouteFileError(f"{where}: missing keys {sorted(missing)}")
        try:
            diameter = float(data["diameter"])
        except (TypeError, ValueError):
            raise RouteFileError(f"{where}: diameter must be a number in mm") from None
        if not diameter > 0:
            raise RouteFileError(f"{where}: diameter must be > 0 mm, got {diameter}")
        curve = None
        if data["curve"] is not None:
            try:
                curve = NurbsCurve.from_dict(data["curve"])
            except (ValueError, TypeError) as exc:
                raise RouteFileError(f"{where}: curve: {exc}") from None
        elif data["success"]:
            raise RouteFileError(f"{where}: a successful route needs a curve")
        metrics = None
        if data.get("metrics"):  # {} or null: a centreline made elsewhere, metrics still to compute
            metrics = RouteMetrics.from_dict(data["metrics"], where)
        violations = [RuleViolation.from_dict(v, where) for v in data.get("violations") or []]
        error_code = str(data.get("error_code") or "")
        if error_code and error_code not in ErrorCode.__members__:
            raise RouteFileError(f"{where}: error_code {error_code!r} is not one of "
                                 f"{', '.join(ErrorCode.__members__)}")
        return cls(task=str(data["task"]), method=str(data["method"]), scene=str(data["scene"]),
                   scenario=data.get("scenario"), success=bool(data["success"]),
                   message=str(data.get("message", "")), diameter=diameter, curve=curve,
                   metrics=metrics, violations=violations, error_code=error_code)

    @classmethod
    def from_json(cls, path: str | Path) -> "Route":
        """Read and validate a route JSON file (RouteFileError for user mistakes)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise RouteFileError(f"{path}: no such route file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise RouteFileError(f"{path}: cannot read: {exc}") from None
        except json.JSONDecodeError as exc:
            raise RouteFileError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
        return cls.from_dict(data, str(path))
