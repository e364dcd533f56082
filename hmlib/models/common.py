"""Building blocks shared by the networks: grouped per-type linear maps, MLPs, init helpers."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn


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
        ws, bs = self.unbound()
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

    def unbound(self) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
        """Per-type weight and bias views (``unbind``: one backward op, not one zero-filled
        gradient per indexed type)."""
        return self.weight.unbind(0), self.bias.unbind(0)


def split_sorted(x_flat: torch.Tensor, perm: torch.Tensor, counts: list[int]) -> tuple[torch.Tensor, ...]:
    """Rows of ``x_flat`` [N, ...] in type-sorted order, split into per-type segments (views)."""
    return x_flat.index_select(0, perm).split(counts, 0)


def mlp(sizes: Sequence[int], act: type[nn.Module] = nn.ReLU, final_act: bool = False) -> nn.Sequential:
    """Linear layers of ``sizes`` with ``act`` between (and after the last if ``final_act``)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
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
