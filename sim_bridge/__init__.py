"""SUMO side of the stack: the scenario, the libsumo environment and their ROS adapters.

The scenario generator (:mod:`sim_bridge.scenario`), the libsumo adapter and the environment
(:mod:`sim_bridge.env`, with PettingZoo's interface in :mod:`sim_bridge.pz_env`), the SUMO bridge
and recorder nodes, command collection, bag writing and recovery, metrics and reports. What a
vehicle computes (kinematics, masks, shield, observation, reward, spec) is in :mod:`cav_core`.
The names below are imported on first use, so ``import sim_bridge.bags`` or
``sim_bridge.commands`` does not load libsumo.

Public entry point::

    from sim_bridge import make_env
    env = make_env(density=300, seed=0)        # PettingZoo ParallelEnv
    obs, infos = env.reset()                   # seeded with 0
    env.pymarl.get_env_info()                  # the pymarl-style environment underneath
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from sim_bridge.config import EnvConfig, ScenarioConfig

if TYPE_CHECKING:
    from sim_bridge.env import IntersectionEnv
    from sim_bridge.pz_env import IntersectionParallelEnv


def __getattr__(name: str) -> Any:
    if name == "IntersectionEnv":
        from sim_bridge.env import IntersectionEnv  # on first use: it loads libsumo

        return IntersectionEnv
    if name == "IntersectionParallelEnv":
        from sim_bridge.pz_env import IntersectionParallelEnv  # on first use: libsumo

        return IntersectionParallelEnv
    raise AttributeError(f"module 'sim_bridge' has no attribute {name!r}")


def make_env(
    density: float = DEFAULT_DENSITY_VEH_H_LANE,
    seed: int = 0,
    sumo_output_dir: Path | str | None = None,
    scenario_dir: Path | str | None = None,
    **config: Any,
) -> IntersectionParallelEnv:
    """Build the intersection environment as a PettingZoo ``ParallelEnv``.

    Args:
        density: demand per incoming lane, veh/h (the paper uses 150 and 300).
        seed: seed of the first ``reset()`` without an explicit seed; later resets count up.
        sumo_output_dir: folder for SUMO's tripinfo, collision and summary XML of every episode.
        scenario_dir: cache folder of the generated SUMO files.
        **config: any field of :class:`EnvConfig` or :class:`ScenarioConfig` (unknown names raise
            ``ValueError``).

    The pymarl-style interface is ``env.pymarl`` (an :class:`IntersectionEnv`).
    """
    # Imported here so that ``import sim_bridge`` does not load libsumo (see the docstring).
    from sim_bridge.env import IntersectionEnv
    from sim_bridge.pz_env import IntersectionParallelEnv  # (the same reason)

    env_config = EnvConfig.from_kwargs(density=density, **config)
    inner = IntersectionEnv(
        env_config,
        scenario_dir=Path(scenario_dir) if scenario_dir is not None else None,
        sumo_output_dir=Path(sumo_output_dir) if sumo_output_dir is not None else None,
    )
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed {seed!r} must be a non-negative int")
    inner.seed = seed - 1  # so that the first reset() without a seed uses ``seed``
    return IntersectionParallelEnv(inner)


__all__ = ["EnvConfig", "IntersectionEnv", "IntersectionParallelEnv", "ScenarioConfig", "make_env"]
