# An external component (EC) that pipes avoid (or, if attractive, run close to). Engine frame, metres.
uint8 MESH=1
uint8 PRIMITIVE=2
# A routed pipe (rule target `pipes`): later pipes keep clearance from it (multi-pipe routing).
uint8 PIPE=3

string id
# Which of `mesh`, `primitive` + `pose`, or `centerline` + `diameter` applies; 0 is invalid and rejected.
uint8 geometry
shape_msgs/Mesh mesh
shape_msgs/SolidPrimitive primitive
geometry_msgs/Pose pose
bool attractive
# For PIPE: the pipe's centreline (engine frame, m) and outer diameter (m).
geometry_msgs/Point[] centerline
float64 diameter
