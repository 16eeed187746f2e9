# A design change: add, modify or remove one obstacle. Published on /slpr/obstacle_updates.
uint8 ADD=1
uint8 MODIFY=2
uint8 REMOVE=3

std_msgs/Header header
# 0 means unset and is rejected, so a forgotten field never silently adds.
uint8 operation
# For REMOVE only obstacle.id is read.
Obstacle obstacle
# Who sends it: a planner's fully qualified node name; empty for a user. The env_server refuses a
# planner's pipe of a task the layout queue gives to another planner (EnvironmentEvent.NOT_OWNER).
string source
# True on the last update of a burst that must be applied as one batch (a planner's moved pipes):
# the env_server applies the batch as soon as this update arrives. False (a user's update): the
# batch closes once no update has arrived for the env_server's coalesce_s.
bool closes_batch
