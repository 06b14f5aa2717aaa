"""The one registry of learning methods, read by the trainer (``cav-train --variant``) and the
method table (``cav-report methods``).

A method is a learner family (the value-decomposition :class:`~training.learner.Learner`, learning
off policy from a replay in the overlapped loop, or the on-policy
:class:`~training.ppo.PPOLearner`) and a recipe: the values of its config's fields that make it
this method (the mixer, the optimiser, the initialisation, the target, the critic). The learners
read those fields, never the method's name. Adding a recipe of an existing family is one line of
:data:`METHODS`; adding a family is one module (its config and learner) and one :class:`Family`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import torch

from cav_nodes.agent_net import AgentNetConfig
from training.learner import Learner, LearnerConfig
from training.ppo import PPOConfig, PPOLearner

LearnerLike = Learner | PPOLearner
ConfigLike = LearnerConfig | PPOConfig


@dataclass(frozen=True)
class Family:
    """A kind of learner: its config class, how to build it, and how it trains."""

    name: str
    config_class: type[LearnerConfig] | type[PPOConfig]
    build: Callable[..., LearnerLike]
    """``build(config, agent_config, seed, device=device)``."""
    on_policy: bool
    """Trained by collecting and then learning on exactly those episodes (PPO), not from a
    replay while collectors run (the value methods)."""
    learns_from_bags: bool


VALUE = Family("value", LearnerConfig, Learner, on_policy=False, learns_from_bags=True)
POLICY = Family("policy", PPOConfig, PPOLearner, on_policy=True, learns_from_bags=False)


@dataclass(frozen=True)
class Method:
    """A named recipe of a :class:`Family`."""

    name: str
    family: Family
    summary: str
    recipe: Mapping[str, Any] = field(default_factory=dict)
    """The config fields that differ from the family's defaults."""

    def config(self, **overrides: Any) -> ConfigLike:
        """The method's config with ``overrides`` (config field names, refused by name when the
        family's config has no such field)."""
        known = {f.name for f in fields(self.family.config_class)} - {"variant"}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown {self.name} setting(s) {unknown}; known: {sorted(known)}")
        return self.family.config_class(variant=self.name, **{**self.recipe, **overrides})

    def build(self, config: ConfigLike, agent_config: AgentNetConfig, seed: int,
              device: torch.device | str = "cpu") -> LearnerLike:
        """The method's learner, initialised from ``seed`` and placed on ``device``."""
        return self.family.build(config, agent_config, seed, device=device)


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("qmix", VALUE, "the paper's modified QMIX: Peng's Q(lambda), reward clipping, Adam with "
           "learning-rate decay, Xavier and orthogonal initialisation"),
    Method("qmix-original", VALUE, "original QMIX: one-step TD, RMSProp, PyTorch's "
           "initialisation, no reward clipping",
           {"target": "one_step", "td_lambda": 0.0, "reward_clip": None, "lr": 5e-4,
            "lr_decay": 1.0, "optimiser": "rmsprop", "init": "torch"}),
    Method("vdn", VALUE, "the qmix recipe with a sum mixer", {"mixer": "vdn"}),
    Method("iql", VALUE, "independent Q-learning with the qmix recipe (no mixer)",
           {"mixer": "none"}),
    Method("mappo", POLICY, "PPO with a centralised critic of the global state",
           {"critic": "central"}),
    Method("ippo", POLICY, "PPO with a decentralised critic of each agent's observation",
           {"critic": "local"}),
)}
"""Every method, in table order."""
METHOD_NAMES: tuple[str, ...] = tuple(METHODS)
VALUE_METHODS: tuple[str, ...] = tuple(n for n, m in METHODS.items() if m.family is VALUE)
POLICY_METHODS: tuple[str, ...] = tuple(n for n, m in METHODS.items() if m.family is POLICY)


def method(name: str) -> Method:
    """The method named ``name``, or a ``ValueError`` listing them."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"--variant {name!r} must be one of {METHOD_NAMES}") from None
