"""Potential-energy table (Section 4.3, Eq. 11): rule potentials precomputed on fan-shaped cells.

Cells have size s in z and rho and angular width dtheta = 2 pi / n_theta with
n_theta = floor(2 pi rho_min / s), i.e. about s of arc at the casing (Eq. 11 uses s / rho_min;
rounding to a whole number of cells makes the theta seam at 0 = 2 pi exact). Indices:
i_z = floor((z - z_min)/s), i_rho = floor((rho - rho_min)/s), i_theta = floor((theta mod 2 pi)/dtheta),
clamped to the table, so a point inside the layout space but in a partial cell still gets one.

What is stored per cell, at its centre:
- the summed fields of every EC (obstacles, routed pipes) within its reach, and a separate
  boolean "in a repulsive zone" grid, so a violation never depends on sums cancelling;
- ``data``: the total potential (ECs plus boundary rules; ``outside_value`` where the centre lies
  outside the layout space), float32 [n_z, n_rho, n_theta], for visualisation and ``max_potential``;
- the repulsive slack at the centre: over every EC and repulsive rule, the least (clearance - gap
  - the EC model's distance error) in mm.

``query`` and ``violations`` add the boundary rules (casing, nacelle, layout) analytically at
the query point rather than at the cell centre, so the boundary's repulsive zone is exact even
in cells the casing cuts through. EC fields are evaluated at the cell centre. ``violations`` is
nevertheless conservative: distance is 1-Lipschitz, so a point p of a cell with centre c keeps
at least the centre's clearance minus |p - c|, and p counts as a violation wherever the centre's
slack is below |p - c| (the EC model's own error, ``distance_error``, is in the slack). A point
the table calls clean is clean on the EC models; only points in the cells right at a zone's
edge pay (by how far they are from their centre), not whole cells. ``repulsive`` (rays, graphs)
stays the cell-centre verdict. Each EC's field lives only in its influence box, so adding,
modifying or removing one EC recomputes only those cells, with the same arithmetic in the same
order as a full build: the result equals a rebuild bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from slpr_env_server.components import CylindricalBounds, ExternalComponent
from slpr_env_server.layout_space import BoundaryDistances, LayoutSpace, ShiftedDistances
from slpr_env_server.rules import RuleSet

TWO_PI = 2.0 * math.pi
DEFAULT_RAY_RANGE = 500.0  # mm
ESTIMATE_CAP = 2.0  # cells: the slack `_estimated_slack` gives where the table stores none (inf)


def _cylindrical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,3) xyz -> contiguous z, rho, theta in [0, 2 pi) (the table's theta range)."""
    points = np.asarray(points, dtype=float)
    x, y, z = (np.ascontiguousarray(points[:, i]) for i in range(3))
    rho = np.sqrt(x * x + y * y)
    theta = np.arctan2(y, x)
    theta[theta < 0.0] += TWO_PI
    return z, rho, theta


@dataclass(frozen=True)
class ComponentField:
    """One EC's non-zero contribution: flat cell indices (sorted, unique), potentials, repulsive flags."""

    cells: np.ndarray
    potential: np.ndarray
    repulsive: np.ndarray
    slack: np.ndarray


def ray_directions(points: np.ndarray) -> np.ndarray:
    """(N,3) xyz -> (N,10,3) unit directions: +rho, -rho, +z, -z, +theta, -theta tangent, then the
    four rho-z diagonals (+rho+z, +rho-z, -rho+z, -rho-z)/sqrt(2). On the axis, +rho is +x."""
    n = len(points)
    rho = np.hypot(points[:, 0], points[:, 1])
    safe = np.where(rho > 0.0, rho, 1.0)
    c = np.where(rho > 0.0, points[:, 0] / safe, 1.0)
    s = np.where(rho > 0.0, points[:, 1] / safe, 0.0)
    zero = np.zeros(n)
    e_rho = np.stack([c, s, zero], axis=1)
    e_theta = np.stack([-s, c, zero], axis=1)
    e_z = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    h = 1.0 / math.sqrt(2.0)
    return np.stack(
        [
            e_rho, -e_rho, e_z, -e_z, e_theta, -e_theta,
            h * (e_rho + e_z), h * (e_rho - e_z), h * (-e_rho + e_z), h * (-e_rho - e_z),
        ],
        axis=1,
    )


