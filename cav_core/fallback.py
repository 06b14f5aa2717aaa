"""The safe fallback: the action a slot vehicle gets when its own command is late or invalid.

Why an action of the mask and not SUMO's car-following: the safety shield's argument
(:mod:`cav_core.shield`) holds only while every slot vehicle takes an action its mask admits.
SUMO's car-following does not know the road side's hold: seen here, it drove a held left-turner
from 5.3 to 5.7 m/s at 3.5 m from its stop line, where stopping needs 4.6 m, and the vehicle ran
the line into a crossing one. A masked action keeps every rule the shield relies on (the hold, the
stopping slack to the leader), whatever the node does.

Rule: keep the speed (the no-op) where the mask allows it, else the available action closest to
zero acceleration (the mildest braking the mask leaves). It is also the ``keep`` baseline policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from msgs_schema.actions import ACCELERATIONS_MPS2, NOOP_ACTION

if TYPE_CHECKING:
    import numpy as np


def fallback_action(mask: Sequence[int] | np.ndarray) -> int:
    """The fallback's action index for a 7-entry mask (1: available); always available in it."""
    if mask[NOOP_ACTION]:
        return NOOP_ACTION
    available = [i for i, ok in enumerate(mask) if ok]
    if not available:
        raise ValueError(f"mask {list(mask)} has no available action")
    return min(available, key=lambda i: (abs(ACCELERATIONS_MPS2[i]), i))
