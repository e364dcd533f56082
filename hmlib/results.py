"""Results I/O: loading and checking the results files, and the paper's digitised curves.

What the notebooks call to read ``results/`` (pandas + numpy, no torch, no Taichi): the train,
transfer and zero-shot rows (:func:`load_results` for a notebook's :class:`hmlib.params.Params`,
:func:`read_results` for any selection), the PPO diagnostics (:func:`read_stats`) and which runs
are missing (:func:`missing_runs`). The layout of ``results/`` (which file holds what) is in
:mod:`hmlib.storage`, the notebooks' parameters in :mod:`hmlib.params`, aggregation and tables in
:mod:`hmlib.tables`, the plots in :mod:`hmlib.figures`, the attention results in
:mod:`hmlib.attention_results`.

The paper's digitised mean curves are package data (``hmlib/data/paper_curves.csv``); they are
stochastic returns (sampled actions), so curves compare against ``eval_return_stochastic`` by
default (``metric="stochastic"``; ``"deterministic"`` shows ``eval_return``).
Loading keeps one robot set (``robots``) per task (``robots="default"``: the task's default set,
as the runs resolve it). Files written before the ``robots`` / ``eval_return_stochastic`` columns
existed read as robots "hmlib" (they were made with the generated sets) and NaN.
Every function that can meet bad input raises ``ValueError`` with a message that says what to fix.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

import hmlib
from hmlib import EXTENSION_METHODS, METHODS, TASKS
from hmlib.labels import METHOD_LABELS
from hmlib.params import METRICS, Params, profile_config
# the robot sets and how a run resolves "default" (hmlib.robots is numpy-only: no torch, no Taichi)
from hmlib.robots import ROBOT_SETS, resolve_robots
from hmlib.storage import KINDS, LEGACY_DEFAULTS, RESULT_COLUMNS, STATS_COLUMNS, result_path, stats_path

PAPER_CURVES = Path(hmlib.__file__).resolve().parent / "data" / "paper_curves.csv"

#: columns added later: a file without them is accepted, its rows take these values (the loader's
#: view of :data:`hmlib.storage.LEGACY_DEFAULTS`: an empty stochastic return reads as NaN)
OPTIONAL_COLUMNS: dict[str, Any] = {k: (math.nan if v == "" else v) for k, v in LEGACY_DEFAULTS.items()}
#: what every train/transfer CSV must have
REQUIRED_COLUMNS: tuple[str, ...] = tuple(c for c in RESULT_COLUMNS if c not in OPTIONAL_COLUMNS)


def read_stats(results_dir: str | Path, kind: str, task: str, method: str, seed: int) -> pd.DataFrame:
    """The per-iteration diagnostics of one run's seed file (every profile and robot set in it;
    empty with :data:`STATS_COLUMNS` when the run wrote none). ValueError names a corrupt file."""
    path = stats_path(results_dir, kind, task, method, seed)
    if not path.is_file() or path.stat().st_size == 0:
        return pd.DataFrame(columns=list(STATS_COLUMNS))
    try:
        df = pd.read_csv(path)
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"{path}: cannot be read as CSV ({exc})") from exc
    missing = [c for c in STATS_COLUMNS if c not in df.columns and c not in OPTIONAL_COLUMNS]
    if missing:
        raise ValueError(f"{path}: not a diagnostics file (missing columns {', '.join(missing)})")
    for col, default in OPTIONAL_COLUMNS.items():  # files from before these columns existed
        if col in STATS_COLUMNS and col not in df.columns:
            df[col] = default
    return df


def found_seeds(results_dir: str | Path, kind: str, task: str, method: str) -> list[int]:
    """Seeds with a result file for (kind, task, method), sorted."""
    folder = Path(results_dir) / kind / task / method
    out = []
    for p in folder.glob("seed*.csv"):
        try:
            out.append(int(p.stem[4:]))
        except ValueError:
            continue
    return sorted(out)


def validate_results(df: pd.DataFrame, kind: str, source: str = "results") -> pd.DataFrame:
    """Check columns, names and numbers of a train/transfer table; return it typed, duplicates dropped.

    A resumed run may evaluate the same iteration twice: the last row of each
    (task, method, seed, profile, iteration, body) wins.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown results kind {kind!r}; known: {', '.join(KINDS)}")
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{source}: missing column(s) {', '.join(missing)}; expected {', '.join(REQUIRED_COLUMNS)}")
    df = df.copy()
    for col, default in OPTIONAL_COLUMNS.items():  # files from before these columns existed
        if col not in df.columns:
            df[col] = default
    if df.empty:
        return df.loc[:, list(RESULT_COLUMNS) + [c for c in df.columns if c not in RESULT_COLUMNS]].copy()
    for col in ("seed", "iteration", "body"):
        num = pd.to_numeric(df[col], errors="coerce")
        if num.isna().any() or (num < 0).any() or (num != np.floor(num)).any():
            raise ValueError(f"{source}: column {col!r} must hold non-negative integers")
        df[col] = num.astype("int64")
    for col in ("env_steps", "eval_return", "wall_s"):
        num = pd.to_numeric(df[col], errors="coerce")
        if col == "eval_return" and not np.isfinite(num.to_numpy(dtype=float)).all():
            raise ValueError(f"{source}: eval_return holds non-numbers or non-finite values")
        df[col] = num.astype("float64")
    stoch = df["eval_return_stochastic"]
    num = pd.to_numeric(stoch, errors="coerce")
    bad = (num.isna() & stoch.notna() & (stoch.astype(str).str.strip() != "")) | np.isinf(num.to_numpy(dtype=float))
    if bad.any():
        raise ValueError(f"{source}: eval_return_stochastic holds non-numbers or infinite values (empty = not measured)")
    df["eval_return_stochastic"] = num.astype("float64")
    for col, meaning in (("continued_from", "the iteration a run was continued from"),
                         ("train_iteration", "the training iteration a fine-tuning started from")):
        num = pd.to_numeric(df[col], errors="coerce")
        given = df[col].notna() & (df[col].astype(str).str.strip() != "")
        if (num.isna() & given).any() or (num < 0).any() or (num.dropna() != np.floor(num.dropna())).any():
            raise ValueError(f"{source}: {col} must be empty or a non-negative integer ({meaning})")
        df[col] = num.astype("float64")
    df["robots"] = df["robots"].fillna(OPTIONAL_COLUMNS["robots"]).astype(str)
    bad_sets = set(df["robots"]) - set(ROBOT_SETS)
    if bad_sets:
        raise ValueError(f"{source}: unknown robot set(s) {sorted(bad_sets)}; known: {', '.join(ROBOT_SETS)}")
    phase, split = KINDS[kind]
    bad_phase = set(df["phase"].astype(str)) - {phase}
    if bad_phase:
        raise ValueError(f"{source}: phase must be {phase!r} for {kind} results, found {sorted(bad_phase)}")
    bad_split = set(df["split"].astype(str)) - {split}
    if bad_split:
        raise ValueError(f"{source}: split must be {split!r} for {kind} results, found {sorted(bad_split)}")
    for col, known in (("task", TASKS), ("method", METHODS + EXTENSION_METHODS)):
        bad = set(df[col].astype(str)) - set(known)
        if bad:
            raise ValueError(f"{source}: unknown {col}(s) {sorted(bad)}")
    for col in ("task", "method", "profile", "phase", "split", "version"):
        df[col] = df[col].astype(str)
    key = ["task", "method", "seed", "profile", "robots", "iteration", "body"]
    df = df.drop_duplicates(subset=key, keep="last").sort_values(key, kind="stable").reset_index(drop=True)
    return df.loc[:, list(RESULT_COLUMNS) + [c for c in df.columns if c not in RESULT_COLUMNS]]


