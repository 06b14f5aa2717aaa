"""Value-decomposition mixers: QMIX (monotonic hypernetwork mixer) and VDN (sum).

Shapes: ``agent_qs`` ``(batch, n_agents)`` (the chosen actions' Q-values), ``states``
``(batch, state_dim)``; both return ``q_tot`` ``(batch, 1)``.

QMIX layout (the paper's table, read with the 80-dimensional state as the hypernetworks' input):
``W1 = |Linear(64 -> n*32)(ReLU(Linear(state -> 64)))|``, ``b1 = Linear(state -> 32)``,
``W2 = |Linear(64 -> 32)(ReLU(Linear(state -> 64)))|``, and the final bias from the two-layer
hypernetwork ``b2 = Linear(32 -> 1)(ReLU(Linear(state -> 32)))``;
``q_tot = W2 . ELU(W1 . q + b1) + b2``. The absolute values keep ``dQ_tot/dQ_i >= 0``
(monotonicity), hence the per-agent argmaxes maximise ``Q_tot`` (IGM).

:class:`QMixer` evaluates this as one autograd node (:class:`_QMix`) with a hand-written
backward: the four hypernetworks' first layers (all on the state) in one product, the per-row
``(1, n) @ (n, e)`` and ``(1, e) @ (e, 1)`` products as ``n`` fused multiply-adds and a row sum
(``bmm`` of such small matrices is slow on the CPU), and no large autograd intermediates (each a
fresh allocation, whose first touch costs page faults). The same maths as stepping the
submodules under autograd (:meth:`QMixer.reference`), up to float rounding.
"""

from __future__ import annotations

from typing import Any, cast

import torch
from torch import nn

from training.recurrence import Workspace


class _QMix(torch.autograd.Function):
    """``(agent_qs, states, space, w_first, b_first, w1, b1, w2, b2, w3, b3, hd) -> q_tot``.

    ``w_first`` ``(2 hd + 2 e, S)`` stacks the first layers of the hypernetworks of
    ``[W1 | W2 | b2 | b1]`` (the first three followed by a ReLU); ``w1``, ``w2``, ``w3`` are the
    second layers of ``W1``, ``W2`` and ``b2``, ``(n e, hd)``, ``(e, hd)``, ``(1, e)``. Large
    intermediates live in ``space`` (saved ones under names of their own when gradients are
    recorded, so a forward without them cannot overwrite a pending graph's)."""

    @staticmethod
    def forward(ctx: Any, agent_qs: torch.Tensor, states: torch.Tensor, space: Workspace,
                w_first: torch.Tensor, b_first: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor,
                w2: torch.Tensor, b2: torch.Tensor, w3: torch.Tensor, b3: torch.Tensor,
                hypernet_dim: int) -> torch.Tensor:
        rows, n = agent_qs.shape
        hd, e = hypernet_dim, w2.shape[0]
        prefix = "saved_" if any(ctx.needs_input_grad) else "local_"
        z = space.get(prefix + "z", (rows, w_first.shape[0]), states)  # [h1 | h2 | h3 | b1]
        torch.addmm(b_first, states, w_first.t(), out=z)
        z[:, : 2 * hd + e].relu_()
        h1, h2, h3, bias1 = z[:, :hd], z[:, hd : 2 * hd], z[:, 2 * hd : 2 * hd + e], z[:, -e:]
        u1 = space.get(prefix + "u1", (rows, n * e), states)
        torch.addmm(b1, h1, w1.t(), out=u1)
        a1 = space.get(prefix + "a1", (rows, n * e), states)  # W1
        torch.abs(u1, out=a1)
        pre = space.get(prefix + "pre", (rows, e), states)  # W1 . q + b1
        torch.addcmul(bias1, a1[:, :e], agent_qs[:, :1], out=pre)
        for i in range(1, n):
            pre.addcmul_(a1[:, i * e : (i + 1) * e], agent_qs[:, i : i + 1])
        hidden = space.get(prefix + "hidden", (rows, e), states)
        torch.ops.aten.elu.out(pre, 1.0, 1.0, 1.0, out=hidden)
        u2 = torch.addmm(b2, h2, w2.t())  # (R, e)
        a2 = u2.abs()  # W2
        out = torch.addmm(b3, h3, w3.t())  # b2, (R, 1)
        out.add_(torch.linalg.vecdot(hidden, a2).unsqueeze(1))
        ctx.space, ctx.hypernet_dim = space, hd
        ctx.save_for_backward(agent_qs, states, z, u1, a1, hidden, u2, a2, w_first, w1, w2, w3)
        return out

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[Any, ...]:
        agent_qs, states, z, u1, a1, hidden, u2, a2, w_first, w1, w2, w3 = ctx.saved_tensors
        space: Workspace = ctx.space
        hd, e = ctx.hypernet_dim, w2.shape[0]
        rows, n = agent_qs.shape
        g = grads[0]  # (R, 1)
        h1, h2, h3 = z[:, :hd], z[:, hd : 2 * hd], z[:, 2 * hd : 2 * hd + e]
        d_z = space.get("d_z", tuple(z.shape), z)
        d_pre = d_z[:, -e:]  # dL/d(W1 . q + b1): b1's gradient
        torch.ops.aten.elu_backward.grad_input(g * a2, 1.0, 1.0, 1.0, True, hidden,
                                               grad_input=d_pre)
        d_u2 = (g * hidden).mul_(u2.sgn())  # (R, e), through |.|
        # Through W1 . q: d q_i = sum_e d_pre_e W1_ie and d W1_ie = q_i d_pre_e.
        big = space.get("big", (rows, n, e), z)
        d_qs = None
        if ctx.needs_input_grad[0]:
            d_qs = torch.mul(a1.view(rows, n, e), d_pre.unsqueeze(1), out=big).sum(2)
        sign = space.get("sign", (rows, n * e), z)
        torch.sgn(u1, out=sign)
        d_u1 = torch.mul(agent_qs.unsqueeze(2), d_pre.unsqueeze(1), out=big).view(rows, n * e)
        d_u1.mul_(sign)
        g_w1, g_b1 = (h1.t() @ d_u1).t(), d_u1.sum(0)
        g_w2, g_b2 = (h2.t() @ d_u2).t(), d_u2.sum(0)
        g_w3, g_b3 = (h3.t() @ g).t(), g.sum(0)
        torch.mm(d_u1, w1, out=d_z[:, :hd])
        torch.mm(d_u2, w2, out=d_z[:, hd : 2 * hd])
        torch.mul(g, w3, out=d_z[:, 2 * hd : 2 * hd + e])
        relu_part = d_z[:, : 2 * hd + e]
        torch.ops.aten.threshold_backward.grad_input(relu_part, z[:, : 2 * hd + e], 0.0,
                                                     grad_input=relu_part)
        g_first, g_bfirst = (states.t() @ d_z).t(), d_z.sum(0)
        d_states = d_z @ w_first if ctx.needs_input_grad[1] else None
        return (d_qs, d_states, None, g_first, g_bfirst, g_w1, g_b1, g_w2, g_b2, g_w3, g_b3,
                None)


