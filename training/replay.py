"""Episode replay: whole episodes stored as :class:`~msgs_schema.episode.Episode`, sampled into
padded batches (pymarl's episode buffer, with explicit shapes).

A batch of ``B`` episodes padded to ``T`` transitions:

===============  =====================  ==========================================================
field            shape                  meaning
===============  =====================  ==========================================================
``obs``          ``(B, T+1, n, o)``     observations (padding: zeros)
``state``        ``(B, T+1, n*o)``      global states
``avail``        ``(B, T+1, n, a)``     masks (padding: all ones, so a max over them is finite)
``actions``      ``(B, T, n)``          applied actions; empty slots and fallback steps hold the
                                        no-op (those steps are excluded by ``filled``, see below)
``last_actions`` ``(B, T+1, n)``        previous action of each step (``-1``: none / new vehicle)
``reward``       ``(B, T)``
``terminated``   ``(B, T)``             1 at a terminal transition
``filled``       ``(B, T)``             1 for real transitions the agents' own actions produced:
                                        padding and steps where any slot ran on the fallback are 0
===============  =====================  ==========================================================
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from msgs_schema.actions import NOOP_ACTION
from msgs_schema.episode import Episode


@dataclass
class Batch:
    obs: torch.Tensor
    state: torch.Tensor
    avail: torch.Tensor
    actions: torch.Tensor
    last_actions: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    filled: torch.Tensor

    @property
    def size(self) -> int:
        return int(self.obs.shape[0])

    def to(self, device: torch.device) -> Batch:
        """The batch on ``device``: every field moved once (itself where it is there already, so a
        CPU learner's batch is not copied)."""
        if self.obs.device == device:
            return self
        return Batch(**{f.name: getattr(self, f.name).to(device, non_blocking=True)
                        for f in fields(self)})


def last_actions_of(episode: Episode) -> np.ndarray:
    """Previous action per state, ``(T+1, n)``: ``-1`` at the first step of each vehicle."""
    n = episode.actions.shape[1]
    last = np.full((episode.length + 1, n), -1, dtype=np.int64)
    # One elementwise comparison of the ids (object arrays: Python ==, None == None) for all
    # steps at once; a loop over the steps cost about 1 ms per episode, a tenth of an update.
    vehicles = np.asarray(episode.vehicles, dtype=object)
    same = np.asarray(vehicles[1:] == vehicles[:-1], dtype=bool)  # (T, n)
    previous = episode.actions[: episode.length]
    last[1:] = np.where(same & (previous >= 0), previous, -1)
    return last


def collate(episodes: list[Episode]) -> Batch:
    """Pad ``episodes`` into one :class:`Batch`."""
    if not episodes:
        raise ValueError("cannot collate an empty list of episodes")
    horizon = max(e.length for e in episodes)
    n, obs_dim = episodes[0].obs.shape[1:]
    n_actions = episodes[0].avail.shape[2]
    b = len(episodes)
    obs = np.zeros((b, horizon + 1, n, obs_dim), np.float32)
    avail = np.ones((b, horizon + 1, n, n_actions), np.float32)  # padding: finite maxima
    actions = np.zeros((b, horizon, n), np.int64)
    last = np.full((b, horizon + 1, n), -1, np.int64)
    reward = np.zeros((b, horizon), np.float32)
    terminated = np.zeros((b, horizon), np.float32)
    filled = np.zeros((b, horizon), np.float32)
    for i, ep in enumerate(episodes):
        length = ep.length
        obs[i, : length + 1] = ep.obs
        avail[i, : length + 1] = ep.avail
        actions[i, :length] = np.where(ep.actions >= 0, ep.actions, NOOP_ACTION)
        last[i, : length + 1] = last_actions_of(ep)
        reward[i, :length] = ep.reward
        if ep.terminated:
            terminated[i, length - 1] = 1.0
        filled[i, :length] = ~ep.fallback.any(axis=1)
    as_tensor = torch.from_numpy
    return Batch(
        obs=as_tensor(obs),
        state=as_tensor(obs.reshape(b, horizon + 1, n * obs_dim)),
        avail=as_tensor(avail),
        actions=as_tensor(actions),
        last_actions=as_tensor(last),
        reward=as_tensor(reward),
        terminated=as_tensor(terminated),
        filled=as_tensor(filled),
    )


class EpisodeReplay:
    """FIFO store of the last ``capacity`` episodes, sampled uniformly."""

    def __init__(self, capacity: int, seed: int = 0) -> None:
        self.capacity = capacity
        self.episodes: list[Episode] = []
        self._rng = np.random.default_rng(seed)

    def add(self, episode: Episode) -> None:
        self.episodes.append(episode)
        if len(self.episodes) > self.capacity:
            self.episodes.pop(0)

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def rng_state(self) -> dict[str, Any]:
        """The sampler's generator state (plain values), for an exact resume."""
        return dict(self._rng.bit_generator.state)

    @rng_state.setter
    def rng_state(self, state: dict[str, Any]) -> None:
        self._rng.bit_generator.state = state

    def sample(self, batch_size: int) -> Batch:
        picks = self._rng.choice(len(self.episodes), size=min(batch_size, len(self.episodes)),
                                 replace=False)
        return collate([self.episodes[i] for i in picks])
