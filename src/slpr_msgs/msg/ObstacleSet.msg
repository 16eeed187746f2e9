# Every obstacle of the current environment, latched on /slpr/obstacles after each accepted change,
# so a planner that (re)starts can rebuild the exact environment the potential table was made from.
std_msgs/Header header
uint64 version
Obstacle[] obstacles