class PotentialTable:
    """Potential table of one pipe diameter over the layout space; see the module docstring."""

    def __init__(
        self,
        layout: LayoutSpace,
        rules: RuleSet,
        cell_size: float,
        components: list[ExternalComponent] = (),
        version: int = 0,
        ray_range: float = DEFAULT_RAY_RANGE,
        fields: Mapping[str, ComponentField] | None = None,
    ):
        """``fields``: EC fields by id, as a table of the same key computed them (``table_cache``);
        the fields of components not in it are computed. They are most of a build's time, and the
        rest of the table is derived from them exactly as in a build."""
        self.layout = layout
        self.rules = rules
        self.diameter = rules.diameter
        self.cell_size = float(cell_size)
        self.ray_range = float(ray_range)
        self.version = version
        self.z_min = layout.z_min
        self.rho_min = layout.rho_min
        s = self.cell_size
        n_z = max(1, math.ceil((layout.z_max - layout.z_min) / s))
        n_rho = max(1, math.ceil((layout.rho_max - layout.rho_min) / s))
        n_theta = max(1, math.floor(TWO_PI * layout.rho_min / s))
        self.shape = (n_z, n_rho, n_theta)
        self.theta_step = TWO_PI / n_theta
        self.outside_value = rules.outside_value

        zrt = self._centres_zrt(np.arange(n_z * n_rho * n_theta))
        distances = BoundaryDistances(layout, zrt[:, 0], zrt[:, 1])
        self._centre_inside = distances.inside
        self._boundary_potential, self._boundary_repulsive = rules.boundary_field(distances)
        self._order: list[str] = []
        self._fields: dict[str, ComponentField] = {}
        for component in components:
            self._order.append(component.id)
            self._fields[component.id] = (fields[component.id] if fields is not None and component.id in fields
                                          else self._component_field(component))
        size = n_z * n_rho * n_theta
        self._ec_potential = np.zeros(size)
        self._ec_repulsive = np.zeros(size, dtype=bool)
        self._ec_slack = np.full(size, np.inf)
        self._centre_xyz: np.ndarray | None = None  # built on the first violation query
        self._data = np.zeros(size, dtype=np.float32)
        self._impassable = np.zeros(size, dtype=bool)
        self._runs: np.ndarray | None = None  # caches of rays(): see _free_runs, _padded_impassable
        self._padded: tuple[int, np.ndarray] | None = None
        self._recompute(None)

    # ----- geometry -------------------------------------------------------------------------
    def _centres_zrt(self, flat: np.ndarray) -> np.ndarray:
        n_z, n_rho, n_theta = self.shape
        iz, rest = np.divmod(flat, n_rho * n_theta)
        ir, it = np.divmod(rest, n_theta)
        s = self.cell_size
        return np.column_stack(
            [self.z_min + (iz + 0.5) * s, self.rho_min + (ir + 0.5) * s, (it + 0.5) * self.theta_step]
        )

    def cell_centers(self) -> np.ndarray:
        """(M,3) xyz mm of every cell centre, in the flat order of ``data.ravel()``."""
        zrt = self._centres_zrt(np.arange(self._data.size))
        return np.column_stack([zrt[:, 1] * np.cos(zrt[:, 2]), zrt[:, 1] * np.sin(zrt[:, 2]), zrt[:, 0]])

    def cell_index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) xyz -> (flat cell index (N,), raw (N,3) [i_z, i_rho, i_theta] before clamping) by Eq. 11."""
        indices = self._indices(*_cylindrical(points))
        return self._flat(*indices), np.stack(indices, axis=-1)

    def _indices(self, z, rho, theta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.cell_size
        iz = np.floor((z - self.z_min) / s).astype(np.int64)
        ir = np.floor((rho - self.rho_min) / s).astype(np.int64)
        it = np.floor(theta / self.theta_step).astype(np.int64)
        return iz, ir, it

    def _flat(self, iz, ir, it) -> np.ndarray:
        """Flat index of the (clamped) cell: points in the partial last cells use the last full one."""
        n_z, n_rho, n_theta = self.shape
        return (np.clip(iz, 0, n_z - 1) * n_rho + np.clip(ir, 0, n_rho - 1)) * n_theta + np.minimum(it, n_theta - 1)

    # ----- public queries ---------------------------------------------------------------------
    @property
    def data(self) -> np.ndarray:
        """float32 [n_z, n_rho, n_theta] total potential at the cell centres."""
        return self._data.reshape(self.shape)

    @property
    def repulsive(self) -> np.ndarray:
        """bool [n_z, n_rho, n_theta]: cell centre in any repulsive zone (or outside the layout space)."""
        return self._impassable.reshape(self.shape)

    @property
    def max_potential(self) -> float:
        return self._max_potential

    def component_fields(self) -> dict[str, ComponentField]:
        """Every EC's field by id, in summation order (what ``table_cache`` stores)."""
        return {component_id: self._fields[component_id] for component_id in self._order}

    def _lookup(self, points: np.ndarray, margin: float = 0.0):
        z, rho, theta = _cylindrical(points)
        flat = self._flat(*self._indices(z, rho, theta))
        distances = BoundaryDistances(self.layout, z, rho)
        if margin:
            distances = ShiftedDistances(distances, -margin)  # the worst clearances within margin
        boundary_potential, boundary_repulsive = self.rules.boundary_field(distances)
        return flat, distances.inside, boundary_potential, boundary_repulsive

    def query(self, points: np.ndarray) -> np.ndarray:
        """(N,3) xyz mm -> (N,) float64 potential (Eq. 10-11); outside the layout space: ``outside_value``."""
        flat, inside, boundary_potential, _ = self._lookup(points)
        return np.where(inside, self._ec_potential[flat] + boundary_potential, self.outside_value)

    def _ec_violated(self, points: np.ndarray, flat: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Conservative EC verdict: the centre's slack does not cover the point's offset from it
        (plus margin)."""
        if self._centre_xyz is None:
            self._centre_xyz = self.cell_centers()
        offset = np.linalg.norm(np.asarray(points, dtype=float) - self._centre_xyz[flat], axis=1)
        return self._ec_slack[flat] < offset + margin

    def _estimated_slack(self, points: np.ndarray) -> np.ndarray:
        """(N,) mm: the EC slack trilinearly interpolated in the cell indices between the eight
        cell centres around each point (theta wraps, z and rho clamp at the table's ends). Slack
        that no point's verdict needs (a cell diagonal or more: stored as inf) counts as
        ESTIMATE_CAP cells. Within the EC model's error of the true slack where the distance
        field is smooth; above it near an obstacle's convex edge, by about s^2 / (8 x clearance)."""
        z, rho, theta = _cylindrical(points)
        s = self.cell_size
        n_z, n_rho, n_theta = self.shape
        position = [(z - self.z_min) / s - 0.5, (rho - self.rho_min) / s - 0.5, theta / self.theta_step - 0.5]
        low = [np.floor(v).astype(np.int64) for v in position]
        share = [v - l for v, l in zip(position, low)]
        estimate = np.zeros(len(z))
        for dz, dr, dt in np.ndindex(2, 2, 2):
            iz = np.clip(low[0] + dz, 0, n_z - 1)
            ir = np.clip(low[1] + dr, 0, n_rho - 1)
            it = (low[2] + dt) % n_theta
            weight = ((share[0] if dz else 1.0 - share[0]) * (share[1] if dr else 1.0 - share[1])
                      * (share[2] if dt else 1.0 - share[2]))
            estimate += weight * np.minimum(self._ec_slack[(iz * n_rho + ir) * n_theta + it], ESTIMATE_CAP * s)
        return estimate

    def violations(self, points: np.ndarray, margin: float = 0.0, estimate: bool = False) -> np.ndarray:
        """(N,3) xyz mm -> (N,) bool: possibly in any repulsive zone (conservative, see the module
        docstring), or outside the layout space; with margin (mm): possibly so somewhere within
        margin of the point. One lookup: every distance the verdict rests on is 1-Lipschitz (the
        boundary's up to BOUNDARY_LIPSCHITZ), so lowering each by margin covers the whole ball.
        estimate: the EC verdict from the slack interpolated between the nearest cell centres
        (`_estimated_slack`) instead of its bound, which lies up to a cell diagonal inside the true
        zone edge; no longer a guarantee either way, for a search whose result the exact check
        judges (``polish.tighten_route``). The boundary's verdict is exact in both."""
        flat, inside, _, boundary_repulsive = self._lookup(points, margin)
        ec = (self._estimated_slack(points) < margin) if estimate else self._ec_violated(points, flat, margin)
        return ~inside | boundary_repulsive | ec

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(query(points), violations(points))`` from one lookup: what the RL step and the
        evaluation need for every curve sample."""
        flat, inside, boundary_potential, boundary_repulsive = self._lookup(points)
        potential = np.where(inside, self._ec_potential[flat] + boundary_potential, self.outside_value)
        return potential, ~inside | boundary_repulsive | self._ec_violated(points, flat)

    def rays(self, points: np.ndarray, step: float | None = None) -> np.ndarray:
        """(N,3) xyz mm -> (N,10) mm distance to the nearest impassable cell along ``ray_directions``.

        Marches in ``step`` mm (default: the cell size) up to ``ray_range``; a cell is impassable
        when its centre is in a repulsive zone or outside the layout space, and everything beyond
        the table is impassable. Resolution: one step. 0 where the point itself is in such a cell.

        Fast because the directions are those of the point's own cylindrical frame. Along +-rho
        and +-z a ray walks one index line of the table, so its answer is the run of free cells
        from the start cell, precomputed per cell (``_free_runs``, rebuilt lazily after a change);
        along the rho-z diagonals theta stays fixed and the indices move linearly; along the
        theta tangents z stays fixed, rho = hypot(rho0, t) and theta = theta0 +- atan(t / rho0).
        The result equals a Cartesian march with the same samples. (A -rho ray leaves the table
        below rho_min before it could cross the engine axis.)
        """
        points = np.asarray(points, dtype=float)
        step = self.cell_size if step is None else float(step)
        n_steps = max(1, math.ceil(self.ray_range / step))
        t = np.arange(0, n_steps + 1) * step  # t = 0 checks the start cell
        n_z, n_rho, n_theta = self.shape
        s = self.cell_size
        z, rho, theta = _cylindrical(points)
        fz, fr = (z - self.z_min) / s, (rho - self.rho_min) / s
        it0 = np.minimum(np.floor(theta / self.theta_step), n_theta - 1).astype(np.int64)
        out = np.empty((len(points), 10))

        # +-rho, +-z: the k-th sample is in cell floor(f +- k step / s); the first blocked one is
        # at the end of the free run (cells outside the table count as blocked).
        iz0, ir0 = np.floor(fz), np.floor(fr)
        inside = (iz0 >= 0) & (iz0 < n_z) & (ir0 >= 0) & (ir0 < n_rho)
        cell = (np.clip(iz0, 0, n_z - 1).astype(np.int64) * n_rho
                + np.clip(ir0, 0, n_rho - 1).astype(np.int64)) * n_theta + it0
        run = self._free_runs()[:, cell].T * inside[:, None]  # (N, 4)
        frac = np.repeat(np.column_stack([fr - ir0, fz - iz0]), 2, axis=1)
        ratio = s / step
        plus = np.ceil((run - frac) * ratio - 1e-9)  # smallest k with f + k / ratio >= i0 + run
        minus = np.floor((run - 1 + frac) * ratio + 1e-9) + 1  # ... f - k / ratio < i0 - run + 1
        k = np.where(run == 0, 0.0, np.maximum(np.where([True, False, True, False], plus, minus), 0))
        out[:, :4] = np.where(k <= n_steps, np.minimum(k * step, self.ray_range), self.ray_range)

        # Diagonals and tangents: march the samples in index space, on the table padded with
        # impassable cells so no sample needs a bounds check.
        pad, padded = self._padded_impassable(n_steps * step)
        n_rp = n_rho + 2 * pad
        kk = (t / s)[None, None, :]
        h = 1.0 / math.sqrt(2.0)
        fzp = np.clip(fz, -1.0, n_z)[:, None, None] + pad  # a start outside is blocked anyway
        frp = np.clip(fr, -1.0, n_rho)[:, None, None] + pad
        diag_z = np.floor(fzp + np.array([h, -h, h, -h])[None, :, None] * kk).astype(np.int64)
        diag_r = np.floor(frp + np.array([h, h, -h, -h])[None, :, None] * kk).astype(np.int64)
        diagonal = (diag_z * n_rp + diag_r) * n_theta + it0[:, None, None]
        rho_t = np.floor((np.hypot(rho[:, None], t) - self.rho_min) / s + pad)
        tangent_r = np.clip(rho_t, 0, n_rp - 1).astype(np.int64)[:, None, :]
        turn = np.arctan2(t, rho[:, None])[:, None, :] * np.array([1.0, -1.0])[None, :, None]
        tangent_t = (np.floor((theta[:, None, None] + turn) / self.theta_step) % n_theta).astype(np.int64)
        tangent = (np.floor(fzp[:, :, :1]).astype(np.int64) * n_rp + tangent_r) * n_theta + tangent_t
        blocked = padded[np.concatenate([tangent, diagonal], axis=1)]
        first = np.argmax(blocked, axis=2)
        out[:, 4:] = np.where(blocked.any(axis=2), np.minimum(t[first], self.ray_range), self.ray_range)
        return out

    def _padded_impassable(self, reach_mm: float) -> tuple[int, np.ndarray]:
        """(pad, flat bool array): ``repulsive`` with ``pad`` impassable cells added on both sides
        in z and rho, pad >= reach_mm / cell size + 2. Cached until the next change."""
        pad = math.ceil(reach_mm / self.cell_size) + 2
        if self._padded is None or self._padded[0] < pad:
            padded = np.pad(self.repulsive, ((pad, pad), (pad, pad), (0, 0)), constant_values=True)
            self._padded = (pad, padded.ravel())
        return self._padded

    def _free_runs(self) -> np.ndarray:
        """(4, M) int: for every cell, how many free cells start there along +rho, -rho, +z, -z
        (0 for an impassable cell; the table's edge ends a run). Cached until the next change."""
        if self._runs is None:
            free = ~self.repulsive
            runs = np.zeros((4, *self.shape), dtype=np.int64)
            for axis, offset in ((1, 0), (0, 2)):
                size = self.shape[axis]
                plus, minus = np.moveaxis(runs[offset], axis, 0), np.moveaxis(runs[offset + 1], axis, 0)
                f = np.moveaxis(free, axis, 0)
                plus[size - 1], minus[0] = f[size - 1], f[0]
                for i in range(size - 2, -1, -1):
                    plus[i] = np.where(f[i], plus[i + 1] + 1, 0)
                for i in range(1, size):
                    minus[i] = np.where(f[i], minus[i - 1] + 1, 0)
            self._runs = runs.reshape(4, -1)
        return self._runs

    # ----- EC fields and incremental updates ----------------------------------------------
    def _influence_cells(self, component: ExternalComponent, reach: float) -> np.ndarray:
        """Sorted flat indices of the cells whose centres can lie within ``reach`` mm of the EC:
        those near one of its pieces (`ExternalComponent.pieces`)."""
        boxes = [self._box_cells(piece, reach) for piece in component.pieces]
        return boxes[0] if len(boxes) == 1 else np.unique(np.concatenate(boxes))

    def _box_cells(self, b: CylindricalBounds, reach: float) -> np.ndarray:
        """Sorted flat indices of the cells whose centres can lie within ``reach`` mm of b."""
        n_z, n_rho, n_theta = self.shape
        s = self.cell_size
        iz = np.arange(
            max(0, math.floor((b.z_lo - reach - self.z_min) / s) - 1),
            min(n_z - 1, math.floor((b.z_hi + reach - self.z_min) / s) + 1) + 1,
        )
        ir = np.arange(
            max(0, math.floor((b.rho_lo - reach - self.rho_min) / s) - 1),
            min(n_rho - 1, math.floor((b.rho_hi + reach - self.rho_min) / s) + 1) + 1,
        )
        # A point at radius r within distance R of the EC is within asin(R/r) of its theta span.
        rho_low = max(self.rho_min + 0.5 * s, b.rho_lo - reach)
        full_circle = reach >= rho_low
        if not full_circle:
            spread = math.asin(reach / rho_low)
            t0, t1 = b.theta_start - spread, b.theta_start + b.theta_width + spread
            full_circle = t1 - t0 >= TWO_PI - 2.0 * self.theta_step
        if full_circle:
            it = np.arange(n_theta)
        else:
            it = np.unique(np.arange(math.floor(t0 / self.theta_step) - 1, math.floor(t1 / self.theta_step) + 2) % n_theta)
        if len(iz) == 0 or len(ir) == 0:
            return np.zeros(0, dtype=np.int64)
        return ((iz[:, None, None] * n_rho + ir[None, :, None]) * n_theta + it[None, None, :]).ravel()

    def _component_field(self, component: ExternalComponent) -> ComponentField:
        reach = self.rules.component_reach(component)
        empty = ComponentField(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool), np.zeros(0))
        if reach <= 0.0:
            return empty
        # the farthest a point is from its cell's centre: half the widest cell's arc, and 1.5
        # cells in z and rho (a partial last cell is clamped onto the full one before it)
        s = self.cell_size
        widest = math.sqrt(4.5 * s * s + (0.5 * self.layout.rho_max * self.theta_step) ** 2)
        reach += widest + component.distance_error
        cells = self._influence_cells(component, reach + component.margin)
        if len(cells) == 0:
            return empty
        zrt = self._centres_zrt(cells)
        xyz = np.column_stack([zrt[:, 1] * np.cos(zrt[:, 2]), zrt[:, 1] * np.sin(zrt[:, 2]), zrt[:, 0]])
        distance = component.distance(xyz, cutoff=reach)
        potential, repulsive = self.rules.component_field(component, distance)
        slack = self.rules.component_slack(component, distance) - component.distance_error
        keep = (potential != 0.0) | repulsive | (slack < widest)
        return ComponentField(cells[keep], potential[keep], repulsive[keep], slack[keep])

    def set_component(self, component: ExternalComponent, field: ComponentField | None = None) -> None:
        """Add an EC (appended) or replace the EC of the same id (in place); recomputes its cells only.
        field: the EC's field as `remove_component` returned it (the same EC put back), not computed again."""
        old = self._fields.get(component.id)
        new = self._component_field(component) if field is None else field
        if old is None:
            self._order.append(component.id)
        self._fields[component.id] = new
        self._recompute(np.union1d(old.cells, new.cells) if old is not None else new.cells)

    def remove_component(self, component_id: str) -> ComponentField:
        """Remove an EC; recomputes the cells it reached. Returns its field."""
        old = self._fields.pop(component_id)
        self._order.remove(component_id)
        self._recompute(old.cells)
        return old

    def _recompute(self, region: np.ndarray | None) -> None:
        """Re-sum the EC fields (in EC order) on ``region`` (sorted flat indices; None: everywhere)."""
        if region is None:
            self._ec_potential[:] = 0.0
            self._ec_repulsive[:] = False
            self._ec_slack[:] = np.inf
            for component_id in self._order:
                f = self._fields[component_id]
                self._ec_potential[f.cells] += f.potential
                self._ec_repulsive[f.cells] |= f.repulsive
                self._ec_slack[f.cells] = np.minimum(self._ec_slack[f.cells], f.slack)
            region = slice(None)
        elif len(region):
            self._ec_potential[region] = 0.0
            self._ec_repulsive[region] = False
            self._ec_slack[region] = np.inf
            in_region = np.zeros(self._data.size, dtype=bool)  # a gather per EC, not np.isin's sort
            in_region[region] = True
            for component_id in self._order:
                f = self._fields[component_id]
                sel = in_region[f.cells]
                cells = f.cells[sel]
                self._ec_potential[cells] += f.potential[sel]
                self._ec_repulsive[cells] |= f.repulsive[sel]
                self._ec_slack[cells] = np.minimum(self._ec_slack[cells], f.slack[sel])
        inside = self._centre_inside[region]
        self._data[region] = np.where(
            inside, self._ec_potential[region] + self._boundary_potential[region], self.outside_value
        ).astype(np.float32)
        self._impassable[region] = ~inside | self._boundary_repulsive[region] | self._ec_repulsive[region]
        self._runs = self._padded = None
        self._max_potential = float(self._data.max())
