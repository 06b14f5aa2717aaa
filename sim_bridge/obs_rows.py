"""The slots' observation and mask arrays after a step, as the environment hands them out.

Each slot's row is :func:`cav_core.observe.observe` of its reading and obstacle gap (its per-step
form :class:`~cav_core.observe.SlotObserver`), plus the V2X entries in that mode. The observer
hands back the very same row objects when nothing changed, and the arrays are rebuilt only when
some row did.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np

from cav_core.masks import NOOP_ONLY_MASK
from cav_core.observe import SlotObserver, v2x_entries
from cav_core.shield import JunctionState
from cav_core.v2v import v2v_entries
from msgs_schema.actions import N_ACTIONS, NOOP_ACTION
from msgs_schema.observation import OBS_FIELDS

Sensed = tuple[str, float, float, float, float, float]
"""A slot vehicle as sensed after a step: ``(vid, x, y, qz, qw, speed)``."""


def _same_items(new: Sequence[object], old: Sequence[object]) -> bool:
    """Whether two lists hold the very same objects, position by position."""
    return len(new) == len(old) and all(a is b for a, b in zip(new, old, strict=True))


class ObservationRows:
    """The observation array ``obs`` ``(n_agents, obs_dim)`` float32 and the mask array
    ``avail`` ``(n_agents, N_ACTIONS)`` int8 of the slots, with the masks as plain lists
    (``mask_rows``: what action checks and the fallback read). When SUMO drives the CAVs
    (``policy_driven`` false) only the no-op is available."""

    def __init__(self, observer: SlotObserver, n_agents: int, policy_driven: bool) -> None:
        self.observer = observer
        self.spec = observer.spec
        self.policy_driven = policy_driven
        obs_dim = self.spec.obs_dim
        self.obs = np.zeros((n_agents, obs_dim), dtype=np.float32)
        self.avail = np.zeros((n_agents, N_ACTIONS), dtype=np.int8)
        self.mask_rows: list[list[int]] = [[0] * N_ACTIONS for _ in range(n_agents)]
        self._obs_rows: list[tuple[float, ...]] = []
        """The rows ``obs`` was built from."""
        self._empty = (0.0,) * obs_dim
        self._paper_empty = (0.0,) * len(OBS_FIELDS)
        self._v2v = self.spec.obs_mode == "v2v"
        """Observations carry the V2V entries (:mod:`cav_core.v2v`), from the sensed states."""
        self._noop_avail = np.zeros((n_agents, N_ACTIONS), dtype=np.int8)
        self._noop_avail[:, NOOP_ACTION] = 1
        self._noop_rows = [NOOP_ONLY_MASK] * n_agents

    def fill(self, sensed: Sequence[Sensed | None], gaps: Sequence[float],
             v2x_junction: JunctionState | None, deferred: Collection[int]) -> None:
        """The rows of the state after a step: ``sensed`` slot vehicles, their obstacle gaps,
        the junction state (V2X mode; ``None``: the paper's observation) and the slots SUMO
        still drives (no-op only)."""
        observer = self.observer
        obs_rows: list[tuple[float, ...]] = []
        mask_rows: list[list[int]] = []
        empty = self._empty
        v2v = self._v2v
        if v2x_junction is not None or v2v:
            peers = [(v[1], v[2], v[5]) if v is not None else None for v in sensed]
        for slot, v in enumerate(sensed):
            if v is None:
                # v2v: an empty slot's agent keeps hearing its peers (cav_core.v2v)
                obs_rows.append(self._paper_empty + v2v_entries(self.spec, slot, peers)
                                if v2v else empty)
                mask_rows.append(NOOP_ONLY_MASK)
                continue
            obs, mask = observer.observe(slot, v[1], v[2], v[3], v[4], v[5], gaps[slot])
            if v2x_junction is not None:
                obs = obs + v2x_entries(self.spec, slot, peers, v2x_junction)
            elif v2v:
                obs = obs + v2v_entries(self.spec, slot, peers)
            obs_rows.append(obs)
            mask_rows.append(NOOP_ONLY_MASK if slot in deferred else mask)
        if not _same_items(obs_rows, self._obs_rows):
            self.obs = np.array(obs_rows, dtype=np.float32)
            self._obs_rows = obs_rows
        if self.policy_driven:
            if not _same_items(mask_rows, self.mask_rows):
                self.avail = np.array(mask_rows, dtype=np.int8)
                self.mask_rows = mask_rows
        else:
            self.mask_rows = self._noop_rows
            self.avail = self._noop_avail  # never written: the environment hands out copies
