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


# ---------------------------------------------------------------------------------------- V2X
V2X_PEER_FIELDS: tuple[str, ...] = ("present", "to_line", "speed", "granted", "inside")
"""What a CAV learns of each other slot (``k = 1..7`` slots on, counter-clockwise: slot
``(i + k) mod 8`` for agent ``i``, so ``k`` fixes the relation of the two movements whatever
``i`` is):

- V2V, from that slot's odometry (already on the wire): ``present`` (1: a vehicle holds it),
  ``to_line`` (its front bumper's distance to its stop line / arm length, negative inside the
  junction, clipped to [-1, 1]), ``speed`` (/ speed limit);
- V2I, from the road side's junction state (``/intersection/junction``): ``granted`` (1: the road
  side lets it enter now) and ``inside`` (1: it holds the junction: past its stop line, or left
  to SUMO because it was taken over committed; see :mod:`cav_core.takeover`)."""
V2X_OWN_FIELDS: tuple[str, ...] = ("v2i_granted", "v2i_rank", "v2i_clearing", "v2i_zone_wait")
"""What the road side tells a CAV about itself: ``v2i_granted`` (1: it may enter now, no zone
held for it), ``v2i_rank`` (its place in the road side's order / 8: 0 first, 1 when it has none),
``v2i_clearing`` (vehicles of conflicting movements still holding a zone it needs / 8: under the
box rule, released ones still inside the junction) and ``v2i_zone_wait`` (under the zone rule,
the rough time until the zone it waits for clears / :data:`cav_core.zones.MAX_WAIT_S`, 0 when it
waits for none; always 0 under the box rule): what a CAV needs to time its arrival."""
V2X_OBS_FIELDS: tuple[str, ...] = (
    *OBS_FIELDS,
    *(f"v2v_{k}_{name}" for k in range(1, 8) for name in V2X_PEER_FIELDS),
    *V2X_OWN_FIELDS,
)
"""The ``v2x`` layout: the paper's 10 entries first (so the paper layout is its prefix), then 7
peers of :data:`V2X_PEER_FIELDS`, then :data:`V2X_OWN_FIELDS`: 49 entries."""
V2X_OBS_VERSION: int = 2
"""Version of the ``v2x`` layout's meaning (the paper layout keeps :data:`OBS_VERSION`); 2: the
zone road side, with ``v2i_zone_wait``."""

# ---------------------------------------------------------------------------------------- V2V
V2V_PEER_FIELDS: tuple[str, ...] = (
    "present", "to_line", "speed", "conflicts", "peer_to_zone", "peer_cleared", "own_to_zone",
    "committed", "through", "left", "right",
)
"""What a CAV knows of each other slot (``k = 1..7`` slots on, as in ``v2x``) with no road side:
all of it from the peer's odometry (front-bumper position, speed) and the map every CAV carries
(:class:`cav_core.junction_map.JunctionMap`: the slots' paths and conflict zones):

- ``present`` (1: a vehicle holds the slot), ``to_line`` (its distance to its stop line along its
  path / arm length, negative past it, clipped to [-1, 1]), ``speed`` (/ speed limit);
- ``conflicts`` (1: the two movements conflict, so they share a zone), then, for a conflicting
  peer (all 0 otherwise): ``peer_to_zone`` (the peer's front to the start of the shared zone on
  its path / arm length, negative once in it, clipped), ``peer_cleared`` (1: its rear has left
  that zone for good), ``own_to_zone`` (the receiver's front to the start of the zone on its own
  path, the same way);
- ``committed`` (1: the peer can no longer stop before its hold point: past it, or full braking
  leaves less than :data:`cav_core.takeover.COMMIT_TOLERANCE_M` of slack);
- the peer's movement, one-hot: ``through``, ``left``, ``right`` (this junction has no right
  turns: always 0 here, kept so that the layout reads the same on a junction that has them)."""
V2V_OWN_FIELDS: tuple[str, ...] = ("own_to_line", "own_committed", "own_to_hold")
"""The receiver's own ``to_line`` (computed exactly as its peers compute it of it, so that every
CAV holds the same numbers of every vehicle), its ``committed`` flag and its distance to its
hold point (its earliest zone start or stop line) / arm length, clipped to [-1, 1]."""
V2V_OBS_FIELDS: tuple[str, ...] = (
    *OBS_FIELDS,
    *(f"v2v_{k}_{name}" for k in range(1, 8) for name in V2V_PEER_FIELDS),
    *V2V_OWN_FIELDS,
)
"""The ``v2v`` layout: the paper's 10 entries, 7 peers of :data:`V2V_PEER_FIELDS` and
:data:`V2V_OWN_FIELDS`: 90 entries, no road-side (V2I) field, so it reads the same with a road
side or without one."""
V2V_OBS_VERSION: int = 1
OBS_LAYOUTS: dict[str, tuple[tuple[str, ...], int]] = {
    "paper": (OBS_FIELDS, OBS_VERSION),
    "v2x": (V2X_OBS_FIELDS, V2X_OBS_VERSION),
    "v2v": (V2V_OBS_FIELDS, V2V_OBS_VERSION),
}
"""Observation modes (``--set obs=paper|v2x``) -> ``(fields, version)``: what a spec carries."""


def obs_mode_of(fields: tuple[str, ...], version: int) -> str:
    """The mode whose layout is ``(fields, version)``; ``ValueError`` for an unknown layout."""
    for mode, layout in OBS_LAYOUTS.items():
        if layout == (tuple(fields), version):
            return mode
    raise ValueError(
        f"unknown observation layout (version {version}, {len(fields)} fields): expected one of "
        + ", ".join(f"{m} (version {v}, {len(f)} fields)" for m, (f, v) in OBS_LAYOUTS.items())
    )
