"""One source of configuration and one registry of methods: ``cav-train``'s flags are generated
from :class:`TrainConfig`, whose fields hold the only defaults, and the learners read the recipe
from config fields, never from the method's name."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from cav_nodes.agent_net import AgentNetConfig
from training.config import TrainConfig, build_parser, field_docs, flag_of, parse_args
from training.learner import Learner
from training.mixers import QMixer, VDNMixer
from training.ppo import PPOLearner
from training.registry import METHOD_NAMES, METHODS, POLICY_METHODS, VALUE_METHODS, method

SMALL = AgentNetConfig(obs_dim=4, n_actions=7, n_agents=3)


def test_every_field_has_a_flag_a_help_text_and_its_default_from_the_dataclass() -> None:
    parser = build_parser()
    flags = {a.dest: a for a in parser._actions}
    docs = field_docs(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        assert f.name in flags, f"no flag for {f.name}"
        assert flag_of(f.name) in flags[f.name].option_strings
        assert docs.get(f.name), f"{f.name} has no docstring (its help text)"
    assert parse_args([]) == TrainConfig()  # the command line adds no default of its own


def test_the_flags_users_know_keep_their_names() -> None:
    config = parse_args(["--variant", "vdn", "--eval-every", "7", "--set", "warmup_steps=30",
                         "--learner-set", "td_lambda=0.8", "--lr", "0.002", "--ray",
                         "--weights-every", "3", "--epsilon", "0.2", "--strict"])
    assert config.variant == "vdn" and config.eval_every_episodes == 7
    assert config.env == {"warmup_steps": 30}
    assert config.learner == {"td_lambda": 0.8, "lr": 0.002}
    assert config.ray == "" and config.weights_every == 3 and config.epsilon == 0.2
    assert config.strict and parse_args(["--ray", "head:6379"]).ray == "head:6379"
    assert config.collect_ahead == 2 * config.workers  # resolved, so a run records it


def test_bad_values_are_refused_naming_the_flag() -> None:
    with pytest.raises(ValueError, match="--variant"):
        parse_args(["--variant", "dqn"])
    with pytest.raises(ValueError, match="clip"):
        parse_args(["--variant", "qmix", "--learner-set", "clip=0.2"])
    with pytest.raises(ValueError, match="--resume"):
        parse_args(["--resume", "a", "--warm-start", "b"])
    with pytest.raises(ValueError, match="--collect-ahead"):
        parse_args(["--collect-ahead", "1", "--episodes-per-update", "2"])


def test_the_registry_lists_every_method_once_in_table_order() -> None:
    assert METHOD_NAMES == ("qmix", "qmix-original", "vdn", "iql", "mappo", "ippo")
    assert set(VALUE_METHODS) | set(POLICY_METHODS) == set(METHOD_NAMES)
    assert all(METHODS[name].config().variant == name for name in METHOD_NAMES)


def test_the_learner_follows_the_recipe_fields() -> None:
    qmix = method("qmix").build(method("qmix").config(), SMALL, 0)
    original = method("qmix-original").build(method("qmix-original").config(), SMALL, 0)
    vdn = method("vdn").build(method("vdn").config(), SMALL, 0)
    iql = method("iql").build(method("iql").config(), SMALL, 0)
    assert isinstance(qmix, Learner) and isinstance(qmix.mixer, QMixer)
    assert isinstance(qmix.optimizer, torch.optim.Adam)
    assert isinstance(original, Learner) and isinstance(original.optimizer, torch.optim.RMSprop)
    assert original.config.target == "one_step" and original.config.reward_clip is None
    assert isinstance(vdn, Learner) and isinstance(vdn.mixer, VDNMixer)
    assert isinstance(iql, Learner) and iql.mixer is None
    # The recipe, not the name: "qmix" with the original's optimiser field is RMSProp.
    custom = method("qmix").build(method("qmix").config(optimiser="rmsprop"), SMALL, 0)
    assert isinstance(custom, Learner) and isinstance(custom.optimizer, torch.optim.RMSprop)
    # Paper initialisation zeroes the GRU biases; PyTorch's does not.
    assert torch.count_nonzero(qmix.agent.gru.bias_ih) == 0
    assert torch.count_nonzero(original.agent.gru.bias_ih) > 0
    mappo = method("mappo").build(method("mappo").config(), SMALL, 0)
    ippo = method("ippo").build(method("ippo").config(), SMALL, 0)
    assert isinstance(mappo, PPOLearner) and mappo.critic.central
    assert isinstance(ippo, PPOLearner) and not ippo.critic.central


def test_a_bad_recipe_value_is_refused() -> None:
    with pytest.raises(ValueError, match="mixer"):
        method("qmix").config(mixer="sum")
    with pytest.raises(ValueError, match="critic"):
        method("mappo").config(critic="global")
