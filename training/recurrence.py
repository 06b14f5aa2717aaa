"""The agent network unrolled over padded episodes in a packed layout, as one autograd node with
a hand-written backward through time.

The learner runs the agent network (``FC -> ReLU -> GRUCell -> FC``,
:class:`cav_nodes.agent_net.AgentNetwork`) over ``T`` steps of ``N = B * n`` sequences
(episode x slot) and zeroes the hidden state of a sequence where its slot changes vehicle
(``keep`` 0). Stepping the cell under autograd records about 20 ops and four matrix products per
step, every large intermediate a fresh allocation. On this project's CPUs (one thread) a small
op costs 3-5 us of dispatch, ``tanh`` about 3.5 ns an element against ``sigmoid``'s 1 ns, and
the products run at 35-45 GMAC/s, so what counts is the number of ops per step, the rows each
one touches and the products' shapes. :func:`unroll_agent` (one network) and
:func:`unroll_pair` (the online network with gradients and the target network without, in the
same ops) therefore work on a packed layout (:class:`Packing`, PackedSequence's):

- every sequence is cut where ``keep`` is 0 into segments that start from ``h = 0``, and the
  segments are sorted by length (longest first), so that step ``k`` of all segments still
  running is one block of rows and the segments still running at step ``k + 1`` are a prefix
  of it: no keep mask per step, and later steps touch fewer rows. Step 0 has no ``W_hh``
  product (``gh = b_hh``), and start rows with bit-identical inputs (an empty slot's all-zero
  observation, at every step: about a quarter of the trainer's rows) give identical outputs,
  so each is computed once (their gradients are summed);
- forward, ``G`` networks at once (online and target): per chunk of steps, the input layers of
  all its rows in ``1 + G`` products (biases folded in through a column of ones), then per step
  one ``(G, n_k, H) @ (G, H, 3H)`` batched product and five elementwise ops for all ``G``,
  ``tanh(a) = 2 sigmoid(2 a) - 1`` with the factor 2 folded into the n gate's input weights
  (exact in floating point); then the chunk's output layer (transposed: ``(A, H) @ (H, m)`` is
  the fast shape) and, when a backward will follow, the local derivatives of all its rows
  (seven ops, while the gates are still in cache);
- backward (the online network only): chunks in reverse; per step the local derivatives times
  ``dh`` (one op), then one product with ``W_hh`` and one add into the previous step's prefix;
  per chunk one product per weight gradient (``inputs^T @ derivatives``).

Buffers live in a :class:`Workspace` reused from call to call (a fresh large tensor costs page
faults); one gather brings the inputs in, one brings the Q-values out.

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

import itertools
import math
from dataclasses import dataclass
from typing import Any

import torch

from cav_nodes.agent_net import AgentNetwork

CHUNK_ROWS = 2048
"""Packed rows per chunk of the layers run outside the recurrence: small enough that a chunk's
``(rows, 4H)`` buffers stay in cache, large enough for efficient products. A chunk holds whole
steps (at least one)."""

Params = tuple[torch.Tensor, ...]
"""The eight parameters of an agent network, in :func:`_params`' order."""


class Workspace:
    """Buffers reused from one unroll to the next (fresh large tensors cost page faults).

    A buffer saved for a backward is overwritten by the next unroll that uses the same
    workspace; autograd's version check then refuses the stale graph's backward (an error,
    never a wrong gradient). Give one workspace to one chain of forward/backward pairs."""

    def __init__(self) -> None:
        self._buffers: dict[str, torch.Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: torch.Tensor,
            dtype: torch.dtype | None = None) -> torch.Tensor:
        """An uninitialised buffer of ``shape`` (reused when its size and dtype match);
        ``like``'s dtype and device unless ``dtype`` is given."""
        dtype = like.dtype if dtype is None else dtype
        buffer = self._buffers.get(name)
        count = math.prod(shape)
        if (buffer is None or buffer.numel() < count or buffer.dtype != dtype
                or buffer.device != like.device):
            buffer = like.new_empty(count, dtype=dtype)
            self._buffers[name] = buffer
        return buffer[:count].view(shape)


