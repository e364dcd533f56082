"""Attention results: the stable rank and the attention rollouts under ``results/attention/``.

The writer is :func:`hmlib.experiments.attention`; the notebooks and :mod:`hmlib.figures` read
through :func:`load_attention` (numpy + pandas only).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hmlib.labels import METHOD_LABELS
from hmlib.params import Params
from hmlib.results import found_seeds
from hmlib.storage import ATTENTION_COLUMNS, OPTIONAL_ATTENTION_COLUMNS, result_path


def stable_rank(a: np.ndarray) -> np.ndarray | float:
    """sr(A) = ||A||_F^2 / ||A||_2^2 = sum(sigma_i^2) / sigma_max^2.

    a: [..., n, m] -> [...] (a float for one matrix). The all-zero matrix has stable rank 0.
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim < 2:
        raise ValueError(f"stable_rank needs matrices [..., n, m], got shape {a.shape}")
    s = np.linalg.svd(a, compute_uv=False)  # [..., k]
    num = (s ** 2).sum(-1)
    den = s.max(-1) ** 2
    out = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    return float(out) if out.ndim == 0 else out


@dataclass
class AttentionRun:
    """One attention rollout (see results/attention): the CSV rows and the npz arrays."""

    table: pd.DataFrame           # step, layer, stable_rank, reward, ...
    attention: np.ndarray         # [T, 25, 25]
    body: np.ndarray              # [5, 5]
    robot_pos: np.ndarray | None  # [T', 2, n]
    peak_step: int
    valley_step: int
    arrays: dict[str, np.ndarray]  # every npz array (package_pos etc. when written)
    source: Path

    @property
    def train_iteration(self) -> int | None:
        """How far the run had trained when analysed (None for files from before it was written)."""
        return int(self.arrays["train_iteration"]) if "train_iteration" in self.arrays else None

    @property
    def layer(self) -> int | None:
        """The layer whose matrices ``attention`` holds (None: not recorded)."""
        return int(self.arrays["layer"]) if "layer" in self.arrays else None

    @property
    def stable_rank_layers(self) -> np.ndarray:
        """[T, L] every recorded layer's stable rank per step (columns in layer order; older files
        recorded one layer: [T, 1])."""
        if "stable_rank_layers" in self.arrays:
            return np.asarray(self.arrays["stable_rank_layers"], dtype=np.float64)
        wide = self.table.pivot_table(index="step", columns="layer", values="stable_rank", aggfunc="first")
        return wide.sort_index().to_numpy(dtype=np.float64)

    @property
    def layers(self) -> list[int]:
        """The layer index of each column of :attr:`stable_rank_layers`."""
        if "stable_rank_layers" in self.arrays:
            return list(range(self.stable_rank_layers.shape[1]))
        return sorted(int(v) for v in self.table["layer"].unique())

    @property
    def start_up(self) -> int:
        """Steps at the start left out when the peak and the valley were picked (0: none)."""
        return int(self.arrays["start_up"]) if "start_up" in self.arrays else 0

    def where(self) -> str:
        """Which layer, network and body were analysed ("layer 2 of 3 (actor), training body 0")."""
        a = self.arrays
        parts = []
        if self.layer is not None:
            n = int(a["n_layers"]) if "n_layers" in a else None
            parts.append(f"layer {self.layer}" + ("" if n is None else f" of {n}")
                         + (f" ({a['net']})" if "net" in a else ""))
        if "body_index" in a:
            split = str(a["split"]) if "split" in a else "train"
            parts.append(f"{'training' if split == 'train' else 'unseen'} body {int(a['body_index'])}")
        return ", ".join(parts)

    def label(self, task: str, method: str, seed: int) -> str:
        """A figure title: task, method, seed and, when known, how far the run had trained and the
        checkpoint's own iteration where it differs (a best checkpoint)."""
        it = self.train_iteration
        ck = int(self.arrays["checkpoint_iteration"]) if "checkpoint_iteration" in self.arrays else it
        return (f"{task}, {METHOD_LABELS.get(method, method)}, seed {seed}"
                + ("" if it is None else f", trained {it} iterations")
                + ("" if ck == it else f" (best checkpoint: iteration {ck})"))


def load_attention(results_dir: str | Path, task: str, method: str, seed: int) -> AttentionRun:
    """Read ``results/attention/<task>/<method>/seed<S>.{csv,npz}`` and check shapes."""
    csv = result_path(results_dir, "attention", task, method, seed)
    npz = csv.with_suffix(".npz")
    if not csv.is_file() or not npz.is_file():
        raise ValueError(f"no attention results at {csv} (+ .npz): run "
                         f"`python -m hmlib attention --task {task} --method {method} --seed {seed}` or set run=True")
    table = pd.read_csv(csv)
    miss = [c for c in ATTENTION_COLUMNS if c not in table.columns and c not in OPTIONAL_ATTENTION_COLUMNS]
    if miss:
        raise ValueError(f"{csv}: missing column(s) {', '.join(miss)}")
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    for k in ("attention", "body"):
        if k not in arrays:
            raise ValueError(f"{npz}: missing array {k!r} (has {sorted(arrays)})")
    att = np.asarray(arrays["attention"], dtype=np.float64)
    if att.ndim != 3 or att.shape[1:] != (25, 25):
        raise ValueError(f"{npz}: attention must be [T, 25, 25], got {att.shape}")
    body = np.asarray(arrays["body"]).astype(np.int64)
    if body.shape != (5, 5):
        raise ValueError(f"{npz}: body must be [5, 5], got {body.shape}")
    sr = stable_rank(att)
    peak = int(arrays["peak_step"]) if "peak_step" in arrays else int(np.argmax(sr))
    valley = int(arrays["valley_step"]) if "valley_step" in arrays else int(np.argmin(sr))
    for name, step in (("peak_step", peak), ("valley_step", valley)):
        if not 0 <= step < len(att):
            raise ValueError(f"{npz}: {name}={step} outside the rollout (0..{len(att) - 1})")
    srl = arrays.get("stable_rank_layers")
    if srl is not None and (srl.ndim != 2 or srl.shape[0] != len(att)):
        raise ValueError(f"{npz}: stable_rank_layers must be [T={len(att)}, layers], got {srl.shape}")
    rp = arrays.get("robot_pos")
    if rp is not None and (rp.ndim != 3 or rp.shape[1] != 2):
        raise ValueError(f"{npz}: robot_pos must be [T, 2, n], got {rp.shape}")
    return AttentionRun(table, att, body, rp, peak, valley, arrays, csv)


def find_attention_runs(params: Params) -> list[tuple[str, str, int]]:
    """(task, method, seed) with attention results for the notebook's tasks/methods/seeds."""
    out = []
    for t in params.tasks:
        for m in params.methods:
            for s in (found_seeds(params.results_dir, "attention", t, m) if params.seeds is None else params.seeds):
                if result_path(params.results_dir, "attention", t, m, s).is_file():
                    out.append((t, m, int(s)))
    return out
