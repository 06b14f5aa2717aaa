"""The ``v2v`` observation's entries: what a CAV knows of the other slots with no road side.

:func:`v2v_entries` appends, to a slot's paper observation (all zeros for an empty slot), the
entries of :data:`msgs_schema.observation.V2V_OBS_FIELDS` from every slot's odometry of the
same state (its ``(x, y, speed)``) and the junction map of the spec
(:class:`cav_core.junction_map.JunctionMap`).
The environment, the CAV node and the bag reader all call it with the same values, so a ROS run
and an in-process run observe the same numbers bit for bit. Pure Python: no ROS, SUMO or torch.
"""

from __future__ import annotations

from collections.abc import Sequence

from cav_core.junction_map import JunctionMap
from cav_core.layout import SLOTS
from cav_core.masks import stopping_slack_m
from cav_core.spec import CavSpec
from cav_core.takeover import COMMIT_TOLERANCE_M
from msgs_schema.observation import V2V_PEER_FIELDS

MOVEMENT_ONE_HOT: dict[str, tuple[float, float, float]] = {
    "through": (1.0, 0.0, 0.0), "left": (0.0, 1.0, 0.0), "right": (0.0, 0.0, 1.0)}


_ABSENT = (0.0,) * len(V2V_PEER_FIELDS)
"""An empty peer slot's entries."""


def _clip(value: float) -> float:
    return -1.0 if value < -1.0 else 1.0 if value > 1.0 else value


def committed(junction_map: JunctionMap, slot: int, u: float, speed_mps: float) -> bool:
    """Whether a vehicle of ``slot`` at ``u`` can no longer stop before its hold point with full
    braking (the action table's strongest deceleration), as :mod:`cav_core.zones` decides it."""
    hold = junction_map.table.hold_point_m[slot]
    return u > hold or (speed_mps > 0.0
                        and stopping_slack_m(hold - u, speed_mps) < COMMIT_TOLERANCE_M)


def v2v_entries(
    spec: CavSpec,
    slot: int,
    peers: Sequence[tuple[float, float, float] | None],
) -> tuple[float, ...]:
    """The entries the ``v2v`` layout appends to an occupied slot's paper observation.

    Args:
        spec: the scenario as the CAV knows it; must carry a junction map.
        slot: the agent's slot ``i``; peer ``k`` (1..7) is slot ``(i + k) mod n``.
        peers: length ``n``, each slot's ``(x, y, speed)`` from its odometry (``None``: empty).
            With the agent's own slot empty, the peers' entries are given all the same (so that
            a CAV node whose slot waits for its next vehicle keeps hearing the others) and every
            entry about the receiver (``own_to_zone``, the own fields) is 0.
    """
    junction_map = spec.junction_map
    if junction_map is None:
        raise ValueError("the v2v observation needs a spec that carries the junction map")
    own = peers[slot]
    n = spec.n_slots
    scale = spec.normalisation.position_scale_m
    speed_scale = spec.normalisation.speed_scale_mps
    length = junction_map.table.vehicle_length_m
    zones = junction_map.table.zones
    own_u = junction_map.arc_of(slot, own[0], own[1]) if own is not None else 0.0
    out: list[float] = []
    for k in range(1, n):
        other = (slot + k) % n
        peer = peers[other]
        if peer is None:
            out.extend(_ABSENT)
            continue
        u = junction_map.arc_of(other, peer[0], peer[1])
        speed = peer[2]
        out.extend((1.0, _clip(-u / scale), speed / speed_scale))
        mine, theirs = zones[slot][other], zones[other][slot]
        if mine is None or theirs is None:
            out.extend((0.0, 0.0, 0.0, 0.0))
        else:
            out.extend((1.0, _clip((theirs[0] - u) / scale), 1.0 if u - length > theirs[1] else 0.0,
                        _clip((mine[0] - own_u) / scale) if own is not None else 0.0))
        out.append(1.0 if committed(junction_map, other, u, speed) else 0.0)
        out.extend(MOVEMENT_ONE_HOT[SLOTS[other].movement])
    if own is None:
        out.extend((0.0, 0.0, 0.0))
        return tuple(out)
    hold = junction_map.table.hold_point_m[slot]
    out.extend((_clip(-own_u / scale),
                1.0 if committed(junction_map, slot, own_u, own[2]) else 0.0,
                _clip((hold - own_u) / scale)))
    return tuple(out)