@dataclass(frozen=True)
class Packing:
    """Where each row of a padded unroll ``(T, N)`` sits in the packed layout.

    Packed rows are grouped by step: step 0 holds one row per distinct start row (the first row
    of a segment; rows whose inputs are bit-identical share one), step ``k >= 1`` one row per
    segment longer than ``k``, ordered by segment length (longest first, ties in sequence
    order), so the rows of step ``k + 1`` continue the first ``sizes[k + 1]`` rows of step
    ``k``. Build it with :meth:`of`; it depends on the inputs and the keep mask only, so the
    online and the target unroll of one batch share it."""

    steps: int
    """``T``, the padded steps."""
    sequences: int
    """``N``, the padded sequences."""
    sizes: tuple[int, ...]
    """Packed rows of each step (``sizes[0]``: distinct start rows); ``R = sum(sizes)``."""
    source: torch.Tensor
    """``(R,)`` long: the time-major row (``t * N + s``) whose inputs each packed row takes."""
    place: torch.Tensor
    """``(T * N,)`` long: the packed row that holds each time-major row's outputs."""
    prev: torch.Tensor
    """``(R - sizes[0],)`` long: for each packed row of a step ``k >= 1``, the packed row of the
    previous step of its segment (its ``h_{t-1}``)."""
    starts: torch.Tensor
    """``(S,)`` long: the time-major row of each segment's first step."""
    start_ids: torch.Tensor
    """``(S,)`` long: the step-0 packed row (``< sizes[0]``) of each segment's first step."""

    @property
    def rows(self) -> int:
        """``R``, the packed rows."""
        return sum(self.sizes)

    @classmethod
    def of(cls, features: torch.Tensor, keep: torch.Tensor) -> Packing:
        """The packing of ``features`` ``(T, N, D)`` under ``keep`` ``(T, N, 1)`` (0 where the
        hidden state restarts from zero, 1 elsewhere; row 0 is ignored: every sequence starts
        from zero). A handful of whole-tensor ops and one transfer of the step sizes."""
        steps, seqs = keep.shape[:2]
        total = steps * seqs
        if total == 0:
            raise ValueError("nothing to unroll: no steps or no sequences")
        device = keep.device
        flat_keep = keep.reshape(steps, seqs)
        if bool(((flat_keep != 0) & (flat_keep != 1)).any()):
            raise ValueError("keep must be a 0/1 mask")
        restart = flat_keep == 0  # (T, N)
        restart[0] = True
        # Sequence-major order (row s * T + t) makes each segment a run of consecutive rows.
        flags = restart.t().reshape(-1)
        segment = flags.cumsum(0) - 1  # (T * N,) segment of each sequence-major row
        starts = flags.nonzero().squeeze(1)  # (S,) its first row
        count = starts.numel()
        lengths = torch.diff(starts, append=starts.new_full((1,), total))  # (S,)
        order = torch.argsort(lengths, descending=True, stable=True)  # rank -> segment
        rank = torch.empty_like(order).scatter_(0, order, torch.arange(count, device=device))
        index = torch.arange(total, device=device)
        step = index - starts.index_select(0, segment)  # step of each row within its segment
        longest = int(lengths.max())
        longer = count - torch.bincount(lengths, minlength=longest + 1).cumsum(0)
        starts_tm = (starts % steps) * seqs + starts // steps  # time-major rows t * N + s
        start_rows = features.reshape(total, -1).index_select(0, starts_tm)
        distinct, n_distinct = _distinct_rows(start_rows)  # (S,) representative of each start
        sizes = (n_distinct, *longer[1:longest].tolist())
        offsets = torch.tensor((0, *sizes), device=device).cumsum(0)  # first row of each step
        # The packed row of each sequence-major row: step k's block, at its segment's rank.
        packed = offsets.index_select(0, step).add_(rank.index_select(0, segment))
        packed.index_copy_(0, starts, distinct)
        place = packed.view(seqs, steps).t().reshape(-1)  # time-major
        rows = sum(sizes)
        source = torch.empty(rows, dtype=torch.long, device=device)
        source.scatter_(0, place, index)  # duplicates of a start row: any (identical inputs)
        later = (~flags).nonzero().squeeze(1)  # sequence-major rows of steps >= 1
        prev = torch.empty(rows - n_distinct, dtype=torch.long, device=device)
        prev.scatter_(0, packed.index_select(0, later) - n_distinct,
                      packed.index_select(0, later - 1))
        return cls(steps=steps, sequences=seqs, sizes=sizes, source=source, place=place,
                   prev=prev, starts=starts_tm, start_ids=distinct)

    def chunks(self) -> list[tuple[int, int]]:
        """Consecutive steps ``[k0, k1)`` per chunk: step 0 alone (no recurrent product, no
        ``W_hh`` gradient), then up to :data:`CHUNK_ROWS` rows (at least one step) each."""
        out = [(0, 1)]
        k = 1
        while k < len(self.sizes):
            end, rows = k + 1, self.sizes[k]
            while end < len(self.sizes) and rows + self.sizes[end] <= CHUNK_ROWS:
                rows += self.sizes[end]
                end += 1
            out.append((k, end))
            k = end
        return out


