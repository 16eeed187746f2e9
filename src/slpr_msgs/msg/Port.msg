# A pipe port: where a pipe leaves or enters. Metres, frame `engine` (REP 103).
geometry_msgs/Point position
# Outward unit vector: the pipe leaves a start port along it and arrives at a target port against it.
geometry_msgs/Vector3 direction
