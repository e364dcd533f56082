"""The Taichi re-implementation of Evolution Gym: scene building, engine, tasks and envs.

``hmlib.sim.VecEnv`` and ``hmlib.sim.make`` load lazily (they start Taichi on first use).
"""
from __future__ import annotations

from typing import Any

from hmlib.sim.build import TASK_IDS, Scene, SceneObject, build_scene

__all__ = ["TASK_IDS", "Scene", "SceneObject", "build_scene", "VecEnv", "Obs", "make"]


def __getattr__(name: str) -> Any:
    if name in ("VecEnv", "Obs", "make"):
        from hmlib.sim import env

        return getattr(env, name)
    raise AttributeError(f"module 'hmlib.sim' has no attribute {name!r}")
