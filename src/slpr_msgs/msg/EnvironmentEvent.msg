# The env_server's answer to every update (accepted or not), on /slpr/environment_events.
std_msgs/Header header
# Environment version after the update (unchanged when rejected).
uint64 version
# The obstacles the update concerned.
string[] changed_ids
bool accepted
# Why an update was rejected (empty when accepted).
string message
