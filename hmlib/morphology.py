"""Voxel bodies: validation and Evogym's connectivity helpers.

A body is an (H, W) integer grid, row 0 = top, with the voxel codes below. The experiments use
5x5 bodies; the simulator accepts any size.
"""
from __future__ import annotations

import random
from typing import Any, Sequence

import numpy as np

EMPTY, RIGID, SOFT, H_ACT, V_ACT = 0, 1, 2, 3, 4
VOXEL_NAMES: dict[int, str] = {EMPTY: "empty", RIGID: "rigid", SOFT: "soft", H_ACT: "h-actuator", V_ACT: "v-actuator"}
N_TYPES = 5


def is_connected(body: np.ndarray) -> bool:
    """True iff every non-empty cell is 4-connected to the first non-empty one (False if empty)."""
    body = np.asarray(body)
    filled = body != EMPTY
    if not filled.any():
        return False
    h, w = body.shape
    start = tuple(np.argwhere(filled)[0])
    seen = {start}
    stack = [start]
    while stack:
        r, c = stack.pop()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < h and 0 <= nc < w and filled[nr, nc] and (nr, nc) not in seen:
                seen.add((nr, nc))
                stack.append((nr, nc))
    return len(seen) == int(filled.sum())


def has_actuator(body: np.ndarray) -> bool:
    """True iff the body holds a horizontal or vertical actuator."""
    body = np.asarray(body)
    return bool(np.isin(body, (H_ACT, V_ACT)).any())


def full_connectivity(body: np.ndarray) -> np.ndarray:
    """Evogym's ``get_full_connectivity``: (2, k) flat row-major index pairs of 4-neighbours."""
    body = np.asarray(body)
    h, w = body.shape
    pairs = []
    for r in range(h):
        for c in range(w):
            if body[r, c] == EMPTY:
                continue
            i = r * w + c
            if c + 1 < w and body[r, c + 1] != EMPTY:
                pairs.append((i, i + 1))
            if r + 1 < h and body[r + 1, c] != EMPTY:
                pairs.append((i, i + w))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2).T.copy()


def validate_body(body: Any, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Check a body and return it as an int64 (H, W) array; raise ValueError naming the problem.

    Rejected: not 2-D (or not ``shape`` when given), non-integer values, codes outside 0..4,
    disconnected voxels, no actuator.
    """
    arr = np.asarray(body)
    if arr.ndim != 2 or 0 in arr.shape:
        raise ValueError(f"body must be a non-empty 2-D grid, got shape {arr.shape}")
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"body must have shape {tuple(shape)}, got {arr.shape}")
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"body must hold integer voxel codes, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise ValueError("body must hold integer voxel codes, got non-integer values")
    arr = arr.astype(np.int64)
    bad = np.setdiff1d(np.unique(arr), list(VOXEL_NAMES))
    if bad.size:
        raise ValueError(f"unknown voxel type(s) {bad.tolist()}: codes are 0 empty, 1 rigid, 2 soft, "
                         "3 horizontal actuator, 4 vertical actuator")
    if not (arr != EMPTY).any():
        raise ValueError("body is empty: it has no voxel")
    if not is_connected(arr):
        raise ValueError("body is disconnected: every voxel must be 4-connected to the others")
    if not has_actuator(arr):
        raise ValueError("body has no actuator (voxel type 3 or 4)")
    return arr


# Evogym's sample_robot distribution: pd [0.6, 0.2, 0.2, 0.2, 0.2] normalised over 0..4.
SAMPLE_PD: tuple[float, ...] = (3 / 7, 1 / 7, 1 / 7, 1 / 7, 1 / 7)


def _draw(rng: random.Random, pd: Sequence[float]) -> int:
    u = rng.uniform(0, 1)
    total = 0.0
    for i, p in enumerate(pd):
        total += p
        if u <= total:
            return i
    return len(pd) - 1


def sample_body(rng: random.Random, shape: tuple[int, int] = (5, 5),
                pd: Sequence[float] = SAMPLE_PD) -> np.ndarray:
    """One body drawn like Evogym's ``sample_robot``: cells i.i.d. from ``pd`` (Python ``random``),
    rejected until connected and with an actuator. Returns an int64 ``shape`` array."""
    pd = np.asarray(pd, dtype=float) / float(np.sum(pd))
    while True:
        body = np.array([[_draw(rng, pd) for _ in range(shape[1])] for _ in range(shape[0])], dtype=np.int64)
        if is_connected(body) and has_actuator(body):
            return body
