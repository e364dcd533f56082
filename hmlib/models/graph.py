"""Per-body graph tensors, precomputed once per body and gathered by body index in batches.

A :class:`GraphBatch` holds, for NB bodies of C = 25 cells (row-major, 5x5):
    types     [NB, C] int64   voxel type 0..4
    node_mask [NB, C] bool    non-empty cells (enter the value mean)
    act_mask  [NB, C] bool    actuator cells (types 3, 4: the only cells that produce actions)
    targets   [NB, C] bool    cells updated by message passing (convention dependent)
    adj       [NB, C, C] bool adj[b, t, s]: edge target t <- source s
    rel       [NB, C, C] int64 edge type as a *local* index within the target's type group
              (see :func:`relation_layout`), -1 where no edge; None for models without edge types
    slot_rel  [NB, C, S] int64 the same per neighbour slot: slot k of target t is the cell in
              direction k (morphology.DIRECTIONS; S = 4 or 8), -1 where no edge; None likewise
``batch[idx]`` (idx: int array / tensor / slice / list of body ids) gathers rows, so a minibatch
mixing bodies is ``graphs[body_ids]``. Derived tensors (type-sorted permutation, neighbour-slot masks
tensor) are computed lazily once per GraphBatch and cached, so actor, critic and every layer of a
minibatch share them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np
import torch

from hmlib import morphology as M

CELLS = 25
SHAPE = (5, 5)


@dataclass(frozen=True)
class RelationLayout:
    """How the global edge-type ids of one edge kind are grouped by target type.

    local_of: [n_dirs, 5, 5] int64, local id of (direction, source type, target type), -1 = none;
    groups:   [5, R] int64, groups[tau, r] = global edge-type id of local id r for target type tau
              (-1 rows for types that are never targets); R = local ids per target type;
    n_global: number of global edge types; shared: True when every target type uses the same
              global ids (edge kind "d"), so one matrix stack serves all targets."""
    kind: str
    neighbourhood: int
    convention: str
    local_of: np.ndarray
    groups: np.ndarray
    n_local: int
    n_global: int
    shared: bool


def relation_layout(kind: str, neighbourhood: int = 4, convention: str = "empty-source") -> RelationLayout:
    """Group the edge types of ``kind`` by target type (see :class:`RelationLayout`)."""
    space = M.edge_type_space(kind, neighbourhood, convention)  # [dirs, src, tgt]
    _, tgt_types = M.role_types(convention)
    per_type = {t: np.unique(space[:, :, t][space[:, :, t] >= 0]) for t in tgt_types}
    sizes = {len(v) for v in per_type.values()}
    if len(sizes) != 1:  # never happens for n / d / nd
        raise ValueError(f"edge kind {kind!r}: target types have different relation counts {sizes}")
    n_local = sizes.pop()
    groups = np.full((M.N_TYPES, n_local), -1, dtype=np.int64)
    local_of = np.full(space.shape, -1, dtype=np.int64)
    for t, ids in per_type.items():
        groups[t] = ids
        for r, gid in enumerate(ids):
            local_of[:, :, t][space[:, :, t] == gid] = r
    rows = [tuple(groups[t]) for t in tgt_types]
    return RelationLayout(kind, neighbourhood, convention, local_of, groups, n_local,
                          int(space.max()) + 1, len(set(rows)) == 1)


class TypeGroups(NamedTuple):
    """The type-sorted layout of a batch's flattened [N = B * C] cells.

    perm:   [N'] flat row at each sorted position (N' = N, or more with padding: pad rows read row 0)
    inv:    [N]  sorted position of each flat row
    counts: rows per type 0..4 in the sorted layout (a multiple of ``pad_to`` when padded)
    pad:    [P] the padding positions (P = N' - N); None without padding.
    Padding keeps the row counts of per-type matmuls to a few sizes: oneDNN's bf16 matmuls build
    a kernel per new shape (an addmm of varying rows cost 2.4-2.7 ms against 0.14-0.16 ms for a
    repeated one on this CPU, idle), which made random PPO minibatches ~45% slower than repeated ones."""
    perm: torch.Tensor
    inv: torch.Tensor
    counts: list[int]
    pad: torch.Tensor | None


def _as_index(idx: Any, n: int) -> torch.Tensor:
    if isinstance(idx, slice):
        return torch.arange(n)[idx]
    if isinstance(idx, (int, np.integer)):
        return torch.as_tensor([int(idx)])
    t = torch.as_tensor(np.asarray(idx) if not isinstance(idx, torch.Tensor) else idx)
    if t.dtype == torch.bool:
        return t.nonzero().flatten()
    if t.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8):
        raise ValueError(f"graph index must be integer body ids, got dtype {t.dtype}")
    t = t.long().flatten()
    if t.numel() and (int(t.min()) < -n or int(t.max()) >= n):
        raise ValueError(f"body index out of range for {n} bodies")
    return t


class GraphBatch:
    """Graph tensors of a batch of bodies (see the module docstring)."""

    def __init__(self, types: torch.Tensor, node_mask: torch.Tensor, act_mask: torch.Tensor,
                 targets: torch.Tensor, adj: torch.Tensor, rel: torch.Tensor | None = None,
                 slot_rel: torch.Tensor | None = None, n_local: int = 0):
        self.types, self.node_mask, self.act_mask = types, node_mask, act_mask
        self.targets, self.adj, self.rel, self.slot_rel, self.n_local = targets, adj, rel, slot_rel, n_local
        self._cache: dict[str, Any] = {}

    def _map(self, fn) -> "GraphBatch":
        opt = (lambda t: None if t is None else fn(t))
        return GraphBatch(fn(self.types), fn(self.node_mask), fn(self.act_mask), fn(self.targets), fn(self.adj),
                          opt(self.rel), opt(self.slot_rel), self.n_local)

    def __len__(self) -> int:
        return int(self.types.shape[0])

    @property
    def device(self) -> torch.device:
        return self.types.device

    def __getitem__(self, idx: Any) -> "GraphBatch":
        i = _as_index(idx, len(self)).to(self.types.device)
        return self._map(lambda t: t.index_select(0, i))

    def to(self, device: Any) -> "GraphBatch":
        return self._map(lambda t: t.to(device))

    # ---- lazily derived, cached -------------------------------------------------------------
    def type_groups(self, pad_to: int = 1) -> TypeGroups:
        """Type-sorted order of the flattened [B * C] cells (see :class:`TypeGroups`):
        ``x.flatten(0, 1)[perm]`` lists type-0 cells first, then type 1, ...; with ``pad_to`` > 1
        each type's segment is padded to a multiple of ``pad_to`` rows."""
        key = f"groups-{pad_to}"
        if key not in self._cache:
            if pad_to < 1:
                raise ValueError(f"pad_to must be >= 1, got {pad_to}")
            flat = self.types.reshape(-1)
            perm = torch.argsort(flat, stable=True)
            counts = torch.bincount(flat, minlength=M.N_TYPES).tolist()
            if pad_to == 1:
                inv = torch.empty_like(perm)
                inv[perm] = torch.arange(perm.numel(), device=perm.device)
                self._cache[key] = TypeGroups(perm, inv, counts, None)
            else:
                padded = [-(-n // pad_to) * pad_to for n in counts]
                starts = np.cumsum([0] + padded[:-1])
                pos = torch.cat([torch.arange(n) + int(s0) for n, s0 in zip(counts, starts)]).to(perm.device)
                perm_pad = torch.zeros(sum(padded), dtype=perm.dtype, device=perm.device)  # pad rows read row 0
                perm_pad[pos] = perm
                is_pad = torch.ones(sum(padded), dtype=torch.bool, device=perm.device)
                is_pad[pos] = False
                pad = is_pad.nonzero().flatten()
                inv = torch.empty_like(perm)
                inv[perm] = pos
                self._cache[key] = TypeGroups(perm_pad, inv, padded, pad)
        return self._cache[key]

    def slot_mask(self) -> torch.Tensor:
        """[B, C, S] bool: neighbour slot k of target t carries an edge."""
        if "slot_mask" not in self._cache:
            if self.slot_rel is None:
                raise ValueError("this graph batch has no edge types")
            self._cache["slot_mask"] = self.slot_rel >= 0
        return self._cache["slot_mask"]

    def occupied(self, pad_to: int = 1) -> torch.Tensor:
        """[N] int64 rows of the flattened [B * C] cells that hold a voxel, in order; with
        ``pad_to`` > 1, N is padded to a multiple of ``pad_to`` with the index B * C (a scratch row
        past the last cell)."""
        key = f"occupied-{pad_to}"
        if key not in self._cache:
            if pad_to < 1:
                raise ValueError(f"pad_to must be >= 1, got {pad_to}")
            rows = self.node_mask.reshape(-1).nonzero().flatten()
            pad = (-rows.numel()) % pad_to
            if pad:
                rows = torch.cat([rows, rows.new_full((pad,), self.node_mask.numel())])
            self._cache[key] = rows
        return self._cache[key]

    def key_padding(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """[B, 1, 1, C] additive mask of ``dtype`` (that of the attention scores): 0 for non-empty
        cells, -inf for empty ones."""
        key = f"kpm-{dtype}"
        if key not in self._cache:
            m = torch.zeros(self.node_mask.shape, dtype=dtype, device=self.device)
            self._cache[key] = m.masked_fill(~self.node_mask, float("-inf"))[:, None, None, :]
        return self._cache[key]


def make_graph_batch(bodies: Sequence[Any], layout: RelationLayout | None = None, neighbourhood: int = 4,
                     convention: str = "empty-source") -> GraphBatch:
    """Graph tensors of 5x5 bodies (validated; ValueError on a bad one). With ``layout`` the
    edge types of its kind are stored as local ids; its neighbourhood/convention win."""
    if len(bodies) == 0:
        raise ValueError("need at least one body")
    if layout is not None:
        neighbourhood, convention = layout.neighbourhood, layout.convention
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("types", "node", "act", "tgt", "adj", "rel", "slot")}
    for body in bodies:
        g = M.body_graph(M.validate_body(body, SHAPE), neighbourhood, convention)
        cols["types"].append(g.types)
        cols["node"].append(g.types != M.EMPTY)
        cols["act"].append(np.isin(g.types, (M.H_ACT, M.V_ACT)))
        cols["tgt"].append(g.targets)
        cols["adj"].append(g.adj)
        if layout is not None:
            d = np.maximum(g.direction, 0)
            loc = layout.local_of[d, g.types[None, :], g.types[:, None]]
            rel = np.where(g.adj, loc, -1)
            cols["rel"].append(rel)
            nbr = slot_neighbours(neighbourhood)                     # [C, S], C = outside the grid
            relp = np.concatenate([rel, np.full((CELLS, 1), -1)], 1)  # column C: no edge
            cols["slot"].append(np.take_along_axis(relp, nbr, 1))
    t = {k: torch.from_numpy(np.stack(v)) for k, v in cols.items() if v}
    if layout is None:
        return GraphBatch(t["types"].long(), t["node"], t["act"], t["tgt"], t["adj"])
    return GraphBatch(t["types"].long(), t["node"], t["act"], t["tgt"], t["adj"], t["rel"].long(),
                      t["slot"].long(), layout.n_local)


def slot_neighbours(neighbourhood: int = 4) -> np.ndarray:
    """[C, S] int64: the cell in direction k (morphology.DIRECTIONS) of each cell, C if outside."""
    h, w = SHAPE
    out = np.full((CELLS, neighbourhood), CELLS, dtype=np.int64)
    for r in range(h):
        for c in range(w):
            for k, (_, dr, dc) in enumerate(M.DIRECTIONS[:neighbourhood]):
                if 0 <= r + dr < h and 0 <= c + dc < w:
                    out[r * w + c, k] = (r + dr) * w + c + dc
    return out
