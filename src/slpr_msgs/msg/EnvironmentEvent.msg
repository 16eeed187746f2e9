# The env_server's answer to every update (accepted or not), on /slpr/environment_events.
std_msgs/Header header
# Environment version after the update (unchanged when rejected).
uint64 version
# The obstacles the update concerned.
string[] changed_ids
bool accepted
# Why an update was rejected (empty when accepted).
string message
# Why, as a code: the update itself unusable (a field; `message` says which), a pipe registration that
# clashes with pipes registered meanwhile (closer than the pipes gap: `clashing_ids`), or a pipe of a
# task the layout queue gives to another planner.
uint8 NONE=0
uint8 INVALID_UPDATE=1
uint8 PIPE_CLASH=2
uint8 NOT_OWNER=3
uint8 reason
# PIPE_CLASH: the registered pipes the refused one comes too close to.
string[] clashing_ids
# The update this event answers, by its source and header.stamp (ObstacleUpdate): a planner pairs an
# accepted pipe update it heard (its own or another planner's) with its version here and applies it
# to its mirror before the state that holds it arrives. Empty and zero for a scenario's event.
string source
builtin_interfaces/Time update_stamp
