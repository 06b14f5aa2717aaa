"""Per-agent policies: what one CAV runs, in a ROS node or in the in-process evaluation.

A policy instance drives one slot. Everything it needs arrives with each decision: the slot's
observation, its action mask and the id of the vehicle holding the slot (``None`` when empty), so
it keeps per-vehicle state (the GRU hidden state, the previous action) and resets it when the
vehicle changes. ``reset(episode_seed)`` starts an episode; random draws come from a generator
seeded with ``(episode_seed, slot)`` and are made for occupied slots only (an empty slot takes the
no-op without drawing), so resetting at the episode's start or lazily at its first occupied state
gives the same actions: in process and in a ROS node alike.

Policies:

- ``sumo``: the slot vehicles are driven by SUMO's own junction logic and IDM car-following, as if
  they were human vehicles (the environment runs with ``cav_driver="sumo"``, where the no-op is the
  only action; this policy always takes it);
- ``signal``: the same, at a traffic light running SUMO's actuated programme (what such a junction
  would otherwise have): the scenario's ``junction_type`` is ``traffic_light``;
- ``overpass-sumo``: the same, at a junction where crossing vehicles do not interact, as if the
  movements were grade-separated (``junction_type`` ``overpass``: SUMO's ``unregulated`` node,
  junction collision checks off): human-like driving with no conflicts;
- ``overpass``: the limit, what CAVs could do with no conflicts at all: the slot vehicles drive the
  ``accelerate`` rule (below) through that same junction. The environment sees no conflicting
  movements there (the road side holds nobody), so only the mask's leader rules and the speed
  limits hold a CAV back; it is the ceiling of the gap a policy closes
  (:data:`experiments.compare.CEILING`), ``sumo`` its floor;
- ``random``: uniform over the available actions;
- ``keep``: the no-op (keep the speed) where the mask allows it, otherwise the mildest available
  deceleration (the mask forbids the no-op only near an obstacle: too close to the leader, or
  where the stopping rule of the safety shield bites);
- ``accelerate``: the strongest available acceleration (else the no-op, else the mildest
  deceleration): the greedy rule "as fast as the mask allows", a hand-written reference for what
  a policy can gain under the safety shield;
- ``glide`` and ``yield``: hand-written rules that read the ``v2x`` observation
  (:mod:`cav_nodes.rules`): arrive as the held zone clears instead of stopping at the line, and
  let a conflicting platoon through first; they show what the action space allows beyond
  ``accelerate``;
- ``untrained``: the QMIX agent network with seeded, untrained weights, greedy (or epsilon-greedy)
  over available actions;
- a checkpoint folder (:mod:`cav_nodes.checkpoint`): the trained agent network, the same way.

Every policy class says what it needs of the environment: ``cav_driver`` and
``scenario_overrides`` (config fields it fixes, e.g. ``{"junction_type": "traffic_light"}``);
:func:`sim_bridge.config.configure_env` applies both to a config (and refuses a config that
contradicts them), :func:`policy_class` finds the class of a policy name without building it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np
import torch

from cav_core.fallback import fallback_action
from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from cav_core.spec import CavSpec
from cav_nodes.agent_net import (
    AgentNetConfig,
    AgentNetwork,
    build_inputs,
    masked_greedy,
    sample_masked,
    uniform_action,
    untrained_network,
)
from cav_nodes.checkpoint import load_checkpoint, read_checkpoint_spec
from cav_nodes.rules import RULES, RulePolicy, strongest_action
from msgs_schema.actions import NOOP_ACTION
from msgs_schema.topics import N_SLOTS

SUMO_REFERENCES = ("sumo", "signal", "overpass-sumo")
"""SUMO drives the slot vehicles (``cav_driver="sumo"``), at the priority junction, a traffic light
or an overpass."""
LIMIT_POLICY = "overpass"
"""The true limit: ``accelerate`` driving the slot vehicles through an overpass, where no movement
conflicts with another (``cav_driver="policy"``)."""
REFERENCE_POLICIES = (*SUMO_REFERENCES, LIMIT_POLICY)
"""The references a policy is judged against: the SUMO-driven ones and the limit."""
RULE_POLICIES = ("accelerate", *RULES)
"""The hand-written rules a learned policy must at least equal."""
BASELINE_POLICIES = (*REFERENCE_POLICIES, "random", "keep", *RULE_POLICIES)
POLICIES = (*BASELINE_POLICIES, "untrained", "default")
POLICIES_DIR = Path(__file__).resolve().parents[1] / "policies"
"""The shipped policies, one folder each, and ``defaults.json``."""
DEFAULT_POLICY_DIR = POLICIES_DIR / "qmix-150"
"""The shipped policy of 150 veh/h/lane (and of any density ``defaults.json`` does not name a
nearer one for): QMIX trained at 150 veh/h/lane."""
DEFAULTS_FILE = POLICIES_DIR / "defaults.json"
"""``{"<density>": "<folder under policies/>", ...}``: the shipped policy trained for each
density (``--policy default`` takes the one of the nearest density)."""


def default_policies() -> dict[float, Path]:
    """Density (veh/h/lane) -> shipped checkpoint folder, from :data:`DEFAULTS_FILE` (the
    default density -> :data:`DEFAULT_POLICY_DIR` where the file is missing)."""
    if not DEFAULTS_FILE.is_file():
        return {DEFAULT_DENSITY_VEH_H_LANE: DEFAULT_POLICY_DIR}
    try:
        table = json.loads(DEFAULTS_FILE.read_text())
        return {float(density): POLICIES_DIR / str(folder) for density, folder in table.items()}
    except (ValueError, AttributeError) as exc:
        raise ValueError(f"{DEFAULTS_FILE}: not a table of density -> folder ({exc})") from None


def default_policy_dir(density: float | None = None) -> Path:
    """The shipped policy trained for the density nearest ``density`` (ties: the lower
    density); ``None``: the one of the default density, or the nearest to it."""
    table = default_policies()
    wanted = DEFAULT_DENSITY_VEH_H_LANE if density is None else float(density)
    nearest = min(table, key=lambda d: (abs(d - wanted), d))
    return table[nearest]


def resolve_policy(name: str, density: float | None = None) -> str:
    """``default`` -> the folder of the shipped checkpoint trained for the density nearest
    ``density`` (:func:`default_policy_dir`); other names unchanged."""
    if name != "default":
        return name
    folder = default_policy_dir(density)
    if not (folder / "meta.json").exists():
        raise ValueError(f"the default policy is not shipped here ({folder} missing)")
    return str(folder)


class AgentPolicy(Protocol):
    """What the evaluation loop and the CAV node need of a policy."""

    name: str
    cav_driver: str
    """``policy`` if the actions drive the vehicles, ``sumo`` if SUMO drives them."""
    scenario_overrides: ClassVar[dict[str, object]]
    """Config fields the policy fixes (applied by :func:`sim_bridge.config.configure_env`);
    empty for most."""

    def reset(self, episode_seed: int) -> None:
        """Called at the start of every episode."""

    def act(self, obs: np.ndarray, mask: np.ndarray, vehicle_id: str | None) -> int:
        """One action index, available in ``mask``."""

    def preferred(self, mask: np.ndarray) -> int | None:
        """The action the last decision would have taken under another ``mask`` (``None``: the
        policy has no preference)."""


class KeepPolicy:
    """No-op where available, else the available action closest to zero acceleration: the
    bridge's safe fallback (:func:`cav_core.fallback.fallback_action`) as a policy."""

    name = "keep"
    cav_driver = "policy"
    scenario_overrides: ClassVar[dict[str, object]] = {}

    def __init__(self, slot: int = 0) -> None:
        self.slot = slot

    def reset(self, episode_seed: int) -> None:
        del episode_seed

    def act(self, obs: np.ndarray, mask: np.ndarray, vehicle_id: str | None) -> int:
        return fallback_action(mask)

    def preferred(self, mask: np.ndarray) -> int | None:
        """What the rule would have chosen under ``mask`` (the paper's mask, without the shield):
        the rule is a function of the mask alone."""
        return self.act(np.zeros(0), mask, None)


