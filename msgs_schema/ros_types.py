"""ROS types of the contract: the QoS profile and the message class of each topic kind.

Kept apart from :mod:`msgs_schema.topics` (plain names) because importing these needs the ROS 2
wheels.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped, PoseStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from msgs_schema.topics import QOS_DEPTH

QOS = QoSProfile(depth=QOS_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
"""Every contract topic: reliable, keep-last 100, volatile."""
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
"""``/recorder/ready``, ``/intersection/spec``, ``/stack/start``: a late joiner still sees the last
value."""
MESSAGE_CLASSES: dict[str, type] = {
    "rosgraph_msgs/msg/Clock": Clock,
    "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray,
    "nav_msgs/msg/Odometry": Odometry,
    "sensor_msgs/msg/Range": Range,
    "geometry_msgs/msg/AccelStamped": AccelStamped,
    "std_msgs/msg/String": String,
    "visualization_msgs/msg/MarkerArray": MarkerArray,
    "geometry_msgs/msg/PoseStamped": PoseStamped,
    "geometry_msgs/msg/Vector3Stamped": Vector3Stamped,
}
"""The message class of every contract and viewer type (the recorder subscribes by type name)."""
