"""Step-by-step digests of short runs under every road side, to compare the environment with a
trace recorded from an earlier version of the code (``tests/data/road_side_traces.json``).

Each case is a configuration (``--set`` names of this version), a policy and a seed; each step's
digest covers the observations, masks, reward, collisions and slot holders after it, so the
first step where two versions part is named. ``python -m tests.road_side_trace OUT`` writes the
trace of the current code.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

TRACE_FILE = Path(__file__).parent / "data" / "road_side_traces.json"
STEPS = 300

CASES: dict[str, tuple[dict[str, Any], str, int]] = {
    "zones-accelerate-300": ({"road_side": "zones", "density": 300.0}, "accelerate", 4_000_000),
    "zones-random-300": ({"road_side": "zones", "density": 300.0}, "random", 4_000_001),
    "zones-v2x-glide-300": (
        {"road_side": "zones", "density": 300.0, "obs": "v2x"}, "glide", 4_000_002),
    "zones-sumo-warmup-300": (
        {"road_side": "zones", "density": 300.0, "warmup_steps": 100, "warmup_driver": "sumo"},
        "accelerate", 4_000_003),
    "box-accelerate-300": ({"road_side": "box", "density": 300.0}, "accelerate", 4_000_004),
    "box-v2x-random-300": (
        {"road_side": "box", "density": 300.0, "obs": "v2x"}, "random", 4_000_005),
    "conservative-accelerate-300": (
        {"road_side": "conservative", "density": 300.0}, "accelerate", 4_000_006),
    "none-accelerate-300": ({"road_side": "none", "density": 300.0}, "accelerate", 4_000_007),
    "sumo-reference-300": ({"density": 300.0}, "sumo", 4_000_009),
    "overpass-limit-300": ({"density": 300.0}, "overpass", 4_000_010),
}
"""name -> (config values, policy, seed)."""


def digest_case(values: dict[str, Any], policy_name: str, seed: int,
                steps: int = STEPS) -> list[str]:
    """The per-step digests of ``steps`` steps of ``policy_name`` (episodes restart on their
    seed + 1 when one ends)."""
    from cav_nodes.policies import TeamPolicy, policy_needs, resolve_policy
    from sim_bridge.config import EnvConfig, configure_env
    from sim_bridge.env import IntersectionEnv

    name = resolve_policy(policy_name, values.get("density", 150.0))
    needs = policy_needs(name)
    config = EnvConfig.from_kwargs(**{"episode_steps": 150, **values,
                                      "cav_driver": needs.cav_driver})
    config = configure_env(config, needs)
    env = IntersectionEnv(config)
    team = TeamPolicy.build(name, spec=env.spec)
    out: list[str] = []
    try:
        env.reset(seed=seed)
        team.reset(seed)
        while len(out) < steps:
            actions = team.act(env.get_obs(), env.get_avail_actions(), env.holders)
            reward, terminated, info = env.step(actions)
            h = hashlib.sha1()
            h.update(np.stack(env.get_obs()).tobytes())
            h.update(np.stack(env.get_avail_actions()).tobytes())
            h.update(repr((float(reward), info["collisions"], list(env.holders))).encode())
            out.append(h.hexdigest()[:12])
            if terminated or info["truncated"]:
                seed += 1
                env.reset(seed=seed)
                team.reset(seed)
    finally:
        env.close()
    return out


def record(path: Path) -> None:
    """Write the trace of every case to ``path``."""
    traces = {name: digest_case(*case) for name, case in CASES.items()}
    path.write_text(json.dumps(traces, indent=0) + "\n")


if __name__ == "__main__":
    record(Path(sys.argv[1]))