class AcceleratePolicy(KeepPolicy):
    """The available action with the highest acceleration."""

    name = "accelerate"

    def act(self, obs: np.ndarray, mask: np.ndarray, vehicle_id: str | None) -> int:
        return strongest_action(mask)


class SumoPolicy(KeepPolicy):
    """SUMO drives the slot vehicles; the agent's only action is the no-op."""

    name = "sumo"
    cav_driver = "sumo"


class SignalPolicy(SumoPolicy):
    """SUMO drives the slot vehicles through a traffic light running its actuated programme."""

    name = "signal"
    scenario_overrides: ClassVar[dict[str, object]] = {"junction_type": "traffic_light"}


class OverpassSumoPolicy(SumoPolicy):
    """SUMO drives the slot vehicles through a junction where crossing ones do not interact: the
    human-driven counterpart of :class:`OverpassPolicy`."""

    name = "overpass-sumo"
    scenario_overrides: ClassVar[dict[str, object]] = {"junction_type": "overpass"}


class OverpassPolicy(AcceleratePolicy):
    """The limit: the ``accelerate`` rule drives the slot vehicles through a junction where
    crossing ones do not interact (``junction_type`` ``overpass``).

    With no conflicting movements the road side holds nobody, so the strongest action the mask
    allows (the leader rules, the junction's speed limits) is as fast as a CAV can go: no
    junction control, however clever, can let the same traffic through faster. The same rule as
    ``accelerate`` (its choices and preferences), only the junction differs."""

    name = "overpass"
    scenario_overrides: ClassVar[dict[str, object]] = {"junction_type": "overpass"}


