"""The two Transformer baselines: Amorpheus and MetaMorph (as in the paper's code, cleaned up: docs/deviations.md).

Both use pre-LayerNorm residual blocks (LN -> multi-head self-attention -> residual;
LN -> Linear(d, ff) -> ReLU -> Linear(ff, d) -> residual) over the 25 cells, with dropout 0 by
default. The input embedding is Linear(in -> d) with weights uniform +-0.1 times sqrt(d), as in
the original code.
"""
from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from hmlib import morphology as M
from hmlib.models.common import Decoder, LayerNorm, Linear, cast, mlp, shape_bucket, softmax
from hmlib.models.graph import CELLS, GraphBatch


def take_rows(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Rows ``rows`` [N] (``GraphBatch.occupied``) of x [M, k]; the scratch index M reads zeros."""
    return torch.cat([x, x.new_zeros(1, x.shape[1])]).index_select(0, rows)


def put_rows(y: torch.Tensor, rows: torch.Tensor, m: int) -> torch.Tensor:
    """y [N, k] placed at the rows ``rows`` [N] of zeros [m, k] (the inverse of :func:`take_rows`;
    rows at the scratch index m are dropped)."""
    return y.new_zeros(m + 1, y.shape[1]).index_copy(0, rows, y)[:m]


class Block(nn.Module):
    """Pre-LN Transformer block. x: [B, C, d]; mask: additive [B, 1, 1, C] (or None)."""

    def __init__(self, d_model: int, heads: int, ff: int, dropout: float = 0.0):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model {d_model} is not divisible by heads {heads}")
        self.h, self.dk = heads, d_model // heads
        self.ln1, self.ln2 = LayerNorm(d_model), LayerNorm(d_model)
        self.qkv = Linear(d_model, 3 * d_model)
        self.proj = Linear(d_model, d_model)
        self.ff = nn.Sequential(Linear(d_model, ff), nn.ReLU(), nn.Dropout(dropout), Linear(ff, d_model))
        self.drop = nn.Dropout(dropout)
        self.p = dropout
        nn.init.xavier_uniform_(self.qkv.weight)
        nn.init.zeros_(self.qkv.bias)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None, return_attn: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, c, _ = x.shape
        o, attn = self._attend(self.qkv(self.ln1(x)), b, c, mask, return_attn)
        x = x + self.drop(self.proj(o))
        x = x + self.drop(self.ff(self.ln2(x)))
        return x, attn

    def forward_packed(self, h: torch.Tensor, rows: torch.Tensor, b: int, c: int, mask: torch.Tensor
                       ) -> torch.Tensor:
        """The block on the occupied cells only. h: [N, d], the rows ``rows`` [N] of the
        flattened [B * C] cells (row B * C: scratch); mask: additive [B, 1, 1, C] that hides every
        other cell as a key. Returns [N, d]: the rows :meth:`forward` gives those cells."""
        d = h.shape[1]
        qkv = self.qkv(self.ln1(h))  # [N, 3d]
        o, _ = self._attend(put_rows(qkv, rows, b * c), b, c, mask, False)  # [B, C, d]
        h = h + self.drop(self.proj(take_rows(o.reshape(b * c, d), rows)))
        return h + self.drop(self.ff(self.ln2(h)))

    def _attend(self, qkv: torch.Tensor, b: int, c: int, mask: torch.Tensor | None, return_attn: bool
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Multi-head attention of qkv [B, C, 3d] (or [B * C, 3d]): ([B, C, d], attention [B, h, C, C] or None)."""
        q, k, v = qkv.view(b, c, 3, self.h, self.dk).permute(2, 0, 3, 1, 4)  # [B,h,C,dk]
        # bfloat16: explicit attention (CPU's bf16 scaled_dot_product_attention is ~4x slower)
        if return_attn or qkv.dtype != torch.float32:
            s = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(self.dk))
            if mask is not None:
                s = s + mask
            attn = softmax(s, -1)
            o = F.dropout(attn, self.p, self.training) @ v
        else:
            attn = None
            o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                               dropout_p=self.p if self.training else 0.0)
        return o.transpose(1, 2).reshape(b, c, self.h * self.dk), attn


