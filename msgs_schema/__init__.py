"""The project's contract: action table, observation layout and (later) topics and episode schema.

Pure Python with no ROS or SUMO import, so every other package can depend on it.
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
