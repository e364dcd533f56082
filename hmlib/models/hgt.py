"""HeteroMorpheus: a Heterogeneous Graph Transformer over the 25 cells of a voxel robot.

Shapes: B batch, C = 25 cells, d = 128 model width, h heads of d_k = d / h, R local edge types per
target type (d: 4 directions; n: 5 source types; nd: 20 = direction x source type).

HGT layer (one per ``n_layers``), per target t and head:
    k_s, v_s = K[tau(s)] x_s, V[tau(s)] x_s          (sources)      q_t = Q[tau(t)] x_t (targets)
    alpha_ts = softmax over the target's neighbours s of <q_t, k_s> / sqrt(d_k)
    agg_t    = sum_s alpha_ts E[edge(t, s)] v_s     (edge-type message matrices, d_k x d_k)
    x_t     <- x_t + A[tau(t)] GELU(concat_heads agg_t)
Non-target cells are never updated. Type-specific maps (K, Q, V, A, input encoder) are applied by
each cell's TRUE type with grouped matmuls over the type-sorted cells of the whole batch.
The aggregation uses linearity: agg_t = sum_r E_r (sum_{s: edge(t,s)=r} alpha_ts v_s), i.e. one
batched matmul of the relation-split attention [B*h, C*R, C] with v, then one matmul per target
type with the stacked [R*d_k, d_k] message matrices of that type.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hmlib import morphology as M
from hmlib.models.common import Decoder, TypedLinear, mlp, split_sorted
from hmlib.models.graph import CELLS, GraphBatch, RelationLayout


class HGTLayer(nn.Module):
    """One HGT layer; see the module docstring. ``per_head_messages``: one E per (edge type, head)
    instead of one shared by the heads (the original shares them)."""

    def __init__(self, layout: RelationLayout, d_model: int = 128, heads: int = 2,
                 per_head_messages: bool = False):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model {d_model} is not divisible by heads {heads}")
        self.layout, self.d, self.h, self.dk = layout, d_model, heads, d_model // heads
        src_types, tgt_types = M.role_types(layout.convention)
        self.kv = TypedLinear(d_model, 2 * d_model, src_types)
        self.q = TypedLinear(d_model, d_model, tgt_types)
        self.out = TypedLinear(d_model, d_model, tgt_types)
        he = heads if per_head_messages else 1
        self.msg = nn.Parameter(torch.empty(layout.n_global, he, self.dk, self.dk))
        std = math.sqrt(2.0 / (2 * self.dk))  # Xavier normal per d_k x d_k matrix
        nn.init.normal_(self.msg, 0.0, std)
        self.register_buffer("groups", torch.from_numpy(layout.groups.clip(min=0)), persistent=False)
        self.tgt_types = tuple(tgt_types)

    def _messages(self, tau: int) -> torch.Tensor:
        """Stacked message matrices of target type tau: [he, R * d_k, d_k]."""
        e = self.msg.index_select(0, self.groups[tau])  # [R, he, dk, dk]
        return e.permute(1, 0, 2, 3).reshape(e.shape[1], -1, self.dk)

    def forward(self, x: torch.Tensor, g: GraphBatch, return_attn: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x: [B, C, d] -> ([B, C, d], attention [B, h, C, C] or None)."""
        b, c, d = x.shape
        h, dk, r = self.h, self.dk, self.layout.n_local
        perm, inv, counts = g.type_groups()
        xs = split_sorted(x.reshape(b * c, d), perm, counts)
        kv = self.kv.sorted_forward(xs).index_select(0, inv)     # [B*C, 2d]
        q = self.q.sorted_forward(xs).index_select(0, inv)       # [B*C, d]
        k, v = kv.view(b, c, 2, h, dk).permute(2, 0, 3, 1, 4)    # [B, h, C, dk] each
        q = q.view(b, c, h, dk).transpose(1, 2)
        scores = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(dk))   # [B, h, C(t), C(s)]
        adj = g.adj.unsqueeze(1)
        scores = scores.masked_fill(~adj, -1e9)
        alpha = torch.softmax(scores, -1) * adj                  # rows without neighbours -> 0
        a_rel = alpha.unsqueeze(3) * g.rel_onehot(x.dtype).unsqueeze(1)   # [B, h, C, R, C]
        u = a_rel.reshape(b * h, c * r, c) @ v.reshape(b * h, c, dk)      # [B*h, C*R, dk]
        u = u.view(b, h, c, r * dk).transpose(1, 2).reshape(b * c, h, r * dk)
        us = split_sorted(u, perm, counts)
        outs = []
        for tau, seg in enumerate(us):
            if seg.shape[0] == 0:
                continue
            rr = self.out.row[tau]
            if rr < 0:  # never a target: no update
                outs.append(seg.new_zeros(seg.shape[0], d))
                continue
            e = self._messages(tau)                               # [he, R*dk, dk]
            if e.shape[0] == 1:
                agg = seg @ e[0]                                  # [n, h, dk]
            else:
                agg = torch.einsum("nhk,hkj->nhj", seg, e)
            agg = F.gelu(agg.reshape(-1, d))
            outs.append(torch.addmm(self.out.bias[rr], agg, self.out.weight[rr]))
        upd = torch.cat(outs, 0).index_select(0, inv).view(b, c, d)
        return x + upd, (alpha if return_attn else None)


