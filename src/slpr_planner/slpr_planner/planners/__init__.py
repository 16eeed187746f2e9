"""Routing methods behind one interface; importing this package registers the built-in ones."""
from slpr_planner.planners import bent, bsrrt, ompl_planners, qpso, sac, slpr, straight  # noqa: F401  (each registers its method)
from slpr_planner.planners.base import (BadGoal, EnvironmentNotReady, GoalOccupied,  # noqa: F401
                                        NoValidRouteFound, Planner, PlannerConfigError,
                                        PlannerTimedOut, PlanningCancelled, RoutingError,
                                        StartOccupied, UnknownMethod, UnknownTask, accepts, available_methods,
                                        get_planner, register_planner, run_planner)
