"""Compute precision of the runs: "fp32", "bf16", or "auto" (bf16 where the hardware has fast
bfloat16 matrix units, else fp32).

bf16 means: the networks run in bfloat16 (``ActorCritic.set_precision``) with float32 master
weights, float32 gradients and float32 Adam state; log-probabilities, ratios, advantages, value
targets, the losses and the observation normaliser stay float32; checkpoints stay float32.

"auto" resolves per machine: on CPU to bf16 when the CPU lists ``amx_bf16`` or ``avx512_bf16``
(oneDNN's bf16 matmuls run several times faster there than float32 ones), else to fp32, said once
in the log; on CUDA to bf16 when the GPU supports it. The resolved value is what a run records
(the ``precision`` of its checkpoints and the ``precision`` column of each of its rows).

Precision belongs to the machine, not to a file: a trained model that is used rather than trained
further (evaluated, rendered, analysed) computes in :func:`for_use` of the precision asked for
("auto" by default), whatever precision it was trained in. Without bf16 units torch emulates bf16
matmuls about 20-30x slower than fp32 ones, so an explicit "bf16" there is obeyed but said once.

``HMLIB_CPU_BF16=1`` (or ``0``) makes this process act as if the CPU had (or had no) bf16 matrix
units, so that both paths can be exercised on any machine (tests, benchmarks).
"""
from __future__ import annotations

import argparse
import functools
import os
import sys
from pathlib import Path

from hmlib.config import PRECISION_CHOICES as CHOICES  # "fp32", "bf16", "auto" (one list)

BF16_CPU_FLAGS: tuple[str, ...] = ("amx_bf16", "avx512_bf16")
#: environment variable overriding the detection: "1" acts as if the CPU had bf16 units, "0" as if not
CPU_BF16_ENV = "HMLIB_CPU_BF16"


def check(precision: str) -> str:
    """``precision`` if it is one of :data:`CHOICES` (ValueError listing them otherwise)."""
    if precision not in CHOICES:
        raise ValueError(f"unknown precision {precision!r}; known: {', '.join(CHOICES)}")
    return precision


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """Every flag this CPU lists in /proc/cpuinfo (empty where the file does not exist)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_bf16_flags() -> tuple[str, ...]:
    """The bf16 matrix-unit flags (:data:`BF16_CPU_FLAGS`) this CPU lists in /proc/cpuinfo (empty
    where it lists none or the file does not exist)."""
    flags = cpu_flags()
    return tuple(f for f in BF16_CPU_FLAGS if f in flags)


def cpu_has_bf16() -> bool:
    """Whether this CPU counts as having bf16 matrix units: :data:`CPU_BF16_ENV` when set ("1" | "0"),
    else whether it lists one of :data:`BF16_CPU_FLAGS`."""
    raw = os.environ.get(CPU_BF16_ENV, "").strip()
    if raw:
        if raw not in ("0", "1"):
            raise ValueError(f"{CPU_BF16_ENV} must be 1 or 0, got {raw!r}")
        return raw == "1"
    return bool(cpu_bf16_flags())


def bf16_is_fast(device: str = "cpu") -> bool:
    """Whether bf16 runs natively on ``device`` ("cpu": bf16 matrix units, :func:`cpu_has_bf16`;
    "cuda": a GPU that supports bf16)."""
    if str(device).startswith("cuda"):
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return cpu_has_bf16()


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
        return "bf16" if bf16_is_fast(device) else "fp32"
    if cpu_has_bf16():
        return "bf16"
    _say_once("precision auto: this CPU lists no bf16 matrix units (amx_bf16, avx512_bf16): computing in fp32")
    return "fp32"


def warn_if_emulated(precision: str, device: str = "cpu") -> None:
    """Say once when a concrete ``precision`` is bf16 on a device without native bf16."""
    if precision == "bf16" and not bf16_is_fast(device):
        where = "this GPU" if str(device).startswith("cuda") else "this CPU (no amx_bf16 / avx512_bf16)"
        _say_once(f"precision bf16 was asked for, but {where} has no bf16 units: torch emulates it, about 20-30x "
                  f"slower than fp32 (use --precision auto or fp32)")


def for_use(precision: str = "auto", device: str = "cpu", trained: str | None = None) -> str:
    """The precision ("fp32" | "bf16") a trained model computes in when it is used, not trained:
    ``precision`` ("auto" | "fp32" | "bf16") resolved on ``device``; ``trained`` (the precision the
    model was trained in, a fact about its file) only adds a note to the log when it differs."""
    out = resolve(precision, device)
    warn_if_emulated(out, device)
    if trained is not None and trained != out:
        _say_once(f"trained in {trained}, computing in {out} on this machine (precision {precision})")
    return out


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """``--precision auto|fp32|bf16`` of the commands that use a trained model (default auto)."""
    parser.add_argument("--precision", default="auto", choices=list(CHOICES),
                        help="compute precision of the trained model on this machine (default auto: bf16 where "
                             "the CPU or GPU has bf16 units, else fp32; a policy file keeps what it trained in)")


def measurable(precisions: list[str], device: str = "cpu", force: bool = False) -> list[str]:
    """The precisions a benchmark times: ``precisions`` without bf16 where ``device`` has no bf16
    units (said in one line; timing torch's emulation takes minutes for nothing), unless ``force``."""
    if force or "bf16" not in precisions or bf16_is_fast(device):
        return list(precisions)
    kept = [p for p in precisions if p != "bf16"] or ["fp32"]
    print(f"bench: {'this GPU' if str(device).startswith('cuda') else 'this CPU'} has no bf16 units (amx_bf16, "
          f"avx512_bf16): bf16 would be emulated (about 20-30x slower); measuring {', '.join(kept)} only "
          f"(--force-bf16 times the emulation)", flush=True)
    return kept


def add_force_bf16_argument(parser: argparse.ArgumentParser) -> None:
    """``--force-bf16`` of the benchmarks: time bf16 even where it is emulated."""
    parser.add_argument("--force-bf16", action="store_true",
                        help="time bf16 even on a CPU or GPU without bf16 units (emulated: minutes per step)")
