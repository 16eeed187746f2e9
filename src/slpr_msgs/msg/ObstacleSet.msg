# Every obstacle of the current environment, latched on /slpr/obstacles after each accepted change,
# so a planner that (re)starts can rebuild the exact environment the potential table was made from.
std_msgs/Header header
uint64 version
Obstacle[] obstacles
# What else defines the potential tables, so a mirror builds the very same ones: the scene's name and
# the table cell size in metres (0 = each table's cells are as large as its pipe diameter).
string scene
float64 cell_size
# The scene's tasks whose port straights the env_server reserves (ECs of the `pipes` rules, ids
# straights:<task id>, not in obstacles): no other pipe may come within the pipes gap of them.
string[] reserved_tasks
