"""HeteroMorpheus: a Heterogeneous Graph Transformer over the 25 cells of a voxel robot.

Shapes: B batch, C = 25 cells, d = 128 model width, h heads of d_k = d / h, R local edge types per
target type (d: 4 directions; n: 5 source types; nd: 20 = direction x source type).

HGT layer (one per ``n_layers``), per target t and head:
    k_s, v_s = K[tau(s)] x_s, V[tau(s)] x_s          (sources)      q_t = Q[tau(t)] x_t (targets)
    alpha_ts = softmax over the target's neighbours s of <q_t, k_s> / sqrt(d_k)
    agg_t    = sum_s alpha_ts E[edge(t, s)] v_s     (edge-type message matrices, d_k x d_k)
    x_t     <- x_t + A[tau(t)] GELU(concat_heads agg_t)
Non-target cells are never updated. Type-specific maps (K, Q, V, A, input encoder) are applied by
each cell's TRUE type with grouped matmuls over the type-sorted cells of the whole batch (one
matmul per type, K|V|Q fused). The residual stream stays in that type-sorted order through the
layers (``HGTLayer.forward_sorted``); only K|V|Q and the aggregate visit cell order.

Implementation (dense, batched, no loop over samples or cells): each target has S = 4 (or 8)
neighbour slots, one per direction. Scores: one q k^T per sample and head (25 x 25) read at the
slots. Messages are formed on the source side: edge(t, s) depends only on the source's type and a
"context" of the target (its direction from the source for D; its type for N; both for ND), so
each source computes m[s, ctx] = E[edge(ctx, type(s))] v_s for its n_ctx contexts (one matmul per
source type, or one for all when the kind ignores the source type, as D does). The aggregate is
one batched matmul of the relation-split attention [B*h, C, C*n_ctx] (alpha placed at column
source * n_ctx + context) with m [B*h, C*n_ctx, d_k]. When a source has more contexts than a
target has slots (ND: 16 > 4), the layer aggregates on the target side instead: each target bins
alpha * v of its slots by edge type and applies its type's stacked [R*d_k, d_k] message matrices
(one matmul per target type); both paths give the same numbers (tested).
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hmlib import morphology as M
from hmlib.models.common import (Decoder, LayerNorm, TypedLinear, cast, mlp, shape_bucket, sort_rows, split_sorted,
                                 unsort)
from hmlib.models.graph import CELLS, GraphBatch, RelationLayout, TypeGroups, slot_neighbours


def slot_softmax(scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax over the last (neighbour-slot) axis, 0 on masked slots: scores [..., S], mask
    broadcastable bool. float32/float64: torch's softmax (the numbers of before bf16 existed).
    bfloat16: written out in float32 (torch's softmax over rows of 4 costs ~30x more per element
    than these few vectorised ops, and bf16 softmax is less accurate), the result cast back."""
    if scores.dtype not in (torch.bfloat16, torch.float16):
        return torch.softmax(scores.masked_fill(~mask, -1e9), -1) * mask
    s = scores.float().masked_fill(~mask, -1e9)
    e = (s - s.amax(-1, keepdim=True)).exp() * mask
    return (e / e.sum(-1, keepdim=True).clamp_min(1e-30)).to(scores.dtype)


