"""The value-decomposition learner: agent network (shared, from ``cav_nodes``) + mixer.

Methods (the recipes are in :mod:`training.registry`), all over the same code, which reads the
recipe's choices from :class:`LearnerConfig` fields (``mixer``, ``optimiser``, ``init``,
``target``), never from the method's name:

- ``qmix``: the paper's modified QMIX: Peng's Q(lambda) targets on ``Q_tot`` (lambda 0.4,
  gamma 0.99), per-step reward clipped to ``[-5, 10]``, Adam at 1e-4 whose rate is multiplied by
  0.991 every ``lr_decay_period`` updates (the table's "1e-4 -> 0" fixes the unit: the trainer
  sets the period so that 509 decays, 0.991^509 = 1 %, span the budget), Xavier-normal
  initialisation of linear layers and orthogonal initialisation of the GRU, target networks
  copied every 100 updates (the unit we chose for the table's "target update cycle 100");
- ``qmix-original``: one-step TD targets, RMSProp (lr 5e-4, alpha 0.99, eps 1e-5, as pymarl),
  PyTorch's default initialisation, no reward clipping;
- ``vdn``: the ``qmix`` recipe with a sum mixer;
- ``iql``: independent Q-learning: the ``qmix`` recipe, each agent regressed on the team reward
  with its own max (no mixer).

The loss is a mean squared TD error averaged over real transitions only (``filled``). The GRU is
unrolled over each episode and its hidden state zeroed where a new vehicle takes a slot (previous
action ``-1``), as the CAV node does.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import torch
from torch import nn

from cav_nodes.agent_net import AgentNetConfig, AgentNetwork, build_inputs
from training.device import synchronise
from training.mixers import QMixer, VDNMixer
from training.recurrence import Packing, Workspace, unroll_agent, unroll_pair
from training.replay import Batch
from training.targets import one_step_targets, q_lambda_targets

MIXERS = ("qmix", "vdn", "none")
OPTIMISERS = ("adam", "rmsprop")
INITS = ("paper", "torch")
TARGETS = ("q_lambda", "one_step")


@dataclass(frozen=True)
class LearnerConfig:
    """One value-decomposition recipe; the defaults are the paper's modified QMIX."""

    variant: str = "qmix"
    """The method's name (recorded with the run and the checkpoint; the code reads the fields
    below, not this)."""
    mixer: str = "qmix"
    """qmix (the monotonic hypernetwork mixer), vdn (a sum) or none (independent learners, each
    agent regressed on the team reward)."""
    optimiser: str = "adam"
    """adam, or rmsprop (alpha 0.99, eps 1e-5, as pymarl)."""
    init: str = "paper"
    """paper (Xavier-normal linear layers, orthogonal GRU, zero biases) or torch (PyTorch's
    defaults)."""
    target: str = "q_lambda"
    """q_lambda (Peng's Q(lambda) on Q_tot with ``td_lambda``) or one_step."""
    gamma: float = 0.99
    td_lambda: float = 0.4
    reward_clip: tuple[float, float] | None = (-5.0, 10.0)
    lr: float = 1e-4
    lr_decay: float = 0.991
    lr_decay_period: int = 100
    """Updates between two multiplications of the learning rate by ``lr_decay``."""
    target_update_period: int = 100
    """Updates between two copies of the online networks into the target networks (with
    ``target_tau`` 0). At one update per 2 episodes, 100 updates are pymarl's 200 episodes."""
    target_tau: float = 0.0
    """0: the target networks are copies, made every ``target_update_period`` updates; in
    (0, 1]: a soft update instead, after every update each target weight moves this fraction of
    the way to the online one (Polyak averaging)."""
    grad_clip: float = 10.0
    mixer_embed_dim: int = 32

    def __post_init__(self) -> None:
        for name, allowed in (("mixer", MIXERS), ("optimiser", OPTIMISERS), ("init", INITS),
                              ("target", TARGETS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} must be one of {allowed}")

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def init_gru(cell: nn.GRUCell) -> None:
    """Orthogonal input and recurrent weights, zero biases (the paper's GRU initialisation)."""
    nn.init.orthogonal_(cell.weight_ih)
    nn.init.orthogonal_(cell.weight_hh)
    nn.init.zeros_(cell.bias_ih)
    nn.init.zeros_(cell.bias_hh)


def init_weights(module: nn.Module) -> None:
    """The paper's initialisation: Xavier-normal linear layers, orthogonal GRU, zero biases."""
    for sub in module.modules():
        if isinstance(sub, nn.Linear):
            nn.init.xavier_normal_(sub.weight)
            nn.init.zeros_(sub.bias)
        elif isinstance(sub, nn.GRUCell):
            init_gru(sub)


@dataclass(frozen=True)
class UnrollInputs:
    """A batch's network inputs in time-major order, built once per update and shared by the
    online and the target unroll."""

    features: torch.Tensor
    """``(T+1, B*n, input_dim)``: observation | one-hot last action | one-hot slot id."""
    keep: torch.Tensor
    """``(T+1, B*n, 1)`` float: 0 where a new vehicle takes the slot (last action ``-1``)."""
    batch: int

    @classmethod
    def of(cls, batch: Batch, config: AgentNetConfig) -> UnrollInputs:
        """The inputs of :func:`~cav_nodes.agent_net.build_inputs`' layout (the same values),
        written straight into the time-major tensor: a copy of the observations, one scatter
        for the previous actions' one-hots and one diagonal fill for the slot ids (a third of
        the time of building rows and concatenating them)."""
        b, steps, n, obs_dim = batch.obs.shape
        if n > config.n_agents or obs_dim != config.obs_dim:
            raise ValueError(f"a batch of {n} slots x {obs_dim} observations does not fit "
                             f"the agent network's {config.n_agents} x {config.obs_dim}")
        features = torch.zeros(steps, b, n, config.input_dim, device=batch.obs.device)
        features[..., :obs_dim].copy_(batch.obs.transpose(0, 1))
        last = batch.last_actions.transpose(0, 1)  # (T+1, B, n)
        has_last = last >= 0
        actions = features[..., obs_dim : obs_dim + config.n_actions]
        actions.scatter_(3, last.clamp(min=0).unsqueeze(-1), has_last.unsqueeze(-1).float())
        features[..., obs_dim + config.n_actions :].diagonal(dim1=2, dim2=3).fill_(1.0)
        keep = has_last.float().reshape(steps, b * n, 1)
        return cls(features=features.view(steps, b * n, -1), keep=keep, batch=b)

    @cached_property
    def packing(self) -> Packing:
        """The fused unroll's packed layout of these inputs (:class:`Packing`), built on first
        use and shared by every unroll of them (online and target)."""
        return Packing.of(self.features, self.keep)

    def batch_major(self, qs: torch.Tensor) -> torch.Tensor:
        """A time-major unroll output ``(T+1, B*n, A)`` as ``(B, T+1, n, A)`` (a view)."""
        steps, rows = self.keep.shape[:2]
        return qs.view(steps, self.batch, rows // self.batch, -1).transpose(0, 1)


class Learner:
    """Online and target agent networks (and mixers) with their optimiser.

    ``fused`` picks the GRU unroll: the fused recurrence (:mod:`training.recurrence`, default)
    or the reference cell loop (:meth:`agent_qs_cell_loop`); both compute the same maths.
    ``device`` is where the networks, the optimiser and every update's tensors live
    (:mod:`training.device`); the weights are initialised on the CPU from ``seed`` first, so
    every device starts from the same numbers, and batches are moved there once per update.
    """

    def __init__(self, config: LearnerConfig, agent_config: AgentNetConfig | None = None,
                 seed: int = 0, fused: bool = True,
                 device: torch.device | str = "cpu") -> None:
        torch.manual_seed(seed)
        self.device = torch.device(device)
        self.config = config
        self.fused = fused
        self._workspace = Workspace()  # the fused unroll's buffers, reused across updates
        self.agent = AgentNetwork(agent_config)
        c = self.agent.config
        self.state_dim = c.n_agents * c.obs_dim
        if config.mixer == "qmix":
            self.mixer: nn.Module | None = QMixer(
                self.state_dim, c.n_agents, config.mixer_embed_dim
            )
        elif config.mixer == "vdn":
            self.mixer = VDNMixer()
        else:
            self.mixer = None
        if config.init == "paper":
            init_weights(self.agent)
            if self.mixer is not None:
                init_weights(self.mixer)
        self.agent.to(self.device)
        if self.mixer is not None:
            self.mixer.to(self.device)
        self.target_agent = copy.deepcopy(self.agent)
        self.target_mixer = copy.deepcopy(self.mixer)
        params = list(self.agent.parameters()) + (
            list(self.mixer.parameters()) if self.mixer is not None else []
        )
        self.params = params
        if config.optimiser == "rmsprop":
            self.optimizer: torch.optim.Optimizer = torch.optim.RMSprop(
                params, lr=config.lr, alpha=0.99, eps=1e-5
            )
        else:
            self.optimizer = torch.optim.Adam(params, lr=config.lr)
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=config.lr_decay_period, gamma=config.lr_decay
        )
        self.updates = 0

    # ---------------------------------------------------------------- forward passes
    def agent_qs(self, network: AgentNetwork, batch: Batch) -> torch.Tensor:
        """Q-values of every state, ``(B, T+1, n, n_actions)``, unrolling the GRU over time.

        Uses the fused unroll (:func:`training.recurrence.unroll_agent`) unless the learner was
        built with ``fused=False``, in which case it steps the cell (:meth:`agent_qs_cell_loop`).
        """
        batch = batch.to(self.device)
        if not self.fused:
            return self.agent_qs_cell_loop(network, batch)
        return self._fused_qs(network, UnrollInputs.of(batch, network.config))

    def _fused_qs(self, network: AgentNetwork, inputs: UnrollInputs) -> torch.Tensor:
        """The fused unroll on prepared inputs, ``(B, T+1, n, A)`` (a time-major view)."""
        qs = unroll_agent(network, inputs.features, inputs.keep, self._workspace,
                          inputs.packing)  # (T+1, B*n, A)
        return inputs.batch_major(qs)

    def _fused_pair(self, inputs: UnrollInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """The online agent's Q-values (with their graph) and the target agent's (without),
        each ``(B, T+1, n, A)``, from one fused unroll of both networks."""
        qs, target_qs = unroll_pair(self.agent, self.target_agent, inputs.features, inputs.keep,
                                    self._workspace, inputs.packing)
        assert target_qs is not None
        return inputs.batch_major(qs), inputs.batch_major(target_qs)

    def agent_qs_cell_loop(self, network: AgentNetwork, batch: Batch) -> torch.Tensor:
        """The reference unroll: the GRU cell stepped in a Python loop under autograd,
        ``(B, T+1, n, n_actions)``. Kept to test the fused path against (same maths)."""
        b, steps, n, _ = batch.obs.shape
        c = network.config
        ids = torch.arange(n, device=batch.obs.device).repeat(b * steps)
        last = batch.last_actions.reshape(-1)
        inputs = build_inputs(batch.obs.reshape(b * steps * n, -1), last, ids, c)
        # The layers before and after the recurrence run on all steps at once; only the GRU
        # cell is stepped (the same maths as AgentNetwork.forward, about twice as fast here).
        x = torch.relu(network.fc_in(inputs)).view(b, steps, n, -1)
        # Time-major pieces via unbind: its backward stacks the gradients once, where indexing
        # would allocate a full-size gradient per step.
        xs = x.transpose(0, 1).reshape(steps, b * n, -1).unbind(0)
        keep = (batch.last_actions >= 0).float().transpose(0, 1).reshape(steps, b * n, 1)
        hidden = network.initial_hidden(b * n)
        hiddens = []
        for t in range(steps):
            if t > 0:
                hidden = hidden * keep[t]  # a new vehicle starts from a zero hidden state
            hidden = network.gru(xs[t], hidden)
            hiddens.append(hidden)
        stacked = torch.stack(hiddens, dim=0).view(steps, b, n, -1).transpose(0, 1)
        return network.fc_out(stacked)

    def _mix(self, mixer: nn.Module | None, qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """``qs`` ``(B, T, n)`` -> ``(B, T)`` (or ``(B, T, n)`` for IQL)."""
        if mixer is None:
            return qs
        b, t, n = qs.shape
        return mixer(qs.reshape(b * t, n), states.reshape(b * t, -1)).view(b, t)

    # ---------------------------------------------------------------- one update
    def loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The TD loss of ``batch`` (a scalar with its graph) and the tensors the update
        reports: ``q_taken``, ``targets`` and the transition weights ``filled``, ``(B, T)``
        (``(B*n, T)`` for IQL), and the agent network's Q-values ``qs``, ``(B, T+1, n, A)``."""
        cfg = self.config
        batch = batch.to(self.device)
        if self.fused:  # both agents in one unroll: the target's values carry no graph
            qs, all_target_qs = self._fused_pair(UnrollInputs.of(batch, self.agent.config))
        else:
            qs = self.agent_qs_cell_loop(self.agent, batch)  # (B, T+1, n, A)
        chosen = torch.gather(qs[:, :-1], 3, batch.actions.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            if self.fused:
                target_qs = all_target_qs[:, 1:]
            else:
                target_qs = self.agent_qs_cell_loop(self.target_agent, batch)[:, 1:]
            target_qs = target_qs.masked_fill(batch.avail[:, 1:] == 0, float("-inf"))
            next_max = target_qs.max(dim=-1).values  # (B, T, n)
            next_values = self._mix(self.target_mixer, next_max, batch.state[:, 1:])
        q_taken = self._mix(self.mixer, chosen, batch.state[:, :-1])
        reward = batch.reward
        if cfg.reward_clip is not None:
            reward = reward.clamp(*cfg.reward_clip)
        filled = batch.filled
        if self.mixer is None:  # IQL: every agent on the team reward, one sequence per agent
            b, t, n = chosen.shape

            def per_agent(x: torch.Tensor) -> torch.Tensor:  # (B, T, n) -> (B * n, T)
                return x.permute(0, 2, 1).reshape(b * n, t)

            def shared(x: torch.Tensor) -> torch.Tensor:  # (B, T) -> (B * n, T)
                return per_agent(x.unsqueeze(-1).expand(b, t, n))

            reward_, term_, filled_ = shared(reward), shared(batch.terminated), shared(filled)
            next_values, q_taken = per_agent(next_values), per_agent(q_taken)
        else:
            reward_, term_, filled_ = reward, batch.terminated, filled
        if cfg.target == "one_step" or cfg.td_lambda == 0.0:
            targets = one_step_targets(reward_, term_, filled_, next_values, cfg.gamma)
        else:
            targets = q_lambda_targets(reward_, term_, filled_, next_values, cfg.gamma,
                                       cfg.td_lambda)
        error = (q_taken - targets.detach()) * filled_
        loss = (error**2).sum() / filled_.sum().clamp(min=1.0)
        return loss, {"q_taken": q_taken, "targets": targets, "filled": filled_, "qs": qs}

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step on ``batch`` (and the schedules: learning rate, target copies)."""
        cfg = self.config
        loss, parts = self.loss(batch)
        q_taken, targets, filled_ = parts["q_taken"], parts["targets"], parts["filled"]
        self.optimizer.zero_grad()
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.updates += 1
        if cfg.target_tau > 0.0:
            self.soft_update_targets(cfg.target_tau)
        elif self.updates % cfg.target_update_period == 0:
            self.sync_targets()
        mask = filled_ > 0
        return {
            "loss": float(loss.detach()),
            "grad_norm": float(grad_norm),
            "q_taken_mean": float(q_taken.detach()[mask].mean()) if mask.any() else 0.0,
            "target_mean": float(targets[mask].mean()) if mask.any() else 0.0,
            "lr": float(self.optimizer.param_groups[0]["lr"]),
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything an exact resume needs: the online and target networks, the optimiser's
        moments, the learning-rate schedule and the update count (tensors and plain values)."""
        return {
            "agent": self.agent.state_dict(),
            "mixer": self.mixer.state_dict() if self.mixer is not None else None,
            "target_agent": self.target_agent.state_dict(),
            "target_mixer": (self.target_mixer.state_dict()
                             if self.target_mixer is not None else None),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take a :meth:`state_dict` of a learner of the same recipe."""
        self.agent.load_state_dict(state["agent"])
        self.target_agent.load_state_dict(state["target_agent"])
        if self.mixer is not None and self.target_mixer is not None:
            self.mixer.load_state_dict(state["mixer"])
            self.target_mixer.load_state_dict(state["target_mixer"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.updates = int(state["updates"])

    def sync_targets(self) -> None:
        self.target_agent.load_state_dict(self.agent.state_dict())
        if self.mixer is not None:
            assert self.target_mixer is not None  # a copy of the mixer
            self.target_mixer.load_state_dict(self.mixer.state_dict())

    def soft_update_targets(self, tau: float) -> None:
        """Every target weight ``w_t <- w_t + tau (w - w_t)``, ``w`` the online one."""
        pairs: list[tuple[nn.Module, nn.Module]] = [(self.target_agent, self.agent)]
        if self.mixer is not None:
            assert self.target_mixer is not None
            pairs.append((self.target_mixer, self.mixer))
        with torch.no_grad():
            for target, online in pairs:
                for t, w in zip(target.parameters(), online.parameters(), strict=True):
                    t.lerp_(w, tau)


def schedule_after(config: LearnerConfig, updates: int) -> dict[str, float | int | None]:
    """What the recipe's schedules have done after ``updates`` updates: the learning rate then
    (``lr_end``), the target networks' hard copies (``target_copies``; 0 with a soft update) and
    the soft update's ``target_tau``. The trainer records it in ``config.json``: planned for the
    budget when a run starts, and as done when it ends."""
    decays = updates // config.lr_decay_period
    soft = config.target_tau > 0.0
    return {
        "updates": updates,
        "lr_start": config.lr,
        "lr_end": config.lr * config.lr_decay**decays,
        "lr_decays": decays if config.lr_decay < 1.0 else 0,
        "target_copies": 0 if soft else updates // config.target_update_period,
        "target_tau": config.target_tau if soft else None,
    }


def time_updates(batch: Batch, updates: int = 3,
                 device: torch.device | str = "cpu") -> dict[str, float]:
    """Updates/s of the fused unroll and of the reference cell loop on the same ``batch``.

    Two ``qmix`` learners from one seed on ``device``, one per path, each warmed up by one
    update, then ``updates`` updates each, alternating fused and reference so that a machine
    whose speed drifts slows both alike (each timing waits for the device's queued work). Runs
    on one thread, as the trainer's learner does (the previous thread count is restored).
    Returns ``fused_updates_per_s``, ``reference_updates_per_s``,
    ``speedup`` (fused over reference) and the mean seconds per update of each path
    (``fused_s``, ``reference_s``).
    """
    if updates < 1:
        raise ValueError(f"updates must be at least 1, got {updates}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        learners = {"fused": Learner(LearnerConfig(), fused=True, device=device),
                    "reference": Learner(LearnerConfig(), fused=False, device=device)}
        batch = batch.to(torch.device(device))
        spent = dict.fromkeys(learners, 0.0)
        for learner in learners.values():
            learner.update(batch)  # warm-up: buffers, allocator, lazy initialisation
        for _ in range(updates):
            for name, learner in learners.items():
                synchronise(learner.device)
                start = time.perf_counter()
                learner.update(batch)
                synchronise(learner.device)
                spent[name] += time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    fused_s, reference_s = spent["fused"] / updates, spent["reference"] / updates
    return {
        "fused_updates_per_s": 1.0 / fused_s,
        "reference_updates_per_s": 1.0 / reference_s,
        "speedup": reference_s / fused_s,
        "fused_s": fused_s,
        "reference_s": reference_s,
    }