class RandomPolicy:
    """Uniform over available actions."""

    name = "random"
    cav_driver = "policy"
    scenario_overrides: ClassVar[dict[str, object]] = {}

    def __init__(self, slot: int = 0) -> None:
        self.slot = slot
        self._rng = np.random.default_rng([0, slot])

    def reset(self, episode_seed: int) -> None:
        self._rng = np.random.default_rng([episode_seed, self.slot])

    def act(self, obs: np.ndarray, mask: np.ndarray, vehicle_id: str | None) -> int:
        if vehicle_id is None:
            return NOOP_ACTION
        return uniform_action(mask, self._rng)

    def preferred(self, mask: np.ndarray) -> int | None:
        """A uniform draw has no preferred action: ``None`` (not counted as an intervention)."""
        del mask
        return None


def _check_exploration(epsilon: float, sample: bool) -> None:
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon={epsilon} must be in [0, 1]")
    if sample and epsilon > 0.0:
        raise ValueError(f"sample and epsilon={epsilon} are two ways to explore: use one")


class NetworkPolicy:
    """The shared agent network for one slot: greedy, epsilon-greedy for exploration data, or
    (``sample``) a draw from the masked softmax of its outputs, a policy-gradient actor's own
    stochastic policy (:func:`~cav_nodes.agent_net.sample_masked`).

    Keeps the GRU hidden state and the previous action of the vehicle it drives and resets both
    when the vehicle in the slot changes (or the slot empties).
    """

    cav_driver = "policy"
    scenario_overrides: ClassVar[dict[str, object]] = {}

    def __init__(
        self, network: AgentNetwork, slot: int, epsilon: float = 0.0, name: str = "network",
        sample: bool = False,
    ) -> None:
        _check_exploration(epsilon, sample)
        self.network = network.eval()
        self.slot = slot
        self.epsilon = epsilon
        self.sample = sample
        self.name = name
        self._rng = np.random.default_rng([0, slot])
        self._vehicle: str | None = None
        self._hidden = network.initial_hidden()
        self._last_action = -1

    def reset(self, episode_seed: int) -> None:
        self._rng = np.random.default_rng([episode_seed, self.slot])
        self._vehicle = None
        self._forget()

    def _forget(self) -> None:
        self._hidden = self.network.initial_hidden()
        self._last_action = -1
        self._last_q: np.ndarray | None = None

    @torch.no_grad()
    def act(self, obs: np.ndarray, mask: np.ndarray, vehicle_id: str | None) -> int:
        if vehicle_id != self._vehicle:
            self._vehicle = vehicle_id
            self._forget()
        if vehicle_id is None:
            return NOOP_ACTION
        inputs = build_inputs(
            torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0),
            torch.tensor([self._last_action]),
            torch.tensor([self.slot]),
            self.network.config,
        )
        q_values, self._hidden = self.network(inputs, self._hidden)
        self._last_q = q_values[0].numpy()
        if self.sample:
            self._last_action = sample_masked(self._last_q, mask, self._rng)
            return self._last_action
        greedy = int(masked_greedy(q_values, torch.as_tensor(mask).unsqueeze(0))[0])
        explore = self.epsilon > 0.0 and self._rng.random() < self.epsilon
        action = uniform_action(mask, self._rng) if explore else greedy
        self._last_action = action
        return action

    def preferred(self, mask: np.ndarray) -> int | None:
        """The greedy action of the last decision's Q-values under ``mask`` (the paper's mask,
        without the shield): what the network wanted before the road side narrowed its choice.
        ``None`` when the last decision had no vehicle."""
        if self._vehicle is None or self._last_q is None:
            return None
        return int(np.where(np.asarray(mask) != 0, self._last_q, -np.inf).argmax())


