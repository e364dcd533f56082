"""Building blocks shared by the networks: grouped per-type linear maps, MLPs, init helpers.

Precision: every block runs in the dtype of its input (float32 or bfloat16). Parameters stay
float32 (the master weights the optimiser updates); in bfloat16 each one is cast once per call,
and that cast is part of the autograd graph, so gradients reach the float32 parameters as float32.
In float32 the casts are no-ops and the numbers are those of the plain torch modules.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from hmlib.models.graph import TypeGroups


SHAPE_BUCKET: int = 64
"""Rows per type segment are padded to a multiple of this in bfloat16 / float16 (see
:class:`hmlib.models.graph.TypeGroups`: oneDNN builds a kernel per new matmul shape)."""


def shape_bucket(dtype: torch.dtype) -> int:
    """``pad_to`` of :meth:`GraphBatch.type_groups` for a compute dtype: :data:`SHAPE_BUCKET` in
    bfloat16 / float16, 1 (no padding, the numbers of before) in float32 / float64."""
    return SHAPE_BUCKET if dtype in (torch.bfloat16, torch.float16) else 1


def cast(p: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor | None:
    """``p`` in ``dtype`` (differentiable; ``p`` itself when it already is)."""
    if p is None or p.dtype == dtype:
        return p
    return p.to(dtype)


def softmax(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax computed in float32 and returned in ``x``'s dtype (CPU's bfloat16 softmax over
    short rows is ~3x slower than float32's, and less accurate)."""
    if x.dtype not in (torch.bfloat16, torch.float16):
        return torch.softmax(x, dim)
    return torch.softmax(x.float(), dim).to(x.dtype)


