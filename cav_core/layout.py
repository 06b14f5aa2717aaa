"""Pure geometry of the 4-arm, 2-lanes-per-arm junction: arms, lanes, movements and agent slots.

Arms are listed counter-clockwise starting north; every arm has an incoming edge ``<arm>_in``
(towards the centre) and an outgoing edge ``<arm>_out``. Lane 0 of an incoming edge (the right-hand
lane) goes straight on, lane 1 (the left-hand lane) turns left; routes fix this, vehicles never
change lane. Agent slot ``i`` is incoming lane ``i`` with ``i = 2 * arm_index + lane_index``:

====  =========  ====  ========  ==========
slot  arm        lane  movement  exit edge
====  =========  ====  ========  ==========
0     north      0     through   s_out
1     north      1     left      e_out
2     west       0     through   e_out
3     west       1     left      n_out
4     south      0     through   n_out
5     south      1     left      w_out
6     east       0     through   w_out
7     east       1     left      s_out
====  =========  ====  ========  ==========
"""

from __future__ import annotations

from dataclasses import dataclass

from msgs_schema.topics import N_SLOTS

DEFAULT_DENSITY_VEH_H_LANE = 150.0
"""The default demand of every incoming lane, vehicles per hour (the paper's 150): the one
constant every command's ``--density`` default and the scenario's default read."""

ARMS: tuple[str, ...] = ("n", "w", "s", "e")
"""Arm names, counter-clockwise from north."""
ARM_DIRECTIONS: dict[str, tuple[float, float]] = {
    "n": (0.0, 1.0),
    "w": (-1.0, 0.0),
    "s": (0.0, -1.0),
    "e": (1.0, 0.0),
}
"""Unit vector from the junction centre towards each arm's end."""
MOVEMENTS: tuple[str, ...] = ("through", "left")
"""Movement of incoming lane 0 and lane 1."""
LANES_PER_ARM = len(MOVEMENTS)


@dataclass(frozen=True)
class Slot:
    """One agent slot: an incoming lane and the route its vehicles follow."""

    index: int
    arm: str
    lane_index: int
    movement: str
    in_edge: str
    out_edge: str

    @property
    def in_lane(self) -> str:
        """SUMO lane id of the incoming lane."""
        return f"{self.in_edge}_{self.lane_index}"


def exit_arm(arm: str, movement: str) -> str:
    """Arm a vehicle coming from ``arm`` leaves by, driving on the right.

    Straight on is the opposite arm; a left turn is the previous arm in the counter-clockwise list
    (from north to east, from west to north).
    """
    k = ARMS.index(arm)
    if movement == "through":
        return ARMS[(k + 2) % 4]
    if movement == "left":
        return ARMS[(k - 1) % 4]
    raise ValueError(f"unknown movement {movement!r}")


def build_slots() -> tuple[Slot, ...]:
    """All 8 slots in index order."""
    slots = []
    for arm_index, arm in enumerate(ARMS):
        for lane_index, movement in enumerate(MOVEMENTS):
            slots.append(
                Slot(
                    index=arm_index * LANES_PER_ARM + lane_index,
                    arm=arm,
                    lane_index=lane_index,
                    movement=movement,
                    in_edge=f"{arm}_in",
                    out_edge=f"{exit_arm(arm, movement)}_out",
                )
            )
    return tuple(slots)


SLOTS: tuple[Slot, ...] = build_slots()
if len(SLOTS) != N_SLOTS:  # pragma: no cover - the layout and the contract must agree
    raise RuntimeError(f"the layout has {len(SLOTS)} slots, the contract {N_SLOTS}")
SLOT_BY_LANE: dict[str, int] = {slot.in_lane: slot.index for slot in SLOTS}
"""Incoming lane id -> slot index."""
IN_EDGES: frozenset[str] = frozenset(slot.in_edge for slot in SLOTS)
OUT_EDGES: frozenset[str] = frozenset(f"{arm}_out" for arm in ARMS)
