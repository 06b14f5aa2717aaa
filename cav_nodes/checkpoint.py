"""Policy checkpoints: weights in safetensors plus JSON metadata; loading never unpickles.

A checkpoint is a folder with ``model.safetensors`` (tensors named ``agent.<param>`` and, for the
trainer, ``mixer.<param>``) and ``meta.json``: dimensions, the action table, the observation
layout and normalisation, the :class:`~cav_core.spec.CavSpec` of the scenario it was trained on
(``"spec"``; older checkpoints have none), the variant, steps trained, seed and the project's
version. :func:`load_checkpoint` reads both files and checks them against this project's contract
and, if given, the scenario's spec; a CAV's policy
(:func:`cav_nodes.policies.make_agent_policy`) runs its agent network, the trainer resumes from
the whole (agent and mixer). A checkpoint that cannot be used raises one :class:`CheckpointError`
naming the file and the field that do not fit, before anything of it is used.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from cav_core.spec import CavSpec, SpecError
from cav_nodes.agent_net import AgentNetConfig, AgentNetwork
from msgs_schema.actions import ACCELERATIONS_MPS2, N_ACTIONS
from msgs_schema.observation import OBS_DIM, OBS_FIELDS, OBS_LAYOUTS, ObservationNormalisation
from msgs_schema.topics import N_SLOTS

WEIGHTS = "model.safetensors"
META = "meta.json"
FORMAT = 1

_log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used here; the message names the file and what does not fit."""


def project_version() -> str:
    """The installed version of this project (stored in every checkpoint's metadata)."""
    try:
        return importlib_metadata.version("cav-intersection")
    except importlib_metadata.PackageNotFoundError:  # pragma: no cover - not installed
        return "unknown"


@dataclass
class Checkpoint:
    """A loaded, checked checkpoint: the agent network (in eval mode), the metadata as stored,
    and the mixer's tensors (empty when it was saved without a mixer)."""

    agent: AgentNetwork
    meta: dict[str, Any]
    mixer_state: dict[str, torch.Tensor]

    @property
    def spec(self) -> CavSpec | None:
        """The spec the checkpoint was trained for (``None``: an older checkpoint without one)."""
        return checkpoint_spec(self.meta)