def load_checkpoint_network(folder: Path, spec: CavSpec | None) -> AgentNetwork:
    """The agent network of a checkpoint folder, checked against ``spec``."""
    return load_checkpoint(folder, spec=spec).agent


_NAMED_POLICIES: dict[str, type[KeepPolicy] | type[RandomPolicy] | type[RulePolicy]] = {
    "sumo": SumoPolicy,
    "signal": SignalPolicy,
    "overpass-sumo": OverpassSumoPolicy,
    "overpass": OverpassPolicy,
    "random": RandomPolicy,
    "keep": KeepPolicy,
    "accelerate": AcceleratePolicy,
    **RULES,
}


@dataclass(frozen=True)
class PolicyNeeds:
    """What a policy needs of the environment, known without building it: what
    :func:`sim_bridge.config.configure_env` applies."""

    name: str
    cav_driver: str
    scenario_overrides: dict[str, object]


def policy_needs(name: str) -> PolicyNeeds:
    """The driver and config values policy ``name`` runs with: a named policy's class values; a
    checkpoint's observation mode (``obs``) from the spec it was trained with (``paper`` for one
    without a spec), so ``--policy <checkpoint>`` needs no ``--set obs=...``. Reads metadata
    only; ``ValueError`` (a ``CheckpointError``) for an unknown name or unreadable metadata."""
    kind = policy_class(name)
    folder = Path(resolve_policy(name))
    overrides = dict(kind.scenario_overrides)
    if folder.is_dir():
        spec = read_checkpoint_spec(folder)
        overrides["obs"] = spec.obs_mode if spec is not None else "paper"
    return PolicyNeeds(name, kind.cav_driver, overrides)


def policy_class(
    name: str,
) -> type[KeepPolicy] | type[RandomPolicy] | type[RulePolicy] | type[NetworkPolicy]:
    """The class :func:`make_agent_policy` builds for ``name``, without building it (nothing is
    loaded): its ``cav_driver`` and ``scenario_overrides`` are what the environment needs.
    ``ValueError`` for an unknown name."""
    name = resolve_policy(name)
    if name in _NAMED_POLICIES:
        return _NAMED_POLICIES[name]
    if name == "untrained" or Path(name).is_dir():
        return NetworkPolicy
    raise ValueError(
        f"unknown policy {name!r}: expected one of {POLICIES} or a checkpoint folder"
    )


def make_agent_policy(
    name: str,
    slot: int,
    epsilon: float = 0.0,
    network_seed: int = 0,
    spec: CavSpec | None = None,
    loaded: AgentNetwork | None = None,
    sample: bool = False,
) -> AgentPolicy:
    """Build the policy ``name`` for slot ``slot``; a checkpoint is checked against ``spec`` (the
    scenario's) and refused, naming the fields, if it was trained for another. ``loaded``: the
    checkpoint's network, already loaded (a team shares one). ``sample``: a network policy draws
    from the masked softmax of its outputs instead of taking the argmax (a PPO actor's
    stochastic policy); refused for the named rules."""
    name = resolve_policy(name)
    if sample and name in _NAMED_POLICIES:
        raise ValueError(f"sample applies to network policies, not to {name!r}")
    if name in RULES:
        return RULES[name](slot, spec)
    if name in _NAMED_POLICIES:
        return _NAMED_POLICIES[name](slot)
    if name == "untrained":  # sized for the spec's observation layout (paper: the default)
        config = AgentNetConfig(obs_dim=spec.obs_dim) if spec is not None else None
        return NetworkPolicy(
            untrained_network(network_seed, config), slot, epsilon,
            name=f"untrained-seed{network_seed}", sample=sample,
        )
    if Path(name).is_dir():
        network = loaded if loaded is not None else load_checkpoint_network(Path(name), spec)
        return NetworkPolicy(network, slot, epsilon, name=f"checkpoint:{name}", sample=sample)
    raise ValueError(
        f"unknown policy {name!r}: expected one of {POLICIES} or a checkpoint folder"
    )


