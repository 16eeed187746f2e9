# An external component (EC) that pipes avoid (or, if attractive, run close to). Engine frame, metres.
uint8 MESH=1
uint8 PRIMITIVE=2

string id
# Which of `mesh` or `primitive` + `pose` applies; 0 is invalid and rejected.
uint8 geometry
shape_msgs/Mesh mesh
shape_msgs/SolidPrimitive primitive
geometry_msgs/Pose pose
bool attractive