class HeteroMorpheus(nn.Module):
    """The HM network: per-cell scalar output [B, C] from nodes [B, C, 8], globals [B, G].

    per-type Linear(8 -> d) + tanh (true types) + learnt position embedding [C, d]
    -> n_layers HGT layers -> LayerNorm(d) -> concat MLP_g(globals) [G -> 64 -> 64, ReLU]
    -> decoder [d + 64 -> 64 -> 1] per cell."""

    def __init__(self, global_dim: int, layout: RelationLayout, node_dim: int = 8, d_model: int = 128,
                 heads: int = 2, n_layers: int = 3, global_hidden: tuple[int, ...] = (64, 64),
                 decoder_hidden: tuple[int, ...] = (64,), dropout: float = 0.0, pos_std: float = 0.02,
                 per_head_messages: bool = False):
        super().__init__()
        self.layout = layout
        self.encoder = TypedLinear(node_dim, d_model, range(M.N_TYPES), gain=5.0 / 3.0)  # tanh gain
        self.pos = nn.Parameter(torch.randn(CELLS, d_model) * pos_std)
        self.drop = nn.Dropout(dropout)
        self.layers = nn.ModuleList(HGTLayer(layout, d_model, heads, per_head_messages) for _ in range(n_layers))
        self.norm = nn.LayerNorm(d_model)
        self.glob = mlp([global_dim, *global_hidden], final_act=True)
        self.decoder = Decoder(d_model + global_hidden[-1], decoder_hidden)

    def encode(self, nodes: torch.Tensor, g: GraphBatch, return_attn: bool = False,
               return_states: bool = False) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Node states after the layers and LayerNorm [B, C, d]; attention per layer; states per
        layer (input embedding first, before the norm)."""
        b, c, f = nodes.shape
        perm, inv, counts = g.type_groups()
        x = torch.tanh(self.encoder.sorted_forward(split_sorted(nodes.reshape(b * c, f), perm, counts)))
        x = self.drop(x.index_select(0, inv).view(b, c, -1) + self.pos)
        attn, states = [], [x] if return_states else []
        for layer in self.layers:
            x, a = layer(x, g, return_attn)
            if return_attn:
                attn.append(a)
            if return_states:
                states.append(x)
        return self.norm(x), attn, states

    def forward(self, nodes: torch.Tensor, globals_: torch.Tensor, g: GraphBatch,
                return_attn: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        h, attn, _ = self.encode(nodes, g, return_attn)
        return self.decoder(h, self.glob(globals_)), attn
