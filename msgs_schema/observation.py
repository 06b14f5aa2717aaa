"""Per-agent observation layout: the exact meaning of each of the 10 entries.

The paper's text gives the observation as ``[x_i, y_i, v_i]`` (own position in a frame centred on
the junction and own speed) and its RL table gives 10 entries per agent and 80 for the state. We
keep the text's three values first and fill the other seven with quantities the vehicle knows about
*itself* only (its route and where it is on it), so that no human-driven vehicle is observed and
the state is the concatenation of 8 x 10 = 80 values, as in the table:

====  ==================  ==========================================================  =========
idx   name                meaning                                                     range
====  ==================  ==========================================================  =========
0     ``x``               front-bumper x in the junction frame / arm length           [-1, 1]
1     ``y``               front-bumper y in the junction frame / arm length           [-1, 1]
2     ``speed``           speed / speed limit                                         [0, 1]
3     ``heading_cos``     cos of the driving direction (east = 0 rad, counter-clockwise) [-1, 1]
4     ``heading_sin``     sin of the driving direction                                 [-1, 1]
5     ``dist_to_entry``   distance along the lane to the junction entry / arm length   [0, 1]
6     ``in_junction``     1 while the vehicle is inside the junction area             {0, 1}
7     ``route_through``   1 if the vehicle's route goes straight on                   {0, 1}
8     ``route_left``      1 if the vehicle's route turns left                         {0, 1}
9     ``occupied``        1 if the slot holds a vehicle; 0 for an empty slot          {0, 1}
====  ==================  ==========================================================  =========

An empty slot's observation is all zeros (so ``occupied`` is the only way to tell it from a
vehicle parked at the centre). Heading and route are not recoverable from ``x, y`` alone near the
junction, and ``dist_to_entry``/``in_junction`` tell the agent when it is in the conflict area,
which is what the collision term of the reward depends on.
"""

from __future__ import annotations

from dataclasses import dataclass

OBS_FIELDS: tuple[str, ...] = (
    "x",
    "y",
    "speed",
    "heading_cos",
    "heading_sin",
    "dist_to_entry",
    "in_junction",
    "route_through",
    "route_left",
    "occupied",
)
OBS_DIM: int = len(OBS_FIELDS)


@dataclass(frozen=True)
class ObservationNormalisation:
    """Scales that turn physical values into observation entries.

    Attributes:
        position_scale_m: divisor of x, y and the distance to the junction entry (the arm length).
        speed_scale_mps: divisor of the speed (the speed limit).
    """

    position_scale_m: float = 100.0
    speed_scale_mps: float = 15.0

    def as_dict(self) -> dict[str, float]:
        """Plain-dict form, for checkpoint metadata and documentation."""
        return {"position_scale_m": self.position_scale_m, "speed_scale_mps": self.speed_scale_mps}
