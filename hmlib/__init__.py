"""hmlib: a reproducible replication of HeteroMorpheus (Hao et al.) on a Taichi Evolution Gym.

Heavy dependencies (Taichi, torch) load only when the part that needs them is used:
``import hmlib`` is cheap; ``hmlib.make`` starts the simulator.
"""
from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

TASKS: tuple[str, ...] = ("Walker-v0", "UpStepper-v0", "Pusher-v0", "Carrier-v0", "Catcher-v0")
METHODS: tuple[str, ...] = ("hm-d", "hm-n", "metamorph", "amorpheus")


def make(task_id: str, body: Any, connections: Any = None, **kwargs: Any):
    """One-body gymnasium environment of ``task_id`` for ``body`` ((H, W) ints, row 0 = top).

    See :func:`hmlib.sim.env.make`.
    """
    from hmlib.sim.env import make as _make

    return _make(task_id, body, connections, **kwargs)
