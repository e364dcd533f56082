"""hmlib: a reproducible replication of HeteroMorpheus (Hao et al.) on a Taichi Evolution Gym.

Heavy dependencies (Taichi, torch) load only when the part that needs them is used:
``import hmlib`` is cheap; ``hmlib.make`` starts the simulator.
"""
from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

TASKS: tuple[str, ...] = ("Walker-v0", "UpStepper-v0", "Pusher-v0", "Carrier-v0", "Catcher-v0")
METHODS: tuple[str, ...] = ("hm-d", "hm-n", "metamorph", "amorpheus")
"""The paper's four methods, in the order tables and legends list them."""
EXTENSION_METHODS: tuple[str, ...] = ("hm-nd",)
"""Methods beyond the paper's four that the models also provide (edge types by direction and node type)."""
ALL_METHODS: tuple[str, ...] = METHODS + EXTENSION_METHODS
HM_METHODS: tuple[str, ...] = ("hm-d", "hm-n", "hm-nd")
"""The HeteroMorpheus variants (heterogeneous graphs; the attention analysis is theirs)."""
STAGES: tuple[str, ...] = ("train", "transfer", "attention")
"""The stages of a run's chain, in order (the sweep runs them; train writes the zero-shot curve too)."""
ATTENTION_TASKS: tuple[str, ...] = ("Pusher-v0",)
"""The tasks the attention analysis runs on (the paper's Fig. 5), for :data:`HM_METHODS`."""


def make(task_id: str, body: Any, connections: Any = None, **kwargs: Any):
    """One-body gymnasium environment of ``task_id`` for ``body`` ((H, W) ints, row 0 = top).

    See :func:`hmlib.sim.env.make`.
    """
    from hmlib.sim.env import make as _make

    return _make(task_id, body, connections, **kwargs)
