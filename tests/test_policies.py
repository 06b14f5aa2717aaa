"""Agent network and per-agent policies, without SUMO or ROS."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cav_nodes.agent_net import (
    AgentNetConfig,
    AgentNetwork,
    build_inputs,
    masked_greedy,
    untrained_network,
)
from cav_nodes.policies import NetworkPolicy, RandomPolicy, TeamPolicy, make_agent_policy
from msgs_schema.actions import N_ACTIONS, NOOP_ACTION

ALL = np.ones(7, dtype=np.int8)


def test_input_layout() -> None:
    cfg = AgentNetConfig()
    assert cfg.input_dim == 10 + 7 + 8
    obs = torch.arange(20, dtype=torch.float32).reshape(2, 10)
    x = build_inputs(obs, torch.tensor([-1, 4]), torch.tensor([0, 7]), cfg)
    assert x.shape == (2, 25)
    assert torch.equal(x[:, :10], obs)
    assert x[0, 10:17].sum() == 0 and x[1, 10 + 4] == 1 and x[1, 10:17].sum() == 1
    assert x[0, 17 + 0] == 1 and x[1, 17 + 7] == 1 and x[:, 17:].sum() == 2


def test_network_shapes_and_bad_input() -> None:
    net = AgentNetwork()
    q, h = net(torch.zeros(3, 25), net.initial_hidden(3))
    assert q.shape == (3, 7) and h.shape == (3, 64)
    with pytest.raises(ValueError, match="25"):
        net(torch.zeros(3, 24), net.initial_hidden(3))


def test_untrained_network_is_seeded_and_leaves_the_global_rng_alone() -> None:
    state = torch.random.get_rng_state()
    a, b, c = untrained_network(3), untrained_network(3), untrained_network(4)
    assert torch.equal(torch.random.get_rng_state(), state)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
    assert not all(torch.equal(pa, pc) for pa, pc in zip(
        a.state_dict().values(), c.state_dict().values(), strict=True))


def test_masked_greedy_never_picks_an_unavailable_action() -> None:
    q = torch.tensor([[9.0, 1.0, 0.0, 2.0, 3.0, 4.0, 5.0]])
    assert masked_greedy(q, torch.tensor([[0, 1, 1, 1, 1, 1, 1]])).item() == 6
    assert masked_greedy(q, torch.tensor([[0, 0, 0, 1, 0, 0, 0]])).item() == NOOP_ACTION


def test_hidden_state_resets_when_the_vehicle_changes() -> None:
    obs = np.linspace(0, 1, 10, dtype=np.float32)
    policy = NetworkPolicy(untrained_network(0), slot=2)
    policy.reset(0)
    policy.act(obs, ALL, "a/0")
    hidden_a = policy._hidden.clone()
    policy.act(obs, ALL, "a/0")
    assert not torch.equal(policy._hidden, hidden_a)  # the recurrence moved on
    first_b = policy.act(obs, ALL, "b/0")
    fresh = NetworkPolicy(untrained_network(0), slot=2)
    fresh.reset(0)
    assert fresh.act(obs, ALL, "b/0") == first_b
    assert torch.equal(fresh._hidden, policy._hidden)


@pytest.mark.parametrize("name", ["random", "untrained"])
def test_lazy_and_eager_resets_give_the_same_actions(name: str) -> None:
    """A ROS node resets at its first occupied state, the in-process loop at the episode start:
    empty-slot decisions draw nothing, so both produce the same actions."""
    rng = np.random.default_rng(0)
    occupied = [None, None, "v/0", "v/0", None, "w/0", "w/0", "w/0"]
    masks = [ALL if v else np.array([0, 0, 0, 1, 0, 0, 0], np.int8) for v in occupied]
    observations = [rng.random(10).astype(np.float32) for _ in occupied]
    eager = make_agent_policy(name, 3, epsilon=0.3)
    eager.reset(11)
    eager_actions = [eager.act(o, m, v) for o, m, v in zip(observations, masks, occupied,
                                                           strict=True)]
    lazy = make_agent_policy(name, 3, epsilon=0.3)
    lazy_actions = []
    for o, m, v in zip(observations, masks, occupied, strict=True):
        if v == "v/0" and not lazy_actions.count("reset"):
            lazy.reset(11)
            lazy_actions.append("reset")
        lazy_actions.append(lazy.act(o, m, v))
    assert eager_actions == [a for a in lazy_actions if a != "reset"]
    assert all(a == NOOP_ACTION for a, v in zip(eager_actions, occupied, strict=True) if v is None)


def test_random_policy_depends_on_episode_seed_and_slot_only() -> None:
    def draws(seed: int, slot: int) -> list[int]:
        p = RandomPolicy(slot)
        p.reset(seed)
        return [p.act(np.zeros(10), ALL, "v/0") for _ in range(30)]

    assert draws(5, 1) == draws(5, 1)
    assert draws(5, 1) != draws(6, 1) and draws(5, 1) != draws(5, 2)


def test_unknown_policy_and_bad_epsilon() -> None:
    with pytest.raises(ValueError, match="unknown policy"):
        make_agent_policy("greedy", 0)
    with pytest.raises(ValueError, match="epsilon"):
        make_agent_policy("untrained", 0, epsilon=1.5)
    team = TeamPolicy.build("keep")
    assert team.act([np.zeros(10)] * 8, [ALL] * 8, [None] * 8) == [NOOP_ACTION] * 8


def test_accelerate_takes_the_strongest_available_acceleration() -> None:
    policy = TeamPolicy.build("accelerate").agents[0]
    obs = np.zeros(10, np.float32)
    assert policy.act(obs, np.ones(7, np.int8), "v/0") == 2  # +3.5
    assert policy.act(obs, np.array([1, 1, 0, 1, 1, 1, 1], np.int8), "v/0") == 1  # +2.5
    assert policy.act(obs, np.array([0, 0, 0, 0, 1, 1, 1], np.int8), "v/0") == 4  # -1.5
    assert policy.act(obs, np.array([0, 0, 0, 1, 0, 0, 0], np.int8), "v/0") == 3


def test_the_overpass_limit_drives_the_accelerate_rule() -> None:
    """``overpass`` (the limit) is the ``accelerate`` rule, policy-driven, at an overpass junction:
    the same choice and the same preference under every mask, slot by slot."""
    rng = np.random.default_rng(3)
    masks = [ALL, np.array([0, 0, 0, 1, 0, 0, 0], np.int8)]
    masks += [m for m in (rng.integers(0, 2, N_ACTIONS).astype(np.int8) for _ in range(200))
              if m.any()]
    obs = np.zeros(10, np.float32)
    for slot in (0, 5):
        limit = make_agent_policy("overpass", slot)
        rule = make_agent_policy("accelerate", slot)
        assert limit.cav_driver == "policy" and rule.cav_driver == "policy"
        assert limit.scenario_overrides == {"junction_type": "overpass"}
        assert rule.scenario_overrides == {}
        limit.reset(7)
        rule.reset(7)
        for mask in masks:
            assert limit.act(obs, mask, "v/0") == rule.act(obs, mask, "v/0")
            assert limit.preferred(mask) == rule.preferred(mask)
    team = TeamPolicy.build("overpass")
    assert team.name == "overpass" and team.cav_driver == "policy"
    assert team.act([obs] * 8, [ALL] * 8, ["v/0"] * 8) == [2] * 8  # +3.5 m/s2 everywhere


def test_overpass_sumo_leaves_the_driving_to_sumo() -> None:
    """``overpass-sumo``: SUMO drives at the same junction, the agent takes the no-op (the only
    action of a SUMO-driven slot)."""
    team = TeamPolicy.build("overpass-sumo")
    assert team.name == "overpass-sumo" and team.cav_driver == "sumo"
    assert team.scenario_overrides == {"junction_type": "overpass"}
    noop_only = np.array([0, 0, 0, 1, 0, 0, 0], np.int8)
    assert team.act([np.zeros(10)] * 8, [noop_only] * 8, ["v/0"] * 8) == [NOOP_ACTION] * 8
    with pytest.raises(ValueError, match="sample applies to network policies"):
        make_agent_policy("overpass", 0, sample=True)
