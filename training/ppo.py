"""The policy-gradient learner: PPO with the shared GRU agent network as the actor.

Methods (the recipes are in :mod:`training.registry`), over the same code, which reads the
critic's kind from :attr:`PPOConfig.critic`, never from the method's name:

- ``mappo``: the critic is centralised: ``V(s_t)`` of the global state (the concatenated
  observations, as the QMIX mixer sees it), one value per step for the team reward;
- ``ippo``: the critic is decentralised: ``V_i(o_t^i, i)`` of each agent's own observation and
  slot id, one value per agent. This is what the paper's "single-agent" PPO most likely was with
  8 vehicles and parameter sharing (see ``../shared/DESIGN.md``).

The actor is :class:`cav_nodes.agent_net.AgentNetwork`: its 7 outputs are the action logits, with
unavailable actions masked to ``-inf`` before the softmax, so the CAV nodes run a PPO checkpoint
exactly as a QMIX one (greedy: the argmax of the masked logits; or sampling from the masked
softmax). Recipe, with the paper's PPO table where it gives a value:

=======================  =====================  =============================================
parameter                value                  source
=======================  =====================  =============================================
discount ``gamma``       0.99                   paper
GAE ``lambda``           0.95                   paper
clip range               0.2                    paper (policy ratio), ours for the value clip
epochs per rollout       4                      paper
minibatch                8 episodes             paper's "8", read as episodes: the recurrent
                                                actor learns from whole episodes
learning rate            3e-4, linear to 0      paper (over the run's rollouts)
critic                   2 x 128, tanh          paper's hidden layers and units
initialisation           orthogonal             paper (gain sqrt 2; the actor's output layer
                                                0.01 so the first policy is near uniform; the
                                                critic's output 1)
optimiser                Adam (eps 1e-5)        paper (eps: ours)
rollout                  16 episodes            ours (the paper's n_steps is not given)
entropy bonus            0.01                   ours
value loss weight        0.5                    ours
gradient clip            10 (global norm)       ours
value normalisation      running mean / std     ours (returns here reach hundreds)
advantages               normalised per rollout ours
=======================  =====================  =============================================

Which entries train what: the policy loss and the entropy are averaged over the *decisions*:
real transitions (``filled``) of agents with more than one available action; an agent with one
choice (an empty slot, a vehicle SUMO drives) has a log-probability of 0 whatever the weights,
so it carries no gradient and is left out of the averages. The value loss is averaged over the
real transitions (``mappo``) or real agent-transitions (``ippo``).

On policy: the trainer (:mod:`training.on_policy`) collects a rollout with the current weights,
then updates; ``filled`` marks exactly the real transitions (sim episodes never run on the
fallback), and recorded bags are not a source.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import nn

from cav_nodes.agent_net import AgentNetConfig, AgentNetwork
from msgs_schema.episode import Episode
from training.learner import UnrollInputs, init_gru
from training.recurrence import Workspace, unroll_agent
from training.replay import Batch, collate

CRITICS = ("central", "local")


@dataclass(frozen=True)
class PPOConfig:
    """The recipe of the module docstring; every field can be overridden."""

    variant: str = "mappo"
    """The method's name (recorded with the run and the checkpoint)."""
    critic: str = "central"
    """central (``V(s_t)`` of the global state: MAPPO) or local (``V_i(o_t^i, i)``: IPPO)."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_clip: float = 0.2
    """Clip of the value update around the rollout's values (in normalised units); 0: none."""
    epochs: int = 4
    minibatch_episodes: int = 8
    rollout_episodes: int = 16
    lr: float = 3e-4
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over ``total_rollouts`` (the paper's 3e-4 -> 0)."""
    total_rollouts: int = 1
    """Rollouts in the run's budget (the trainer sets it from ``--steps``)."""
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    grad_clip: float = 10.0
    critic_hidden: int = 128
    critic_layers: int = 2
    normalise_advantages: bool = True
    value_norm: bool = True

    def __post_init__(self) -> None:
        if self.critic not in CRITICS:
            raise ValueError(f"critic={self.critic!r} must be one of {CRITICS}")
        positive = {"epochs": self.epochs, "minibatch_episodes": self.minibatch_episodes,
                    "rollout_episodes": self.rollout_episodes, "total_rollouts":
                    self.total_rollouts, "critic_hidden": self.critic_hidden,
                    "critic_layers": self.critic_layers}
        bad = [f"{k}={v}" for k, v in positive.items() if v < 1]
        if not (self.lr > 0.0 and 0.0 < self.clip < 1.0 and self.value_clip >= 0.0):
            bad.append(f"lr={self.lr}, clip={self.clip}, value_clip={self.value_clip}")
        if not (0.0 <= self.gamma <= 1.0 and 0.0 <= self.gae_lambda <= 1.0):
            bad.append(f"gamma={self.gamma}, gae_lambda={self.gae_lambda}")
        if bad:
            raise ValueError(f"PPO config out of range: {'; '.join(bad)}")

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


# ---------------------------------------------------------------------- pure pieces
def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    terminated: torch.Tensor,
    filled: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and value targets of padded episodes.

    Args:
        rewards: ``(R, T)`` reward of each transition.
        values: ``(R, T+1)`` value of each state; ``values[:, L]`` is the state after an
            episode's last real transition ``L-1``, bootstrapped from when the episode was cut
            by the step limit (truncation).
        terminated: ``(R, T)`` 1 at a transition that ended the episode for good (no bootstrap).
        filled: ``(R, T)`` 1 for real transitions, 0 for padding (real ones come first).
        gamma, lam: discount and GAE lambda.

    Returns:
        ``(advantages, returns)``, both ``(R, T)``, 0 on padding::

            delta_t = r_t + gamma * (1 - term_t) * V_{t+1} - V_t
            A_t     = delta_t + gamma * lam * (1 - term_t) * A_{t+1}   (A_L = 0)
            G_t     = A_t + V_t
    """
    if not rewards.shape == terminated.shape == filled.shape or rewards.ndim != 2:
        raise ValueError(f"rewards, terminated and filled must be one (R, T) shape, got "
                         f"{tuple(rewards.shape)}, {tuple(terminated.shape)}, "
                         f"{tuple(filled.shape)}")
    if values.shape != (rewards.shape[0], rewards.shape[1] + 1):
        raise ValueError(f"values must be (R, T+1) = {(rewards.shape[0], rewards.shape[1] + 1)},"
                         f" got {tuple(values.shape)}")
    runs, horizon = rewards.shape
    advantages = torch.zeros_like(rewards)
    following = torch.zeros(runs, dtype=rewards.dtype, device=rewards.device)  # A_{t+1}
    for t in reversed(range(horizon)):
        alive = 1.0 - terminated[:, t]
        delta = rewards[:, t] + gamma * alive * values[:, t + 1] - values[:, t]
        advantage = (delta + gamma * lam * alive * following) * filled[:, t]
        advantages[:, t] = advantage
        following = advantage
    returns = (advantages + values[:, :-1]) * filled
    return advantages, returns


def masked_log_probs(logits: torch.Tensor, avail: torch.Tensor) -> torch.Tensor:
    """Log-probabilities of the masked softmax: ``logits`` ``(..., A)``, ``avail`` ``(..., A)``
    (1: available) -> ``(..., A)``, ``-inf`` where unavailable."""
    return logits.masked_fill(avail == 0, float("-inf")).log_softmax(dim=-1)


def masked_entropy(log_probs: torch.Tensor) -> torch.Tensor:
    """Entropy of each masked distribution, ``(..., A)`` -> ``(...)`` (unavailable actions
    contribute 0, not ``0 * -inf``)."""
    finite = torch.isfinite(log_probs)
    safe = torch.where(finite, log_probs, torch.zeros_like(log_probs))
    return -(safe.exp() * safe).sum(dim=-1)


def clipped_policy_loss(
    log_probs: torch.Tensor,
    old_log_probs: torch.Tensor,
    advantages: torch.Tensor,
    weights: torch.Tensor,
    clip: float,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """PPO's clipped surrogate, negated and averaged over ``weights``: all four tensors of one
    shape (the taken actions' log-probabilities now and at collection, their advantages, 1 for a
    decision). Returns the loss, ``approx_kl`` (the non-negative estimator
    ``mean((ratio - 1) - log ratio)`` of KL(old || new)) and ``clip_fraction``."""
    log_ratio = log_probs - old_log_probs
    ratio = torch.exp(log_ratio)
    unclipped = ratio * advantages
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantages
    total = weights.sum().clamp(min=1.0)
    loss = -(torch.minimum(unclipped, clipped) * weights).sum() / total
    with torch.no_grad():
        approx_kl = (((ratio - 1.0) - log_ratio) * weights).sum() / total
        clip_fraction = (((ratio - 1.0).abs() > clip).float() * weights).sum() / total
    return loss, {"approx_kl": approx_kl, "clip_fraction": clip_fraction}


def clipped_value_loss(
    values: torch.Tensor,
    old_values: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor,
    clip: float,
) -> torch.Tensor:
    """``0.5 * max((V - G)^2, (V_clip - G)^2)`` averaged over ``weights``, with
    ``V_clip = V_old + clamp(V - V_old, -clip, clip)``; ``clip`` 0: the plain squared error."""
    error = (values - targets) ** 2
    if clip > 0.0:
        clipped = old_values + (values - old_values).clamp(-clip, clip)
        error = torch.maximum(error, (clipped - targets) ** 2)
    return 0.5 * (error * weights).sum() / weights.sum().clamp(min=1.0)


# ---------------------------------------------------------------------- networks
class ValueNorm(nn.Module):
    """Running mean and variance of the value targets (buffers: saved with the critic).

    The critic predicts normalised values; :meth:`denormalise` gives returns' units. The
    statistics are the exact mean and (population) variance of every target seen so far."""

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("var", torch.ones((), dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, targets: torch.Tensor) -> None:
        """Fold ``targets`` (any shape, the real entries only) into the statistics."""
        x = targets.detach().double().reshape(-1)
        if x.numel() == 0:
            return
        n, mean, var = x.numel(), x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / total
        self.mean.copy_(self.mean + delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.double() - self.mean) / self._std()).to(x.dtype)

    def denormalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x.double() * self._std() + self.mean).to(x.dtype)

    def _std(self) -> torch.Tensor:
        return self.var.clamp(min=1e-8).sqrt()


def _mlp(inputs: int, hidden: int, layers: int) -> nn.Sequential:
    parts: list[nn.Module] = []
    width = inputs
    for _ in range(layers):
        parts += [nn.Linear(width, hidden), nn.Tanh()]
        width = hidden
    parts.append(nn.Linear(width, 1))
    return nn.Sequential(*parts)


class Critic(nn.Module):
    """The value network: ``central`` (``mappo``): ``(..., state_dim) -> (...)``, one value of the
    global state; otherwise (``ippo``) ``(..., obs_dim + n_agents) -> (...)``, an agent's value of
    its observation and one-hot slot id. Outputs are in :attr:`norm`'s normalised units."""

    def __init__(self, config: PPOConfig, agent: AgentNetConfig) -> None:
        super().__init__()
        self.central = config.critic == "central"
        self.n_agents, self.obs_dim = agent.n_agents, agent.obs_dim
        inputs = agent.n_agents * agent.obs_dim if self.central else agent.obs_dim + agent.n_agents
        self.body = _mlp(inputs, config.critic_hidden, config.critic_layers)
        self.norm = ValueNorm()

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` ``(B, T+1, n, obs_dim)`` -> values ``(B, T+1)`` (central) or
        ``(B, T+1, n)``."""
        b, steps, n, o = obs.shape
        if self.central:
            return self.body(obs.reshape(b, steps, n * o)).squeeze(-1)
        ids = torch.eye(n, dtype=obs.dtype, device=obs.device).expand(b, steps, n, n)
        return self.body(torch.cat([obs, ids], dim=-1)).squeeze(-1)


def init_ppo(agent: AgentNetwork, critic: Critic) -> None:
    """Orthogonal initialisation (the paper's PPO): gain sqrt(2) for hidden layers, 0.01 for the
    actor's output (a near-uniform first policy), 1 for the critic's output; zero biases."""
    for module, last in ((agent, agent.fc_out), (critic, critic.body[-1])):
        for sub in module.modules():
            if isinstance(sub, nn.Linear):
                gain = (0.01 if module is agent else 1.0) if sub is last else math.sqrt(2.0)
                nn.init.orthogonal_(sub.weight, gain=gain)
                nn.init.zeros_(sub.bias)
            elif isinstance(sub, nn.GRUCell):
                init_gru(sub)


# ---------------------------------------------------------------------- the learner
@dataclass
class Rollout:
    """A collected rollout with everything the epochs reuse (shapes for ``B`` episodes padded to
    ``T`` transitions of ``n`` agents)."""

    batch: Batch
    old_log_probs: torch.Tensor
    """``(B, T, n)`` log-probability of each taken action under the collecting weights."""
    old_values: torch.Tensor
    """``(B, T)`` (mappo) or ``(B, T, n)`` (ippo): the critic's normalised values at collection."""
    advantages: torch.Tensor
    """``(B, T, n)``: the team advantage repeated per agent (mappo) or each agent's own."""
    targets: torch.Tensor
    """Normalised value targets, the shape of ``old_values``."""
    decisions: torch.Tensor
    """``(B, T, n)`` 1 where an agent with more than one available action decided."""
    value_weights: torch.Tensor
    """The shape of ``old_values``: 1 for real (agent-)transitions."""
    value_mean: float
    """Mean value estimate over the real (agent-)transitions at collection, returns' units."""


def _rows(batch: Batch, index: torch.Tensor) -> Batch:
    """The episodes ``index`` of ``batch`` (every field's first dimension)."""
    return Batch(**{f.name: getattr(batch, f.name)[index] for f in fields(Batch)})


class PPOLearner:
    """Actor (the shared agent network), critic and their optimiser.

    ``mixer`` is the critic under the name the trainer and checkpoints use for the learner's
    centralised half (``mixer.*`` tensors); the variant in the checkpoint's metadata says which.
    ``device`` is where the networks, the optimiser and the rollouts' tensors live
    (:mod:`training.device`): initialised on the CPU from ``seed``, then moved; the minibatch
    order is drawn on the CPU, so it is the same on every device.
    """

    def __init__(self, config: PPOConfig, agent_config: AgentNetConfig | None = None,
                 seed: int = 0, device: torch.device | str = "cpu") -> None:
        torch.manual_seed(seed)
        self.config = config
        self.device = torch.device(device)
        self.agent = AgentNetwork(agent_config)
        self.critic = Critic(config, self.agent.config)
        init_ppo(self.agent, self.critic)
        self.agent.to(self.device)
        self.critic.to(self.device)
        self.params = list(self.agent.parameters()) + list(self.critic.parameters())
        self.optimizer = torch.optim.Adam(self.params, lr=config.lr, eps=1e-5)
        total = config.total_rollouts
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda done: max(0.0, 1.0 - done / total) if config.anneal_lr else 1.0,
        )
        self._generator = torch.Generator().manual_seed(seed)
        self._workspace = Workspace()
        self.updates = 0
        """Gradient steps made (``epochs`` x minibatches per rollout)."""
        self.rollouts = 0

    @property
    def mixer(self) -> Critic:
        return self.critic

    def sync_targets(self) -> None:
        """No target networks (the trainer's warm start calls it for every learner)."""

    def state_dict(self) -> dict[str, Any]:
        """Everything an exact resume needs: actor, critic (with its value statistics), the
        optimiser's moments, the learning-rate schedule, the minibatch generator, the counts."""
        return {
            "agent": self.agent.state_dict(), "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "generator": self._generator.get_state(), "updates": self.updates,
            "rollouts": self.rollouts,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take a :meth:`state_dict` of a learner of the same recipe."""
        self.agent.load_state_dict(state["agent"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self._generator.set_state(state["generator"])
        self.updates = int(state["updates"])
        self.rollouts = int(state["rollouts"])

    # ---------------------------------------------------------------- forward passes
    def logits(self, batch: Batch) -> torch.Tensor:
        """The actor's logits of every state, ``(B, T+1, n, A)`` (the fused GRU unroll), on the
        learner's device."""
        inputs = UnrollInputs.of(batch.to(self.device), self.agent.config)
        steps, rows = inputs.keep.shape[:2]
        out = unroll_agent(self.agent, inputs.features, inputs.keep, self._workspace)
        return out.view(steps, inputs.batch, rows // inputs.batch, -1).transpose(0, 1)

    def taken_log_probs(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probabilities of the taken actions ``(B, T, n)`` and the entropies of the
        decisions' distributions ``(B, T, n)``."""
        log_probs = masked_log_probs(self.logits(batch)[:, :-1], batch.avail[:, :-1])
        taken = torch.gather(log_probs, 3, batch.actions.unsqueeze(-1)).squeeze(-1)
        return taken, masked_entropy(log_probs)

    @torch.no_grad()
    def greedy_actions(self, batch: Batch) -> torch.Tensor:
        """The argmax of the masked logits of every state, ``(B, T+1, n)``: the CAV nodes'
        greedy choice."""
        batch = batch.to(self.device)
        return self.logits(batch).masked_fill(batch.avail == 0, float("-inf")).argmax(dim=-1)

    # ---------------------------------------------------------------- one rollout
    @torch.no_grad()
    def prepare(self, episodes: list[Episode]) -> Rollout:
        """Collate ``episodes`` and compute what the epochs reuse: old log-probabilities, old
        values, GAE advantages and (normalised) targets; the value statistics take this
        rollout's returns first."""
        cfg = self.config
        batch = collate(episodes).to(self.device)
        old_log_probs, _ = self.taken_log_probs(batch)
        raw = self.critic(batch.obs)  # (B, T+1) or (B, T+1, n), normalised units
        values = self.critic.norm.denormalise(raw) if cfg.value_norm else raw
        filled = batch.filled
        b, t, n = batch.actions.shape
        if self.critic.central:
            advantages, returns = gae(batch.reward, values, batch.terminated, filled,
                                      cfg.gamma, cfg.gae_lambda)
            value_weights = filled
            team_advantages = advantages.unsqueeze(-1).expand(b, t, n)
        else:
            def per_agent(x: torch.Tensor) -> torch.Tensor:  # (B, T, n) -> (B*n, T)
                return x.permute(0, 2, 1).reshape(b * n, -1)

            def shared(x: torch.Tensor) -> torch.Tensor:  # (B, T) -> (B*n, T)
                return per_agent(x.unsqueeze(-1).expand(b, x.shape[1], n))

            advantages, returns = gae(shared(batch.reward), per_agent(values),
                                      shared(batch.terminated), shared(filled),
                                      cfg.gamma, cfg.gae_lambda)
            advantages = advantages.view(b, n, t).permute(0, 2, 1)
            returns = returns.view(b, n, t).permute(0, 2, 1)
            value_weights = filled.unsqueeze(-1).expand(b, t, n)
            team_advantages = advantages
        decisions = filled.unsqueeze(-1) * (batch.avail[:, :-1].sum(dim=-1) > 1).float()
        team_advantages = team_advantages.contiguous()
        if cfg.normalise_advantages:
            chosen = team_advantages[decisions > 0]
            if chosen.numel() > 1:
                team_advantages = (team_advantages - chosen.mean()) / (chosen.std() + 1e-8)
        if cfg.value_norm:
            self.critic.norm.update(returns[value_weights > 0])
            targets = self.critic.norm.normalise(returns)
        else:
            targets = returns
        value_weights = value_weights.contiguous()
        value_mean = float((values[:, :-1] * value_weights).sum()
                           / value_weights.sum().clamp(min=1.0))
        # Old values stay in the units they were predicted in; the targets use the statistics
        # updated with this rollout (as MAPPO's value normalisation does).
        return Rollout(batch, old_log_probs, raw[:, :-1], team_advantages * decisions, targets,
                       decisions, value_weights, value_mean)

    def losses(self, rollout: Rollout, index: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The total loss of the episodes ``index`` of ``rollout`` (all if ``None``) with its
        graph, and its parts."""
        cfg = self.config

        def pick(x: torch.Tensor) -> torch.Tensor:
            return x if index is None else x[index]

        batch = rollout.batch if index is None else _rows(rollout.batch, index)
        log_probs, entropy = self.taken_log_probs(batch)
        decisions = pick(rollout.decisions)
        policy_loss, info = clipped_policy_loss(log_probs, pick(rollout.old_log_probs),
                                                pick(rollout.advantages), decisions, cfg.clip)
        values = self.critic(batch.obs)[:, :-1]
        value_loss = clipped_value_loss(values, pick(rollout.old_values), pick(rollout.targets),
                                        pick(rollout.value_weights), cfg.value_clip)
        mean_entropy = (entropy * decisions).sum() / decisions.sum().clamp(min=1.0)
        total = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * mean_entropy
        return total, {"policy_loss": policy_loss, "value_loss": value_loss,
                       "entropy": mean_entropy, **info}

    def update(self, episodes: list[Episode]) -> dict[str, float]:
        """``epochs`` passes over the rollout ``episodes`` in shuffled minibatches of
        ``minibatch_episodes``, then one step of the learning-rate schedule. Returns the last
        epoch's mean of each loss part, ``loss`` (the total), ``lr`` and ``value_mean`` (the
        rollout's mean value estimate, returns' units)."""
        cfg = self.config
        rollout = self.prepare(episodes)
        count = rollout.batch.size
        sums: dict[str, float] = {}
        for _ in range(cfg.epochs):
            order = torch.randperm(count, generator=self._generator)
            sums = {}
            for start in range(0, count, cfg.minibatch_episodes):
                index = order[start:start + cfg.minibatch_episodes]
                loss, parts = self.losses(rollout, index)
                self.optimizer.zero_grad()
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
                self.optimizer.step()
                self.updates += 1
                for key, value in {"loss": loss, "grad_norm": grad_norm, **parts}.items():
                    sums[key] = sums.get(key, 0.0) + float(value.detach())
        minibatches = math.ceil(count / cfg.minibatch_episodes)
        stats = {key: total / minibatches for key, total in sums.items()}
        self.scheduler.step()
        self.rollouts += 1
        stats["value_mean"] = rollout.value_mean
        stats["lr"] = float(self.optimizer.param_groups[0]["lr"])
        return stats
