"""Actor-critic wrapper: separate actor and critic networks of one architecture.

Policy: independent Gaussians N(mu_i, 0.9) over the 25 cells; only actuator cells act (the
action of every other cell is 0 and does not enter the log-probability, which is summed over the
actuator cells). Value: mean of the critic's per-cell outputs over the non-empty cells.
Inputs: nodes [B, 25, 8] float32, globals [B, G] float32, graph = graphs[body_ids] (B rows).

Precision: ``compute_dtype`` (float32 by default, or bfloat16; see :meth:`ActorCritic.set_precision`)
is the dtype the two networks run in: inputs are cast to it, the per-cell outputs are returned to
float32 before the Gaussian's log-probabilities, the value mean and everything downstream. The
parameters stay float32 (master weights), and so do their gradients.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import torch
from torch import nn

from hmlib.models.graph import CELLS, GraphBatch, RelationLayout, make_graph_batch

ACTION_STD = 0.9
PRECISIONS: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}


class ActorCritic(nn.Module):
    """See the module docstring. ``factory()`` builds one network mapping (nodes, globals,
    graph, return_attn) -> (per-cell outputs [B, 25], attention list)."""

    def __init__(self, method: str, factory: Callable[[], nn.Module], global_dim: int, node_dim: int = 8,
                 layout: RelationLayout | None = None, neighbourhood: int = 4,
                 convention: str = "empty-source", action_std: float = ACTION_STD):
        super().__init__()
        self.method, self.global_dim, self.node_dim = method, int(global_dim), int(node_dim)
        self.layout, self.neighbourhood, self.convention = layout, neighbourhood, convention
        self.actor = factory()
        self.critic = factory()
        self.register_buffer("log_std", torch.tensor(math.log(action_std)))
        self.compute_dtype: torch.dtype | None = None  # None: the inputs' dtype (fp32)

    def set_precision(self, precision: str) -> "ActorCritic":
        """Run the networks in ``precision`` ("fp32": the inputs' dtype | "bf16"); returns self."""
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; known: {', '.join(PRECISIONS)}")
        self.compute_dtype = None if precision == "fp32" else PRECISIONS[precision]
        return self

    @property
    def precision(self) -> str:
        """The precision the networks run in ("fp32" | "bf16")."""
        return "fp32" if self.compute_dtype is None else "bf16"

    def _run(self, net: nn.Module, nodes: torch.Tensor, globals_: torch.Tensor, graph: GraphBatch,
             return_attn: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """``net`` in ``compute_dtype``: (per-cell outputs [B, 25] in the inputs' dtype, attention)."""
        dt = self.compute_dtype
        if dt is None or dt == nodes.dtype:
            return net(nodes, globals_, graph, return_attn=return_attn)
        out, attn = net(nodes.to(dt), globals_.to(dt), graph, return_attn=return_attn)
        return out.to(nodes.dtype), attn

    # ---- graphs --------------------------------------------------------------------------------
    def graphs(self, bodies: Sequence[Any]) -> GraphBatch:
        """Per-body graph tensors [NB, ...] for this model's edge kind; index with body ids."""
        dev = self.log_std.device
        return make_graph_batch(bodies, self.layout, self.neighbourhood, self.convention).to(dev)

    # ---- helpers -------------------------------------------------------------------------------
    def _check(self, nodes: torch.Tensor, globals_: torch.Tensor, graph: GraphBatch) -> None:
        if nodes.dim() != 3 or nodes.shape[1:] != (CELLS, self.node_dim):
            raise ValueError(f"nodes must be [B, {CELLS}, {self.node_dim}], got {tuple(nodes.shape)}")
        if globals_.dim() != 2 or globals_.shape != (nodes.shape[0], self.global_dim):
            raise ValueError(f"globals must be [B, {self.global_dim}] with B={nodes.shape[0]}, "
                             f"got {tuple(globals_.shape)}")
        if len(graph) != nodes.shape[0]:
            raise ValueError(f"graph holds {len(graph)} rows for a batch of {nodes.shape[0]}: "
                             "pass graphs[body_ids]")

    def _mean(self, nodes, globals_, graph) -> torch.Tensor:
        mu, _ = self._run(self.actor, nodes, globals_, graph)
        return mu * graph.act_mask  # [B, 25], 0 off the actuators

    def _log_prob(self, mu: torch.Tensor, action: torch.Tensor, graph: GraphBatch) -> torch.Tensor:
        std = self.log_std.exp()
        lp = -0.5 * ((action - mu) / std) ** 2 - self.log_std - 0.5 * math.log(2 * math.pi)
        return (lp * graph.act_mask).sum(-1)

    def entropy(self, graph: GraphBatch) -> torch.Tensor:
        """[B] entropy of the action distribution (sum over actuator cells; constant: fixed std)."""
        per_cell = 0.5 + 0.5 * math.log(2 * math.pi) + self.log_std
        return graph.act_mask.sum(-1).to(self.log_std.dtype) * per_cell

    # ---- the contract --------------------------------------------------------------------------
    def value(self, nodes: torch.Tensor, globals_: torch.Tensor, graph: GraphBatch) -> torch.Tensor:
        """[B] mean of the critic's per-cell values over the non-empty cells."""
        self._check(nodes, globals_, graph)
        v, _ = self._run(self.critic, nodes, globals_, graph)
        m = graph.node_mask.to(v.dtype)
        return (v * m).sum(-1) / m.sum(-1)

    def act(self, nodes: torch.Tensor, globals_: torch.Tensor, graph: GraphBatch, deterministic: bool = False,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action [B, 25] (0 off the actuators), log_prob [B], value [B])."""
        self._check(nodes, globals_, graph)
        mu = self._mean(nodes, globals_, graph)
        if deterministic:
            action = mu
        else:
            noise = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            action = (mu + self.log_std.exp() * noise) * graph.act_mask
        return action, self._log_prob(mu, action, graph), self.value(nodes, globals_, graph)

    def mean_action(self, nodes: torch.Tensor, globals_: torch.Tensor, graph: GraphBatch) -> torch.Tensor:
        """[B, 25] deterministic action (the Gaussian mean, 0 off the actuators); actor only."""
        self._check(nodes, globals_, graph)
        return self._mean(nodes, globals_, graph)

    def evaluate_actions(self, nodes: torch.Tensor, globals_: torch.Tensor, graph: GraphBatch,
                         action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log_prob [B], entropy [B], value [B]) of ``action`` [B, 25] (non-actuator entries ignored)."""
        self._check(nodes, globals_, graph)
        if action.shape != (nodes.shape[0], CELLS):
            raise ValueError(f"action must be [B, {CELLS}], got {tuple(action.shape)}")
        mu = self._mean(nodes, globals_, graph)
        return self._log_prob(mu, action, graph), self.entropy(graph), self.value(nodes, globals_, graph)

    @torch.no_grad()
    def attention(self, nodes: torch.Tensor, globals_: torch.Tensor, graph: GraphBatch,
                  net: str = "actor") -> list[torch.Tensor]:
        """Attention per layer, each [B, heads, 25, 25] (row = target / query, column = source / key;
        HM: softmax over the target's neighbours, edge types summed)."""
        self._check(nodes, globals_, graph)
        if net not in ("actor", "critic"):
            raise ValueError(f"net must be 'actor' or 'critic', got {net!r}")
        _, attn = self._run(getattr(self, net), nodes, globals_, graph, return_attn=True)
        return [a.to(nodes.dtype) for a in attn]

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
