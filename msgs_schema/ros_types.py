"""ROS types of the contract: the QoS profile and the message class of each topic kind.

Kept apart from :mod:`msgs_schema.topics` (plain names) because importing these needs the ROS 2
wheels.
"""

from __future__ import annotations

import os

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped, PoseStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from msgs_schema.topics import N_SLOTS, QOS_DEPTH, QOS_ENV, QOS_RELIABILITIES

QOS_CHOICES = {"reliable": ReliabilityPolicy.RELIABLE, "best-effort": ReliabilityPolicy.BEST_EFFORT}
""":data:`~msgs_schema.topics.QOS_RELIABILITIES` as rclpy policies."""


def state_qos(reliability: str = "reliable") -> QoSProfile:
    """The per-state topics' profile: keep-last 100, volatile, ``reliability`` as named in
    :data:`QOS_CHOICES`; ``ValueError`` naming the choices otherwise."""
    if reliability not in QOS_RELIABILITIES:
        raise ValueError(
            f"{QOS_ENV}={reliability!r}: expected one of {', '.join(QOS_RELIABILITIES)}"
        )
    return QoSProfile(depth=QOS_DEPTH, reliability=QOS_CHOICES[reliability])


QOS = state_qos(os.environ.get(QOS_ENV, "reliable"))
"""Every contract (and viewer) topic published per state: reliable unless the run chose
``best-effort`` (docs/across-hosts.md, QoS), keep-last 100, volatile."""
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
"""``/recorder/ready``, ``/intersection/spec``, ``/stack/start``: a late joiner still sees the last
value."""
WIRING_READER_QOS = QoSProfile(
    depth=4 * N_SLOTS, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""The bridge's reader of ``/stack/cav_wiring``: every node's writer is latched (depth 1), but the
topic has no keys, so the reader's history is shared by all the writers and must hold a report
from each of them between two spins."""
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