def _distinct_rows(rows: torch.Tensor) -> tuple[torch.Tensor, int]:
    """An id ``(S,)`` in ``[0, U)`` per row of ``rows`` ``(S, D)``, shared by bit-identical rows,
    and ``U``. Rows are keyed by an integer hash of their bits (``torch.unique`` over rows is
    far slower); a row that differs from its key's representative (a collision, NaNs) keeps an
    id of its own, so ids are only ever shared by identical rows."""
    width = rows.element_size()
    bits = rows.contiguous().view(torch.int16 if width == 2 else torch.int32)  # exact
    columns = torch.arange(1, bits.shape[1] + 1, device=rows.device, dtype=torch.float64)
    weights = (columns * 40503.0) % 65536.0  # integers < 2^16
    # Products < 2^47 and, up to 64 columns, their sums < 2^53 are exact in float64: the key
    # does not depend on the product's summation order (were it to, identical rows could only
    # miss a merge, never merge wrongly: see below).
    keys = bits.to(torch.float64) @ weights
    unique, ids = torch.unique(keys, return_inverse=True)
    count = unique.numel()
    first = torch.empty(count, dtype=torch.long, device=rows.device)
    first.scatter_(0, ids, torch.arange(ids.numel(), device=rows.device))
    representative = bits.index_select(0, first[ids])
    if not torch.equal(bits, representative):
        odd = (bits != representative).any(1).nonzero().squeeze(1)
        ids = ids.clone()
        ids[odd] = torch.arange(count, count + odd.numel(), device=rows.device)
        count += odd.numel()
    return ids, count


def _params(network: AgentNetwork) -> Params:
    """The eight parameters of an agent network, in :class:`_AgentUnroll`'s order."""
    fc_in, gru, fc_out = network.fc_in, network.gru, network.fc_out
    return (fc_in.weight, fc_in.bias, gru.weight_ih, gru.bias_ih, gru.weight_hh, gru.bias_hh,
            fc_out.weight, fc_out.bias)


