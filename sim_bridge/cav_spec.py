"""The :class:`~cav_core.spec.CavSpec` of a configuration and its generated scenario.

Kept apart from :mod:`sim_bridge.env` so that whoever needs only the spec (the trainer reading
bags, the launcher, the evaluation tools) builds it without loading libsumo: it reads the
configuration and the generated network's XML, nothing else.
"""

from __future__ import annotations

from cav_core.junction_map import JunctionMap
from cav_core.spec import CavSpec
from msgs_schema.records import LOOKAHEAD_M
from sim_bridge.config import EnvConfig
from sim_bridge.conflicts import junction_map, junction_speed_limits
from sim_bridge.scenario import ScenarioFiles

LEADER_LOOKAHEAD_M = LOOKAHEAD_M
"""How far ahead a CAV senses its leader (the range sensor's ``max_range``)."""


def spec_for(config: EnvConfig, files: ScenarioFiles) -> CavSpec:
    """The :class:`CavSpec` of a configuration and its generated scenario: what every CAV of
    that scenario must know (the one place it is built). The junction speed limits are read from
    the generated network (rule 6 of :mod:`cav_core.masks` keeps the CAVs to them)."""
    return CavSpec(
        junction_entry_m=files.junction_entry_m,
        step_length_s=config.step_length_s,
        v_max_mps=config.scenario.speed_limit_mps,
        mask_min_gap_m=config.mask_min_gap_m,
        stop_margin_m=config.mask_stop_margin_m,
        position_scale_m=config.scenario.arm_length_m,
        speed_scale_mps=config.scenario.speed_limit_mps,
        lookahead_m=LEADER_LOOKAHEAD_M,
        n_slots=config.n_agents,
        road_side=config.road_side,
        **CavSpec.layout_fields(config.obs),
        junction_speed_mps=junction_speed_limits(files.net),
        junction_map=map_for(config, files) if config.obs == "v2v" else None,
    )


def map_for(config: EnvConfig, files: ScenarioFiles) -> JunctionMap:
    """The junction map a V2V CAV carries (:func:`sim_bridge.conflicts.junction_map`).
    ``ValueError`` at the ``overpass`` junction: its network holds no foe matrix to read the
    zones from, and its movements do not meet (it is a limit for rules, not a V2V scenario)."""
    if config.scenario.junction_type == "overpass":
        raise ValueError("obs=v2v needs a junction whose conflicts its network holds; the "
                         "overpass junction has none (its movements do not meet)")
    return junction_map(files.net, vehicle_length_m=config.scenario.vehicle_length_m)
