"""Rational B-spline (NURBS) centrelines of free-form pipes (Eq. 2-4 of the paper).

A NURBS curve is evaluated as a plain B-spline in homogeneous coordinates (w*P, w) with
scipy's ``BSpline``; the rational point and its derivatives follow from the quotient rule
C^(k) = (A^(k) - sum_{i=1..k} binom(k, i) W^(i) C^(k-i)) / W, where A = sum N w P and W = sum N w.

`OpenRoute` is the incremental construction the RL search uses: an open curve that grows by one
segment per appended control point without moving the segments already built, and `close()`
turns it into the clamped, port-tangent route.
"""
from __future__ import annotations

from functools import cached_property
from math import comb

import numpy as np
from scipy.interpolate import BSpline

# Gauss-Legendre nodes per knot-span piece and pieces per span: exact to ~1e-10 relative for
# the smooth cubic spans of a route (checked against a dense polyline in tests).
_GAUSS = np.polynomial.legendre.leggauss(16)
_PIECES_PER_SPAN = 4
# The arc-length grid (`arc_length_parameters`): intervals per span, and its quadrature: within
# 1/128 of a span the speed is nearly constant, and 5 nodes are as exact there as 16 (below 1e-12 mm)
_ARC_SAMPLES_PER_SPAN = 128
_FINE_GAUSS = np.polynomial.legendre.leggauss(5)
# `arc_length_parameters`: its Hermite slopes' bound, in chord slopes (monotone at 3 or less)
_MAX_SLOPE = 3.0
# Parameter samples per knot span used to tabulate arc length and curvature.
_SAMPLES_PER_SPAN = 64


def basis_matrix(knots: np.ndarray, degree: int, u: np.ndarray) -> np.ndarray:
    """Dense B-spline basis N_{i,p}(u_k), shape (K, n), for batched evaluation of many curves.

    With B = basis_matrix(...) and control points/weights of any batch shape, a rational curve
    is (B @ (w[:, None] * P)) / (B @ w)[:, None]; the same matrix works in torch.
    """
    u = np.clip(np.asarray(u, dtype=float), knots[degree], knots[len(knots) - degree - 1])
    return BSpline.design_matrix(u, np.asarray(knots, dtype=float), degree).toarray()


def clamped_uniform_knots(n_points: int, degree: int = 3) -> np.ndarray:
    """Clamped knot vector with uniform interior knots on [0, 1], shape (n + degree + 1,).

    Uniform (not chord-length) spacing keeps the knot vector a function of the number of
    control points only, so appending a point never reparameterizes the existing segments;
    the control points are the decision variables, not points to interpolate.
    """
    spans = n_points - degree
    interior = np.arange(1, spans) / spans
    return np.concatenate([np.zeros(degree + 1), interior, np.ones(degree + 1)])


