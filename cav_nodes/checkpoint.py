"""Policy checkpoints: weights in safetensors plus JSON metadata; loading never unpickles.

A checkpoint is a folder with ``model.safetensors`` (tensors named ``agent.<param>`` and, for the
trainer, ``mixer.<param>``) and ``meta.json``: dimensions, the action table, the observation
layout and normalisation, the variant, steps trained, seed and the project's version. The CAV node
loads the agent half (:func:`load_agent`); the trainer can resume from the whole. A checkpoint that
does not fit says what does not match.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from cav_nodes.agent_net import AgentNetConfig, AgentNetwork
from msgs_schema.actions import ACCELERATIONS_MPS2
from msgs_schema.observation import OBS_FIELDS, ObservationNormalisation

WEIGHTS = "model.safetensors"
META = "meta.json"
FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used here; the message says what does not match."""


def project_version() -> str:
    try:
        return importlib_metadata.version("cav-intersection")
    except importlib_metadata.PackageNotFoundError:  # pragma: no cover - not installed
        return "unknown"


@dataclass
class Checkpoint:
    agent: AgentNetwork
    meta: dict[str, Any]
    mixer_state: dict[str, torch.Tensor]


def save_checkpoint(
    folder: Path,
    agent: AgentNetwork,
    mixer: torch.nn.Module | None,
    *,
    variant: str,
    steps: int,
    seed: int,
    normalisation: ObservationNormalisation,
    extra: dict[str, Any] | None = None,
) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {f"agent.{k}": v.detach().contiguous() for k, v in agent.state_dict().items()}
    if mixer is not None:
        tensors.update(
            {f"mixer.{k}": v.detach().contiguous() for k, v in mixer.state_dict().items()}
        )
    meta = {
        "format": FORMAT,
        "agent": agent.config.as_dict(),
        "accelerations_mps2": list(ACCELERATIONS_MPS2),
        "obs_fields": list(OBS_FIELDS),
        "obs_normalisation": normalisation.as_dict(),
        "variant": variant,
        "steps": steps,
        "seed": seed,
        "version": project_version(),
        **(extra or {}),
    }
    tmp = folder / f".{WEIGHTS}.tmp"
    save_file(tensors, str(tmp))
    tmp.replace(folder / WEIGHTS)
    (folder / META).write_text(json.dumps(meta, indent=1))
    return folder


def load_checkpoint(
    folder: Path, normalisation: ObservationNormalisation | None = None, n_agents: int = 8
) -> Checkpoint:
    """Load and check a checkpoint against this project's contract (and the scenario's
    observation normalisation, if given)."""
    folder = Path(folder)
    if not (folder / WEIGHTS).exists() or not (folder / META).exists():
        raise CheckpointError(f"{folder}: not a checkpoint (needs {WEIGHTS} and {META})")
    meta = json.loads((folder / META).read_text())
    problems = []
    if meta.get("format") != FORMAT:
        problems.append(f"format {meta.get('format')} (expected {FORMAT})")
    if meta.get("accelerations_mps2") != list(ACCELERATIONS_MPS2):
        problems.append(
            f"action table {meta.get('accelerations_mps2')} != {list(ACCELERATIONS_MPS2)}"
        )
    if meta.get("obs_fields") != list(OBS_FIELDS):
        problems.append(f"observation layout {meta.get('obs_fields')} != {list(OBS_FIELDS)}")
    if normalisation is not None and meta.get("obs_normalisation") != normalisation.as_dict():
        problems.append(
            f"observation normalisation {meta.get('obs_normalisation')} != "
            f"{normalisation.as_dict()}"
        )
    try:
        config = AgentNetConfig(**meta["agent"])
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{folder}: agent dimensions unreadable: {exc}") from None
    if config.n_agents != n_agents:
        problems.append(f"trained for {config.n_agents} agents, the scenario has {n_agents}")
    if problems:
        raise CheckpointError(f"{folder} does not fit: " + "; ".join(problems))
    tensors = load_file(str(folder / WEIGHTS))  # safetensors: data only, never code
    agent = AgentNetwork(config)
    agent_state = {k[len("agent."):]: v for k, v in tensors.items() if k.startswith("agent.")}
    try:
        agent.load_state_dict(agent_state)
    except RuntimeError as exc:
        raise CheckpointError(f"{folder}: agent weights do not fit the network: {exc}") from None
    mixer_state = {k[len("mixer."):]: v for k, v in tensors.items() if k.startswith("mixer.")}
    return Checkpoint(agent.eval(), meta, mixer_state)