class QMixer(nn.Module):
    def __init__(
        self, state_dim: int, n_agents: int, embed_dim: int = 32, hypernet_dim: int = 64
    ) -> None:
        super().__init__()
        self.state_dim, self.n_agents, self.embed_dim = state_dim, n_agents, embed_dim
        self.hypernet_dim = hypernet_dim
        self._space = Workspace()  # forward and backward buffers, reused across calls
        self.hyper_w1 = nn.Sequential(
            nn.Linear(state_dim, hypernet_dim),
            nn.ReLU(),
            nn.Linear(hypernet_dim, n_agents * embed_dim),
        )
        self.hyper_b1 = nn.Linear(state_dim, embed_dim)
        self.hyper_w2 = nn.Sequential(
            nn.Linear(state_dim, hypernet_dim), nn.ReLU(), nn.Linear(hypernet_dim, embed_dim)
        )
        self.hyper_b2 = nn.Sequential(
            nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1)
        )

    def _check(self, agent_qs: torch.Tensor, states: torch.Tensor) -> None:
        if agent_qs.shape[-1] != self.n_agents or states.shape[-1] != self.state_dim:
            raise ValueError(
                f"QMixer expects agent_qs (..., {self.n_agents}) and states (..., "
                f"{self.state_dim}); got {tuple(agent_qs.shape)} and {tuple(states.shape)}"
            )

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """``q_tot`` ``(batch, 1)`` (one autograd node, see the module docstring)."""
        self._check(agent_qs, states)
        first = tuple(cast(nn.Linear, layer) for layer in (
            self.hyper_w1[0], self.hyper_w2[0], self.hyper_b2[0], self.hyper_b1))
        w_first = torch.cat([layer.weight for layer in first])  # (2 hd + 2 e, S)
        b_first = torch.cat([layer.bias for layer in first])
        out = _QMix.apply(agent_qs.contiguous(), states.contiguous(), self._space, w_first,
                          b_first,
                          self.hyper_w1[2].weight, self.hyper_w1[2].bias,
                          self.hyper_w2[2].weight, self.hyper_w2[2].bias,
                          self.hyper_b2[2].weight, self.hyper_b2[2].bias, self.hypernet_dim)
        assert isinstance(out, torch.Tensor)
        return out

    def reference(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """The same ``q_tot`` stepped through the submodules under autograd (for tests)."""
        self._check(agent_qs, states)
        batch = agent_qs.shape[0]
        w1 = torch.abs(self.hyper_w1(states)).view(batch, self.n_agents, self.embed_dim)
        b1 = self.hyper_b1(states).view(batch, 1, self.embed_dim)
        hidden = nn.functional.elu(torch.bmm(agent_qs.view(batch, 1, self.n_agents), w1) + b1)
        w2 = torch.abs(self.hyper_w2(states)).view(batch, self.embed_dim, 1)
        b2 = self.hyper_b2(states).view(batch, 1, 1)
        return (torch.bmm(hidden, w2) + b2).view(batch, 1)


class VDNMixer(nn.Module):
    """``q_tot = sum_i q_i`` (no parameters; the state is ignored)."""

    def forward(self, agent_qs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        del states
        return agent_qs.sum(dim=-1, keepdim=True)
