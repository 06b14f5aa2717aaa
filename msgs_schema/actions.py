"""The discrete action table shared by the environment, the CAV nodes and the trainer.

The paper's individual action is a one-hot over ``[[a_j]_{j=1}^p, 0, [d_j]_{j=1}^p]`` with
``p = 3`` and magnitudes ``[1.5, 2.5, 3.5]`` m/s^2: three accelerations, the no-op, then three
decelerations. Index ``i`` of an agent's action always means ``ACCELERATIONS_MPS2[i]``.
"""

from __future__ import annotations

import math

ACCELERATIONS_MPS2: tuple[float, ...] = (1.5, 2.5, 3.5, 0.0, -1.5, -2.5, -3.5)
"""Longitudinal acceleration of each action index, in m/s^2."""

N_ACTIONS: int = len(ACCELERATIONS_MPS2)
NOOP_ACTION: int = ACCELERATIONS_MPS2.index(0.0)
"""Index of the zero-acceleration action: the only action of an empty slot."""

DECELERATION_ACTIONS: tuple[int, ...] = tuple(
    i for i, a in enumerate(ACCELERATIONS_MPS2) if a < 0.0
)
ACCELERATION_ACTIONS: tuple[int, ...] = tuple(
    i for i, a in enumerate(ACCELERATIONS_MPS2) if a > 0.0
)


def action_index(acceleration_mps2: float) -> int:
    """Return the action index whose acceleration equals ``acceleration_mps2`` exactly.

    Raises ``ValueError`` for NaN, infinities or any value that is not one of the 7 levels, so that
    a malformed command is rejected rather than rounded to the nearest level.
    """
    if not isinstance(acceleration_mps2, (int, float)) or not math.isfinite(acceleration_mps2):
        raise ValueError(f"acceleration {acceleration_mps2!r} is not a finite number")
    for index, level in enumerate(ACCELERATIONS_MPS2):
        if float(acceleration_mps2) == level:
            return index
    raise ValueError(
        f"acceleration {acceleration_mps2!r} m/s^2 is not one of the action levels "
        f"{list(ACCELERATIONS_MPS2)}"
    )