EMBED_BIASES: tuple[str, ...] = ("zero", "default")


def _embed(d_in: int, d_model: int, bias: str = "zero") -> Linear:
    """Linear(d_in -> d_model), weights U(+-0.1); bias "zero", or "default": PyTorch's Linear
    default U(+-1/sqrt(d_in)) (what the paper's code and the original MetaMorph keep)."""
    if bias not in EMBED_BIASES:
        raise ValueError(f"embed_bias must be one of {', '.join(EMBED_BIASES)}, got {bias!r}")
    lin = Linear(d_in, d_model)
    nn.init.uniform_(lin.weight, -0.1, 0.1)
    if bias == "zero":
        nn.init.zeros_(lin.bias)
    else:
        bound = 1.0 / math.sqrt(d_in)
        nn.init.uniform_(lin.bias, -bound, bound)
    return lin


class TransformerNet(nn.Module):
    """Shared body of both baselines; per-cell scalar output [B, C].

    global_mode "input": globals appended to every cell's input (Amorpheus);
    "decoder": MLP_g(globals) joined before the decoder (MetaMorph). Options the paper's code
    differs in (``--set model.<option>=...``): ``pos_std`` (position-embedding init std; the
    paper's code and the original MetaMorph use 1.0), ``mask_empty`` (False: empty cells take part
    as keys), ``embed_bias`` ("default": PyTorch's Linear bias init instead of zeros),
    ``identical_layers`` (True: every block starts as a copy of the first, as the layers of
    PyTorch's ``nn.TransformerEncoder``, which the paper's code and the original MetaMorph
    deep-copy from one layer; False: each block drawn on its own)."""

    #: with ``mask_empty``, run the blocks on the occupied cells only (False: on all 25, the
    #: reference path; the outputs at occupied cells agree to rounding)
    occupied_only: bool = True

    def __init__(self, global_dim: int, node_dim: int = 8, d_model: int = 128, heads: int = 2,
                 n_layers: int = 3, ff: int = 256, dropout: float = 0.0, global_mode: str = "input",
                 pos_embedding: bool = False, pos_std: float = 0.02, mask_empty: bool = False,
                 final_norm: bool = True, global_hidden: tuple[int, ...] = (64, 64),
                 decoder_hidden: tuple[int, ...] = (), type_embedding: bool = False, embed_bias: str = "zero",
                 identical_layers: bool = False):
        super().__init__()
        if global_mode not in ("input", "decoder"):
            raise ValueError(f"global_mode must be 'input' or 'decoder', got {global_mode!r}")
        self.global_mode, self.mask_empty, self.scale = global_mode, mask_empty, math.sqrt(d_model)
        self.embed = _embed(node_dim + (global_dim if global_mode == "input" else 0), d_model, embed_bias)
        self.pos = nn.Parameter(torch.randn(CELLS, d_model) * pos_std) if pos_embedding else None
        self.types = nn.Embedding(M.N_TYPES, d_model) if type_embedding else None
        if self.types is not None:
            nn.init.normal_(self.types.weight, 0.0, 0.02)
        self.drop = nn.Dropout(dropout)
        if identical_layers:
            first = Block(d_model, heads, ff, dropout)
            self.layers = nn.ModuleList([first] + [copy.deepcopy(first) for _ in range(n_layers - 1)])
        else:
            self.layers = nn.ModuleList(Block(d_model, heads, ff, dropout) for _ in range(n_layers))
        self.norm = LayerNorm(d_model) if final_norm else None
        if global_mode == "decoder":
            self.glob = mlp([global_dim, *global_hidden], final_act=True)
            self.decoder = Decoder(d_model + global_hidden[-1], decoder_hidden)
        else:
            self.glob = None
            self.decoder = Decoder(d_model, decoder_hidden)

    def forward(self, nodes: torch.Tensor, globals_: torch.Tensor, g: GraphBatch,
                return_attn: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        b, c, _ = nodes.shape
        inp = nodes
        if self.global_mode == "input":
            inp = torch.cat([nodes, globals_.unsqueeze(1).expand(-1, c, -1)], -1)
        x = self.embed(inp) * self.scale
        if self.pos is not None:
            x = x + cast(self.pos, x.dtype)
        if self.types is not None:
            x = x + (self.types(g.types) if x.dtype == self.types.weight.dtype
                     else cast(self.types.weight, x.dtype)[g.types])
        x = self.drop(x)
        mask = g.key_padding(x.dtype) if self.mask_empty else None
        if self.mask_empty and self.occupied_only and not return_attn:
            return self._forward_occupied(x, globals_, g, mask), []
        attn = []
        for layer in self.layers:
            x, a = layer(x, mask, return_attn)
            if return_attn:
                attn.append(a)
        if self.norm is not None:
            x = self.norm(x)
        return self.decoder(x, self.glob(globals_) if self.glob is not None else None), attn

    def _forward_occupied(self, x: torch.Tensor, globals_: torch.Tensor, g: GraphBatch, mask: torch.Tensor
                          ) -> torch.Tensor:
        """forward's blocks and decoder with empty cells masked, computed on the occupied cells
        only (their outputs are those of the full pass; an empty cell's is the decoder's of a zero
        state, which the policy never reads). x: [B, C, d] embedded input -> [B, C]."""
        b, c, d = x.shape
        rows = g.occupied(shape_bucket(x.dtype))  # [N]
        h = take_rows(x.reshape(b * c, d), rows)  # [N, d]
        for layer in self.layers:
            h = layer.forward_packed(h, rows, b, c, mask)
        if self.norm is not None:
            h = self.norm(h)
        full = put_rows(h, rows, b * c).view(b, c, d)
        return self.decoder(full, self.glob(globals_) if self.glob is not None else None)


def use_full_pass(model: nn.Module) -> int:
    """Switch every :class:`TransformerNet` in ``model`` that masks empty cells to the reference
    pass over all cells (``occupied_only = False`` on the instance; same outputs to rounding, for
    A/B benchmarks). Returns how many networks were switched (0: nothing in ``model`` skips cells)."""
    nets = [m for m in model.modules() if isinstance(m, TransformerNet) and m.mask_empty]
    for m in nets:
        m.occupied_only = False
    return len(nets)


#: the options in which each baseline differs from :class:`TransformerNet`'s defaults
AMORPHEUS: dict = dict(d_model=128, heads=2, n_layers=3, ff=256, global_mode="input", pos_embedding=False,
                       mask_empty=False, final_norm=True, decoder_hidden=())
METAMORPH: dict = dict(d_model=128, heads=1, n_layers=5, ff=1024, global_mode="decoder", pos_embedding=True,
                       mask_empty=True, final_norm=False, decoder_hidden=(64,))


def amorpheus(global_dim: int, **kw) -> TransformerNet:
    """Amorpheus: embed 128, 3 layers, 2 heads, ff 256, globals appended to the node input, final
    LayerNorm, decoder Linear(128 -> 1); no position embedding, no mask (configurable)."""
    return TransformerNet(global_dim, **{**AMORPHEUS, **kw})


def metamorph(global_dim: int, **kw) -> TransformerNet:
    """MetaMorph: embed 128, 5 layers, 1 head, ff 1024, learnt position embedding, key-padding
    mask on empty cells, no final norm, MLP_g [G -> 64 -> 64] before the decoder [192 -> 64 -> 1]."""
    return TransformerNet(global_dim, **{**METAMORPH, **kw})