class HGTLayer(nn.Module):
    """One HGT layer; see the module docstring. ``per_head_messages``: one E per (edge type, head)
    instead of one shared by the heads (the original shares them).

    Parameters: kv [source types, d, 2d], q and out [target types, d, d] (TypedLinear),
    msg [edge types, 1 or h, d_k, d_k]."""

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
        nbr = torch.from_numpy(slot_neighbours(layout.neighbourhood))      # [C, S], C = outside the grid
        self.register_buffer("nbr", nbr, persistent=False)
        self.register_buffer("nbr0", torch.where(nbr == CELLS, 0, nbr), persistent=False)  # safe index
        # source-side messages: a source s sends E[edge(t, s)] v_s, and edge(t, s) depends only on
        # the source type and a "context" of the target: (direction if the kind uses it) x
        # (target type if the kind uses it). ctx_ids[src type, context] = global edge-type id.
        use_dir, use_tgt = layout.kind in ("d", "nd"), layout.kind in ("n", "nd")
        n_dir, n_tgt = (layout.neighbourhood if use_dir else 1), (len(tgt_types) if use_tgt else 1)
        self.n_ctx = n_dir * n_tgt
        space = M.edge_type_space(layout.kind, layout.neighbourhood, layout.convention)
        ctx_ids = np.zeros((M.N_TYPES, self.n_ctx), dtype=np.int64)
        for sigma in src_types:
            for k in range(n_dir):
                for i in range(n_tgt):
                    ctx_ids[sigma, k * n_tgt + i] = space[k, sigma, tgt_types[i] if use_tgt else tgt_types[0]]
        assert (ctx_ids[list(src_types)] >= 0).all()
        self.register_buffer("ctx_ids", torch.from_numpy(ctx_ids), persistent=False)
        self.src_shared = bool((ctx_ids[list(src_types)] == ctx_ids[src_types[0]]).all())
        tgt_index = np.full(M.N_TYPES, -1, dtype=np.int64)
        tgt_index[list(tgt_types)] = np.arange(len(tgt_types))
        self.register_buffer("tgt_index", torch.from_numpy(tgt_index if use_tgt else np.zeros(M.N_TYPES, np.int64)),
                             persistent=False)
        self.register_buffer("slot_dir", torch.arange(layout.neighbourhood) * n_tgt if use_dir
                             else torch.zeros(layout.neighbourhood, dtype=torch.long), persistent=False)
        self.src_types = tuple(src_types)
        # many contexts per source (ND: 16): aggregate on the target side instead (measured faster)
        self.target_side = self.n_ctx > layout.neighbourhood
        self.register_buffer("groups", torch.from_numpy(layout.groups.clip(min=0)), persistent=False)

    @staticmethod
    def _msg_apply(u: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """u: [n, h, K] @ e: [he, K, dk] (he = 1: shared by the heads) -> [n, h, dk]."""
        if e.shape[0] == 1:
            return u @ e[0]
        return (u.transpose(0, 1) @ e).transpose(0, 1)

    def _src_messages(self, sigma: int, dtype: torch.dtype) -> torch.Tensor:
        """Message matrices a source of type sigma uses, side by side over the contexts:
        [he, d_k, n_ctx * d_k]."""
        e = cast(self.msg, dtype).index_select(0, self.ctx_ids[sigma])  # [n_ctx, he, dk, dk]
        return e.permute(1, 2, 0, 3).reshape(e.shape[1], self.dk, -1)

    def _columns(self, g: GraphBatch) -> torch.Tensor:
        """[B, C, S] column of the relation-split source axis (source * n_ctx + context) that
        slot k of target t reads; 0 where the slot has no edge (its attention weight is 0)."""
        key = ("cols", self.layout.kind, self.layout.neighbourhood, self.layout.convention)
        if key not in g._cache:
            ctx = self.slot_dir.view(1, 1, -1) + self.tgt_index[g.types].clamp_min(0).unsqueeze(-1)
            col = self.nbr.unsqueeze(0) * self.n_ctx + ctx
            g._cache[key] = torch.where(g.slot_mask(), col, torch.zeros_like(col))
        return g._cache[key]

    def _kvq(self, xs: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """Type-sorted [k | v | q] rows [N, 3d]; zeros where a type has no such map."""
        d, parts = self.d, []
        dt = next((seg.dtype for seg in xs), self.kv.weight.dtype)
        (wkv, bkv), (wq, bq) = self.kv.unbound(dt), self.q.unbound(dt)
        for tau, seg in enumerate(xs):
            if seg.shape[0] == 0:
                continue
            rs, rt = self.kv.row[tau], self.q.row[tau]
            if rs >= 0 and rt >= 0:
                parts.append(torch.addmm(torch.cat([bkv[rs], bq[rt]]), seg, torch.cat([wkv[rs], wq[rt]], 1)))
            elif rs >= 0:
                parts.append(F.pad(torch.addmm(bkv[rs], seg, wkv[rs]), (0, d)))
            else:
                parts.append(F.pad(torch.addmm(bq[rt], seg, wq[rt]), (2 * d, 0)))
        return torch.cat(parts, 0)

    def forward(self, x: torch.Tensor, g: GraphBatch, return_attn: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x: [B, C, d] -> ([B, C, d], attention [B, h, C, C] or None)."""
        b, c, d = x.shape
        groups = g.type_groups(shape_bucket(x.dtype))
        y, attn = self.forward_sorted(sort_rows(x.reshape(b * c, d), groups), g, groups, return_attn)
        return unsort(y, groups).view(b, c, d), attn

    def forward_sorted(self, x: torch.Tensor, g: GraphBatch, groups: TypeGroups, return_attn: bool = False
                       ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The layer on type-sorted rows: x [N', d] (``groups`` = ``g.type_groups(...)``, padding
        rows included) -> ([N', d], attention [B, h, C, C] or None). A stack of layers keeps its
        residual stream in this order, so only K|V|Q and the aggregate change order per layer."""
        b, c = g.types.shape
        h, dk, n_slots = self.h, self.dk, self.nbr.shape[1]
        kvq_sorted = self._kvq(x.split(groups.counts, 0))
        kvq = unsort(kvq_sorted, groups).view(b, c, 3, h, dk)
        kh, vh, qh = kvq.permute(2, 0, 3, 1, 4).contiguous().unbind(0)      # [B, h, C, dk] each
        # scores: one dense q k^T per (sample, head) (25 x 25, cheap), read at the S neighbour slots
        sd = qh @ kh.transpose(-1, -2)                                       # [B, h, C, C]
        nbr0 = self.nbr0.view(1, 1, c, n_slots).expand(b, h, c, n_slots)
        scores = sd.gather(3, nbr0) * (1.0 / math.sqrt(dk))                  # [B, h, C, S]
        mask = g.slot_mask().unsqueeze(1)                                    # [B, 1, C, S]
        alpha = slot_softmax(scores, mask)                                  # [B, h, C, S]
        if self.target_side:
            aggs = self._aggregate_target_side(alpha, kvq, g, groups)
        else:
            aggs = split_sorted(F.gelu(self._aggregate_source_side(alpha, vh, kvq_sorted, g, groups)), groups)
        upd = self.out.sorted_forward(aggs)                                  # [N', d], 0 for non-targets
        attn = None
        if return_attn:  # dense [B, h, C, C]: row = target, column = source
            attn = alpha.new_zeros(b, h, c, c).scatter_add(3, nbr0, alpha)
        return x + upd, attn

    def _aggregate_source_side(self, alpha: torch.Tensor, vh: torch.Tensor, kvq_sorted: torch.Tensor,
                               g: GraphBatch, groups: TypeGroups) -> torch.Tensor:
        """sum_s alpha_ts E[edge(t, s)] v_s with the messages formed per source: [B*C, d]."""
        b, h, c, n_slots = alpha.shape
        d, dk, n_ctx = self.d, self.dk, self.n_ctx
        # messages on the source side: m[b, h, s, ctx] = E[ctx_ids[type(s), ctx]] v_s
        if self.src_shared:
            e = self._src_messages(self.src_types[0], vh.dtype)                        # [he, dk, n_ctx*dk]
            m = vh @ (e[0] if e.shape[0] == 1 else e.unsqueeze(0))           # [B, h, C, n_ctx*dk]
        else:
            parts = []
            for sigma, seg in enumerate(kvq_sorted.split(groups.counts, 0)):
                n = seg.shape[0]
                if n == 0:
                    continue
                if self.kv.row[sigma] < 0:  # never a source
                    parts.append(seg.new_zeros(n, h, n_ctx * dk))
                    continue
                v = seg[:, d:2 * d].reshape(n, h, dk)
                e = self._src_messages(sigma, v.dtype)
                if e.shape[0] == 1:  # one 2-D matmul (a 3-D one would broadcast e to [n, dk, n_ctx*dk])
                    parts.append((v.reshape(n * h, dk) @ e[0]).view(n, h, n_ctx * dk))
                else:
                    parts.append((v.transpose(0, 1) @ e).transpose(0, 1))
            m = unsort(torch.cat(parts, 0), groups).view(b, c, h, n_ctx * dk).transpose(1, 2)
        m = m.reshape(b, h, c * n_ctx, dk)
        # aggregation: relation-split attention [B, h, C, C * n_ctx] @ messages
        cols = self._columns(g).unsqueeze(1).expand(b, h, c, n_slots)
        a_rel = alpha.new_zeros(b, h, c, c * n_ctx).scatter_add(3, cols, alpha)  # alpha = 0 off the edges
        return (a_rel @ m).transpose(1, 2).reshape(b * c, d)                 # [B*C, d]

    def _aggregate_target_side(self, alpha: torch.Tensor, kvq: torch.Tensor, g: GraphBatch,
                               groups: TypeGroups) -> tuple[torch.Tensor, ...]:
        """The same aggregate, GELU applied, per target type in type-sorted order: each target
        bins alpha * v of its slots by local edge type (RelationLayout) and applies its type's
        stacked [R * d_k, d_k] message matrices. Cheaper when sources have many contexts (ND)."""
        b, h, c, n_slots = alpha.shape
        d, dk, r = self.d, self.dk, self.layout.n_local
        v_ext = F.pad(kvq[:, :, 1], (0, 0, 0, 0, 0, 1))                      # [B, C + 1, h, dk]
        v_n = v_ext.index_select(1, self.nbr.view(-1)).view(b, c, n_slots, h, dk)
        u = alpha.permute(0, 2, 3, 1).contiguous().unsqueeze(-1) * v_n       # [B, C, S, h, dk]
        us = split_sorted(u.view(b * c, n_slots, h, dk), groups)
        rels = split_sorted(g.slot_rel.reshape(b * c, n_slots), groups)
        out = []
        for tau, (seg, rel) in enumerate(zip(us, rels)):
            n = seg.shape[0]
            if self.out.row[tau] < 0 or n == 0:  # never a target: no update
                out.append(seg.new_zeros(n, d))
                continue
            idx = rel.clamp_min(0).view(n, n_slots, 1, 1).expand(n, n_slots, h, dk)
            bins = seg.new_zeros(n, r, h, dk).scatter_add(1, idx, seg).transpose(1, 2).reshape(n, h, r * dk)
            e = cast(self.msg, seg.dtype).index_select(0, self.groups[tau])  # [R, he, dk, dk]
            e = e.permute(1, 0, 2, 3).reshape(e.shape[1], r * dk, dk)
            out.append(F.gelu(self._msg_apply(bins, e).reshape(n, d)))
        return tuple(out)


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
        self.norm = LayerNorm(d_model)
        self.glob = mlp([global_dim, *global_hidden], final_act=True)
        self.decoder = Decoder(d_model + global_hidden[-1], decoder_hidden)

    def encode(self, nodes: torch.Tensor, g: GraphBatch, return_attn: bool = False,
               return_states: bool = False) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Node states after the layers and LayerNorm [B, C, d]; attention per layer; states per
        layer (input embedding first, before the norm)."""
        b, c, f = nodes.shape
        groups = g.type_groups(shape_bucket(nodes.dtype))
        # the residual stream stays type-sorted through the layers ([N', d], padding rows included)
        x = torch.tanh(self.encoder.sorted_forward(split_sorted(nodes.reshape(b * c, f), groups)))
        x = self.drop(x + cast(self.pos, x.dtype).index_select(0, groups.perm % c))

        def in_cell_order(rows: torch.Tensor) -> torch.Tensor:  # [N', d] -> [B, C, d]
            return unsort(rows, groups).view(b, c, -1)

        attn, states = [], [in_cell_order(x)] if return_states else []
        for layer in self.layers:
            x, a = layer.forward_sorted(x, g, groups, return_attn)
            if return_attn:
                attn.append(a)
            if return_states:
                states.append(in_cell_order(x))
        return self.norm(in_cell_order(x)), attn, states

    def forward(self, nodes: torch.Tensor, globals_: torch.Tensor, g: GraphBatch,
                return_attn: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        h, attn, _ = self.encode(nodes, g, return_attn)
        return self.decoder(h, self.glob(globals_)), attn
