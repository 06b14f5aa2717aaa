"""The agent network unrolled over padded episodes as one autograd node, with a hand-written
backward through time.

The learner runs the agent network (``FC -> ReLU -> GRUCell -> FC``,
:class:`cav_nodes.agent_net.AgentNetwork`) over ``T`` steps of ``N = B * n`` sequences
(episode x slot) and zeroes the hidden state of a sequence where its slot changes vehicle.
Stepping the cell under autograd records about 20 ops and four matrix products per step, and
every large intermediate is a fresh allocation; on this project's machines the first touch of
fresh memory (page faults) costs about as much as the arithmetic. :func:`unroll_agent` instead
works in chunks of a few steps in reused buffers that stay in cache:

- forward: per chunk, the input layers and the input-to-hidden projection of all its steps in
  two products, then per step one ``(N, H) @ (H, 3H)`` product and seven elementwise ops, then
  the output layer of the chunk in one product. Only the hidden states ``(T, N, H)`` are kept;
- backward: chunks in reverse; each recomputes its input projections and, step by step, the
  gates (one product) before back-propagating through them (one more product); the weight
  gradients are one product per chunk and layer.

Maths (PyTorch's GRUCell, gate order r, z, n), with ``k_t`` the keep mask (0: new vehicle)::

    x_t = relu(u_t @ W_in^T + b_in)                 (N, H), u_t the inputs
    gi  = x_t @ W_ih^T + b_ih                       (N, 3H)
    p_t = k_t * h_{t-1}   (p_0 = 0)
    gh  = p_t @ W_hh^T + b_hh                       (N, 3H)
    r   = sigmoid(gi_r + gh_r),  z = sigmoid(gi_z + gh_z)
    n   = tanh(gi_n + r * gh_n)
    h_t = n + z * (p_t - n)     (= (1 - z) * n + z * p_t)
    q_t = h_t @ W_out^T + b_out                     (N, A)
"""

from __future__ import annotations

import math
from typing import Any

import torch

from cav_nodes.agent_net import AgentNetwork

CHUNK_ROWS = 2048
"""Rows (steps x sequences) per chunk of the layers run outside the recurrence: small enough
that a chunk's ``(rows, 3H)`` projections stay in cache, large enough for efficient products."""


