"""The team network's decision (:class:`cav_nodes.policies.NetworkTeam`) as it was written before
it was made fast (issue 30), kept verbatim as the reference the fast one must equal bit for bit:
the same Q-values, hidden states and actions, and the same random streams
(``tests/test_policy_fast.py``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cav_nodes.agent_net import sample_masked
from cav_nodes.policies import NetworkTeam
from msgs_schema.actions import NOOP_ACTION


class ReferenceNetworkTeam(NetworkTeam):
    """:class:`NetworkTeam` with its previous ``q_values`` and ``act``."""

    def q_values(self, observations: np.ndarray, changed: np.ndarray) -> np.ndarray:
        """One forward of the ``n`` agents: ``observations`` ``(n, obs_dim)``, ``changed`` ``(n,)``
        bool (a new vehicle: zero hidden state, no previous action) -> Q-values ``(n, A)``; the
        hidden states advance."""
        self._hidden[changed] = 0.0
        self._last[changed] = -1
        inputs = self._inputs
        o = self._obs_dim
        inputs[:, o:o + self._w_out.shape[1]] = 0.0
        inputs[:, :o] = observations
        has_last = self._last >= 0
        inputs[has_last, o + self._last[has_last]] = 1.0
        x = np.maximum(inputs @ self._w_in + self._b_in, 0.0)  # (n, H)
        gi = x @ self._w_ih + self._b_ih  # (n, 3H)
        gh = self._hidden @ self._w_hh + self._b_hh  # (n, 3H)
        h = self._hidden_dim
        r = 1.0 / (1.0 + np.exp(-(gi[:, :h] + gh[:, :h])))
        z = 1.0 / (1.0 + np.exp(-(gi[:, h:2 * h] + gh[:, h:2 * h])))
        candidate = np.tanh(gi[:, 2 * h:] + r * gh[:, 2 * h:])
        self._hidden = (1.0 - z) * candidate + z * self._hidden
        return self._hidden @ self._w_out + self._b_out  # (n, A)

    def act(
        self,
        observations: Sequence[np.ndarray],
        masks: Sequence[np.ndarray],
        vehicle_ids: Sequence[str | None],
    ) -> list[int]:
        changed = np.fromiter((v != old for v, old in zip(vehicle_ids, self._vehicles,
                                                          strict=True)), dtype=bool,
                              count=self.n)
        self._vehicles = list(vehicle_ids)
        q = self._last_q = self.q_values(np.asarray(observations, dtype=np.float32), changed)
        mask = np.asarray(masks)
        greedy = np.where(mask != 0, q, -np.inf).argmax(axis=1).tolist()
        actions = []
        for slot, vid in enumerate(vehicle_ids):
            if vid is None:
                actions.append(NOOP_ACTION)
                continue
            rng = self._rngs[slot]
            if self.sample:
                actions.append(sample_masked(q[slot], mask[slot], rng))
                continue
            explore = self.epsilon > 0.0 and rng.random() < self.epsilon
            actions.append(int(rng.choice(np.flatnonzero(mask[slot]))) if explore
                           else greedy[slot])
        self._last = np.array([a if v is not None else -1
                               for a, v in zip(actions, vehicle_ids, strict=True)],
                              dtype=np.int64)
        return actions
