"""Per-agent observation layout: the exact meaning of each of the 10 entries.

The paper's text gives the observation as ``[x_i, y_i, v_i]`` (own position in a frame centred on
the junction and own speed) and its RL table gives 10 entries per agent and 80 for the state. We
keep the text's three values first and fill the other seven with quantities the vehicle knows about
*itself* only (its route, where it is on it, and what its own forward range reading says), so
that no human-driven vehicle is observed and the state is the concatenation of 8 x 10 = 80
values, as in the table:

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
8     ``obstacle_gap``    ``front_gap`` / arm length, capped at 1 (1: nothing ahead)   [0, 1]
9     ``occupied``        1 if the slot holds a vehicle; 0 for an empty slot          {0, 1}
====  ==================  ==========================================================  =========

An empty slot's observation is all zeros (so ``occupied`` is the only way to tell it from a
vehicle parked at the centre). Heading and route are not recoverable from ``x, y`` alone near the
junction, and ``dist_to_entry``/``in_junction`` tell the agent when it is in the conflict area,
which is what the collision term of the reward depends on. ``obstacle_gap`` is the CAV's own
range reading, the same value its mask reads (:mod:`msgs_schema.topics`, ``front_gap``): the
distance to its leader or, while the safety shield holds it, to its stop line. Without it the
network cannot tell a held approach from a free one, which the mask alone then has to enforce by
braking. (The route's left-turn flag it replaces was redundant: it is ``occupied -
route_through``, and the agent id fixes the movement anyway.)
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
    "obstacle_gap",
    "occupied",
)
OBS_DIM: int = len(OBS_FIELDS)
OBS_VERSION: int = 2
"""Version of the entries' meaning (2: ``obstacle_gap`` replaced the left-turn flag at index 8);
carried by every spec, so data and checkpoints of another layout are refused, not misread."""


@dataclass(frozen=True)
class ObservationNormalisation:
    """Scales that turn physical values into observation entries.

    Attributes:
        position_scale_m: divisor of x, y, the distance to the junction entry and the obstacle gap
            (the arm length).
        speed_scale_mps: divisor of the speed (the speed limit).
    """

    position_scale_m: float = 100.0
    speed_scale_mps: float = 15.0

    def as_dict(self) -> dict[str, float]:
        """Plain-dict form, for checkpoint metadata and documentation."""
        return {"position_scale_m": self.position_scale_m, "speed_scale_mps": self.speed_scale_mps}
