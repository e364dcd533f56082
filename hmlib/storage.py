"""Durable files of the runs: where each lives, atomic writes, the results CSVs (locked appends
and rewrites, rows of files that predate a column), checkpoints and the stages' status sidecars.

The layout (the one place that says it; runners write it, :mod:`hmlib.results` reads it):

- ``results/train/<task>/<method>/seed<S>.csv``     phase "train",    split "train"
- ``results/transfer/<task>/<method>/seed<S>.csv``  phase "finetune", split "unseen"; iteration 0 = zero-shot
- ``results/zeroshot/<task>/<method>/seed<S>.csv``  phase "zeroshot": the frozen policy at each training evaluation
- ``results/stats/<train|transfer>/<task>/<method>/seed<S>.csv``: per-iteration PPO diagnostics
- ``results/attention/<task>/<method>/seed<S>.csv`` (+ ``.npz``): stable rank per rollout step and layer
- ``results/policies/<profile>/<robots>/<task>/<method>/seed<S>[-finetune].pt``: exported policies
  (:mod:`hmlib.policies`); profile and robot set are folder levels (as in ``checkpoints/``)
  because a CSV holds rows of several profiles and robot sets while a file holds one policy
- ``checkpoints/<profile>/<robots>/<task>/<method>/seed<S>/``: ``latest.pt`` (the last evaluation),
  ``best.pt``, ``partial.pt`` (the last iteration since, with the envs' state), ``finetune_*.pt``
  and the ``*.json`` status of each stage

Every write is atomic (a temporary file in the same folder, fsync, rename) or an fsynced append
under an exclusive lock, so a run killed at any moment leaves whole files, and two runs sharing a
results CSV (an ablation beside its base run) never lose each other's rows. Checkpoints load with
``torch.load(weights_only=True)``: loading never executes code.
"""
from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import os
from pathlib import Path
from typing import Any, Iterator, Sequence

from hmlib.robots import resolve_robots


# ----------------------------------------------------------------------------- layout

KINDS: dict[str, tuple[str, str]] = {  # kind -> (phase, split)
    "train": ("train", "train"),
    "transfer": ("finetune", "unseen"),
    "zeroshot": ("zeroshot", "unseen"),  # the frozen policy at each training evaluation (iteration: training's)
}
#: the kinds of run that write per-iteration PPO diagnostics (zero-shot rows come from training's)
STATS_KINDS: tuple[str, ...] = ("train", "transfer")
#: columns of a train/transfer CSV, in the order :mod:`hmlib.experiments` writes them;
#: ``continued_from``: empty, or the iteration N of the policy file a training went on from after
#: its checkpoints were lost (:mod:`hmlib.experiments.continuation`; rows past N only)
RESULT_COLUMNS: tuple[str, ...] = (
    "task", "method", "seed", "profile", "robots", "phase", "iteration", "env_steps", "body", "split",
    "eval_return", "eval_return_stochastic", "precision", "wall_s", "continued_from", "version",
)
#: columns of a transfer CSV: the result columns and ``train_iteration``, the training iteration the
#: fine-tuning started from (a file from before the column reads empty: the profile's last iteration,
#: the only start there was)
TRANSFER_COLUMNS: tuple[str, ...] = RESULT_COLUMNS + ("train_iteration",)
#: columns of a per-iteration PPO diagnostics CSV (``<results>/stats/<train|transfer>/<task>/<method>/seed<S>.csv``):
#: means over the update's minibatches, the rollout's mean raw reward, episodes ended, seconds
STATS_COLUMNS: tuple[str, ...] = (
    "task", "method", "seed", "profile", "robots", "phase", "iteration", "env_steps", "pg_loss", "v_loss",
    "approx_kl", "clipfrac", "explained_variance", "grad_norm", "mean_raw_reward", "episodes_done",
    "rollout_s", "update_s", "precision", "continued_from", "version",
)
#: columns of an attention CSV as written; ``robots`` and ``train_iteration`` (how far the training
#: run had trained when analysed) are optional when reading (older files lack them)
ATTENTION_COLUMNS: tuple[str, ...] = (
    "task", "method", "seed", "profile", "robots", "train_iteration", "body", "step", "layer", "stable_rank",
    "reward", "version",
)
OPTIONAL_ATTENTION_COLUMNS = ("robots", "train_iteration")


def result_columns(kind: str) -> tuple[str, ...]:
    """The columns a ``kind`` CSV is written with: :data:`TRANSFER_COLUMNS` for "transfer", else
    :data:`RESULT_COLUMNS`."""
    return TRANSFER_COLUMNS if kind == "transfer" else RESULT_COLUMNS


def result_path(results_dir: str | Path, kind: str, task: str, method: str, seed: int, ext: str = "csv") -> Path:
    """``<results_dir>/<kind>/<task>/<method>/seed<seed>.<ext>``."""
    if kind not in (*KINDS, "attention"):
        raise ValueError(f"unknown results kind {kind!r}; known: {', '.join((*KINDS, 'attention'))}")
    return Path(results_dir) / kind / task / method / f"seed{int(seed)}.{ext}"