class Workspace:
    """Buffers reused from one unroll to the next (fresh large tensors cost page faults).

    A buffer saved for a backward is overwritten by the next unroll that uses the same
    workspace; autograd's version check then refuses the stale graph's backward (an error,
    never a wrong gradient). Give one workspace to one chain of forward/backward pairs."""

    def __init__(self) -> None:
        self._buffers: dict[str, torch.Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """An uninitialised buffer of ``shape`` (reused when its size and dtype match)."""
        buffer = self._buffers.get(name)
        count = math.prod(shape)
        if buffer is None or buffer.numel() < count or buffer.dtype != like.dtype:
            buffer = like.new_empty(count)
            self._buffers[name] = buffer
        return buffer[:count].view(shape)


def _params(network: AgentNetwork) -> tuple[torch.Tensor, ...]:
    """The eight parameters of an agent network, in :class:`_AgentUnroll`'s order."""
    fc_in, gru, fc_out = network.fc_in, network.gru, network.fc_out
    return (fc_in.weight, fc_in.bias, gru.weight_ih, gru.bias_ih, gru.weight_hh, gru.bias_hh,
            fc_out.weight, fc_out.bias)


def _forward(features: torch.Tensor, keep: torch.Tensor, params: tuple[torch.Tensor, ...],
             space: Workspace, save: bool) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """Q-values ``(T, N, A)`` and, if ``save``, what the backward needs: per step the gates
    ``[r | z | gh_n]`` ``(T, N, 3H)``, the candidates ``n`` and the hidden states
    ``(T, N, H)``. Without ``save`` only one chunk of them is kept."""
    w_in, b_in, w_ih, b_ih, w_hh, b_hh, w_out, b_out = params
    steps, rows, _ = features.shape
    h = w_hh.shape[1]
    chunk = max(1, CHUNK_ROWS // rows)
    w_in_t, w_ih_t, w_hh_t, w_out_t = w_in.t(), w_ih.t(), w_hh.t(), w_out.t()
    # b_hh's r and z parts are added with gi (the same sum, one broadcast copy less per step);
    # its n part stays inside r * gh_n.
    b_gi = torch.cat([b_ih[: 2 * h] + b_hh[: 2 * h], b_ih[2 * h :]])
    b_hn = b_hh[2 * h :]
    qs = features.new_empty(steps, rows, w_out.shape[0])  # returned: never a workspace buffer
    x = space.get("x", (chunk * rows, h), features)
    gi = space.get("gi", (chunk * rows, 3 * h), features)
    kept = steps if save else chunk
    prefix = "saved_" if save else "local_"
    gates = space.get(prefix + "gates", (kept, rows, 3 * h), features)  # [r | z | gh_n]
    cands = space.get(prefix + "cands", (kept, rows, h), features)
    hiddens = space.get(prefix + "hiddens", (kept, rows, h), features)
    prev = space.get("prev", (rows, h), features)
    prev.zero_()  # p_0 = 0
    for t0 in range(0, steps, chunk):
        t1 = min(t0 + chunk, steps)
        m = (t1 - t0) * rows
        xc, gic = x[:m], gi[:m]
        torch.addmm(b_in, features[t0:t1].reshape(m, -1), w_in_t, out=xc)
        xc.relu_()
        torch.addmm(b_gi, xc, w_ih_t, out=gic)
        gis = gic.view(t1 - t0, rows, 3 * h)
        base = 0 if save else t0
        for t in range(t0, t1):
            g, s, n, out = gis[t - t0], gates[t - base], cands[t - base], hiddens[t - base]
            if t > 0:
                torch.mul(hiddens[t - 1 - base] if t - 1 >= base else hiddens[kept - 1],
                          keep[t], out=prev)  # a new vehicle starts from zero
            torch.mm(prev, w_hh_t, out=s)  # gh less b_hh, (N, 3H)
            s[:, 2 * h :].add_(b_hn)
            rz = s[:, : 2 * h]
            rz.add_(g[:, : 2 * h]).sigmoid_()  # r | z
            torch.addcmul(g[:, 2 * h :], s[:, :h], s[:, 2 * h :], out=n)
            n.tanh_()
            torch.lerp(n, prev, s[:, h : 2 * h], out=out)  # n + z (p - n)
        lo = t0 - base
        torch.addmm(b_out, hiddens[lo : lo + t1 - t0].reshape(m, h), w_out_t,
                    out=qs[t0:t1].view(m, -1))
    return qs, (gates, cands, hiddens) if save else ()


class _AgentUnroll(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, features: torch.Tensor, keep: torch.Tensor, space: Workspace,
                *params: torch.Tensor) -> torch.Tensor:
        qs, saved = _forward(features, keep, params, space, save=True)
        ctx.space = space
        ctx.save_for_backward(features, keep, *saved, *params)
        return qs

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[Any, ...]:
        features, keep, gates, cands, hiddens, *params = ctx.saved_tensors
        space: Workspace = ctx.space
        w_in, b_in, w_ih, _, w_hh, _, w_out, _ = params
        d_qs = grads[0]  # (T, N, A)
        steps, rows, _ = features.shape
        h = w_hh.shape[1]
        chunk = max(1, CHUNK_ROWS // rows)
        w_in_t = w_in.t()
        grad = [torch.zeros_like(p) for p in params]
        x = space.get("x", (chunk * rows, h), features)
        d_h = space.get("d_h", (chunk * rows, h), features)  # dL/dh_t: output layer, then all
        prevs = space.get("prevs", (chunk * rows, h), features)  # p_t
        coeff = space.get("coeff", (chunk * rows, 5 * h), features)  # dh_t -> d_g, see below
        d_g = space.get("d_g", (chunk * rows, 5 * h), features)
        tmp = space.get("tmp", (chunk * rows, h), features)
        one = features.new_ones(())
        carry: torch.Tensor | None = None  # dL/dh_t through h_{t+1}, (N, H)
        for t0 in reversed(range(0, steps, chunk)):
            t1 = min(t0 + chunk, steps)
            n_steps, m = t1 - t0, (t1 - t0) * rows
            xc, d_hc, pc, cc, gc, tc = x[:m], d_h[:m], prevs[:m], coeff[:m], d_g[:m], tmp[:m]
            feats = features[t0:t1].reshape(m, -1)
            torch.addmm(b_in, feats, w_in_t, out=xc)
            xc.relu_()
            d_qc = d_qs[t0:t1].reshape(m, -1)
            outs = hiddens[t0:t1].reshape(m, h)
            torch.mm(d_qc, w_out, out=d_hc)
            grad[6].addmm_(d_qc.t(), outs)
            grad[7].add_(d_qc.sum(dim=0))
            # p_t = k_t h_{t-1} for the chunk's steps (p_0 = 0).
            pv = pc.view(n_steps, rows, h)
            if t0 == 0:
                pv[0].zero_()
                torch.mul(hiddens[: t1 - 1], keep[1:t1], out=pv[1:])
            else:
                torch.mul(hiddens[t0 - 1 : t1 - 1], keep[t0:t1], out=pv)
            # Local derivatives of h_t, the chunk at once: coeff = [d a_r | d a_z | d gh_n |
            # d a_n | d p (direct)] per unit of dh_t, with a_r = gi_r + gh_r,
            # a_z = gi_z + gh_z, a_n = gi_n + r gh_n.
            sc = gates[t0:t1].reshape(m, 3 * h)
            r, z, gh_n = sc[:, :h], sc[:, h : 2 * h], sc[:, 2 * h :]
            n = cands[t0:t1].reshape(m, h)
            c_r, c_z, c_ghn, c_an, c_p = (cc[:, i * h : (i + 1) * h] for i in range(5))
            torch.addcmul(one, n, n, value=-1.0, out=tc)  # 1 - n^2
            torch.addcmul(tc, tc, z, value=-1.0, out=c_an)  # (1 - z)(1 - n^2)
            torch.mul(c_an, r, out=c_ghn)
            torch.addcmul(z, z, z, value=-1.0, out=c_p)  # z (1 - z), the sigmoid's slope
            torch.sub(pc, n, out=tc)
            torch.mul(tc, c_p, out=c_z)  # (p - n) z (1 - z)
            torch.addcmul(r, r, r, value=-1.0, out=tc)  # r (1 - r)
            torch.mul(c_an, gh_n, out=c_r)
            c_r.mul_(tc)  # (1 - z)(1 - n^2) gh_n r (1 - r)
            c_p.copy_(z)  # h_t = n + z (p - n): dh/dp = z besides the path through gh
            cs, gs = cc.view(n_steps, rows, 5, h), gc.view(n_steps, rows, 5, h)
            dhs = d_hc.view(n_steps, rows, h)
            for j in reversed(range(n_steps)):
                t = t0 + j
                dh = dhs[j]
                if carry is not None:
                    dh.add_(carry)
                torch.mul(cs[j], dh.unsqueeze(1), out=gs[j])
                if t > 0:
                    g = gc[j * rows : (j + 1) * rows]
                    carry = torch.addmm(g[:, 4 * h :], g[:, : 3 * h], w_hh)  # dL/dp_t, (N, H)
                    carry.mul_(keep[t])
            d_gh = gc[:, : 3 * h]  # (m, 3H)
            grad[4].addmm_(d_gh.t(), pc)
            grad[5].add_(d_gh.sum(dim=0))
            d_gi = torch.cat([gc[:, : 2 * h], gc[:, 3 * h : 4 * h]], dim=1)  # (m, 3H)
            grad[2].addmm_(d_gi.t(), xc)
            grad[3].add_(d_gi.sum(dim=0))
            d_x = torch.mm(d_gi, w_ih, out=tc)  # (m, H)
            d_x.mul_(xc > 0)  # through the ReLU
            grad[0].addmm_(d_x.t(), feats)
            grad[1].add_(d_x.sum(dim=0))
        return (None, None, None, *grad)


def unroll_agent(network: AgentNetwork, features: torch.Tensor, keep: torch.Tensor,
                 workspace: Workspace | None = None) -> torch.Tensor:
    """Q-values ``(T, N, n_actions)`` of an agent network unrolled over ``T`` steps of ``N``
    sequences, the same maths as stepping it (:meth:`AgentNetwork.forward`) with the hidden
    state zeroed where ``keep`` is 0.

    Args:
        network: an :class:`~cav_nodes.agent_net.AgentNetwork` (``fc_in``, ``gru``, ``fc_out``).
        features: ``(T, N, input_dim)`` float32 inputs (:func:`~cav_nodes.agent_net.build_inputs`
            of each step), time-major.
        keep: ``(T, N, 1)`` float, 0 where the hidden state restarts from zero (row 0 is
            ignored: every sequence starts from zero).
        workspace: buffers to reuse (see :class:`Workspace`); a fresh one if ``None``.

    Differentiable in the network's parameters (one autograd node) when gradients are enabled
    and they require them; otherwise only the forward runs and keeps one chunk of hidden states.
    """
    space = workspace if workspace is not None else Workspace()
    params = _params(network)
    features, keep = features.contiguous(), keep.contiguous()
    if torch.is_grad_enabled() and any(p.requires_grad for p in params):
        qs = _AgentUnroll.apply(features, keep, space, *params)
        assert isinstance(qs, torch.Tensor)
        return qs
    with torch.no_grad():
        return _forward(features, keep, tuple(p.detach() for p in params), space, save=False)[0]