def _forward(features: torch.Tensor, packing: Packing, nets: list[Params], space: Workspace,
             save: bool) -> tuple[list[torch.Tensor], tuple[torch.Tensor, ...]]:
    """Q-values ``(T, N, A)`` of each of the ``G`` networks ``nets`` (fresh tensors) and, if
    ``save``, what the backward of the first needs, per packed row: the inputs ``[u | 1]``
    ``(R, D+1)``, the input layers' outputs ``[x | 1]`` ``(R, G, H+1)``, the hidden states
    ``(G, R, H)`` and the local derivatives of ``h`` ``(R, 5, H)`` (:func:`_local_derivatives`,
    computed chunk by chunk while its gates are still in cache). The columns of ones fold the
    input layers' biases into their products (no broadcast copy of a bias per product, no bias
    sums in the backward)."""
    g_count = len(nets)
    h = nets[0][4].shape[1]
    dim = features.shape[-1]
    n_actions = nets[0][6].shape[0]
    sizes, rows = packing.sizes, packing.rows
    chunks = packing.chunks()
    widest = max(sum(sizes[k0:k1]) for k0, k1 in chunks)
    prefix = "saved_" if save else "local_"
    # Weights of all networks, prepared once (small). Input layers side by side, each with a
    # row that makes the column of ones; the input-to-hidden product's outputs ordered
    # [n | r | z] with the n gate's doubled (tanh via sigmoid) and b_hh's r and z parts added.
    ones_row = torch.zeros(1, dim + 1, dtype=features.dtype, device=features.device)
    ones_row[0, dim] = 1.0
    w_in_t = torch.cat([t for p in nets for t in (torch.cat([p[0], p[1].unsqueeze(1)], 1),
                                                   ones_row)]).t()  # (D+1, G*(H+1))
    w_x_t = [torch.cat([torch.cat([2.0 * p[2][2 * h :], p[2][: 2 * h]]),
                        torch.cat([2.0 * p[3][2 * h :], p[3][: 2 * h] + p[5][: 2 * h]])
                        .unsqueeze(1)], 1).t() for p in nets]  # (H+1, 3H)
    w_hh_t = torch.stack([p[4].t() for p in nets])  # (G, H, 3H)
    b_hn = torch.stack([p[5][2 * h :] for p in nets]).unsqueeze(1)  # (G, 1, H)
    neg_one = features.new_full((), -1.0)

    feats = space.get(prefix + "feats", (rows, dim + 1), features)
    torch.index_select(torch.cat([features.reshape(-1, dim),
                                  features.new_ones(features.shape[0] * features.shape[1], 1)],
                                 1), 0, packing.source, out=feats)
    xs = space.get(prefix + "x", (rows if save else widest, g_count, h + 1), features)
    # The gates and candidates of one chunk (cache-resident; the backward needs only the local
    # derivatives made from them), the hidden states of all rows (the next step's inputs).
    gates = space.get("gates", (g_count, widest, 4 * h), features)  # [2 gi_n | r | z | gh_n]
    cands = space.get("cands", (g_count, widest, h), features)  # n
    hiddens = space.get(prefix + "hiddens", (g_count, rows, h), features)
    local = space.get("saved_local", (rows if save else 0, 5, h), features)
    q_t = space.get("q_t", (g_count, n_actions, rows), features)  # transposed
    first = space.get("first", (g_count, sizes[1] if len(sizes) > 1 else 0, h), features)
    h_s = hiddens.split(sizes, 1)
    # Step k >= 1 continues the first sizes[k] rows of step k - 1 (step 1: gathered, as the
    # distinct start rows are shared).
    prevs = [first][: len(sizes) - 1] + [h_s[k - 1][:, : sizes[k]] for k in range(2, len(sizes))]
    addcmul, add, lerp, sigmoid_ = torch.addcmul, torch.add, torch.lerp, torch.Tensor.sigmoid_
    row = 0
    for k0, k1 in chunks:
        m = sum(sizes[k0:k1])
        a, b = row, row + m
        xc = xs[a:b] if save else xs[:m]  # (m, G, H+1)
        torch.mm(feats[a:b], w_in_t, out=xc.view(m, -1))
        xc.relu_()
        gc, nc = gates[:, :m], cands[:, :m]
        for g in range(g_count):
            torch.mm(xc[:, g], w_x_t[g], out=gc[g, :, : 3 * h])  # [2 gi_n | gi_r | gi_z]
        gc[..., 3 * h :].copy_(b_hn)  # gh_n before its product (step 0: gh_n = b_hn)
        part = sizes[k0:k1]
        if k0 == 0:  # p = 0: gh = b_hh, no product
            r, z, gh_n, n = gc[..., h : 2 * h], gc[..., 2 * h : 3 * h], gc[..., 3 * h :], nc
            gc[..., h : 3 * h].sigmoid_()  # r | z
            addcmul(gc[..., :h], r, gh_n, value=2.0, out=n)  # 2 a_n
            n.sigmoid_()
            add(neg_one, n, alpha=2.0, out=n)  # tanh(a_n) = 2 sigmoid(2 a_n) - 1
            addcmul(n, z, n, value=-1.0, out=h_s[0])  # (1 - z) n
        else:
            if k0 == 1:
                torch.index_select(hiddens, 1, packing.prev[: sizes[1]], out=first)
            # This chunk's per-step views, each list made by one split.
            steps = zip(gc[..., h:].split(part, 1), gc[..., h : 3 * h].split(part, 1),
                        gc[..., :h].split(part, 1), gc[..., h : 2 * h].split(part, 1),
                        gc[..., 3 * h :].split(part, 1), gc[..., 2 * h : 3 * h].split(part, 1),
                        nc.split(part, 1), h_s[k0:k1], prevs[k0 - 1 : k1 - 1], strict=True)
            for s3, rz, gin_k, r, ghn, z, n, out, prev in steps:
                s3.baddbmm_(prev, w_hh_t)  # [a_r | a_z | gh_n], (G, n_k, 3H)
                sigmoid_(rz)  # r | z
                addcmul(gin_k, r, ghn, value=2.0, out=n)  # 2 a_n
                sigmoid_(n)
                add(neg_one, n, alpha=2.0, out=n)  # tanh(a_n) = 2 sigmoid(2 a_n) - 1
                lerp(n, prev, z, out=out)  # n + z (p - n)
        for g, p in enumerate(nets):  # the output layer transposed: (A, H) @ (H, m) is fast
            torch.addmm(p[7].unsqueeze(1), p[6], hiddens[g, a:b].t(), out=q_t[g, :, a:b])
        if save:
            _local_derivatives(gc[0], nc[0], hiddens[0, a:b], local[a:b],
                               space.get("tmp", (widest, h), features)[:m])
        row = b
    shape = (packing.steps, packing.sequences, n_actions)
    # Gathered along the rows of the transposed values and handed out as a transposed view
    # (gathering rows of a transposed tensor, or copying it contiguous, costs more than both).
    outs = [q_t[g].index_select(1, packing.place).t().view(shape) for g in range(g_count)]
    return outs, (feats, xs, hiddens, local) if save else ()


