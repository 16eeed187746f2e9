"""The env_server's latched state (ObstacleSet) as it arrived, built into a message only when needed.

A planner receives a state after every pipe the env_server registers, its own included, and
most of them it has followed already through the env_server's answers (`PlannerNode._catch_up`):
building the message then was wasted work, and on the wrong thread. For the default engine a
state's meshes and pipe centrelines are some 15,000 Point and triangle objects, 40-60 ms of the
GIL in the executor thread, which arrived while the worker published the goal's route (measured:
20-240 ms from the pipe's acceptance to the published route, instead of 10-20 ms). So the node
subscribes to the serialized state, reads its header and version from the first bytes, and
deserializes the rest in the worker, only for a state it has not followed.
"""
from __future__ import annotations

import struct
from functools import cached_property

from rclpy.serialization import deserialize_message
from slpr_msgs.msg import ObstacleSet

# CDR encapsulation identifiers (the first two bytes, big-endian) and the alignment of a uint64
# in each: XCDR1 aligns 8-byte primitives to 8, XCDR2 to 4 (relative to the end of the 4-byte
# encapsulation header). ObstacleSet begins: std_msgs/Header (int32 sec, uint32 nanosec, string
# frame_id: uint32 length with the NUL, then the bytes), then uint64 version.
_LITTLE_ENDIAN_ALIGNMENT = {0x0001: 8, 0x0007: 4}
_HEADER = 4


class PublishedState:
    """One serialized ObstacleSet: ``version`` and ``stamp_ns`` at once, ``message`` on first use."""

    def __init__(self, raw: bytes) -> None:
        self.raw = bytes(raw)
        peeked = _peek(self.raw)
        if peeked is None:  # an encoding not read here: the whole message tells
            header, version = self.message.header, self.message.version
            peeked = int(version), int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        self.version, self.stamp_ns = peeked

    @cached_property
    def message(self) -> ObstacleSet:
        return deserialize_message(self.raw, ObstacleSet)


def _peek(raw: bytes) -> tuple[int, int] | None:
    """(version, header stamp ns) from the first bytes of a serialized ObstacleSet; None when its
    encoding is not little-endian CDR or the bytes end too soon."""
    if len(raw) < _HEADER + 12:
        return None
    alignment = _LITTLE_ENDIAN_ALIGNMENT.get(int.from_bytes(raw[:2], "big"))
    if alignment is None:
        return None
    sec, nanosec, length = struct.unpack_from("<iII", raw, _HEADER)
    offset = _HEADER + 12 + length
    offset += -(offset - _HEADER) % alignment
    if offset + 8 > len(raw):
        return None
    (version,) = struct.unpack_from("<Q", raw, offset)
    return int(version), sec * 1_000_000_000 + nanosec
