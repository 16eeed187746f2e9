"""One interface for every routing method (nav2's planner plugins, loaded by name).

A planner turns a task on an environment into a `Route`. It reports failures by raising a typed
`RoutingError` (slpr_planner.error_codes, with the code each one maps to); `run_planner` turns
those into a route with success false, the code and the reason, so a failed search is written as
a failure, never as a straight line drawn through obstacles. `run_planner` is the skeleton every
method shares (port checks before the search, timing, a cancel honoured even when the method
returned a route), so a method's `create_plan` only searches.
Methods register themselves with `register_planner(name, factory)`; a new method is a module
that calls it plus one import line in `slpr_planner/planners/__init__.py`.
"""
from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable
from typing import Protocol

from slpr_planner.error_codes import (BadGoal, EnvironmentNotReady, GoalOccupied, NoValidRouteFound,  # noqa: F401
                                     PlannerConfigError, PlannerTimedOut, PlanningCancelled, RoutingError,
                                     StartOccupied, UnknownMethod, UnknownTask)
from slpr_planner.route import Route

CancelChecker = Callable[[], bool]
Progress = Callable[[str, float], None]  # (what is happening, fraction done in [0, 1])


class Planner(Protocol):
    """A routing method."""

    name: str

    def create_plan(self, task, environment, *, cancel_checker: CancelChecker = lambda: False,
                    progress: Progress | None = None) -> Route:
        """Route for task (a TaskSpec) on environment (an EngineEnvironment); raises RoutingError."""
        ...


_FACTORIES: dict[str, Callable[..., Planner]] = {}


def register_planner(name: str, factory: Callable[..., Planner]) -> None:
    """Make `get_planner(name, **config)` call factory(**config).

    The factory's signature is checked against config first (a planner class works as is).
    Import heavy dependencies (torch, ompl) inside the factory so listing methods stays cheap.
    """
    _FACTORIES[name] = factory


def available_methods() -> list[str]:
    return sorted(_FACTORIES)


def accepts(name: str, option: str) -> bool:
    """Whether method `name` takes setting `option` (so callers offer settings, never special-case a method)."""
    parameters = inspect.signature(_FACTORIES[name]).parameters
    return option in parameters or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())


def get_planner(name: str, **config) -> Planner:
    """The planner registered as name, configured with config; UnknownMethod if none."""
    if name not in _FACTORIES:
        raise UnknownMethod(f"unknown method '{name}'; available: {', '.join(available_methods())}")
    factory = _FACTORIES[name]
    try:
        inspect.signature(factory).bind(**config)
    except TypeError as exc:
        raise PlannerConfigError(f"method '{name}' does not take these settings: {exc}") from None
    return factory(**config)


def check_ports(task, environment) -> None:
    """StartOccupied / GoalOccupied when a port's straight (the port-straight rule's length along
    the port axis) breaks a gap on the real geometry (`validity.port_straight_violations`).

    Every route of every method contains both straights, so no search can make such a task
    valid; `run_planner` calls this before any search to fail fast with the reason.
    """
    from slpr_planner.validity import port_straight_violations

    broken = port_straight_violations(environment, task)
    for end, error in (("start", StartOccupied), ("target", GoalOccupied)):
        if broken[end]:
            raise error(f"the {end} port straight of {task.id} breaks "
                        + "; ".join(v.describe() for v in broken[end]), violations=broken[end])


def run_planner(planner: Planner, task, environment, *, scenario: str | None = None,
                cancel_checker: CancelChecker = lambda: False,
                progress: Progress | None = None, budget_s: float | None = None) -> Route:
    """Check the ports, run the planner, and return a Route: RoutingErrors become success false,
    their code, message and violations (an occupied port's name what is in its way); a cancel
    requested while the method ran fails the route as CANCELLED even when the method returned one
    (a cancelled goal never yields a success).

    budget_s: a wall-clock deadline for any method (on top of a method's own `budget_s` option):
    the method sees it as a cancel, and its route fails as TIMED_OUT (a valid route it still
    returned is kept).

    Only RoutingErrors are caught. A planner turns every failure a user's task or scene can cause
    (occupied port, no path, bends that do not fit) into one; any other exception is a bug in
    the planner and propagates with its traceback rather than being filed as a failed route.
    """
    started = time.perf_counter()
    deadline = math.inf if budget_s is None else started + budget_s

    def stop() -> bool:
        return cancel_checker() or time.perf_counter() >= deadline

    try:
        check_ports(task, environment)
        route = planner.create_plan(task, environment, cancel_checker=stop, progress=progress)
        if cancel_checker() and route.success:
            raise PlanningCancelled(f"routing of {task.id} cancelled")
    except RoutingError as exc:
        error = exc
        if isinstance(exc, PlanningCancelled) and not cancel_checker() and budget_s is not None:
            error = PlannerTimedOut(f"the {budget_s:g} s budget for {task.id} ran out ({exc})")
        route = Route(task=task.id, method=planner.name, scene=environment.scene.name,
                      diameter=task.diameter, success=False,
                      message=f"{type(error).__name__}: {error}", error_code=error.code.name,
                      violations=error.violations)
    elapsed = time.perf_counter() - started
    route.scenario = scenario
    if route.metrics is not None and route.metrics.time_s == 0.0:
        route.metrics.time_s = elapsed
    return route