def save_checkpoint(
    folder: Path,
    agent: AgentNetwork,
    mixer: torch.nn.Module | None,
    *,
    variant: str,
    steps: int,
    seed: int,
    normalisation: ObservationNormalisation | None = None,
    spec: CavSpec | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``folder/model.safetensors`` and ``folder/meta.json`` and return ``folder``.

    ``spec`` is the scenario the agent was trained on: stored as ``meta["spec"]`` so that loading
    can refuse a checkpoint for another scenario by name of the differing field. The observation
    normalisation is stored too (``obs_normalisation``, what older code checks); it is taken from
    ``spec`` when ``normalisation`` is not given. At least one of the two is required, and when
    both are given they must agree (``ValueError`` otherwise: the metadata would contradict
    itself).
    """
    if spec is not None:
        if normalisation is None:
            normalisation = spec.normalisation
        elif normalisation.as_dict() != spec.normalisation.as_dict():
            raise ValueError(
                f"normalisation {normalisation.as_dict()} disagrees with the spec's "
                f"{spec.normalisation.as_dict()}"
            )
    if normalisation is None:
        raise ValueError("save_checkpoint needs the scenario's spec or its normalisation")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    # CPU copies: a checkpoint is the same file whichever device trained it.
    tensors = {f"agent.{k}": v.detach().cpu().contiguous() for k, v in agent.state_dict().items()}
    if mixer is not None:
        tensors.update(
            {f"mixer.{k}": v.detach().cpu().contiguous() for k, v in mixer.state_dict().items()}
        )
    meta: dict[str, Any] = {
        "format": FORMAT,
        "agent": agent.config.as_dict(),
        "accelerations_mps2": list(ACCELERATIONS_MPS2),
        "obs_fields": list(spec.obs_fields if spec is not None else OBS_FIELDS),
        "obs_normalisation": normalisation.as_dict(),
    }
    if spec is not None:
        meta["spec"] = spec.as_dict()
    meta.update(
        {
            "variant": variant,
            "steps": steps,
            "seed": seed,
            "version": project_version(),
            **(extra or {}),
        }
    )
    tmp = folder / f".{WEIGHTS}.tmp"
    save_file(tensors, str(tmp))
    tmp.replace(folder / WEIGHTS)
    (folder / META).write_text(json.dumps(meta, indent=1))
    return folder


def checkpoint_spec(meta: dict[str, Any], source: str = META) -> CavSpec | None:
    """The spec stored in a checkpoint's metadata, ``None`` for an older checkpoint without one.

    Raises :class:`CheckpointError` naming ``source`` and the field when the stored spec cannot
    be read (a missing or unknown field, a bad value): such a checkpoint is never half-read.
    """
    if "spec" not in meta:
        return None
    try:
        return CavSpec.from_dict(meta["spec"], source=f"{source}: field spec")
    except SpecError as exc:
        raise CheckpointError(str(exc)) from None


def _fields(spec: CavSpec, names: list[str]) -> str:
    return " and ".join(f"{name}={getattr(spec, name)!r}" for name in names)


def _agent_config(meta: dict[str, Any], meta_path: Path) -> tuple[AgentNetConfig, list[str]]:
    """The agent network's dimensions from ``meta["agent"]``, and what in them breaks the
    contract (``obs_dim``, ``n_actions``): caught here, not as a shape error mid-run."""
    values = meta.get("agent")
    if not isinstance(values, dict):
        raise CheckpointError(f"{meta_path}: field agent (the network's dimensions) is missing")
    try:
        config = AgentNetConfig(**values)
    except TypeError as exc:
        raise CheckpointError(f"{meta_path}: field agent unreadable: {exc}") from None
    for name, value in config.as_dict().items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise CheckpointError(f"{meta_path}: field agent.{name}={value!r} must be an int >= 1")
    problems = []
    layout = meta.get("obs_fields")
    entries = len(layout) if isinstance(layout, list) else OBS_DIM
    if config.obs_dim != entries:
        problems.append(
            f"agent.obs_dim={config.obs_dim}, the observation layout has {entries} entries"
        )
    if config.n_actions != N_ACTIONS:
        problems.append(
            f"agent.n_actions={config.n_actions}, the action table has N_ACTIONS={N_ACTIONS}"
        )
    return config, problems


def read_checkpoint_spec(folder: Path) -> CavSpec | None:
    """The spec a checkpoint folder was trained with, from its metadata alone (``None``: an older
    checkpoint without one); :class:`CheckpointError` if the metadata cannot be read."""
    return checkpoint_spec(_read_meta(Path(folder)), str(Path(folder) / META))


def _read_meta(folder: Path) -> dict[str, Any]:
    meta_path = folder / META
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{meta_path}: not JSON ({exc})") from None
    except OSError as exc:
        raise CheckpointError(f"{meta_path}: unreadable ({exc})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_path}: must be a JSON object, got {type(meta).__name__}")
    return meta


def _read_weights(folder: Path) -> dict[str, torch.Tensor]:
    weights_path = folder / WEIGHTS
    try:
        return load_file(str(weights_path))  # safetensors: data only, never code
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(
            f"{weights_path}: unreadable (truncated or corrupt safetensors file: {exc})"
        ) from None


def load_checkpoint(
    folder: Path,
    normalisation: ObservationNormalisation | None = None,
    n_agents: int = N_SLOTS,
    spec: CavSpec | None = None,
) -> Checkpoint:
    """Load a checkpoint and check it against this project's contract and the scenario.

    Checked, in this order, each failure one :class:`CheckpointError` naming the file and field:
    both files exist; ``meta.json`` is a JSON object; its format, action table, observation
    layout and agent dimensions (``obs_dim``, ``n_actions``, ``n_agents``) fit this code; its
    stored spec (if any) is readable and agrees with the contract and with the metadata;
    ``normalisation`` (if given) is the stored one; ``spec`` (if given) is the stored spec, every
    differing field named with both values. A checkpoint without a stored spec is checked
    against ``spec`` on what its metadata does carry (normalisation, layout, action table, agent
    count), with a warning. Then ``model.safetensors`` must be readable and its ``agent.*``
    tensors must fit the network.
    """
    folder = Path(folder)
    meta_path, weights_path = folder / META, folder / WEIGHTS
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: not a checkpoint (no such folder)")
    missing = [str(p) for p in (weights_path, meta_path) if not p.is_file()]
    if missing:
        raise CheckpointError(
            f"{folder}: not a checkpoint (needs {WEIGHTS} and {META}; missing {', '.join(missing)})"
        )
    meta = _read_meta(folder)

    problems = []
    if meta.get("format") != FORMAT:
        problems.append(f"format {meta.get('format')} (expected {FORMAT})")
    if meta.get("accelerations_mps2") != list(ACCELERATIONS_MPS2):
        problems.append(
            f"action table {meta.get('accelerations_mps2')} != {list(ACCELERATIONS_MPS2)}"
        )
    known = [list(fields) for fields, _ in OBS_LAYOUTS.values()]
    if meta.get("obs_fields") not in known:
        problems.append(f"observation layout {meta.get('obs_fields')} is none of this code's "
                        f"({', '.join(OBS_LAYOUTS)})")
    config, dimension_problems = _agent_config(meta, meta_path)
    problems += dimension_problems
    if config.n_agents != n_agents:
        problems.append(f"trained for {config.n_agents} agents, the scenario has {n_agents}")

    stored = checkpoint_spec(meta, str(meta_path))
    if stored is not None:
        # The stored spec's layout is one this code knows (CavSpec checks it on reading).
        if list(stored.obs_fields) != meta.get("obs_fields"):
            problems.append("spec.obs_fields disagrees with the metadata's obs_fields")
        if stored.accelerations_mps2 != ACCELERATIONS_MPS2:
            problems.append(f"spec.accelerations_mps2={stored.accelerations_mps2!r}, this code "
                            f"has {ACCELERATIONS_MPS2!r}")
        if meta.get("obs_normalisation") != stored.normalisation.as_dict():
            problems.append(
                f"obs_normalisation {meta.get('obs_normalisation')} disagrees with the stored "
                f"spec's {stored.normalisation.as_dict()}"
            )
        if stored.n_slots != config.n_agents:
            problems.append(
                f"spec.n_slots={stored.n_slots} disagrees with agent.n_agents={config.n_agents}"
            )

    wanted = [normalisation] if normalisation is not None else []
    if spec is not None and stored is None:
        _log.warning(
            "%s carries no spec (an older checkpoint): checking only its observation "
            "normalisation, layout, action table and agent count against the scenario's",
            folder,
        )
        wanted.append(spec.normalisation)
        if list(spec.obs_fields) != meta.get("obs_fields"):
            problems.append(
                f"observation layout {meta.get('obs_fields')}, the scenario has "
                f"{list(spec.obs_fields)}"
            )
        if list(spec.accelerations_mps2) != meta.get("accelerations_mps2"):
            problems.append(
                f"action table {meta.get('accelerations_mps2')}, the scenario has "
                f"{list(spec.accelerations_mps2)}"
            )
        if spec.n_slots != config.n_agents:
            problems.append(
                f"trained for {config.n_agents} agents, the scenario has {spec.n_slots} slots"
            )
    for norm in wanted:
        if meta.get("obs_normalisation") != norm.as_dict():
            problems.append(
                f"observation normalisation {meta.get('obs_normalisation')} != {norm.as_dict()}"
            )
            break
    if problems:
        raise CheckpointError(f"{folder} does not fit ({meta_path}): " + "; ".join(problems))

    if spec is not None and stored is not None:
        # The road side is provenance: a network trained under one rule runs under another
        # (without one, or under one when trained without, is the stopping margin's business).
        differing = [d.split(":")[0] for d in stored.differences(spec, ignore=("road_side",))]
        if {"obs_fields", "obs_version"} & set(differing):
            raise CheckpointError(
                f"{folder} was trained with the observation obs={stored.obs_mode}, the scenario "
                f"has obs={spec.obs_mode}: run it with --set obs={stored.obs_mode} "
                f"({meta_path}: field spec.obs_fields)"
            )
        if differing:
            raise CheckpointError(
                f"{folder} was trained for {_fields(stored, differing)}, the scenario has "
                f"{_fields(spec, differing)} ({meta_path}: field spec)"
            )

    tensors = _read_weights(folder)
    agent = AgentNetwork(config)
    agent_state = {k[len("agent."):]: v for k, v in tensors.items() if k.startswith("agent.")}
    try:
        agent.load_state_dict(agent_state)
    except RuntimeError as exc:
        raise CheckpointError(
            f"{weights_path}: agent weights do not fit the network: {exc}"
        ) from None
    mixer_state = {k[len("mixer."):]: v for k, v in tensors.items() if k.startswith("mixer.")}
    return Checkpoint(agent.eval(), meta, mixer_state)
