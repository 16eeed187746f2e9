"""Test peer: a RoutePipe action server that sends feedback and returns a straight route.

It stands in for the planner only to test the action contract between two processes.
"""
import time

import rclpy
from geometry_msgs.msg import Point, PoseStamped
from rclpy.action import ActionServer
from rclpy.node import Node
from slpr_msgs.action import RoutePipe


def execute(goal_handle):
    task = goal_handle.request.task
    total = goal_handle.request.episodes or 3
    for episode in range(1, total + 1):
        goal_handle.publish_feedback(RoutePipe.Feedback(
            episode=episode, total_episodes=total, best_return=float(episode), best_length=0.0))
        time.sleep(0.05)
    goal_handle.succeed()
    result = RoutePipe.Result()
    route = result.route
    route.header.frame_id = "engine"
    route.task_id = task.id
    route.method = goal_handle.request.method or "test"
    route.success = True
    route.diameter = task.diameter
    for port in (task.start, task.target):
        pose = PoseStamped()
        pose.header.frame_id = "engine"
        pose.pose.position = Point(x=port.position.x, y=port.position.y, z=port.position.z)
        route.path.poses.append(pose)
    return result


rclpy.init()
node = Node("route_pipe_server")
server = ActionServer(node, RoutePipe, "/slpr/route_pipe", execute)
print("ready", flush=True)
try:
    rclpy.spin(node)
except KeyboardInterrupt:
    pass
