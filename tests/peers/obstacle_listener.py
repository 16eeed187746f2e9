"""Test peer: receives one ObstacleUpdate on /slpr/obstacle_updates, prints it as JSON, exits 0."""
import json
import sys
import time

import rclpy
from rclpy.node import Node
from slpr_msgs.msg import ObstacleUpdate

rclpy.init()
node = Node("obstacle_listener")
received: list[ObstacleUpdate] = []
node.create_subscription(ObstacleUpdate, "/slpr/obstacle_updates", received.append, 10)
print("ready", flush=True)
deadline = time.monotonic() + 30.0
while not received and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
if not received:
    sys.exit(1)
update = received[0]
print(json.dumps({
    "operation": update.operation,
    "id": update.obstacle.id,
    "geometry": update.obstacle.geometry,
    "vertices": [[v.x, v.y, v.z] for v in update.obstacle.mesh.vertices],
    "triangles": [[int(i) for i in t.vertex_indices] for t in update.obstacle.mesh.triangles],
    "frame_id": update.header.frame_id,
}), flush=True)
node.destroy_node()
rclpy.shutdown()