class TeamPolicy:
    """One :class:`AgentPolicy` per slot, driven together by the in-process evaluation."""

    def __init__(self, agents: Sequence[AgentPolicy]) -> None:
        self.agents = list(agents)
        self.name = self.agents[0].name
        self.cav_driver = self.agents[0].cav_driver
        self.scenario_overrides: dict[str, object] = dict(self.agents[0].scenario_overrides)
        """Config fields the team's policy fixes (see :func:`sim_bridge.config.configure_env`)."""
        for agent in self.agents[1:]:
            if (agent.cav_driver, agent.scenario_overrides) != (
                self.cav_driver, self.scenario_overrides
            ):
                raise ValueError(
                    f"a team drives one way: {agent.name} needs cav_driver={agent.cav_driver} "
                    f"and {agent.scenario_overrides}, {self.name} {self.cav_driver} and "
                    f"{self.scenario_overrides}"
                )

    @classmethod
    def build(
        cls,
        name: str,
        n_agents: int = N_SLOTS,
        epsilon: float = 0.0,
        network_seed: int = 0,
        spec: CavSpec | None = None,
        sample: bool = False,
    ) -> TeamPolicy:
        """One policy ``name`` per slot; a checkpoint is loaded once and checked against
        ``spec``."""
        folder = Path(resolve_policy(name))
        loaded = load_checkpoint_network(folder, spec) if folder.is_dir() else None
        return cls([make_agent_policy(name, s, epsilon, network_seed, spec, loaded, sample)
                    for s in range(n_agents)])

    def reset(self, episode_seed: int) -> None:
        for agent in self.agents:
            agent.reset(episode_seed)

    def act(
        self,
        observations: Sequence[np.ndarray],
        masks: Sequence[np.ndarray],
        vehicle_ids: Sequence[str | None],
    ) -> list[int]:
        return [
            agent.act(o, m, v)
            for agent, o, m, v in zip(self.agents, observations, masks, vehicle_ids, strict=True)
        ]

    def preferred(self, masks: np.ndarray) -> list[int | None]:
        """Each agent's preferred action of its last decision under ``masks`` (``None``: no
        preference, e.g. ``random``); compared with what it took, it counts the shield's
        interventions."""
        return [agent.preferred(m) for agent, m in zip(self.agents, masks, strict=True)]


