"""Recordings made before ``road_side`` and ``warmup_driver`` existed still load and decode:
two lean bags recorded by the stack of that version (``tests/data/old-bags``: cold, 20 steps,
``accelerate``; one with ``safety_shield=false``, one with ``conflict_model=box``) and the
launcher's JSON of each. Their episodes equal, bit for bit, this version's in-process run of the
configuration they recorded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bags.decode import read_bag
from cav_nodes.policies import TeamPolicy
from sim_bridge.config import EnvConfig
from tests.ros_helpers import replay_in_process

OLD = Path(__file__).parent / "data" / "old-bags"


@pytest.mark.sumo
@pytest.mark.parametrize(("name", "road_side"), [("no-shield", "none"), ("box", "box")])
def test_a_bag_of_the_earlier_version_decodes_as_this_version_runs_it(
    name: str, road_side: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim_bridge.env import IntersectionEnv

    contents = read_bag(OLD / name)
    assert contents.run is not None
    assert "road_side" not in contents.run.config and "safety_shield" in contents.run.config
    assert contents.spec.road_side == road_side  # named by the run's own old settings
    config = EnvConfig.from_recorded(contents.run.flat_config())
    assert (config.road_side, config.warmup_driver) == (road_side, "sumo")
    assert "deprecated" not in capsys.readouterr().err  # recorded data is mapped silently
    report = json.loads((OLD / f"{name}.json").read_text())
    env = IntersectionEnv(config)
    try:
        assert env.spec == contents.spec
        reference = replay_in_process(report, env, TeamPolicy.build("accelerate", spec=env.spec))
    finally:
        env.close()
    assert [e.seed for e in contents.episodes] == [e["seed"] for e in report["episodes"]]
    for got, want in zip(contents.episodes, reference, strict=True):
        assert got.equals(want) == []
