"""One agent's observation and mask from what its CAV node receives, in either observation mode.

:func:`observe_agent` is what the CAV node and the bag reader call (so the two agree bit for bit
with each other and with the environment's ``_observe``):

- ``paper``: :func:`cav_core.observe.observe` of the slot's own odometry and front gap;
- ``v2v``: the same, and the entries of :func:`cav_core.v2v.v2v_entries` from every slot's
  odometry of the same state and the spec's junction map (no road side), for an empty slot too
  (its paper entries are zeros, its peers' entries given);
- ``v2x``: the same, and for an occupied slot the entries of
  :func:`cav_core.observe.v2x_entries` appended, from every slot's odometry of the same state
  (V2V) and the road side's junction state (V2I, ``/intersection/junction``); an empty slot's
  observation is all zeros (``spec.obs_dim`` of them).

In both modes a slot the junction state reports ``deferred`` (SUMO still drives its vehicle until
the road side can take it over, :mod:`cav_core.takeover`) may only take the no-op, as in the
environment; the node of the ``paper`` mode reads the junction state for that flag alone (under
the shield), the bag reader wherever the bag has it.

Pure (no ROS, SUMO or torch import): the bag reader runs where none is installed.
"""

from __future__ import annotations

from collections.abc import Sequence

from cav_core.masks import NOOP_ONLY_MASK
from cav_core.observe import VehicleReading, observe, v2x_entries
from cav_core.spec import CavSpec
from cav_core.v2v import v2v_entries
from msgs_schema.junction import JunctionReport


def peer_states(
    readings: Sequence[VehicleReading | None],
) -> list[tuple[float, float, float] | None]:
    """Each slot's ``(x, y, speed)`` from its odometry (``None``: empty slot): the ``peers`` of
    :func:`cav_core.observe.v2x_entries`."""
    return [(r.x_m, r.y_m, r.speed_mps) if r is not None else None for r in readings]


def observe_agent(
    spec: CavSpec,
    slot: int,
    reading: VehicleReading | None,
    front_gap_m: float,
    readings: Sequence[VehicleReading | None] | None = None,
    junction: JunctionReport | None = None,
) -> tuple[tuple[float, ...], list[int]]:
    """The observation (``spec.obs_dim`` entries) and the mask of ``slot`` at one state.

    Args:
        spec: the scenario as the CAV knows it (its ``obs_mode`` picks the layout).
        slot: the agent slot.
        reading: the slot's own odometry (``None``: empty slot).
        front_gap_m: the slot's forward range reading.
        readings: every slot's odometry of the same state (``None`` entries: empty slots);
            needed by ``v2x``.
        junction: the junction state of the same state; needed by ``v2x``, optional for
            ``paper`` (then only its ``deferred`` flags are read).
    """
    obs, mask = observe(spec, slot, reading, front_gap_m)
    if reading is not None and junction is not None and junction.deferred[slot]:
        mask = NOOP_ONLY_MASK
    if spec.obs_mode == "paper":
        return obs, mask
    if spec.obs_mode == "v2v":
        if readings is None or len(readings) != spec.n_slots:
            raise ValueError(f"the v2v observation of slot {slot} needs every slot's odometry "
                             f"of the same stamp ({spec.n_slots} readings)")
        # an empty slot's node keeps hearing its peers (its paper entries are zeros)
        return obs + v2v_entries(spec, slot, peer_states(readings)), mask
    if readings is None or junction is None:
        raise ValueError(
            f"the {spec.obs_mode!r} observation of slot {slot} needs every slot's odometry and "
            "the junction state of the same stamp"
        )
    if len(readings) != spec.n_slots:
        raise ValueError(f"expected {spec.n_slots} readings, got {len(readings)}")
    if reading is None:
        return (0.0,) * spec.obs_dim, mask
    return obs + v2x_entries(spec, slot, peer_states(readings), junction), mask
