"""Test peer: publishes one PotentialTable on the latched /slpr/potential_table, then idles."""
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from slpr_msgs.msg import PotentialTable

rclpy.init()
node = Node("table_latcher")
qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
publisher = node.create_publisher(PotentialTable, "/slpr/potential_table", qos)
table = PotentialTable(version=7, diameter=0.019, z_min=0.0, rho_min=0.41875, cell_size=0.019,
                       shape=[2, 3, 4], data=[float(i) for i in range(24)])
table.header.frame_id = "engine"
publisher.publish(table)
print("published", flush=True)
try:
    rclpy.spin(node)
except KeyboardInterrupt:
    pass