def read_results(results_dir: str | Path, kind: str, tasks: Iterable[str] = TASKS,
                 methods: Iterable[str] = METHODS, seeds: Iterable[int] | None = None,
                 profile: str | None = None, robots: str | None = None) -> pd.DataFrame:
    """All rows of ``kind`` ("train" | "transfer") for the given tasks/methods/seeds (None = all found).

    ``profile`` keeps only rows of that profile; ``robots`` only rows of that robot set per task
    ("default": each task's default set; None: every set). Returns the validated tidy table (maybe empty).
    """
    frames = []
    for task in tasks:
        for method in methods:
            for seed in (found_seeds(results_dir, kind, task, method) if seeds is None else seeds):
                path = result_path(results_dir, kind, task, method, seed)
                if not path.is_file() or path.stat().st_size == 0:
                    continue
                try:
                    df = pd.read_csv(path)
                except pd.errors.EmptyDataError:
                    continue
                except Exception as exc:  # noqa: BLE001
                    raise ValueError(f"{path}: cannot be read as CSV ({exc})") from exc
                df = validate_results(df, kind, source=str(path))
                if ((df["task"] != task) | (df["method"] != method) | (df["seed"] != int(seed))).any():
                    raise ValueError(f"{path}: rows name another task/method/seed than the file's path")
                frames.append(df)
    if not frames:
        return validate_results(pd.DataFrame(columns=list(RESULT_COLUMNS)), kind)
    df = pd.concat(frames, ignore_index=True)
    if profile is not None:
        df = df[df["profile"] == profile].reset_index(drop=True)
    if robots is not None:
        want = {t: resolve_robots(t, robots) for t in set(df["task"])}
        df = df[df["robots"] == df["task"].map(want)].reset_index(drop=True)
    return df