class NurbsCurve:
    """A NURBS curve of any degree; millimetres, parameter u on [knots[p], knots[n]].

    The curve is evaluated from the spline built once in __init__, so it is a value: its length
    and arc-length table are computed once and kept (the exact check asks for them three times).
    """

    def __init__(self, degree: int, knots, control_points, weights) -> None:
        self.degree = int(degree)
        self.knots = np.asarray(knots, dtype=float)
        self.control_points = np.asarray(control_points, dtype=float).reshape(-1, 3)
        self.weights = np.asarray(weights, dtype=float).reshape(-1)
        n = len(self.control_points)
        if self.degree < 1:
            raise ValueError(f"degree must be >= 1, got {self.degree}")
        if len(self.weights) != n:
            raise ValueError(f"{n} control points but {len(self.weights)} weights")
        if len(self.knots) != n + self.degree + 1:
            raise ValueError(
                f"knot vector must have n + degree + 1 = {n + self.degree + 1} entries, "
                f"got {len(self.knots)}")
        if np.any(np.diff(self.knots) < 0):
            raise ValueError("knot vector must be non-decreasing")
        if n <= self.degree:
            raise ValueError(f"a degree-{self.degree} curve needs at least {self.degree + 1} "
                             f"control points, got {n}")
        if np.any(self.weights <= 0):
            raise ValueError("weights must be positive")
        if not (np.all(np.isfinite(self.control_points)) and np.all(np.isfinite(self.knots))
                and np.all(np.isfinite(self.weights))):
            raise ValueError("control points, knots and weights must be finite")
        if self.knots[n] <= self.knots[self.degree]:
            raise ValueError("knot vector has an empty parameter domain")
        homogeneous = np.column_stack([self.control_points * self.weights[:, None], self.weights])
        self._spline = BSpline(self.knots, homogeneous, self.degree, extrapolate=False)

    @property
    def domain(self) -> tuple[float, float]:
        """Parameter interval [u_start, u_end]."""
        return float(self.knots[self.degree]), float(self.knots[len(self.control_points)])

    def span_breaks(self) -> np.ndarray:
        """Distinct knots inside the domain (span boundaries), ascending."""
        u0, u1 = self.domain
        k = np.unique(self.knots)
        return k[(k >= u0) & (k <= u1)]

    def _clip(self, u) -> np.ndarray:
        u0, u1 = self.domain
        return np.clip(np.atleast_1d(np.asarray(u, dtype=float)), u0, u1)

    def _derivatives(self, u, order: int) -> list[np.ndarray]:
        """[C, C', ..., C^(order)] at u, each (K, 3)."""
        u = self._clip(u)
        homog = [self._spline(u, nu=k) for k in range(order + 1)]
        a = [h[:, :3] for h in homog]
        w = [h[:, 3:] for h in homog]
        c: list[np.ndarray] = []
        for k in range(order + 1):
            ck = a[k] - sum(comb(k, i) * w[i] * c[k - i] for i in range(1, k + 1))
            c.append(ck / w[0])
        return c

    def evaluate(self, u) -> np.ndarray:
        """Points C(u), shape (K, 3) mm."""
        return self._derivatives(u, 0)[0]

    def derivative(self, u, order: int = 1) -> np.ndarray:
        """Derivative d^order C / du^order, shape (K, 3)."""
        return self._derivatives(u, order)[order]

    def curvature(self, u) -> np.ndarray:
        """Curvature |C' x C''| / |C'|^3 in 1/mm, shape (K,)."""
        _, d1, d2 = self._derivatives(u, 2)
        speed = np.linalg.norm(d1, axis=1)
        return np.linalg.norm(np.cross(d1, d2), axis=1) / np.maximum(speed, 1e-300) ** 3

    def _dense_parameters(self, per_span: int = _SAMPLES_PER_SPAN) -> np.ndarray:
        breaks = self.span_breaks()
        steps = np.linspace(0.0, 1.0, per_span, endpoint=False)
        u = (breaks[:-1, None] + np.diff(breaks)[:, None] * steps[None, :]).ravel()
        return np.append(u, breaks[-1])

    def _piece_lengths(self, u: np.ndarray, rule: tuple[np.ndarray, np.ndarray] = _GAUSS) -> np.ndarray:
        """Arc length of each interval [u_i, u_{i+1}] by Gauss-Legendre quadrature (rule: its
        nodes and weights), (len(u)-1,)."""
        half = np.diff(u)[:, None] / 2
        mid = (u[:-1] + u[1:])[:, None] / 2
        nodes = (mid + half * rule[0][None, :]).ravel()
        speed = np.linalg.norm(self.derivative(nodes), axis=1).reshape(len(half), -1)
        return (speed * rule[1][None, :] * half).sum(axis=1)

    def length(self, u_start: float | None = None, u_end: float | None = None) -> float:
        """Arc length in mm between two parameters (default: the whole curve)."""
        if u_start is None and u_end is None:
            return self._total_length
        return self._length_between(u_start, u_end)

    @cached_property
    def _total_length(self) -> float:
        return self._length_between(None, None)

    def _length_between(self, u_start: float | None, u_end: float | None) -> float:
        d0, d1 = self.domain
        a = d0 if u_start is None else max(float(u_start), d0)
        b = d1 if u_end is None else min(float(u_end), d1)
        if b <= a:
            return 0.0
        breaks = self.span_breaks()
        inner = breaks[(breaks > a) & (breaks < b)]
        ends = np.concatenate([[a], inner, [b]])
        pieces = np.linspace(0.0, 1.0, _PIECES_PER_SPAN + 1)
        u = np.unique((ends[:-1, None] + np.diff(ends)[:, None] * pieces[None, :]).ravel())
        return float(self._piece_lengths(u).sum())

    def arc_length_parameters(self, s: np.ndarray) -> np.ndarray:
        """Parameters u at arc lengths s (mm from the start), shape (K,).

        Tabulates s(u) by quadrature on a dense grid (128 intervals a span) with the speed
        ds/du = |C'(u)| at its nodes, and interpolates u(s) between them by cubic Hermite, whose
        slopes are du/ds = 1 / |C'| (bounded where the curve nearly stops, so u still grows with
        s): equal-s samples are equal to ~1e-8 mm on a route's smooth spans (a few hundredths
        of a mm next to a point where the curve turns back on itself), with no curve
        evaluation per sample (two Newton steps per sample took 5 of the 14 ms of a 1.2 m
        route's shape check, `validity.check_shape`).
        """
        u_grid, s_grid, speed = self._arc_table
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, s_grid[-1])
        i = np.clip(np.searchsorted(s_grid, s, side="right") - 1, 0, len(s_grid) - 2)
        h = s_grid[i + 1] - s_grid[i]
        t = np.divide(s - s_grid[i], h, out=np.zeros_like(s), where=h > 0.0)
        du = u_grid[i + 1] - u_grid[i]
        # slopes in units of the interval (du/ds h), at most 3 du: then the cubic cannot leave
        # its interval or turn back (Fritsch-Carlson), where the speed at a node nearly vanishes
        m0 = np.minimum(h / np.maximum(speed[i], 1e-300), _MAX_SLOPE * du)
        m1 = np.minimum(h / np.maximum(speed[i + 1], 1e-300), _MAX_SLOPE * du)
        t2, t3 = t * t, t * t * t
        u = ((2 * t3 - 3 * t2 + 1) * u_grid[i] + (t3 - 2 * t2 + t) * m0
             + (3 * t2 - 2 * t3) * u_grid[i + 1] + (t3 - t2) * m1)
        return self._clip(u)

    @cached_property
    def _arc_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, s(u), |C'(u)|) on the dense grid that `arc_length_parameters` interpolates."""
        u_grid = self._dense_parameters(_ARC_SAMPLES_PER_SPAN)
        s_grid = np.concatenate([[0.0], np.cumsum(self._piece_lengths(u_grid, _FINE_GAUSS))])
        return u_grid, s_grid, np.linalg.norm(self.derivative(u_grid), axis=1)

    def sample_by_arc_length(self, step_mm: float = 5.0) -> np.ndarray:
        """Points at equal arc-length spacing <= step_mm, both ends included, shape (K, 3).

        The spacing is L / ceil(L / step_mm), so every interval has the same length.
        """
        total = self.length()
        count = max(int(np.ceil(total / step_mm - 1e-9)), 1)
        return self.evaluate(self.arc_length_parameters(np.linspace(0.0, total, count + 1)))

    def min_bend_radius(self) -> float:
        """Smallest radius of curvature in mm (inf for a straight curve)."""
        kappa = self.curvature(self._dense_parameters()).max()
        return float(np.inf) if kappa < 1e-12 else float(1.0 / kappa)

    def to_dict(self) -> dict:
        """The route JSON "curve" object."""
        return {"degree": self.degree, "knots": self.knots.tolist(),
                "control_points": self.control_points.tolist(), "weights": self.weights.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> "NurbsCurve":
        """Inverse of `to_dict`; ValueError naming the problem for malformed input."""
        missing = {"degree", "knots", "control_points", "weights"} - set(data)
        if missing:
            raise ValueError(f"curve is missing {sorted(missing)}")
        points = np.asarray(data["control_points"], dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"curve.control_points must be a list of [x, y, z], "
                             f"got shape {points.shape}")
        return cls(int(data["degree"]), data["knots"], points, data["weights"])


class OpenRoute:
    """A route under incremental construction: [P_s, P_0, P_1, appended...] and its open curve.

    Knots are t_i = max(0, i - p) in "segment units": clamped at the start (the curve starts at
    P_s, tangent to P_0 - P_s) and uniform, unclamped at the open end. Appending a control point
    adds one knot at the end and nothing else, so the new span [n - p - 1, n - p] is the only
    part of the curve that changes: earlier segments stay exactly where they were (the reward
    of earlier steps stays valid). `close(end)` appends the end stub (ports.py) and sets the last
    p knots to n - p (clamping the end at P_t): this keeps every open segment and adds the three
    closing spans. The closed curve's knots are rescaled to [0, 1] (the same curve).
    """

    def __init__(self, start3: np.ndarray, degree: int = 3, start_weights=None) -> None:
        self.degree = degree
        self.points = [np.asarray(p, dtype=float) for p in np.asarray(start3, dtype=float)]
        self.weights = list(np.ones(len(self.points)) if start_weights is None else start_weights)

    def __len__(self) -> int:
        return len(self.points)

    def knots(self) -> np.ndarray:
        """Start-clamped, end-open uniform knots, shape (n + p + 1,)."""
        n, p = len(self.points), self.degree
        return np.maximum(np.arange(n + p + 1) - p, 0).astype(float)

    def append(self, point, weight: float = 1.0) -> None:
        """Append one control point: the open curve grows by one segment."""
        self.points.append(np.asarray(point, dtype=float))
        self.weights.append(float(weight))

    def curve(self) -> NurbsCurve:
        """The open curve (needs at least p + 1 control points)."""
        return NurbsCurve(self.degree, self.knots(), np.array(self.points), np.array(self.weights))

    def last_segment(self) -> tuple[float, float]:
        """Parameter interval of the segment the last append added (segment units)."""
        end = len(self.points) - self.degree
        return float(end - 1), float(end)

    def last_segment_length(self) -> float:
        """Arc length in mm of the segment the last append added (R2 of the reward)."""
        return self.curve().length(*self.last_segment())

    def close(self, end: np.ndarray, end_weights=None) -> NurbsCurve:
        """The closed, end-clamped route over [start stub, appended..., end stub]."""
        end = np.asarray(end, dtype=float)
        points = np.vstack([np.array(self.points), end])
        weights = np.concatenate([self.weights, np.ones(len(end)) if end_weights is None else end_weights])
        return NurbsCurve(self.degree, clamped_uniform_knots(len(points), self.degree),
                          points, weights)

    @staticmethod
    def closing_interval(n_open: int, n_end: int, degree: int = 3) -> tuple[float, float]:
        """Parameter interval on [0, 1] of the closed curve that the closing adds.

        n_open is the number of control points before `close`, n_end the end stub's.
        """
        spans = n_open + n_end - degree
        return max(n_open - degree, 0) / spans, 1.0