def policy_path(results_dir: str | Path, profile: str, task: str, method: str, seed: int,
                finetune: bool = False, robots: str | None = None) -> Path:
    """``<results_dir>/policies/<profile>/<robots>/<task>/<method>/seed<S>[-finetune].pt`` (an
    exported policy; ``robots`` None / "default": the task's default set, as the runs resolve it).

    Profile and robot set are folder levels, as in ``checkpoints/`` (unlike the CSVs, which hold
    rows of several profiles and robot sets): one file holds one policy."""
    return Path(results_dir) / "policies" / str(profile) / resolve_robots(task, robots) / task / method / \
        f"seed{int(seed)}{'-finetune' if finetune else ''}.pt"


def stats_path(results_dir: str | Path, kind: str, task: str, method: str, seed: int) -> Path:
    """``<results_dir>/stats/<kind>/<task>/<method>/seed<seed>.csv``: the per-iteration PPO
    diagnostics (:data:`STATS_COLUMNS`) of a train or transfer run, beside its evaluation rows."""
    if kind not in STATS_KINDS:
        raise ValueError(f"unknown results kind {kind!r} for diagnostics; known: {', '.join(STATS_KINDS)}")
    return result_path(Path(results_dir) / "stats", kind, task, method, seed)


def checkpoint_path(checkpoint_dir: str | Path, profile: str, task: str, method: str, seed: int,
                    robots: str | None = None) -> Path:
    """``<checkpoints>/<profile>/<robots>/<task>/<method>/seed<S>/`` (``robots`` None: the task's
    default set). The one place that lays out checkpoints: robot sets and profiles never share one."""
    return Path(checkpoint_dir) / profile / resolve_robots(task, robots) / task / method / f"seed{seed}"


# ----------------------------------------------------------------------------- files

#: what rows written before a column existed read as (made with the generated set, no stochastic eval,
#: not continued from a policy file, fine-tuned from the training's last iteration)
LEGACY_DEFAULTS: dict[str, str] = {"robots": "hmlib", "eval_return_stochastic": "", "precision": "fp32",
                                   "continued_from": "", "train_iteration": ""}


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, then atomic rename."""
    import torch

    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """``torch.load(weights_only=True)`` of a checkpoint (CPU)."""
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows of a results CSV (empty list if absent); columns a row's file predates read as
    :data:`LEGACY_DEFAULTS` (``robots`` "hmlib", ``eval_return_stochastic`` empty, ``precision`` "fp32")."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in LEGACY_DEFAULTS.items():
            if r.get(k) is None:
                r[k] = v
    return rows


def csv_header(path: Path) -> list[str] | None:
    """The header row of a CSV (None if the file is absent or empty)."""
    if not path.exists() or path.stat().st_size == 0:
        return None
    with open(path, newline="") as f:
        return next(csv.reader(f), None)


def rewrite_rows(path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    """Replace the CSV at ``path`` with ``rows`` in ``columns`` (atomically)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: r[c] for c in columns})
    atomic_write_bytes(path, buf.getvalue().encode())


@contextlib.contextmanager
def results_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``<folder>/.<name>.lock`` while a results CSV is read and
    rewritten or appended to: runs of several profiles of one (task, method, seed), e.g. an
    ablation beside its base run, share the file and must not lose each other's rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(f".{path.name}.lock"), "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def append_rows(path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    """Append and flush (fsync) rows; writes the header first if the file is new. A file with an
    older header (before ``robots`` / ``eval_return_stochastic``) is first rewritten with
    ``columns``, its rows completed by :data:`LEGACY_DEFAULTS`. Under :func:`results_lock`."""
    with results_lock(path):
        head = csv_header(path)
        if head is not None and head != list(columns):
            rewrite_rows(path, read_rows(path), columns)
        new = not path.exists() or path.stat().st_size == 0
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(columns), lineterminator="\n")
            if new:
                w.writeheader()
            for r in rows:
                w.writerow({c: r[c] for c in columns})
            f.flush()
            os.fsync(f.fileno())


def drop_rows_after(path: Path, profile: str, robots: str, max_iteration: int,
               columns: Sequence[str] = RESULT_COLUMNS) -> int:
    """Drop the rows of this (profile, robots) with iteration > max_iteration (-1: all of them);
    keep every other row (under :func:`results_lock`; no file: nothing to drop). Returns how many
    rows were dropped."""
    if not path.exists():
        return 0
    with results_lock(path):
        rows = read_rows(path)
        kept = [r for r in rows if r["profile"] != profile or r["robots"] != robots
                or int(r["iteration"]) <= max_iteration]
        if len(kept) != len(rows):
            rewrite_rows(path, kept, columns)
        return len(rows) - len(kept)


def write_status(path: Path, status: dict[str, Any]) -> None:
    """Write a stage's JSON status sidecar atomically."""
    atomic_write_bytes(path, (json.dumps(status, indent=1) + "\n").encode())


def read_status(path: Path) -> dict[str, Any] | None:
    """The JSON status sidecar of a stage (None if absent or unreadable)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
