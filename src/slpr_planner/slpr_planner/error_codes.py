"""Why a route failed, as a code: the one table from typed routing errors to contract codes.

nav2's ComputePathToPose carries `error_code` constants plus `error_msg`; SLPR does the same:
`PipeRoute.error_code` and the `RoutePipe` result's `error_code`/`error_msg` use the values of
`ErrorCode` (slpr_msgs declares the same constants; tests/test_ros_contract.py checks they agree),
and the route JSON carries the code's name. Clients branch on the code, never on the message.

The typed errors live here rather than in `planners/` so that everything that fails a route (the
planners, the training loop, the node's goal check) can raise them without importing a planner.
"""
from __future__ import annotations

from enum import IntEnum


class ErrorCode(IntEnum):
    """Values of the `error_code` constants of slpr_msgs/PipeRoute and RoutePipe.Result."""

    NONE = 0
    UNKNOWN_TASK = 1  # the goal names a task id the scene does not have and gives no ports
    UNKNOWN_METHOD = 2  # no planner is registered under the goal's method
    BAD_GOAL = 3  # a field out of its documented bounds (id, diameter, ports, episodes)
    START_INVALID = 4  # the start port's straight breaks a rule: no route can be valid
    TARGET_INVALID = 5  # the same for the target port
    NO_VALID_ROUTE = 6  # the search ended without a route that closes at the target
    RULE_VIOLATED = 7  # a route was found but breaks the rules named in `failed_rules`
    TIMED_OUT = 8  # the method's time budget ran out
    CANCELLED = 9  # the goal was cancelled
    ENVIRONMENT_NOT_READY = 10  # no usable environment state (none yet, or tables differ from env_server's)
    INTERNAL = 11  # a bug: an exception no planner should raise (the log has the traceback)


class RoutingError(Exception):
    """Base of the failures a planner reports; str() is the message for the user, `violations`
    the rules broken (validity.RuleViolation) when a check found them, for the failed route."""

    code = ErrorCode.NO_VALID_ROUTE

    def __init__(self, message: str = "", violations: list | None = None) -> None:
        super().__init__(message)
        self.violations = list(violations or [])


class StartOccupied(RoutingError):
    """The start port (or its stub P_s-P_1) lies in a repulsive zone."""

    code = ErrorCode.START_INVALID


class GoalOccupied(RoutingError):
    """The target port (or its stub P_{t-2}-P_t) lies in a repulsive zone."""

    code = ErrorCode.TARGET_INVALID


class NoValidRouteFound(RoutingError):
    """The search ended without a route that satisfies the rules."""

    code = ErrorCode.NO_VALID_ROUTE


class PlannerTimedOut(RoutingError):
    """The time budget ran out before a valid route was found."""

    code = ErrorCode.TIMED_OUT


class PlanningCancelled(RoutingError):
    """cancel_checker() asked the planner to stop."""

    code = ErrorCode.CANCELLED


class PlannerConfigError(ValueError):
    """A method name or setting the registry cannot honour (a user error)."""

    code = ErrorCode.BAD_GOAL


class UnknownMethod(RoutingError, PlannerConfigError):
    """No planner is registered under the requested name."""

    code = ErrorCode.UNKNOWN_METHOD


class UnknownTask(RoutingError):
    """A goal names only a task id, and the scene has no task of that id."""

    code = ErrorCode.UNKNOWN_TASK


class BadGoal(RoutingError):
    """A goal field is outside its documented bounds."""

    code = ErrorCode.BAD_GOAL


class EnvironmentNotReady(RoutingError):
    """The planner has no environment it may plan on."""

    code = ErrorCode.ENVIRONMENT_NOT_READY


def code_of_exception(error: BaseException) -> ErrorCode:
    """The code of any exception: a typed error's own, INTERNAL for everything else (a bug)."""
    return getattr(type(error), "code", ErrorCode.INTERNAL) if isinstance(
        error, (RoutingError, PlannerConfigError)) else ErrorCode.INTERNAL


def code_of(success: bool, error_code: str, failed_rules: list[str] | None) -> ErrorCode:
    """A route's code from its fields: its recorded code when it has one; else NONE for a valid
    route, RULE_VIOLATED when the validity check named broken rules, NO_VALID_ROUTE otherwise."""
    if error_code:
        return ErrorCode[error_code]
    if success:
        return ErrorCode.NONE
    return ErrorCode.RULE_VIOLATED if failed_rules else ErrorCode.NO_VALID_ROUTE
