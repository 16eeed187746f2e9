"""`ompl-rrtstar`, `ompl-bitstar`, `ompl-informed`: OMPL 2.0's asymptotically optimal planners.

RRT* (Karaman & Frazzoli, IJRR 2011), BIT* (Gammell, Srinivasa & Barfoot, ICRA 2015) and
Informed RRT* (Gammell, Srinivasa & Barfoot, IROS 2014) from the Open Motion Planning Library
(Sucan, Moll & Kavraki, IEEE RAM 2012), ``ompl==2.0.1`` Python bindings, minimizing path length.

Problem: a 3D real vector space bounded by the layout space's bounding box, start P_1 and goal
P_{t-2} (the port stubs are fixed, ``ports``). A state is valid when the potential table has no
violation there (outside the layout space counts as one) nor at six points ``margin_mm`` away
along +-x, +-y, +-z. The margin (default a quarter cell) keeps the path off the very edge of the
repulsive zones, so the smooth curve fitted to it may cut the path's corners by that much;
without it the shortcut path hugs the zones and every fitted corner cuts into them. When a port
point itself is within the margin of a zone the margin is dropped. Motions are checked at
``resolution`` (default half a cell), all points of a motion in one vectorized table query (a
``MotionValidator`` subclass: one Python call per motion instead of one per state).

After planning for ``budget_s`` seconds the path is shortened with OMPL's ``PathSimplifier``
and fitted to the port-tangent cubic NURBS with as few free control points as keep it valid
(``slpr_planner.nurbs_fit``). The whole budget is spent planning (all three are anytime
planners that keep improving); ``seed`` seeds OMPL's global RNG, which OMPL allows once per
process (the first plan's seed holds for the process). Planning time varies with machine load,
so even a seeded run is reproducible only up to the iterations the budget allowed.
"""
from __future__ import annotations

import functools
import math
import time

import numpy as np

from slpr_planner.nurbs_fit import fit_route
from slpr_planner.planners.base import (NoValidRouteFound, PlannerTimedOut, PlanningCancelled,
                                        register_planner)
from slpr_planner.ports import stub_entry
from slpr_planner.route import Route

_AXES = np.vstack([np.zeros(3), np.eye(3), -np.eye(3)])  # centre + six axis offsets


class _Validity:
    """The table as OMPL's oracle: points (N, 3) mm valid iff no violation within the margin."""

    def __init__(self, table, margin_mm: float) -> None:
        self.table = table
        self.offsets = _AXES * margin_mm

    def valid(self, points: np.ndarray) -> np.ndarray:
        probes = (points[:, None, :] + self.offsets).reshape(-1, 3)
        return ~self.table.violations(probes).reshape(len(points), -1).any(axis=1)


