"""Every road side over the real ROS stack: ``cav-launch --set road_side=R`` with a warm-up the
CAV nodes drive (``warmup_driver=policy``) gives, bit for bit, the in-process environment's
episodes: the bridge's records and the bag's decoded episodes (which start at step 0, the
warm-up's states dropped) equal the same policy run in process on the same seeds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bags.decode import read_bag
from cav_nodes.policies import TeamPolicy
from sim_bridge.config import EnvConfig
from sim_bridge.env import IntersectionEnv
from tests.ros_helpers import (
    PATIENT,
    fresh_domain_id,
    launch_argv,
    process_group,
    replay_in_process,
    ros_env,
)

pytestmark = [pytest.mark.ros, pytest.mark.sumo]

WARMUP_STEPS, EPISODE_STEPS = 30, 30


@pytest.mark.parametrize("road_side", ["none", "zones", "box", "conservative"])
def test_the_stack_equals_the_in_process_run_under_every_road_side(
    tmp_path: Path, road_side: str
) -> None:
    overrides = {"road_side": road_side, "density": 300, "warmup_steps": WARMUP_STEPS,
                 "episode_steps": EPISODE_STEPS}
    sets = [arg for k, v in overrides.items() if k != "density"
            for arg in ("--set", f"{k}={v}")]
    bag, out, run_dir = tmp_path / "bag", tmp_path / "out.json", tmp_path / "run"
    domain = fresh_domain_id()
    argv = launch_argv(*PATIENT, "--episodes", "2", "--seed", "41", "--policy", "accelerate",
                       "--density", "300", *sets, "--record", str(bag), "--json", str(out),
                       "--run-dir", str(run_dir), "--domain-id", str(domain))
    with process_group(argv, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    report = json.loads(out.read_text())
    assert report["config"]["road_side"] == road_side
    assert report["config"]["warmup_driver"] == "policy"
    assert [e["seed"] for e in report["episodes"]] == [41, 42]
    assert all(e["fallback_steps"] == 0 for e in report["episodes"])

    env = IntersectionEnv(EnvConfig.from_kwargs(**overrides))
    try:
        reference = replay_in_process(report, env, TeamPolicy.build("accelerate", spec=env.spec))
    finally:
        env.close()
    assert reference[0].obs.shape[0] == EPISODE_STEPS + 1  # step 0 on: no warm-up state
    contents = read_bag(bag)
    assert contents.spec.road_side == road_side
    assert contents.run is not None
    assert contents.run.config["warmup_driver"] == "policy"
    assert [e.seed for e in contents.episodes] == [41, 42]
    for got, want in zip(contents.episodes, reference, strict=True):
        assert got.equals(want) == []
