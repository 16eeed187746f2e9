# A routed pipe, on /slpr/routes. Metres, frame `engine`.
std_msgs/Header header
string task_id
# Method that produced it (slpr, sac, bsrrt, qpso, ompl-*, bent).
string method
# True only when the route closes at the target with zero violation points and passes the exact mesh check.
bool success
string message
# Centreline sampled at equal arc length.
nav_msgs/Path path
float64 diameter
# Exact centreline: NURBS of this degree, knots (n + degree + 1), control points and weights.
uint8 degree
float64[] knots
geometry_msgs/Point[] control_points
float64[] weights
float64 length
uint32 violation_points
float64 mean_potential
float64 min_bend_radius
# Minimum clearance between the pipe wall and every obstacle/boundary by the exact mesh check.
float64 min_clearance
# Seconds the method spent planning (training included).
float64 planning_time
# The environment version this route was checked against.
uint64 environment_version
# The tightest centreline bend in pipe diameters (inf when the route is straight; the default bend rule asks >= 2).
float64 min_bend_radius_d
# The nearest other registered pipe (its task id; empty when there is none) and the wall-to-wall gap
# to it, metres (NaN when there is none).
string closest_pipe
float64 closest_pipe_clearance
# Names of the rules the route breaks on the real geometry; empty when it is valid.
string[] failed_rules
# Why the route failed, as a code (nav2 style; slpr_planner/error_codes.py is the one table) and the
# message above in words. NONE for a valid route. The route JSON carries the code's name.
uint16 NONE=0
uint16 UNKNOWN_TASK=1
uint16 UNKNOWN_METHOD=2
uint16 BAD_GOAL=3
uint16 START_INVALID=4
uint16 TARGET_INVALID=5
uint16 NO_VALID_ROUTE=6
uint16 RULE_VIOLATED=7
uint16 TIMED_OUT=8
uint16 CANCELLED=9
uint16 ENVIRONMENT_NOT_READY=10
uint16 INTERNAL=11
uint16 error_code