class OmplPlanner:
    """Options: budget_s (planning time, s), seed, margin_mm (None: cell / 4), resolution_mm
    (motion check step, None: cell / 2), simplify_s (PathSimplifier time, s)."""

    def __init__(self, name: str, algorithm: str, budget_s: float = 10.0, seed: int = 0,
                 margin_mm: float | None = None, resolution_mm: float | None = None,
                 simplify_s: float = 1.0) -> None:
        self.name = name
        self.algorithm = algorithm
        self.budget_s = float(budget_s)
        self.seed = int(seed)
        self.margin_mm = margin_mm
        self.resolution_mm = resolution_mm
        self.simplify_s = float(simplify_s)

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        started = time.perf_counter()
        table = environment.table(task.diameter)
        layout = environment.layout
        start, goal = stub_entry(task, environment.manufacturing(task).port_straight_mm)

        margin = table.cell_size / 4 if self.margin_mm is None else float(self.margin_mm)
        validity = _Validity(table, margin)
        if not validity.valid(np.vstack([start, goal])).all():
            validity = _Validity(table, 0.0)
        step = table.cell_size / 2 if self.resolution_mm is None else float(self.resolution_mm)

        ou.setLogLevel(ou.LOG_WARN)
        _seed_once(ou, self.seed)
        space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for axis, (low, high) in enumerate([(-layout.rho_max, layout.rho_max)] * 2
                                           + [(layout.z_min, layout.z_max)]):
            bounds.setLow(axis, float(low))
            bounds.setHigh(axis, float(high))
        space.setBounds(bounds)
        space.setLongestValidSegmentFraction(step / space.getMaximumExtent())
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(lambda s: bool(validity.valid(np.array([[s[0], s[1], s[2]]]))[0]))
        validator = _motion_validator_class()(si, validity, step)
        si.setMotionValidator(validator)
        si.setup()

        setup = og.SimpleSetup(si)
        setup.setStartAndGoalStates(_state(space, start), _state(space, goal), 1e-6)
        setup.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        setup.setPlanner(getattr(og, self.algorithm)(si))
        setup.setup()

        deadline = started + self.budget_s
        cancelled = [False]

        def terminate() -> bool:
            if cancel_checker():
                cancelled[0] = True
            return cancelled[0] or time.perf_counter() >= deadline

        if progress is not None:
            progress(f"{self.algorithm}: planning for {self.budget_s:.0f} s", 0.0)
        status = setup.solve(ob.PlannerTerminationCondition(terminate))
        if cancelled[0]:
            raise PlanningCancelled(f"routing of {task.id} cancelled")
        if not setup.haveExactSolutionPath():
            raise PlannerTimedOut(f"{self.algorithm} found no collision-free path from P_1 to "
                                  f"P_{{t-2}} of {task.id} within {self.budget_s:g} s "
                                  f"({status.asString()})")
        path = setup.getSolutionPath()
        og.PathSimplifier(si).simplify(path, self.simplify_s)
        polyline = np.array([[s[0], s[1], s[2]] for s in path.getStates()])
        if progress is not None:
            progress(f"{self.algorithm}: fitting a NURBS to {len(polyline)} vertices", 0.9)
        fit = fit_route(environment, task, polyline, self.name)
        if fit is None:
            raise NoValidRouteFound(f"{self.algorithm} found a path for {task.id}, but no "
                                    f"port-tangent NURBS fitted to its {len(polyline)} vertices "
                                    f"passed the rules and the exact check")
        return fit.route


_SEEDED: list[int] = []


def _seed_once(ou, seed: int) -> None:
    """Seed OMPL's global RNG: possible once per process, before its first random number (OMPL
    refuses later changes), so only a process's first plan is reproducible from its seed."""
    if not _SEEDED:
        ou.RNG.setSeed(seed + 1)  # OMPL rejects seed 0
        _SEEDED.append(seed)


def _state(space, point: np.ndarray):
    state = space.allocState()
    for axis in range(3):
        state[axis] = float(point[axis])
    return state


@functools.cache
def _motion_validator_class():
    """Built on first use so that listing methods does not import ompl."""
    from ompl import base as ob

    class MotionValidator(ob.MotionValidator):
        """Straight motion valid iff all points every step mm along it are valid (one query)."""

        def __init__(self, si, validity: _Validity, step: float) -> None:
            super().__init__(si)
            self.validity = validity
            self.step = step

        def checkMotion(self, s1, s2, *last_valid) -> bool:
            a = np.array([s1[0], s1[1], s1[2]])
            b = np.array([s2[0], s2[1], s2[2]])
            n = max(1, math.ceil(np.linalg.norm(b - a) / self.step))
            t = np.arange(1, n + 1)[:, None] / n
            return bool(self.validity.valid(a + t * (b - a)).all())

    return MotionValidator


def _factory(name: str, algorithm: str):
    def make(budget_s: float = 10.0, seed: int = 0, margin_mm: float | None = None,
             resolution_mm: float | None = None, simplify_s: float = 1.0) -> OmplPlanner:
        return OmplPlanner(name, algorithm, budget_s, seed, margin_mm, resolution_mm, simplify_s)
    return make


for _name, _algorithm in (("ompl-rrtstar", "RRTstar"), ("ompl-bitstar", "BITstar"),
                          ("ompl-informed", "InformedRRTstar")):
    register_planner(_name, _factory(_name, _algorithm))