class Linear(nn.Linear):
    """``nn.Linear`` that runs in its input's dtype (same parameters and state-dict keys)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == self.weight.dtype:
            return F.linear(x, self.weight, self.bias)
        return F.linear(x, cast(self.weight, x.dtype), cast(self.bias, x.dtype))


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` that runs in its input's dtype (same parameters and state-dict keys)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == self.weight.dtype:
            return super().forward(x)
        return F.layer_norm(x, self.normalized_shape, cast(self.weight, x.dtype), cast(self.bias, x.dtype), self.eps)


class TypedLinear(nn.Module):
    """One affine map per node type, applied to each row by its type (grouped matmuls).

    Only the listed ``types`` get weights; rows of other types get zeros. Weights are
    Xavier-uniform per [d_in, d_out] matrix (not over the whole stacked tensor), biases zero.
    weight: [T, d_in, d_out], bias: [T, d_out]."""

    def __init__(self, d_in: int, d_out: int, types: Sequence[int], n_types: int = 5, gain: float = 1.0):
        super().__init__()
        self.d_in, self.d_out, self.types = d_in, d_out, tuple(int(t) for t in types)
        row = [-1] * n_types
        for i, t in enumerate(self.types):
            row[t] = i
        self.row = tuple(row)  # type -> parameter row, -1 = no weights
        self.weight = nn.Parameter(torch.empty(len(self.types), d_in, d_out))
        self.bias = nn.Parameter(torch.zeros(len(self.types), d_out))
        bound = gain * math.sqrt(6.0 / (d_in + d_out))
        nn.init.uniform_(self.weight, -bound, bound)

    def sorted_forward(self, segments: Sequence[torch.Tensor]) -> torch.Tensor:
        """segments[t]: [n_t, ..., d_in] rows of type t (type-sorted order) -> [sum n_t, ..., d_out]."""
        outs = []
        ws, bs = self.unbound(segments[0].dtype if len(segments) else self.weight.dtype)
        for t, seg in enumerate(segments):
            if seg.shape[0] == 0:
                continue
            r = self.row[t]
            if r < 0:
                outs.append(seg.new_zeros(*seg.shape[:-1], self.d_out))
            elif seg.dim() == 2:
                outs.append(torch.addmm(bs[r], seg, ws[r]))
            else:
                outs.append(seg @ ws[r] + bs[r])
        return torch.cat(outs, 0)

    def unbound(self, dtype: torch.dtype | None = None) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
        """Per-type weight and bias views in ``dtype`` (default: the parameters'); ``unbind``: one
        backward op, not one zero-filled gradient per indexed type; one cast for all types."""
        if dtype is None or dtype == self.weight.dtype:
            return self.weight.unbind(0), self.bias.unbind(0)
        return cast(self.weight, dtype).unbind(0), cast(self.bias, dtype).unbind(0)


class _GatherRows(torch.autograd.Function):
    """``x.index_select(0, idx)`` whose backward is the gather ``grad.index_select(0, back)`` with
    the rows ``back_zero`` (indices) set to 0: the same numbers as index_select's scatter-add backward
    when ``idx`` is a permutation (``back`` its inverse), or a type-sorted layout with padding
    (:class:`hmlib.models.graph.TypeGroups`), without its zero-fill and scatter."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, idx: torch.Tensor, back: torch.Tensor,
                back_zero: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(back, back_zero)
        return x.index_select(0, idx)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        back, back_zero = ctx.saved_tensors
        g = grad.index_select(0, back)
        if back_zero is not None:
            g.index_fill_(0, back_zero, 0)
        return g, None, None, None


def permute_rows(x: torch.Tensor, idx: torch.Tensor, back: torch.Tensor,
                 back_zero: torch.Tensor | None = None) -> torch.Tensor:
    """Rows ``idx`` of ``x`` [N, ...]; the gradient is gathered back by ``back`` (rows of
    ``back_zero`` get none): see :class:`_GatherRows`."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _GatherRows.apply(x, idx, back, back_zero)
    return x.index_select(0, idx)


def sort_rows(x_flat: torch.Tensor, groups: TypeGroups) -> torch.Tensor:
    """Rows of ``x_flat`` [N, ...] in type-sorted order [N', ...] (padding rows included);
    ``groups`` = ``GraphBatch.type_groups(pad_to)``; :func:`unsort` is its inverse."""
    return permute_rows(x_flat, groups.perm, groups.inv)


def split_sorted(x_flat: torch.Tensor, groups: TypeGroups) -> tuple[torch.Tensor, ...]:
    """:func:`sort_rows`, split into per-type segments (views)."""
    return sort_rows(x_flat, groups).split(groups.counts, 0)


def unsort(x_sorted: torch.Tensor, groups: TypeGroups) -> torch.Tensor:
    """Type-sorted rows [N', ...] back in the batch's cell order [N, ...] (padding rows dropped;
    the inverse of :func:`split_sorted`)."""
    return permute_rows(x_sorted, groups.inv, groups.perm, groups.pad)


def mlp(sizes: Sequence[int], act: type[nn.Module] = nn.ReLU, final_act: bool = False) -> nn.Sequential:
    """Linear layers of ``sizes`` with ``act`` between (and after the last if ``final_act``)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or final_act:
            layers.append(act())
    return nn.Sequential(*layers)


def small_init_(layer: nn.Linear, bound: float = 0.01) -> nn.Linear:
    """Weights uniform in [-bound, bound], bias 0 (the output layers of the decoders)."""
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.zeros_(layer.bias)
    return layer


class Decoder(nn.Module):
    """Per-cell head: concat(node state [B, C, d], global code [B, g]) -> MLP -> [B, C]."""

    def __init__(self, d_in: int, hidden: Sequence[int]):
        super().__init__()
        self.net = mlp([d_in, *hidden, 1])
        small_init_(self.net[-1])

    def forward(self, h: torch.Tensor, g: torch.Tensor | None = None) -> torch.Tensor:
        if g is not None:
            h = torch.cat([h, g.unsqueeze(1).expand(-1, h.shape[1], -1)], -1)
        return self.net(h).squeeze(-1)
