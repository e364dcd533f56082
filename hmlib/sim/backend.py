"""Taichi start-up for the simulator: one idempotent ``init``.

Float64 by default (Evogym runs in double precision, simulator.md §4), no fast-math (the parity
tests compare with Evogym to 1e-9, so the compiler must not re-associate or fuse operations), and
the CPU thread count from ``threads`` or the environment variable ``HMLIB_THREADS`` (default 2).
"""
from __future__ import annotations

import os

import taichi as ti

ARCHS: tuple[str, ...] = ("cpu", "cuda")

_state: dict[str, object] = {"arch": None, "threads": None}


def default_threads() -> int:
    """Threads from ``HMLIB_THREADS`` (default 2); ValueError if it is not a positive integer."""
    raw = os.environ.get("HMLIB_THREADS", "2")
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"HMLIB_THREADS must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"HMLIB_THREADS must be a positive integer, got {raw!r}")
    return n


def init(arch: str = "cpu", threads: int | None = None) -> str:
    """Start Taichi once (f64, no fast-math) on ``arch`` ("cpu" or "cuda"); later calls are no-ops.

    ``threads``: CPU threads (None: ``HMLIB_THREADS``, default 2). Asking for a different arch or
    thread count after Taichi has started raises ValueError (Taichi cannot switch in-process
    without dropping every field and kernel). Returns the arch in use.
    """
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}; choose one of {ARCHS}")
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    n_threads = default_threads() if threads is None else threads
    if _state["arch"] is not None:
        if _state["arch"] != arch:
            raise ValueError(f"Taichi already runs on {_state['arch']!r}; cannot switch to {arch!r} "
                             "in the same process")
        if threads is not None and arch == "cpu" and threads != _state["threads"]:
            raise ValueError(f"Taichi already runs with {_state['threads']} CPU threads; cannot "
                             f"switch to {threads} in the same process")
        return arch
    kwargs: dict[str, object] = dict(default_fp=ti.f64, default_ip=ti.i32, fast_math=False,
                                     offline_cache=True, log_level=ti.WARN)
    if arch == "cpu":
        ti.init(arch=ti.cpu, cpu_max_num_threads=n_threads, **kwargs)
    else:
        ti.init(arch=ti.cuda, **kwargs)
        if ti.lang.impl.current_cfg().arch != ti.cuda:
            _reset_state()
            raise ValueError("arch='cuda' was asked for but Taichi could not start CUDA")
    _state["arch"] = arch
    _state["threads"] = n_threads
    return arch


def _reset_state() -> None:
    _state["arch"] = None
    _state["threads"] = None


def current() -> tuple[str | None, int | None]:
    """(arch, threads) in use, or (None, None) before ``init``."""
    return _state["arch"], _state["threads"]  # type: ignore[return-value]
