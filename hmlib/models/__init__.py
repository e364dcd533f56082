"""The controllers: ``build(method, global_dim, **overrides) -> ActorCritic``.

Methods: hm-n, hm-d, hm-nd (HeteroMorpheus with edge types by node types, by direction, by both),
amorpheus, metamorph. Overrides go to the network (e.g. ``dropout=0.1``, ``n_layers=1``) except
the graph options ``neighbourhood`` (4 or 8) and ``convention`` ("empty-source" default,
"empty-target" = the original code's), which HM methods take.
"""
from __future__ import annotations

import inspect
from typing import Any

from hmlib import ALL_METHODS
from hmlib.models.graph import GraphBatch, RelationLayout, make_graph_batch, relation_layout
from hmlib.models.hgt import HeteroMorpheus
from hmlib.models.policy import ActorCritic
from hmlib.models.transformer import AMORPHEUS, METAMORPH, TransformerNet, amorpheus, metamorph, use_full_pass

HM_KINDS = {"hm-n": "n", "hm-d": "d", "hm-nd": "nd"}
METHODS: tuple[str, ...] = ALL_METHODS  # every method the models provide (hmlib's one registry)
_GRAPH_DEFAULTS: dict[str, Any] = {"neighbourhood": 4, "convention": "empty-source"}
_GRAPH_KEYS = tuple(_GRAPH_DEFAULTS)
#: the Transformer baselines: (factory, the options in which it differs from TransformerNet's defaults)
_BASELINES: dict[str, tuple[Any, dict[str, Any]]] = {"amorpheus": (amorpheus, AMORPHEUS),
                                                     "metamorph": (metamorph, METAMORPH)}

__all__ = ["ActorCritic", "GraphBatch", "METHODS", "build", "default_options", "make_graph_batch",
           "relation_layout", "RelationLayout", "n_params", "use_full_pass"]


def _options(fn: Any) -> dict[str, inspect.Parameter]:
    """The keyword options of a network's constructor (what an override may name)."""
    return {name: p for name, p in inspect.signature(fn).parameters.items()
            if name not in ("self", "global_dim", "layout")}


def _allowed(fn: Any) -> set[str]:
    return set(_options(fn))


def _defaults(fn: Any) -> dict[str, Any]:
    return {name: p.default for name, p in _options(fn).items() if p.default is not inspect.Parameter.empty}


def default_options(method: str) -> dict[str, Any]:
    """Every option :func:`build` takes for ``method``, with the value it uses when not overridden
    (ValueError on an unknown method)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    if method in HM_KINDS:
        return {**_defaults(HeteroMorpheus.__init__), **_GRAPH_DEFAULTS}
    return {**_defaults(TransformerNet.__init__), **_BASELINES[method][1]}


def build(method: str, global_dim: int, **overrides: Any) -> ActorCritic:
    """The actor-critic of ``method`` for ``global_dim`` global features (ValueError on an unknown
    method, a bad global_dim or an unknown override)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    if not isinstance(global_dim, int) or global_dim < 1:
        raise ValueError(f"global_dim must be a positive int, got {global_dim!r}")
    graph = {k: overrides.pop(k) for k in _GRAPH_KEYS if k in overrides}
    if method in HM_KINDS:
        allowed = _allowed(HeteroMorpheus.__init__)
        bad = sorted(set(overrides) - allowed)
        if bad:
            raise ValueError(f"unknown option(s) {bad} for {method}; known: {sorted(allowed | set(_GRAPH_KEYS))}")
        graph = {**_GRAPH_DEFAULTS, **graph}
        layout = relation_layout(HM_KINDS[method], graph["neighbourhood"], graph["convention"])
        node_dim = overrides.get("node_dim", 8)
        return ActorCritic(method, lambda: HeteroMorpheus(global_dim, layout, **overrides), global_dim,
                           node_dim=node_dim, layout=layout, neighbourhood=layout.neighbourhood,
                           convention=layout.convention)
    if graph:
        raise ValueError(f"{method} takes no graph options {sorted(graph)}")
    allowed = _allowed(TransformerNet.__init__)
    bad = sorted(set(overrides) - allowed)
    if bad:
        raise ValueError(f"unknown option(s) {bad} for {method}; known: {sorted(allowed)}")
    fn = _BASELINES[method][0]
    return ActorCritic(method, lambda: fn(global_dim, **overrides), global_dim,
                       node_dim=overrides.get("node_dim", 8))


def n_params(method: str, global_dim: int = 2, **overrides: Any) -> int:
    """Parameters of the actor + critic of ``method``."""
    return build(method, global_dim, **overrides).n_params()
