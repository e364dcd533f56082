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
from hmlib.models.graph import CELLS, GraphBatch, RelationLayout, slot_neighbours


class HGTLayer(nn.Module):
    """One HGT layer; see the module docstring. ``per_head_messages``: one E per (edge type, head)
    instead of one shared by the heads (the original shares them).

    Neighbours are handled as S = 4 (or 8) slots per target, one per direction: the states are
    laid on the 5x5 grid, padded to 7x7, and the neighbour in direction k is a shifted view (no
    gather, no dense 25 x 25 attention). Parameters: kv [source types, d, 2d], q and out
    [target types, d, d] (TypedLinear), msg [edge types, 1 or h, d_k, d_k]."""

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
        self.register_buffer("nbr", torch.from_numpy(slot_neighbours(layout.neighbourhood)), persistent=False)
        self.offsets = [(dr, dc) for _, dr, dc in M.DIRECTIONS[:layout.neighbourhood]]
        # edge kind "d": local relation id == slot (direction) for every target type
        self.slot_is_relation = layout.shared and layout.n_local == layout.neighbourhood

    def _messages(self, tau: int) -> torch.Tensor:
        """Stacked message matrices of target type tau: [he, R * d_k, d_k]."""
        e = self.msg.index_select(0, self.groups[tau])  # [R, he, dk, dk]
        return e.permute(1, 0, 2, 3).reshape(e.shape[1], -1, self.dk)

    @staticmethod
    def _msg_apply(u: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """u: [n, h, K], e: [he, K, dk] -> [n, h, dk]."""
        if e.shape[0] == 1:
            return u @ e[0]
        return (u.transpose(0, 1) @ e).transpose(0, 1)

    def _kvq(self, xs: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """Type-sorted [k | v | q] rows [N, 3d]; zeros where a type has no such map."""
        d, parts = self.d, []
        for tau, seg in enumerate(xs):
            if seg.shape[0] == 0:
                continue
            rs, rt = self.kv.row[tau], self.q.row[tau]
            if rs >= 0 and rt >= 0:
                w = torch.cat([self.kv.weight[rs], self.q.weight[rt]], 1)
                parts.append(torch.addmm(torch.cat([self.kv.bias[rs], self.q.bias[rt]]), seg, w))
            elif rs >= 0:
                parts.append(F.pad(torch.addmm(self.kv.bias[rs], seg, self.kv.weight[rs]), (0, d)))
            else:
                parts.append(F.pad(torch.addmm(self.q.bias[rt], seg, self.q.weight[rt]), (2 * d, 0)))
        return torch.cat(parts, 0)

    def forward(self, x: torch.Tensor, g: GraphBatch, return_attn: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x: [B, C, d] -> ([B, C, d], attention [B, h, C, C] or None)."""
        b, c, d = x.shape
        h, dk, n_slots = self.h, self.dk, len(self.offsets)
        perm, inv, counts = g.type_groups()
        xs = split_sorted(x.reshape(b * c, d), perm, counts)
        kvq = self._kvq(xs).index_select(0, inv).view(b, 5, 5, 3 * d)
        q = kvq[..., 2 * d:].unflatten(-1, (h, dk))                    # [B, 5, 5, h, dk]
        kvp = F.pad(kvq[..., :2 * d], (0, 0, 1, 1, 1, 1))              # [B, 7, 7, 2d]
        scale = 1.0 / math.sqrt(dk)
        kv_slots = [kvp[:, 1 + dr:6 + dr, 1 + dc:6 + dc] for dr, dc in self.offsets]
        scores = torch.stack([(q * s[..., :d].unflatten(-1, (h, dk))).sum(-1) for s in kv_slots], -1)
        mask = g.slot_mask().view(b, 5, 5, 1, n_slots)
        alpha = torch.softmax(scores.mul(scale).masked_fill(~mask, -1e9), -1) * mask  # [B, 5, 5, h, S]
        u = torch.stack([alpha[..., k:k + 1] * s[..., d:].unflatten(-1, (h, dk))
                         for k, s in enumerate(kv_slots)], 4)          # [B, 5, 5, h, S, dk]
        u = u.view(b * c, h, n_slots, dk)
        if self.slot_is_relation:
            agg = self._msg_apply(u.view(b * c, h, n_slots * dk), self._messages(self.out.types[0]))
            aggs = split_sorted(F.gelu(agg.reshape(b * c, d)), perm, counts)
        else:
            us = split_sorted(u, perm, counts)
            rels = split_sorted(g.slot_rel.reshape(b * c, n_slots), perm, counts)
        outs = []
        for tau in range(len(counts)):
            n = counts[tau]
            if n == 0:
                continue
            rr = self.out.row[tau]
            if rr < 0:  # never a target: no update
                outs.append(x.new_zeros(n, d))
                continue
            if self.slot_is_relation:
                a = aggs[tau]
            else:
                r = self.layout.n_local
                idx = rels[tau].clamp_min(0).view(n, 1, n_slots, 1).expand(n, h, n_slots, dk)
                bins = us[tau].new_zeros(n, h, r, dk).scatter_add(2, idx, us[tau])
                a = F.gelu(self._msg_apply(bins.view(n, h, r * dk), self._messages(tau)).reshape(n, d))
            outs.append(torch.addmm(self.out.bias[rr], a, self.out.weight[rr]))
        upd = torch.cat(outs, 0).index_select(0, inv).view(b, c, d)
        attn = None
        if return_attn:  # dense [B, h, C, C]: row = target, column = source
            dense = alpha.new_zeros(b, c, h, c + 1)
            idx = self.nbr.view(1, c, 1, n_slots).expand(b, c, h, n_slots)
            dense.scatter_(3, idx, alpha.reshape(b, c, h, n_slots))
            attn = dense[..., :c].transpose(1, 2)
        return x + upd, attn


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
