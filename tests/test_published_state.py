"""PublishedState: a serialized ObstacleSet's version and stamp read from its first bytes, the
message built only on use; checked against rclpy's own serialization of real messages."""
from __future__ import annotations

import pytest
from geometry_msgs.msg import Point
from rclpy.serialization import serialize_message
from slpr_msgs.msg import Obstacle, ObstacleSet

from slpr_planner.published_state import PublishedState, _peek


def _state(frame_id: str, version: int, sec: int, nanosec: int) -> ObstacleSet:
    msg = ObstacleSet(version=version, scene="test-small", cell_size=0.01, reserved_tasks=["free-short"])
    msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec = frame_id, sec, nanosec
    msg.obstacles = [Obstacle(id="pipe:a", geometry=Obstacle.PIPE, diameter=0.019,
                              centerline=[Point(x=0.3, y=0.01 * i, z=0.2) for i in range(50)])]
    return msg


@pytest.mark.parametrize("frame_id", ["", "e", "engine", "engine-frame", "x" * 13])
@pytest.mark.parametrize("version", [0, 7, 2**40 + 3])
def test_the_version_and_stamp_are_read_without_building_the_message(frame_id, version):
    msg = _state(frame_id, version, 1_797_868_211, 458_479_948)
    state = PublishedState(serialize_message(msg))
    assert state.version == version
    assert state.stamp_ns == 1_797_868_211 * 1_000_000_000 + 458_479_948
    assert "message" not in vars(state)  # not built yet
    built = state.message
    assert built.version == version and built.header.frame_id == frame_id
    assert [p.y for p in built.obstacles[0].centerline] == [p.y for p in msg.obstacles[0].centerline]


def test_bytes_it_cannot_read_are_left_to_the_whole_message():
    raw = serialize_message(_state("engine", 5, 1, 2))
    assert _peek(raw[:10]) is None
    assert _peek(b"\x00\x03" + raw[2:]) is None  # an encoding other than little-endian CDR
    assert _peek(raw) == (5, 1_000_000_002)
