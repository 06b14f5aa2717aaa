"""A run's resumable state, written without pickles: nested state (learner, optimiser,
schedules, random generators, the loop's counters) as a safetensors file of its tensors and a JSON
skeleton of everything else, and the replay as append-only chunks of episodes (NumPy ``.npz``
without object arrays, the vehicle ids in JSON).

The state lives in ``<run>/state/``: ``state.json`` (the skeleton and the loop's counters) and
``tensors.safetensors``; the replay's chunks in ``<run>/replay/chunk-<first episode>.npz`` (+
``.json``). It is written
whole into ``state.tmp/`` and renamed over ``state/``, so a process stopped at any moment leaves
either the previous state or the new one, never a mix; replay chunks are written before the
state that counts them. :func:`load_state` refuses a folder whose files do not match.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from msgs_schema.episode import Episode

STATE_FORMAT = 1
STATE_DIR = "state"
REPLAY_DIR = "replay"
_TENSOR = "__tensor__"
_TUPLE = "__tuple__"


class StateError(ValueError):
    """A resumable state that is missing, of another format or inconsistent (names the file)."""


# ---------------------------------------------------------------------- nested state <-> files
def flatten(value: Any, tensors: dict[str, torch.Tensor], prefix: str = "s") -> Any:
    """``value`` (dicts, lists, tuples, tensors, NumPy arrays and scalars) as JSON, every tensor
    moved into ``tensors`` under a path-like key and replaced by a reference to it."""
    if isinstance(value, torch.Tensor):
        key = prefix
        tensors[key] = value.detach().cpu().contiguous().clone()
        return {_TENSOR: key}
    if isinstance(value, np.ndarray):
        return flatten(torch.from_numpy(np.ascontiguousarray(value)), tensors, prefix)
    if isinstance(value, dict):
        if not all(isinstance(k, (str, int)) for k in value):
            raise TypeError(f"{prefix}: keys must be str or int")
        # int keys (an optimiser's parameter ids) survive JSON as "int:N"
        return {(f"int:{k}" if isinstance(k, int) else k): flatten(v, tensors, f"{prefix}.{k}")
                for k, v in value.items()}
    if isinstance(value, tuple):
        return {_TUPLE: [flatten(v, tensors, f"{prefix}.{i}") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [flatten(v, tensors, f"{prefix}.{i}") for i, v in enumerate(value)]
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"{prefix}: cannot store a {type(value).__name__}")


def unflatten(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """The inverse of :func:`flatten`."""
    if isinstance(value, dict):
        if set(value) == {_TENSOR}:
            return tensors[value[_TENSOR]]
        if set(value) == {_TUPLE}:
            return tuple(unflatten(v, tensors) for v in value[_TUPLE])
        return {(int(k[4:]) if k.startswith("int:") else k): unflatten(v, tensors)
                for k, v in value.items()}
    if isinstance(value, list):
        return [unflatten(v, tensors) for v in value]
    return value


# ---------------------------------------------------------------------- the replay's chunks
def _chunk_paths(folder: Path, first: int) -> tuple[Path, Path]:
    return folder / f"chunk-{first:08d}.npz", folder / f"chunk-{first:08d}.json"


def write_replay_chunk(folder: Path, first: int, episodes: list[Episode]) -> None:
    """Episodes ``first .. first + len - 1`` of a run (in the order its loop stored them)."""
    folder.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    meta = []
    for k, ep in enumerate(episodes):
        for name in ("obs", "avail", "actions", "fallback", "reward", "collisions"):
            arrays[f"{k}.{name}"] = np.asarray(getattr(ep, name))
        meta.append({"seed": int(ep.seed), "terminated": bool(ep.terminated),
                     "truncated": bool(ep.truncated),
                     "vehicles": [[None if v is None else str(v) for v in row]
                                  for row in ep.vehicles]})
    npz, side = _chunk_paths(folder, first)
    tmp = npz.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, allow_pickle=False, **arrays)
    side.write_text(json.dumps({"first": first, "episodes": meta}))
    os.replace(tmp, npz)


def read_replay_chunks(folder: Path, upto: int, keep: int) -> list[Episode]:
    """The last ``keep`` of the run's first ``upto`` stored episodes, from the chunks in
    ``folder`` (a missing chunk is a :class:`StateError`)."""
    wanted_from = max(0, upto - keep)
    chunks = sorted(folder.glob("chunk-*.npz")) if folder.is_dir() else []
    episodes: dict[int, Episode] = {}
    for npz in chunks:
        side = npz.with_suffix(".json")
        if not side.is_file():
            raise StateError(f"{npz}: its {side.name} is missing")
        meta = json.loads(side.read_text())
        first, metas = int(meta["first"]), meta["episodes"]
        if first + len(metas) <= wanted_from or first >= upto:
            continue
        with np.load(npz, allow_pickle=False) as data:
            for k, m in enumerate(metas):
                index = first + k
                if not wanted_from <= index < upto:
                    continue
                episodes[index] = Episode(
                    seed=m["seed"], obs=data[f"{k}.obs"], avail=data[f"{k}.avail"],
                    actions=data[f"{k}.actions"], fallback=data[f"{k}.fallback"],
                    reward=data[f"{k}.reward"], collisions=data[f"{k}.collisions"],
                    vehicles=np.asarray(m["vehicles"], dtype=object),
                    terminated=m["terminated"], truncated=m["truncated"])
    missing = [i for i in range(wanted_from, upto) if i not in episodes]
    if missing:
        raise StateError(f"{folder}: replay episodes {missing[0]}..{missing[-1]} are missing")
    return [episodes[i] for i in range(wanted_from, upto)]


def prune_replay_chunks(folder: Path, upto: int, keep: int) -> None:
    """Remove the chunks every episode of which is older than the last ``keep`` of ``upto``."""
    oldest_kept = max(0, upto - keep)
    for npz in sorted(folder.glob("chunk-*.npz")) if folder.is_dir() else []:
        side = npz.with_suffix(".json")
        if not side.is_file():
            continue
        meta = json.loads(side.read_text())
        if int(meta["first"]) + len(meta["episodes"]) <= oldest_kept:
            npz.unlink()
            side.unlink()


# ---------------------------------------------------------------------- the state folder
def save_state(run_dir: Path, state: dict[str, Any]) -> Path:
    """Write ``state`` (nested, tensors anywhere) as ``run_dir/state`` atomically."""
    tensors: dict[str, torch.Tensor] = {}
    skeleton = flatten(state, tensors)
    final, tmp = run_dir / STATE_DIR, run_dir / f"{STATE_DIR}.tmp"
    old = run_dir / f"{STATE_DIR}.old"
    for stale in (tmp, old):
        if stale.exists():
            shutil.rmtree(stale)
    tmp.mkdir(parents=True)
    save_file(tensors, str(tmp / "tensors.safetensors"))
    (tmp / "state.json").write_text(json.dumps({"format": STATE_FORMAT, "state": skeleton}))
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)
    return final


def state_folder(run_dir: Path) -> Path | None:
    """The state folder of ``run_dir`` (the previous one if a save was cut short between its
    two renames), or ``None``."""
    for name in (STATE_DIR, f"{STATE_DIR}.old"):
        if (run_dir / name / "state.json").is_file():
            return run_dir / name
    return None


def load_state(run_dir: Path) -> dict[str, Any]:
    """The state :func:`save_state` wrote in ``run_dir``."""
    folder = state_folder(run_dir)
    if folder is None:
        raise StateError(f"{run_dir} has no resumable state ({STATE_DIR}/state.json)")
    try:
        document = json.loads((folder / "state.json").read_text())
        tensors = load_file(str(folder / "tensors.safetensors"))
    except (OSError, ValueError) as exc:
        raise StateError(f"{folder}: unreadable state ({exc})") from None
    if document.get("format") != STATE_FORMAT:
        raise StateError(f"{folder}/state.json: format {document.get('format')!r}, this version "
                         f"reads {STATE_FORMAT}")
    return unflatten(document["state"], tensors)