def _local_derivatives(gates: torch.Tensor, n: torch.Tensor, hidden: torch.Tensor,
                       out: torch.Tensor, tmp: torch.Tensor) -> None:
    """Per row, the derivatives of ``h = n + z (p - n)`` per unit of ``dh`` (``out`` ``(m, 5,
    H)``): ``[d gh_n | d a_r | d a_z | d a_n | d p]`` (``d p`` the direct path, besides the one
    through ``gh``), with ``a_r = gi_r + gh_r``, ``a_z = gi_z + gh_z``,
    ``a_n = gi_n + r gh_n``; from the gates ``[2 gi_n | r | z | gh_n]`` ``(m, 4H)``, ``n`` and
    ``h`` ``(m, H)``. Seven elementwise ops and a copy over the rows."""
    h = n.shape[1]
    r, z, gh_n = gates[:, h : 2 * h], gates[:, 2 * h : 3 * h], gates[:, 3 * h :]
    c_ghn, c_r, c_z, c_n, c_p = out.unbind(1)
    torch.addcmul(n.new_ones(()), n, n, value=-1.0, out=tmp)  # 1 - n^2
    torch.addcmul(tmp, tmp, z, value=-1.0, out=c_n)  # (1 - z)(1 - n^2)
    torch.mul(c_n, r, out=c_ghn)
    torch.mul(c_ghn, gh_n, out=c_r)
    torch.addcmul(c_r, c_r, r, value=-1.0, out=c_r)  # (1 - z)(1 - n^2) r (1 - r) gh_n
    torch.sub(hidden, n, out=tmp)  # h - n = z (p - n)
    torch.addcmul(tmp, tmp, z, value=-1.0, out=c_z)  # (p - n) z (1 - z)
    c_p.copy_(z)


