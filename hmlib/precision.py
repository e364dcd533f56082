"""Compute precision of the runs: "fp32", "bf16", or "auto" (bf16 where the hardware has fast
bfloat16 matrix units, else fp32).

bf16 means: the networks run in bfloat16 (``ActorCritic.set_precision``) with float32 master
weights, float32 gradients and float32 Adam state; log-probabilities, ratios, advantages, value
targets, the losses and the observation normaliser stay float32; checkpoints stay float32.

"auto" resolves per machine: on CPU to bf16 when the CPU lists ``amx_bf16`` or ``avx512_bf16``
(oneDNN's bf16 matmuls run several times faster there than float32 ones), else to fp32, said once
in the log; on CUDA to bf16 when the GPU supports it. The resolved value is what a run records
(checkpoint identity and the ``precision`` column of its rows).
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path

from hmlib.config import PRECISION_CHOICES as CHOICES  # "fp32", "bf16", "auto" (one list)

BF16_CPU_FLAGS: tuple[str, ...] = ("amx_bf16", "avx512_bf16")


def check(precision: str) -> str:
    """``precision`` if it is one of :data:`CHOICES` (ValueError listing them otherwise)."""
    if precision not in CHOICES:
        raise ValueError(f"unknown precision {precision!r}; known: {', '.join(CHOICES)}")
    return precision


@functools.lru_cache(maxsize=1)
def cpu_bf16_flags() -> tuple[str, ...]:
    """The bf16 matrix-unit flags this CPU lists in /proc/cpuinfo (empty where it lists none or
    the file does not exist)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ()
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
            break
    return tuple(f for f in BF16_CPU_FLAGS if f in flags)


_said: set[str] = set()


def _say_once(message: str) -> None:
    if message not in _said:
        _said.add(message)
        print(message, file=sys.stderr, flush=True)


def resolve(precision: str, device: str = "cpu") -> str:
    """The concrete precision ("fp32" | "bf16") of ``precision`` on ``device`` ("cpu" | "cuda")."""
    check(precision)
    if precision != "auto":
        return precision
    if str(device).startswith("cuda"):
        import torch

        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    if cpu_bf16_flags():
        return "bf16"
    _say_once("precision auto: this CPU lists no bf16 matrix units (amx_bf16, avx512_bf16): training in fp32")
    return "fp32"
