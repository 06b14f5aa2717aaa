"""The speeds of the vehicles present when an episode starts (``initial_speed=random``).

The paper's vehicles "approach the intersection at random speeds" (its table: the CAVs' initial
speed is random, between the minimal allowed 2 m/s and the maximal 15 m/s). Each vehicle's speed
is a function of the episode seed and the vehicle's id alone, so an episode is reproduced by its
seed, and a vehicle that SUMO could not insert shifts nobody else's draw.

Pure Python and NumPy: no ROS, SUMO or torch.
"""

from __future__ import annotations

import zlib

import numpy as np

_STREAM_TAG = 0x1517
"""Keeps these draws apart from any other stream seeded with the episode seed."""


def initial_speed(seed: int, vehicle_id: str, low_mps: float, high_mps: float) -> float:
    """The start speed (m/s) of ``vehicle_id`` in the episode of ``seed``: uniform in
    ``[low_mps, high_mps)``, from a generator seeded with ``(seed, crc32(vehicle_id))``."""
    if not 0.0 <= low_mps <= high_mps:
        raise ValueError(f"initial speed range [{low_mps}, {high_mps}] must have 0 <= low <= high")
    rng = np.random.default_rng([_STREAM_TAG, int(seed), zlib.crc32(vehicle_id.encode())])
    return float(rng.uniform(low_mps, high_mps))