def _backward(d_qs: torch.Tensor, packing: Packing, space: Workspace,
              saved: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
    """Gradients of the first network's eight parameters from ``d_qs`` ``(T, N, A)`` and what
    :func:`_forward` saved."""
    feats, xs, hiddens_all, local, *params = saved
    w_ih, w_hh, w_out = params[2], params[4], params[6]
    h = w_hh.shape[1]
    sizes = packing.sizes
    chunks = packing.chunks()
    widest = max(sum(sizes[k0:k1]) for k0, k1 in chunks)
    h_all = hiddens_all[0]  # the online network
    x_aug = xs[:, 0]  # (R, H+1)
    # W_hh's rows as [n | r | z]: the local derivatives are laid out [gh_n | a_r | a_z | a_n |
    # p] so that both d_gh (gate order n, r, z) and d_gi (r, z, n) are contiguous columns.
    w_hh_p = torch.cat([w_hh[2 * h :], w_hh[: 2 * h]])  # (3H, H)
    # Weight gradients transposed (inputs^T @ derivatives is the faster product), the input
    # layers' with their bias as the last row (the inputs' column of ones).
    g_in = feats.new_zeros(feats.shape[1], h)  # [W_in | b_in]^T
    g_ih = feats.new_zeros(h + 1, 3 * h)  # [W_ih | b_ih]^T, columns r, z, n
    g_hh = feats.new_zeros(h, 3 * h)  # W_hh^T, columns n, r, z
    g_bn = feats.new_zeros(h)  # b_hh's n part: the sum of d gh_n (r and z: b_ih's)
    n_actions = w_out.shape[0]
    # d_qs's rows in packed order (contiguous first: gathering rows of a transposed tensor is
    # slow); a distinct start row sums those of the rows it stands for.
    flat = d_qs.reshape(-1, n_actions).contiguous()
    d_q = space.get("d_q", (packing.rows, n_actions), feats)
    torch.index_select(flat, 0, packing.source, out=d_q)
    d_q[: sizes[0]].zero_().index_add_(0, packing.start_ids,
                                       flat.index_select(0, packing.starts))
    g_out = d_q.t() @ h_all  # (A, H)
    d_h = space.get("d_h", (packing.rows, h), feats)  # dL/dh per packed row: output layer, then all
    torch.mm(d_q, w_out, out=d_h)
    d_g = space.get("d_g", (widest, 5, h), feats)  # local derivatives times dh
    tmp = space.get("tmp", (widest, h), feats)
    prevs = space.get("prevs", (widest, h), feats)  # p
    carry = space.get("carry", (sizes[1] if len(sizes) > 1 else 0, h), feats)
    d_h_s = d_h.split(sizes)
    into_s = [None, None] + [d_h_s[k - 1][: sizes[k]] for k in range(2, len(sizes))]
    ends = list(itertools.accumulate(sizes, initial=0))  # first packed row of each step
    mul, add_, addmm_ = torch.mul, torch.Tensor.add_, torch.Tensor.addmm_
    for k0, k1 in reversed(chunks):
        a, b = ends[k0], ends[k1]
        m = b - a
        gc = d_g[:m]
        if k0 == 0:  # step 0: no previous step
            mul(local[:m], d_h_s[0].unsqueeze(1), out=gc)
            steps = []
        else:
            steps = list(zip(local[a:b].split(sizes[k0:k1]), gc.split(sizes[k0:k1]),
                             gc.view(m, 5 * h)[:, : 3 * h].split(sizes[k0:k1]),
                             gc[:, 4].split(sizes[k0:k1]), d_h_s[k0:k1], into_s[k0:k1],
                             strict=True))
        for c5, g5, d_gh, d_p, dh, into in reversed(steps[1:] if k0 == 1 else steps):
            mul(c5, dh.unsqueeze(1), out=g5)  # dh complete: its outputs' and the next step's
            addmm_(into, d_gh, w_hh_p)  # into step k - 1's prefix: through gh
            add_(into, d_p)  # and directly (h = n + z (p - n): dh/dp = z besides gh)
        if k0 == 1:  # step 1: step 0's rows are shared, scatter-add into them
            c5, g5, d_gh, d_p, dh, _ = steps[0]
            mul(c5, dh.unsqueeze(1), out=g5)
            torch.addmm(d_p, d_gh, w_hh_p, out=carry)
            d_h[: sizes[0]].index_add_(0, packing.prev[: sizes[1]], carry)
        flat5 = gc.view(m, 5 * h)
        g_bn.add_(flat5[:, :h].sum(0))
        if k0 > 0:  # p = 0 at step 0: no W_hh gradient
            pc = prevs[:m]
            torch.index_select(h_all, 0, packing.prev[a - sizes[0] : b - sizes[0]], out=pc)
            g_hh.addmm_(pc.t(), flat5[:, : 3 * h])
        d_gi = flat5[:, h : 4 * h]  # [a_r | a_z | a_n]
        xc = x_aug[a:b]
        g_ih.addmm_(xc.t(), d_gi)
        d_x = torch.mm(d_gi, w_ih, out=tmp[:m])  # (m, H)
        torch.ops.aten.threshold_backward.grad_input(d_x, xc[:, :h], 0.0, grad_input=d_x)
        g_in.addmm_(feats[a:b].t(), d_x)
    g_hh = torch.cat([g_hh[:, h:], g_hh[:, :h]], 1).t()  # rows back to r, z, n
    g_bhh = torch.cat([g_ih[h, : 2 * h], g_bn])  # d b_hh_rz = d b_ih_rz = sum of d a_rz
    return [g_in[:-1].t().contiguous(), g_in[-1].clone(),
            g_ih[:h].t().contiguous(), g_ih[h].clone(),
            g_hh.contiguous(), g_bhh, g_out, d_q.sum(0)]


class _AgentUnroll(torch.autograd.Function):
    """One network over padded inputs: ``(features, keep, workspace, *params) -> qs``."""

    @staticmethod
    def forward(ctx: Any, features: torch.Tensor, keep: torch.Tensor, space: Workspace,
                *params: torch.Tensor) -> torch.Tensor:
        packing = Packing.of(features, keep)
        (qs,), saved = _forward(features, packing, [params], space, save=True)
        ctx.space, ctx.packing = space, packing
        ctx.save_for_backward(*saved, *params)
        return qs

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[Any, ...]:
        return (None, None, None,
                *_backward(grads[0], ctx.packing, ctx.space, ctx.saved_tensors))


class _PackedUnroll(torch.autograd.Function):
    """The first of ``G`` networks with gradients, the others (detached) without, over one
    :class:`Packing`: ``(features, packing, workspace, count, *params) -> (qs_1, ..., qs_G)``,
    ``count`` parameters per network."""

    @staticmethod
    def forward(ctx: Any, features: torch.Tensor, packing: Packing, space: Workspace,
                count: int, *params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        nets = [params[i : i + count] for i in range(0, len(params), count)]
        outs, saved = _forward(features, packing, nets, space, save=True)
        ctx.space, ctx.packing = space, packing
        ctx.save_for_backward(*saved, *nets[0])
        ctx.mark_non_differentiable(*outs[1:])
        return tuple(outs)

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple[Any, ...]:
        online = _backward(grads[0], ctx.packing, ctx.space, ctx.saved_tensors)
        return (None, None, None, None, *online, *([None] * (len(grads) - 1) * len(online)))


def unroll_agent(network: AgentNetwork, features: torch.Tensor, keep: torch.Tensor,
                 workspace: Workspace | None = None,
                 packing: Packing | None = None) -> torch.Tensor:
    """Q-values ``(T, N, n_actions)`` of an agent network unrolled over ``T`` steps of ``N``
    sequences, the same maths as stepping it (:meth:`AgentNetwork.forward`) with the hidden
    state zeroed where ``keep`` is 0.

    Args:
        network: an :class:`~cav_nodes.agent_net.AgentNetwork` (``fc_in``, ``gru``, ``fc_out``).
        features: ``(T, N, input_dim)`` float inputs (:func:`~cav_nodes.agent_net.build_inputs`
            of each step), time-major.
        keep: ``(T, N, 1)`` 0/1 float, 0 where the hidden state restarts from zero (row 0 is
            ignored: every sequence starts from zero).
        workspace: buffers to reuse (see :class:`Workspace`); a fresh one if ``None``.
        packing: ``Packing.of(features, keep)`` if already built (it is, otherwise).

    Differentiable in the network's parameters (one autograd node) when gradients are enabled
    and they require them; otherwise only the forward runs. The result is a view of a
    transposed ``(n_actions, T * N)`` tensor (strides ``(N, 1, T * N)``), the layout its
    gather produces fastest.
    """
    return unroll_pair(network, None, features, keep, workspace, packing)[0]


def unroll_pair(online: AgentNetwork, target: AgentNetwork | None, features: torch.Tensor,
                keep: torch.Tensor, workspace: Workspace | None = None,
                packing: Packing | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`unroll_agent` of ``online`` and, in the same ops (one batched product per step
    for both), of ``target`` without gradients (a target network's values are constants of the
    loss): ``(qs_online, qs_target)``, each ``(T, N, n_actions)``; ``qs_target`` is ``None``
    when ``target`` is. Only ``online`` is differentiable (when gradients are enabled and its
    parameters require them)."""
    space = workspace if workspace is not None else Workspace()
    features, keep = features.contiguous(), keep.contiguous()
    if packing is None:
        packing = Packing.of(features, keep)
    params = _params(online)
    nets = [params] + ([tuple(p.detach() for p in _params(target))] if target is not None else [])
    if torch.is_grad_enabled() and any(p.requires_grad for p in params):
        flat = [p for net in nets for p in net]
        outs = _PackedUnroll.apply(features, packing, space, len(params), *flat)
    else:
        with torch.no_grad():
            outs, _ = _forward(features, packing, [tuple(p.detach() for p in net)
                                                   for net in nets], space, save=False)
    return outs[0], (outs[1] if target is not None else None)
