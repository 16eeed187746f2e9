"""Constant-curvature (bent) pipes: straight legs joined by circular bends of one radius.

A bent pipe is given by its bend points (the polyline vertices V_0 = P_s, V_1..V_m-1, V_m = P_t)
and the bend radius R of the bending die. At vertex i with incoming direction a and outgoing b
the bend angle is alpha = acos(a.b), the arc starts and ends T = R tan(alpha/2) before and after
the vertex. The centreline is stored as an exact degree-2 NURBS: each bend is the rational
quadratic (A, V_i, B) with weights (1, cos(alpha/2), 1), each straight leg a quadratic with its
midpoint as middle control point; pieces meet at double knots (G1, tangent-continuous), knots
spaced by arc length. The bend table (feed, rotation, bend angle per bend: the LRA / YBC format of
tube-bending machines) follows from the same vertices.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slpr_planner.nurbs import NurbsCurve

COLLINEAR_DEG = 1e-6  # vertices with a smaller bend angle are not bends
MAX_BEND_DEG = 179.0  # a bend of ~180 degrees folds the pipe back on itself


class BendGeometryError(ValueError):
    """Bend points that no pipe of the given bend radius can follow."""


@dataclass
class Bend:
    """One row of the bend table (YBC): feed before the bend, plane rotation, bend angle."""

    feed_mm: float        # straight length before the bend (from the previous bend's end)
    rotation_deg: float   # rotation of the bend plane about the pipe axis since the last bend
    angle_deg: float      # bend angle


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def simplify_vertices(vertices: np.ndarray) -> np.ndarray:
    """Drop repeated and collinear interior vertices, (M, 3) -> (M', 3)."""
    keep = [vertices[0]]
    for point in vertices[1:]:
        if np.linalg.norm(point - keep[-1]) > 1e-9:
            keep.append(point)
    out = [keep[0]]
    for i in range(1, len(keep) - 1):
        a = keep[i] - out[-1]
        b = keep[i + 1] - keep[i]
        cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
        if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) > COLLINEAR_DEG:
            out.append(keep[i])
    out.append(keep[-1])
    return np.array(out)


def bend_angles(vertices: np.ndarray) -> np.ndarray:
    """Bend angle in radians at each interior vertex, (M - 2,)."""
    legs = _unit_rows(np.diff(vertices, axis=0))
    return np.arccos(np.clip(np.einsum("ij,ij->i", legs[:-1], legs[1:]), -1.0, 1.0))


def tangent_lengths(vertices: np.ndarray, radius: float) -> np.ndarray:
    """Distance T = R tan(alpha/2) from each interior vertex to its arc ends, (M - 2,) mm."""
    return radius * np.tan(bend_angles(vertices) / 2)


def feed_lengths(vertices: np.ndarray, radius: float) -> np.ndarray:
    """Straight length left on each leg between arcs, (M - 1,) mm (negative: bends overlap)."""
    tangents = np.concatenate([[0.0], tangent_lengths(vertices, radius), [0.0]])
    return np.linalg.norm(np.diff(vertices, axis=0), axis=1) - tangents[:-1] - tangents[1:]


def bent_curve(vertices: np.ndarray, radius: float) -> NurbsCurve:
    """Exact degree-2 NURBS centreline of the bent pipe through the bend points (M, 3) mm."""
    vertices = simplify_vertices(np.asarray(vertices, dtype=float))
    angles = bend_angles(vertices)
    if np.any(np.degrees(angles) > MAX_BEND_DEG):
        raise BendGeometryError(f"a bend of {np.degrees(angles.max()):.1f} deg folds the pipe back")
    feeds = feed_lengths(vertices, radius)
    if np.any(feeds < -1e-6):
        leg = int(np.argmin(feeds))
        raise BendGeometryError(
            f"leg {leg} is {-feeds[leg]:.1f} mm too short for its bends at radius {radius:.1f} mm")
    legs = _unit_rows(np.diff(vertices, axis=0))
    tangents = radius * np.tan(angles / 2)
    points, weights, lengths = [vertices[0]], [1.0], []

    def straight_to(end: np.ndarray) -> None:
        length = np.linalg.norm(end - points[-1])
        if length > 1e-9:
            points.extend([(points[-1] + end) / 2, end])
            weights.extend([1.0, 1.0])
            lengths.append(length)

    for i, (angle, tangent) in enumerate(zip(angles, tangents), start=1):
        straight_to(vertices[i] - tangent * legs[i - 1])
        points.extend([vertices[i], vertices[i] + tangent * legs[i]])
        weights.extend([np.cos(angle / 2), 1.0])
        lengths.append(radius * angle)
    straight_to(vertices[-1])
    # normalise by the cumulative sum's own last entry (not np.sum, which adds pairwise and can
    # differ in the last bit) so the final break is exactly 1.0 and the knots never decrease
    cumulative = np.cumsum(lengths)
    breaks = np.concatenate([[0.0], cumulative / cumulative[-1]])
    knots = np.concatenate([[0.0], np.repeat(breaks, 2), [1.0]])
    return NurbsCurve(2, knots, np.array(points), np.array(weights))


def bend_table(vertices: np.ndarray, radius: float) -> tuple[list[Bend], float]:
    """The YBC bend table of the bent pipe and the final straight length after the last bend.

    Rotation of the first bend is 0; later rotations are the signed angle (right-hand about the
    incoming leg) from the previous bend plane's normal to this one's, in (-180, 180].
    """
    vertices = simplify_vertices(np.asarray(vertices, dtype=float))
    legs = _unit_rows(np.diff(vertices, axis=0))
    feeds = feed_lengths(vertices, radius)
    angles = np.degrees(bend_angles(vertices))
    normals = _unit_rows(np.cross(legs[:-1], legs[1:])) if len(legs) > 1 else np.zeros((0, 3))
    bends, previous = [], None
    for i, normal in enumerate(normals):
        rotation = 0.0
        if previous is not None:
            rotation = np.degrees(np.arctan2(np.cross(previous, normal) @ legs[i],
                                             previous @ normal))
        bends.append(Bend(float(feeds[i]), float(rotation), float(angles[i])))
        previous = normal
    return bends, float(feeds[-1])


def bend_points_from_curve(curve: NurbsCurve) -> tuple[np.ndarray, float]:
    """Recover (bend points (M, 3), bend radius mm) from a `bent_curve` centreline.

    Arc middle control points are the ones with weight < 1; BendGeometryError for other curves.
    """
    arcs = np.flatnonzero(curve.weights < 1.0 - 1e-12)
    if curve.degree != 2 or len(arcs) == 0:
        raise BendGeometryError("the curve is not a bent pipe (degree 2 with circular arcs)")
    cp = curve.control_points
    vertices = np.vstack([cp[0], cp[arcs], cp[-1]])
    half_angle = np.arccos(curve.weights[arcs[0]])
    radius = np.linalg.norm(cp[arcs[0] + 1] - cp[arcs[0]]) / np.tan(half_angle)
    return vertices, float(radius)