def load_results(params: Params, kind: str, *, require: bool = True) -> pd.DataFrame:
    """The rows of ``kind`` for a notebook's parameters; with ``require``, ValueError when there are none.

    Prints which (task, method, seed) runs are missing so a figure with gaps says so.
    """
    df = read_results(params.results_dir, kind, params.tasks, params.methods, params.seeds, params.profile,
                      params.robots)
    missing = missing_runs(params, kind, df)
    if df.empty:
        if require:
            others = read_results(params.results_dir, kind, params.tasks, params.methods, params.seeds)
            hint = ""
            if not others.empty:
                hint = f" (there are {kind} rows of profile(s) {sorted(others['profile'].unique())}"
                same = others[others["profile"] == params.profile]
                if not same.empty:
                    hint += f"; of profile {params.profile!r} with robots {sorted(same['robots'].unique())}"
                hint += ")"
            sets = ", ".join(f"{t}: {params.robots_of(t)}" for t in params.tasks)
            raise ValueError(f"no {kind} results of profile {params.profile!r} and robots ({sets}) in "
                             f"{params.results_dir}{hint}; run `make reproduce PROFILE={params.profile}`, "
                             f"set run=True or choose another robots")
        return df
    col = METRICS[params.metric]
    unmeasured = df[df[col].isna()].groupby(["task", "method", "seed"]).size()
    if len(unmeasured):
        shown = ", ".join(f"{t}/{m}/seed{s}" for t, m, s in list(unmeasured.index)[:8])
        print(f"note: {len(unmeasured)} {kind} run(s) have no {col} (made before it was recorded): {shown}; "
              f"their curves are left out of metric={params.metric!r} (metric='deterministic' shows them)")
    if missing:
        shown = ", ".join(f"{t}/{m}/seed{s}" for t, m, s in missing[:8])
        more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
        print(f"note: {len(missing)} {kind} run(s) missing for profile {params.profile}: {shown}{more}")
    return df


def missing_runs(params: Params, kind: str, df: pd.DataFrame | None = None) -> list[tuple[str, str, int]]:
    """(task, method, seed) combinations asked for by ``params`` with no row of its profile.

    With ``params.seeds`` None, the seeds are those of the profile's config (if known) or else the
    union of seeds found for any task/method, so a run missing for one method is still reported.
    """
    if df is None:
        df = read_results(params.results_dir, kind, params.tasks, params.methods, params.seeds, params.profile,
                          params.robots)
    seeds = params.seeds
    if seeds is None:
        seeds = profile_seeds(params.profile) or tuple(sorted(set(df["seed"].tolist()))) or ()
    have = set(zip(df["task"], df["method"], df["seed"].astype(int)))
    return [(t, m, int(s)) for t in params.tasks for m in params.methods for s in seeds if (t, m, int(s)) not in have]


def profile_seeds(profile: str) -> tuple[int, ...] | None:
    """The seeds a profile runs (from hmlib.config), or None when unknown."""
    cfg = profile_config(profile)
    if cfg is None:
        return None
    for name in ("seeds", "n_seeds", "num_seeds"):
        val = cfg.get(name) if isinstance(cfg, dict) else getattr(cfg, name, None)
        if val is None:
            continue
        if isinstance(val, int):
            return tuple(range(val))
        try:
            return tuple(int(v) for v in val)
        except TypeError:
            continue
    return None


def load_paper_curves(phase: str | None = None, path: str | Path = PAPER_CURVES) -> pd.DataFrame:
    """The paper's digitised mean curves: columns phase, task, method, iteration, mean_return.

    ``phase``: "train" | "finetune" | None (both). Method names are mapped to ours (e.g. "HM-D" -> "hm-d").
    """
    df = pd.read_csv(path)
    need = ["phase", "task", "method", "iteration", "mean_return"]
    if any(c not in df.columns for c in need):
        raise ValueError(f"{path}: expected columns {need}, found {list(df.columns)}")
    alias = {v.lower(): k for k, v in METHOD_LABELS.items()}
    df["method"] = df["method"].astype(str).map(lambda m: alias.get(m.lower(), m.lower()))
    if phase is not None:
        if phase not in ("train", "finetune"):
            raise ValueError(f"unknown phase {phase!r}; known: train, finetune")
        df = df[df["phase"] == phase]
    return df.sort_values(["phase", "task", "method", "iteration"]).reset_index(drop=True)
