"""Faster DDS discovery and repair for the SLPR nodes and the clients that start them.

Fast DDS, Jazzy's default middleware, announces a new participant 5 times 100 ms apart and then
every 3 s, best effort. When the first announcements are missed (processes starting together on
a loaded machine), two processes match only at the next periodic one: a latched message reached a
subscriber started just after its publisher 2.8 s late in one of six trials here, and a
two-planner layout waited 2.8 s for the env_server's first state (its wall time 16.5 s; 11.9 s
and 14.3 s in the two runs after, with this profile). The profile shipped beside this module
announces 10 times, then every second, and declares a participant gone when it has not been
heard from for 5 s instead of 20 s: a crashed planner's layout tasks go back to the queue
(`planner_timeout_s` later) within about 10 s, not 25 s. Five announcements in a row must be lost
for a live process to be taken for gone.

It also gives reliable writers a heartbeat every 100 ms instead of every 3 s. A reader asks again
for a lost sample or fragment only when a heartbeat comes, and the env_server's latched tables
(about 1.2 MB a state for the default engine) leave in many fragments, back to back: in one
service run 4 of 24 states reached the planner 1.4-2.3 s late, as a repair on the default
heartbeat would.

A profile the user chose (``FASTRTPS_DEFAULT_PROFILES_FILE``) and any other middleware are left
alone. Call it before ``rclpy.init``; processes started afterwards inherit it.
"""
from __future__ import annotations

import os
from pathlib import Path

PROFILE = Path(__file__).with_name("fastdds_discovery.xml")
PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"


def use_discovery_profile() -> None:
    """Point Fast DDS at the shipped profile unless the user set one."""
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp").startswith("rmw_fastrtps"):
        os.environ.setdefault(PROFILE_VARIABLE, str(PROFILE))
