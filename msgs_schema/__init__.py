"""The project's contract: action table, observation layout, topics, message records, episodes.

Importing the package and its pure modules (:mod:`~msgs_schema.actions`,
:mod:`~msgs_schema.observation`, :mod:`~msgs_schema.topics`, :mod:`~msgs_schema.records`,
:mod:`~msgs_schema.episode`) pulls in no ROS, SUMO or torch, so every other package (and a bag
reader on a machine without ROS) can depend on it. Only :mod:`~msgs_schema.codec` (the encoders)
and :mod:`~msgs_schema.ros_types` (QoS and message classes) need the ROS 2 wheels.
"""

from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS, NOOP_ACTION, action_index
from msgs_schema.observation import OBS_DIM, OBS_FIELDS, ObservationNormalisation

__all__ = [
    "ACCELERATIONS_MPS2",
    "NOOP_ACTION",
    "N_ACTIONS",
    "OBS_DIM",
    "OBS_FIELDS",
    "ObservationNormalisation",
    "action_index",
]
