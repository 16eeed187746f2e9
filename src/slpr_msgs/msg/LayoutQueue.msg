# Who holds each task of the layout queue, latched on /slpr/layout_queue after every claim: a planner
# drops (never re-checks, registers or publishes) a task another planner has taken over.
std_msgs/Header header
string[] task_ids
# The planner (fully qualified node name) holding each of task_ids.
string[] planners