class NetworkTeam:
    """All slots' network policies in one batched NumPy forward per step (training collection).

    Behaves like ``TeamPolicy([NetworkPolicy(network, s, epsilon) ...])`` (per-slot hidden
    states reset on vehicle change, per-slot random streams seeded ``(episode_seed, slot)``,
    empty slots take the no-op without drawing), but runs the network once for the 8 agents, in
    float32 NumPy with the weights the network holds at :meth:`reset`: the same GRU equations as
    ``torch.nn.GRUCell`` (gates r, z, n), about 20 small array operations per step where the torch
    forward of 8 agents costs several times more in per-call overhead. Greedy choices can differ
    from the torch forward only by float rounding; the CAV nodes and the evaluations use
    :class:`NetworkPolicy`.
    """

    cav_driver = "policy"
    scenario_overrides: ClassVar[dict[str, object]] = {}

    def __init__(
        self, network: AgentNetwork, n_agents: int = N_SLOTS, epsilon: float = 0.0,
        sample: bool = False,
    ) -> None:
        _check_exploration(epsilon, sample)
        self.network = network.eval()
        self.n = n_agents
        self.epsilon = epsilon
        self.sample = sample
        self.name = "network-team"
        self.reset(0)

    def _read_weights(self) -> None:
        """The network's current weights as float32 arrays, transposed for ``x @ W``."""
        weights = {k: v.detach().cpu().numpy().astype(np.float32)
                   for k, v in self.network.state_dict().items()}
        c = self.network.config
        self._w_in = weights["fc_in.weight"].T.copy()  # (input_dim, H)
        self._b_in = weights["fc_in.bias"]  # (H,)
        self._w_ih = weights["gru.weight_ih"].T.copy()  # (H, 3H): gates r | z | n
        self._b_ih = weights["gru.bias_ih"]
        self._w_hh = weights["gru.weight_hh"].T.copy()  # (H, 3H)
        self._b_hh = weights["gru.bias_hh"]
        self._w_out = weights["fc_out.weight"].T.copy()  # (H, A)
        self._b_out = weights["fc_out.bias"]
        self._hidden_dim = c.hidden_dim
        self._obs_dim = c.obs_dim
        # The input layout of build_inputs: obs | one-hot previous action | one-hot slot.
        self._inputs = np.zeros((self.n, c.input_dim), dtype=np.float32)
        self._inputs[np.arange(self.n), c.obs_dim + c.n_actions + np.arange(self.n)] = 1.0

    def reset(self, episode_seed: int) -> None:
        self._read_weights()
        self._rngs = [np.random.default_rng([episode_seed, s]) for s in range(self.n)]
        self._vehicles: list[str | None] = [None] * self.n
        self._hidden = np.zeros((self.n, self._hidden_dim), dtype=np.float32)  # (n, H)
        self._last = np.full(self.n, -1, dtype=np.int64)
        self._last_q = np.zeros((self.n, self.network.config.n_actions), dtype=np.float32)

    def q_values(self, observations: np.ndarray, changed: np.ndarray) -> np.ndarray:
        """One forward of the ``n`` agents: ``observations`` ``(n, obs_dim)``, ``changed`` ``(n,)``
        bool (a new vehicle: zero hidden state, no previous action) -> Q-values ``(n, A)``; the
        hidden states advance. (The r and z gates share one exponential: elementwise, so the
        same numbers as two.)"""
        if changed.any():
            self._hidden[changed] = 0.0
            self._last[changed] = -1
        inputs = self._inputs
        o = self._obs_dim
        h = self._hidden_dim
        inputs[:, o:o + self._w_out.shape[1]] = 0.0
        inputs[:, :o] = observations
        has_last = self._last >= 0
        inputs[has_last, o + self._last[has_last]] = 1.0
        x = np.maximum(inputs @ self._w_in + self._b_in, 0.0)  # (n, H)
        gi = x @ self._w_ih + self._b_ih  # (n, 3H)
        gh = self._hidden @ self._w_hh + self._b_hh  # (n, 3H)
        rz = 1.0 / (1.0 + np.exp(-(gi[:, :2 * h] + gh[:, :2 * h])))  # (n, 2H): r | z
        r, z = rz[:, :h], rz[:, h:]
        candidate = np.tanh(gi[:, 2 * h:] + r * gh[:, 2 * h:])
        self._hidden = (1.0 - z) * candidate + z * self._hidden
        return self._hidden @ self._w_out + self._b_out  # (n, A)

    def act(
        self,
        observations: Sequence[np.ndarray],
        masks: Sequence[np.ndarray],
        vehicle_ids: Sequence[str | None],
    ) -> list[int]:
        changed = np.array([v != old for v, old in zip(vehicle_ids, self._vehicles, strict=True)],
                           dtype=bool)
        self._vehicles = list(vehicle_ids)
        q = self._last_q = self.q_values(np.asarray(observations, dtype=np.float32), changed)
        mask = np.asarray(masks)
        greedy = np.where(mask != 0, q, -np.inf).argmax(axis=1).tolist()
        actions: list[int] = []
        last: list[int] = []
        epsilon, sample, rngs = self.epsilon, self.sample, self._rngs
        for slot, vid in enumerate(vehicle_ids):
            if vid is None:
                actions.append(NOOP_ACTION)
                last.append(-1)
                continue
            rng = rngs[slot]
            if sample:
                action = sample_masked(q[slot], mask[slot], rng)
            elif epsilon > 0.0 and rng.random() < epsilon:
                action = uniform_action(mask[slot], rng)
            else:
                action = greedy[slot]
            actions.append(action)
            last.append(action)
        self._last = np.array(last, dtype=np.int64)
        return actions

    def preferred(self, masks: np.ndarray) -> list[int | None]:
        """Greedy actions of the last decision's Q-values under ``masks`` (``None`` for empty
        slots), as :meth:`TeamPolicy.preferred`."""
        greedy = np.where(np.asarray(masks) != 0, self._last_q, -np.inf).argmax(axis=1)
        return [int(a) if v is not None else None for a, v in zip(greedy, self._vehicles,
                                                                   strict=True)]
