"""The one set-up of a run: a policy name, a density and ``--set`` overrides become the
environment's configuration, the scenario's :class:`~cav_core.spec.CavSpec` and the team that
drives it.

Every tool that runs a policy builds its run here: ``cav-eval`` (its ``main`` and
:func:`experiments.evaluate.evaluate_policy`), ``cav-compare``
(:func:`experiments.compare.run_cell`) and ``cav-launch`` (:func:`stack.launch.validate`), so
the policy's needs, the scenario and the spec a checkpoint is loaded with cannot drift apart
between them. :func:`shield_load_spec` is the one place that decides the spec a checkpoint is
loaded with.

It lives in :mod:`stack` because it stands on both halves below it, the road side
(:mod:`sim_bridge`: configuration, scenario, spec) and the vehicles (:mod:`cav_nodes`: the
policies), which may not import each other; :mod:`experiments` stands above :mod:`stack`. It
loads neither ROS nor libsumo: the scenario's files are generated with ``netconvert`` and the
spec is read from them (:mod:`sim_bridge.cav_spec`).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cav_core.spec import CavSpec
from cav_nodes.checkpoint import read_checkpoint_spec
from cav_nodes.policies import (
    DEFAULTS_FILE,
    POLICIES_DIR,
    PolicyNeeds,
    TeamPolicy,
    default_policies,
    default_policy_dir,
    policy_needs,
    resolve_policy,
)
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import EnvConfig, configure_env
from sim_bridge.scenario import ScenarioFiles, generate

DENSITY_NAMES = ("density", "density_veh_h_lane")
"""The config names of the density, which a run takes as its own argument, not as a ``--set``."""


@dataclass(frozen=True)
class RunSetup:
    """What :func:`set_up_run` builds: everything a tool needs to run a policy."""

    policy: str
    """The policy's resolved name: ``default`` replaced by the shipped checkpoint's folder."""
    needs: PolicyNeeds
    """What the policy needs of the environment (driver, fixed config fields)."""
    config: EnvConfig
    """The environment's configuration, with the policy's needs applied."""
    files: ScenarioFiles
    """The generated scenario (generated with the configuration's step length)."""
    spec: CavSpec
    """The scenario's spec: what every CAV of it must know (what the bridge publishes)."""
    load_spec: CavSpec
    """The spec the policy was loaded with (:func:`shield_load_spec`); ``spec`` except for a
    checkpoint run with the shield swapped."""
    team: TeamPolicy
    """One policy per slot, built and (a checkpoint) checked against ``load_spec``."""
    choice: str | None
    """For ``--policy default``: which shipped checkpoint it runs and why
    (:func:`default_choice`); ``None`` for any other policy."""


def shield_load_spec(policy_name: str, spec: CavSpec, prog: str | None = "cav-eval") -> CavSpec:
    """The spec to load a checkpoint with: ``spec``, except that a network trained under the
    shield may be run without it (``--set road_side=none``: what the network alone has
    learnt, the shield's own contribution taken away), and one trained without it (the paper's
    setting) may be run under it (what the shield adds to it). The two specs then differ only in
    the mask's stopping margin and the road side, which the network never reads; every other
    field must still match. ``prog``: the tool that says so on stderr when it swaps (``None``:
    silent)."""
    folder = Path(resolve_policy(policy_name))
    if not folder.is_dir():
        return spec
    trained = read_checkpoint_spec(folder)
    if trained is None or trained.shielded == spec.shielded:
        return spec
    if prog is not None:
        print(f"{prog}: running {folder} (trained {'under' if trained.shielded else 'without'} "
              f"the shield) {'without' if trained.shielded else 'under'} it", file=sys.stderr)
    return dataclasses.replace(spec, stop_margin_m=trained.stop_margin_m,
                               road_side=trained.road_side)


def default_choice(density: float) -> str:
    """Which shipped checkpoint ``--policy default`` runs at ``density`` (veh/h/lane) and why:
    the one trained for the nearest density of :data:`~cav_nodes.policies.DEFAULTS_FILE`; where
    two are equally near (225 between 150 and 300), the tie-break of
    :func:`~cav_nodes.policies.default_policy_dir` (the lower density) decides, and the line
    says so."""
    table = default_policies()
    folder = default_policy_dir(density)
    trained = min((d for d, f in table.items() if f == folder), key=lambda d: abs(d - density))
    distance = abs(trained - density)
    tied = sorted(d for d in table if d != trained and abs(d - density) == distance)
    try:
        shown = folder.relative_to(POLICIES_DIR.parent)
    except ValueError:
        shown = folder
    if distance == 0:
        why = "trained for this density"
    else:
        why = f"trained for {trained:g} veh/h/lane, the nearest density in {DEFAULTS_FILE.name}"
    if tied:
        side = "lower" if all(trained < d for d in tied) else "higher"
        why += (f"; {', '.join(f'{d:g}' for d in tied)} veh/h/lane is as near, and a tie "
                f"takes the {side} density")
    return f"--policy default at {density:g} veh/h/lane: {shown} ({why})"


def set_up_run(
    policy: str,
    density: float,
    overrides: Mapping[str, Any],
    requested: Mapping[str, Any] | None = None,
    *,
    epsilon: float = 0.0,
    network_seed: int = 0,
    sample: bool = False,
    prog: str | None = "cav-eval",
) -> RunSetup:
    """Build a run of ``policy`` at ``density``: its configuration, scenario, spec and team.

    Args:
        policy: a policy name (:data:`cav_nodes.policies.POLICIES`) or a checkpoint folder;
            ``default`` is the shipped checkpoint of the nearest density
            (:func:`~cav_nodes.policies.resolve_policy`, :func:`default_choice`).
        density: demand per incoming lane, veh/h.
        overrides: the configuration's fields (``--set`` plus what a protocol adds, e.g.
            :func:`experiments.evaluate.protocol_overrides`); ``cav_driver`` is the policy's own
            and a density here must equal ``density``.
        requested: the fields the user set (checked against the policy's needs by
            :func:`~sim_bridge.config.configure_env`); ``None``: ``overrides``.
        epsilon, network_seed, sample: how network policies explore, and the weights of
            ``untrained`` (:meth:`~cav_nodes.policies.TeamPolicy.build`).
        prog: the tool named when :func:`shield_load_spec` swaps the shield (``None``: silent).

    The steps, in order: resolve the policy, read its needs, build the configuration from
    ``overrides`` with the policy's driver, apply the needs (:func:`configure_env`, which
    refuses a contradicting ``requested`` field), generate the scenario with the configuration's
    step length, build the spec, and build the team under :func:`shield_load_spec`'s spec.
    ``ValueError`` (``CheckpointError`` and ``SpecError`` included) names the field or file.
    """
    settings = dict(overrides)
    for name in DENSITY_NAMES:
        if name in settings and settings.pop(name) != density:
            raise ValueError(f"config value {name}={overrides[name]!r}: the density is "
                             f"{density:g} veh/h/lane here (give it as the density, not --set)")
    settings.pop("cav_driver", None)
    resolved = resolve_policy(policy, density)
    needs = policy_needs(resolved)
    config = EnvConfig.from_kwargs(density=density, cav_driver=needs.cav_driver, **settings)
    config = configure_env(config, needs, overrides if requested is None else requested)
    files = generate(config.scenario, step_length_s=config.step_length_s)
    spec = spec_for(config, files)
    load_spec = shield_load_spec(resolved, spec, prog)
    team = TeamPolicy.build(resolved, epsilon=epsilon, network_seed=network_seed,
                            spec=load_spec, sample=sample)
    choice = default_choice(density) if policy == "default" else None
    return RunSetup(resolved, needs, config, files, spec, load_spec, team, choice)
