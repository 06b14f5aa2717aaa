"""The team network's fast decision (:class:`cav_nodes.policies.NetworkTeam`) equals the one it
replaced (``tests/policy_reference.py``) bit for bit: Q-values, hidden states, actions and the
random streams, greedy, epsilon-greedy and sampling, on real episodes; and the shared uniform
draw equals ``Generator.choice`` on the same stream."""

from __future__ import annotations

import numpy as np
import pytest

from cav_nodes.agent_net import uniform_action, untrained_network
from cav_nodes.policies import NetworkTeam
from tests.policy_reference import ReferenceNetworkTeam


def test_the_uniform_draw_is_generator_choice_on_the_same_stream() -> None:
    for seed in range(300):
        fast, slow = np.random.default_rng([seed, 1]), np.random.default_rng([seed, 1])
        for k in range(12):
            mask = np.random.default_rng([seed, k]).integers(0, 2, size=7).astype(np.int8)
            mask[k % 7] = 1
            assert uniform_action(mask, fast) == int(slow.choice(np.flatnonzero(mask)))
            assert fast.random() == slow.random()


@pytest.mark.parametrize(("epsilon", "sample"), [(0.0, False), (0.3, False), (0.0, True)])
def test_fast_team_decisions_equal_the_reference_on_real_episodes(epsilon: float,
                                                                  sample: bool) -> None:
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv

    network = untrained_network(3)
    fast = NetworkTeam(network, 8, epsilon=epsilon, sample=sample)
    slow = ReferenceNetworkTeam(network, 8, epsilon=epsilon, sample=sample)
    env = IntersectionEnv(EnvConfig.from_kwargs(density=300))
    steps = changes = 0
    try:
        for seed in (5, 6):
            env.reset(seed=seed)
            fast.reset(seed)
            slow.reset(seed)
            previous = list(env.holders)
            while not env.done:
                obs, masks, holders = env.get_obs(), env.get_avail_actions(), list(env.holders)
                changes += sum(a != b for a, b in zip(holders, previous, strict=True))
                previous = holders
                chosen = fast.act(obs, masks, holders)
                assert chosen == slow.act(obs, masks, holders)
                assert np.array_equal(fast._last_q, slow._last_q)
                assert np.array_equal(fast._hidden, slow._hidden)
                assert np.array_equal(fast._last, slow._last)
                assert fast.preferred(np.stack(masks)) == slow.preferred(np.stack(masks))
                env.step(chosen)
                steps += 1
    finally:
        env.close()
    assert steps == 400 and changes >= 1  # vehicles came and went: hidden states were reset
