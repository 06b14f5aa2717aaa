"""The pure agent core: what a vehicle and the road side compute, with no ROS, SUMO or torch.

- :mod:`cav_core.layout`: arms, lanes, movements and agent slots of the 4-arm junction;
- :mod:`cav_core.kinematics`: the paper's longitudinal kinematics (clamped, SUMO's ballistic step);
- :mod:`cav_core.masks`: the action mask, with the safety shield's stopping rule;
- :mod:`cav_core.shield`: the road side's junction grants (which vehicles may enter now);
- :mod:`cav_core.fallback`: the action a slot gets when its command is late, missing or invalid;
- :mod:`cav_core.observe`: one reading to one observation and one mask (:func:`observe`);
- :mod:`cav_core.rewards`: the paper's team reward;
- :mod:`cav_core.spec`: :class:`CavSpec`, the one spec of what a CAV knows about its scenario.

It stands on the pure parts of :mod:`msgs_schema` (action table, observation layout, topic
names) only; ``tests/test_boundaries.py`` checks that importing it pulls in none of rclpy,
libsumo or torch.
"""

from cav_core.observe import observe
from cav_core.spec import CavSpec, SpecError

__all__ = ["CavSpec", "SpecError", "observe"]
