"""Aggregation and tables: per-seed curves, seed means, and ours against the paper's curves.

From the rows :mod:`hmlib.results` loads (pandas + numpy, no torch, no Taichi): the mean over
bodies per evaluation (:func:`per_seed_curves`), over seeds (:func:`seed_summary`), the tables the
notebooks write (:func:`training_tables`, :func:`transfer_tables`) and their Markdown
(:func:`save_table`). Rows of different robot sets (``robots``) are never averaged together: every
table groups by it. ``metric`` picks the evaluation, "stochastic" (the paper's protocol,
``eval_return_stochastic``) or "deterministic" (``eval_return``); tables show both.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pandas as pd

from hmlib import EXTENSION_METHODS, METHODS, TASKS
from hmlib.labels import METHOD_LABELS
from hmlib.params import METRICS, profile_config
from hmlib.results import OPTIONAL_COLUMNS, load_paper_curves


def _with_optional_columns(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with the robot set and the continuation mark where it predates them."""
    missing = {c: OPTIONAL_COLUMNS[c] for c in ("robots", "continued_from") if c not in df.columns}
    return df.assign(**missing) if missing else df


def per_seed_curves(df: pd.DataFrame, metric: str = "deterministic") -> pd.DataFrame:
    """Mean return over bodies per evaluation: one row per (task, method, robots, seed, iteration).

    ``metric``: "deterministic" (``eval_return``) or "stochastic" (``eval_return_stochastic``;
    evaluations without it are left out). Columns: task, method, robots, seed, iteration,
    env_steps, mean_return, n_bodies, continued_from (NaN, or the iteration a run went on from its
    policy file, :mod:`hmlib.experiments.continuation`).
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    cols = ["task", "method", "robots", "seed", "iteration", "env_steps", "mean_return", "n_bodies", "continued_from"]
    col = METRICS[metric]
    if df.empty or col not in df.columns:
        return pd.DataFrame(columns=cols)
    df = _with_optional_columns(df)
    df = df[df[col].notna()]
    if df.empty:
        return pd.DataFrame(columns=cols)
    g = df.groupby(["task", "method", "robots", "seed", "iteration"], sort=True)
    out = g.agg(env_steps=("env_steps", "max"), mean_return=(col, "mean"),
                n_bodies=("body", "nunique"), continued_from=("continued_from", "max")).reset_index()
    return out[cols]


def seed_summary(curves: pd.DataFrame) -> pd.DataFrame:
    """Mean and spread over seeds of :func:`per_seed_curves`: one row per (task, method, robots, iteration).

    Columns: task, method, robots, iteration, env_steps, mean, std (sample std over seeds; 0 for
    one seed), min, max, n_seeds, seed_set (the seeds averaged, e.g. "0,1": a curve whose seed set
    changes between iterations is not one seed mean), continued_from (the latest iteration any of
    them went on from its policy file, NaN: none).
    """
    cols = ["task", "method", "robots", "iteration", "env_steps", "mean", "std", "min", "max", "n_seeds", "seed_set",
            "continued_from"]
    if curves.empty:
        return pd.DataFrame(columns=cols)
    curves = _with_optional_columns(curves)
    g = curves.groupby(["task", "method", "robots", "iteration"], sort=True)
    out = g.agg(env_steps=("env_steps", "mean"), mean=("mean_return", "mean"), std=("mean_return", "std"),
                min=("mean_return", "min"), max=("mean_return", "max"),
                n_seeds=("seed", "nunique"),
                seed_set=("seed", lambda v: ",".join(str(int(x)) for x in sorted(set(v)))),
                continued_from=("continued_from", "max")).reset_index()
    out["std"] = out["std"].fillna(0.0)
    return out[cols]


def aggregate(df: pd.DataFrame, metric: str = "deterministic") -> pd.DataFrame:
    """Bodies then seeds: ``seed_summary(per_seed_curves(df, metric))``."""
    return seed_summary(per_seed_curves(df, metric))


def _last_fraction(values: pd.Series, iterations: pd.Series, frac: float = 0.2) -> float:
    if len(values) == 0:
        return math.nan
    hi, lo = iterations.max(), iterations.min()
    cut = hi - frac * (hi - lo)
    return float(values[iterations >= cut].mean())


def paper_at(p: pd.DataFrame, iteration: float) -> float:
    """The paper's curve ``p`` (iteration, mean_return) linearly interpolated at ``iteration``
    (NaN outside its range or without a curve)."""
    if not len(p):
        return math.nan
    x, y = p["iteration"].to_numpy(float), p["mean_return"].to_numpy(float)
    order = np.argsort(x)
    x, y = x[order], y[order]
    if not x[0] <= iteration <= x[-1]:
        return math.nan
    return float(np.interp(iteration, x, y))


def paper_through(p: pd.DataFrame, last_iteration: float) -> pd.DataFrame:
    """Rows of the paper's curve ``p`` up to its first digitised point at or past ``last_iteration``
    (all of them when none is that far): what a partial run of ours is drawn against."""
    past = p["iteration"][p["iteration"] >= last_iteration]
    return p[p["iteration"] <= past.min()] if len(past) else p


def _final(c: pd.DataFrame) -> tuple[int, pd.Series, float]:
    """(last iteration every seed reached, the per-seed values there, mean over the last 20%)."""
    last = int(c.groupby("seed")["iteration"].max().min())
    seedwise = c[c["iteration"] <= last].groupby("iteration")["mean_return"].mean()  # iterations every seed has
    return last, c[c["iteration"] == last]["mean_return"], _last_fraction(seedwise.reset_index(drop=True),
                                                                          pd.Series(seedwise.index))


def _std(v: pd.Series) -> float:
    return float(v.std(ddof=1)) if len(v) > 1 else 0.0


def final_returns_table(df: pd.DataFrame, paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """Final training return per (task, method, robots), ours (both protocols) vs the paper's.

    ``df``: train rows. Ours = the mean over seeds of the body-mean return at the last iteration
    every seed reached (``iteration``; ± sample std over seeds) and the mean over the last 20% of
    iterations, deterministic (``ours_final``, ``ours_std``, ``ours_last20``) and stochastic, the
    paper's protocol (``ours_stoch_final``, ``ours_stoch_std``, ``ours_stoch_last20``; NaN for rows
    made before it was recorded); paper = its curve at our ``iteration`` (``paper_at_iteration``,
    interpolated: comparable per iteration at the cpu and paper profiles), at its last iteration
    (1000, ``paper_final``) and over its last 20% (800-1000, ``paper_last20``).
    """
    det, sto = per_seed_curves(df, "deterministic"), per_seed_curves(df, "stochastic")
    if paper is None:
        paper = load_paper_curves("train")
    rows = []
    for (task, method, robots), c in det.groupby(["task", "method", "robots"], sort=False):
        last, at, last20 = _final(c)
        cs = sto[(sto["task"] == task) & (sto["method"] == method) & (sto["robots"] == robots)]
        s_at = cs[cs["iteration"] == last]["mean_return"]
        s_last20 = _final(cs)[2] if len(cs) else math.nan
        p = paper[(paper["task"] == task) & (paper["method"] == method)]
        rows.append(dict(
            task=task, method=method, robots=robots, iteration=last, seeds=int(c["seed"].nunique()),
            ours_final=float(at.mean()), ours_std=_std(at), ours_last20=last20,
            ours_stoch_final=float(s_at.mean()) if len(s_at) else math.nan,
            ours_stoch_std=_std(s_at) if len(s_at) else math.nan, ours_stoch_last20=s_last20,
            paper_at_iteration=paper_at(p, last),
            paper_final=float(p.loc[p["iteration"].idxmax(), "mean_return"]) if len(p) else math.nan,
            paper_last20=_last_fraction(p["mean_return"].reset_index(drop=True),
                                        p["iteration"].reset_index(drop=True)) if len(p) else math.nan,
        ))
    return _order(pd.DataFrame(rows))


RATIO_MIN_PAPER = 0.5
"""Below this value of the paper's curve (Carrier-v0 and Catcher-v0 in the first 100 iterations,
whose returns sit near or below zero) a ratio ours / paper means nothing: tables leave it empty and
compare the gains since iteration 0 instead."""


def at_iterations_table(df: pd.DataFrame, iterations: Sequence[int] = (50, 100),
                        paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """Ours against the paper at fixed training iterations (comparable per iteration at the cpu and
    paper profiles, whose iteration is the paper's): one row per (task, method, robots, iteration)
    that at least one seed reached.

    ``df``: train rows. Columns: task, method, robots, iteration, seeds (how many reached it),
    ours (deterministic, mean over those seeds), ours_std, ours_stoch (the paper's protocol),
    ours_stoch_std, paper (its curve there, linearly interpolated between digitised points),
    stoch_vs_paper (ours_stoch / paper; empty where the paper's curve is below
    :data:`RATIO_MIN_PAPER`), stoch_gain (ours_stoch minus the same seeds' stochastic return at
    iteration 0) and paper_gain (the paper's curve there minus at 0): how far each has learnt,
    whatever the task's return scale; continued_from (the latest iteration one of those seeds went on
    from its policy file before this one, :mod:`hmlib.experiments.continuation`; NaN: none)."""
    det, sto = per_seed_curves(df, "deterministic"), per_seed_curves(df, "stochastic")
    if paper is None:
        paper = load_paper_curves("train")
    cols = ["task", "method", "robots", "iteration", "seeds", "ours", "ours_std", "ours_stoch",
            "ours_stoch_std", "paper", "stoch_vs_paper", "stoch_gain", "paper_gain", "continued_from"]
    rows = []
    for (task, method, robots), c in det.groupby(["task", "method", "robots"], sort=False):
        cs = sto[(sto["task"] == task) & (sto["method"] == method) & (sto["robots"] == robots)]
        start = cs[cs["iteration"] == 0].set_index("seed")["mean_return"]
        p = paper[(paper["task"] == task) & (paper["method"] == method)]
        p0 = paper_at(p, 0)
        for it in iterations:
            at, s_at = c[c["iteration"] == it]["mean_return"], cs[cs["iteration"] == it]
            if at.empty:
                continue
            pv = paper_at(p, it)
            s_mean = float(s_at["mean_return"].mean()) if len(s_at) else math.nan
            gains = [v - start[sd] for sd, v in zip(s_at["seed"], s_at["mean_return"]) if sd in start.index]
            rows.append(dict(task=task, method=method, robots=robots, iteration=int(it), seeds=int(len(at)),
                             ours=float(at.mean()), ours_std=_std(at), ours_stoch=s_mean,
                             ours_stoch_std=_std(s_at["mean_return"]) if len(s_at) else math.nan, paper=pv,
                             stoch_vs_paper=s_mean / pv if pv >= RATIO_MIN_PAPER else math.nan,
                             stoch_gain=float(np.mean(gains)) if gains else math.nan, paper_gain=pv - p0,
                             continued_from=float(c[c["iteration"] == it]["continued_from"].max())))
    if not rows:
        return pd.DataFrame(columns=cols)
    return _order(pd.DataFrame(rows, columns=cols))


def zero_shot_table(zs: pd.DataFrame, train: pd.DataFrame | None = None,
                    iterations: Sequence[int] | None = (50, 100)) -> pd.DataFrame:
    """The zero-shot curve (``zs``: zeroshot rows, the frozen policy on the unseen bodies at each
    training evaluation) at fixed training iterations (None: every evaluated one), beside the
    training return at the same iteration (``train``: train rows; optional).

    One row per (task, method, robots, iteration) that at least one seed reached. Columns: task,
    method, robots, iteration, seeds, zero_shot / zero_shot_std (deterministic, mean and sample std
    over seeds), zero_shot_stoch / zero_shot_stoch_std (the paper's protocol), train, train_stoch
    (the training bodies' return at that iteration, the same seeds; NaN without ``train``),
    stoch_vs_train (zero_shot_stoch / train_stoch: how much of its training return the policy keeps
    on bodies it never saw)."""
    cols = ["task", "method", "robots", "iteration", "seeds", "zero_shot", "zero_shot_std", "zero_shot_stoch",
            "zero_shot_stoch_std", "train", "train_stoch", "stoch_vs_train"]
    det, sto = per_seed_curves(zs, "deterministic"), per_seed_curves(zs, "stochastic")
    train = zs.iloc[:0] if train is None else train
    tdet, tsto = per_seed_curves(train, "deterministic"), per_seed_curves(train, "stochastic")

    def pick(c: pd.DataFrame, task: str, method: str, robots: str, it: int, seeds: Iterable[int]) -> pd.Series:
        m = (c["task"] == task) & (c["method"] == method) & (c["robots"] == robots) & (c["iteration"] == it)
        return c[m & c["seed"].isin(list(seeds))]["mean_return"]

    rows = []
    for (task, method, robots), c in det.groupby(["task", "method", "robots"], sort=False):
        its = sorted(set(c["iteration"])) if iterations is None else list(iterations)
        for it in its:
            at = c[c["iteration"] == it]
            if at.empty:
                continue
            seeds = at["seed"].tolist()
            s_at = pick(sto, task, method, robots, it, seeds)
            t_at, ts_at = pick(tdet, task, method, robots, it, seeds), pick(tsto, task, method, robots, it, seeds)
            s_mean = float(s_at.mean()) if len(s_at) else math.nan
            ts_mean = float(ts_at.mean()) if len(ts_at) else math.nan
            rows.append(dict(task=task, method=method, robots=robots, iteration=int(it), seeds=len(seeds),
                             zero_shot=float(at["mean_return"].mean()), zero_shot_std=_std(at["mean_return"]),
                             zero_shot_stoch=s_mean, zero_shot_stoch_std=_std(s_at) if len(s_at) else math.nan,
                             train=float(t_at.mean()) if len(t_at) else math.nan, train_stoch=ts_mean,
                             stoch_vs_train=s_mean / ts_mean if ts_mean and not math.isnan(ts_mean) else math.nan))
    if not rows:
        return pd.DataFrame(columns=cols)
    return _order(pd.DataFrame(rows, columns=cols))


#: columns of :func:`transfer_table`
TRANSFER_TABLE_COLUMNS: tuple[str, ...] = (
    "task", "method", "robots", "seeds", "from_train_iteration", "ours_zero_shot", "ours_zero_shot_std",
    "ours_stoch_zero_shot", "ours_stoch_zero_shot_std", "paper_zero_shot", "iteration", "ours_finetuned",
    "ours_finetuned_std", "ours_stoch_finetuned", "ours_stoch_finetuned_std", "paper_at_iteration",
    "paper_finetuned")


EVAL_ITERATIONS: tuple[int, ...] = tuple(range(10, 101, 10))
"""The training iterations the per-iteration table compares with the paper (the cpu profile's evaluations)."""


def training_tables(train: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The tables notebook 01 writes, by file name: ``table_train_final`` (:func:`final_returns_table`)
    and ``table_train_at_iterations`` (:func:`at_iterations_table` at :data:`EVAL_ITERATIONS`)."""
    return {"table_train_final": final_returns_table(train),
            "table_train_at_iterations": at_iterations_table(train, EVAL_ITERATIONS)}


def _pace(ratio: float) -> str:
    """Words for ours / the paper's: like (>= 0.9), a little slower (0.75-0.9), slower (0.5-0.75),
    far slower (under half)."""
    return ("like the paper or faster" if ratio >= 0.9 else "a little slower than the paper" if ratio >= 0.75
            else "slower than the paper" if ratio >= 0.5
            else "far slower than the paper (under half: worth finding out why)")


def pace_sentences(at_iterations: pd.DataFrame, min_paper: float = RATIO_MIN_PAPER,
                   flat: float = 0.2) -> list[str]:
    """One sentence per (task, method, robots) of :func:`at_iterations_table`: at the last
    iteration its runs reached, ours (stochastic, the paper's protocol) against the paper's curve,
    and whether that is like the paper (ratio >= 0.9), a little slower (0.75-0.9), slower (0.5-0.75)
    or far slower (under half: worth finding out why), then the gains since iteration 0
    (``stoch_gain``, ``paper_gain``; early on they say more, the paper's first digitised point not
    being an untrained policy's). Where the paper's curve is below ``min_paper`` a ratio means
    nothing: the sentence compares the gains alone; a gain within ``flat`` of zero counts as flat.
    Where the ratio is under 0.9 but the paper's curve starts more than ``flat`` higher at
    iteration 0, the sentence says so and judges by the gains: ours as much or more, or the pace of
    ours / the paper's gain (where the paper's gained more than ``flat``)."""
    out = []
    for (task, method, robots), t in at_iterations.groupby(["task", "method", "robots"], sort=False):
        r = t.sort_values("iteration").iloc[-1]
        ours, paper, it = float(r["ours_stoch"]), float(r["paper"]), int(r["iteration"])
        seeds = f"{int(r['seeds'])} seed{'s' if int(r['seeds']) > 1 else ''}"
        head = f"{task} {METHOD_LABELS.get(method, method)} ({robots} robots, {seeds}) at iteration {it}: " \
               f"{ours:.2f} against the paper's {paper:.2f}"
        gain, p_gain = float(r.get("stoch_gain", math.nan)), float(r.get("paper_gain", math.nan))
        if math.isnan(ours) or math.isnan(paper):
            out.append(head + " (no comparison: a value is missing).")
        elif paper < min_paper:
            if math.isnan(gain) or math.isnan(p_gain):
                out.append(head + "; the paper's curve is still near or below zero there, so no ratio.")
                continue
            if abs(gain) <= flat and abs(p_gain) <= flat:
                pace = "both flat so far, like the paper"
            elif abs(gain) <= flat and p_gain < -flat:
                pace = "ours flat, the paper's fell"
            elif gain >= p_gain:
                pace = "ours has gained as much as the paper's or more"
            else:
                pace = "ours has gained less than the paper's"
            out.append(head + f"; the paper's curve is near or below zero there, so no ratio: since iteration 0 "
                              f"ours gained {gain:+.2f}, the paper's {p_gain:+.2f} ({pace}).")
        else:
            ratio = ours / paper
            start_gap = (paper - p_gain) - (ours - gain)           # the paper's iteration-0 point minus ours
            lower = f" ({ratio:.0%}): below the paper's curve, which starts {start_gap:.2f} higher " \
                    f"(where the curves start: docs/fidelity.md)"
            if ratio < 0.9 and gain >= p_gain and start_gap > flat:
                out.append(head + f"{lower}, but since iteration 0 ours gained {gain:+.2f}, the paper's "
                                  f"{p_gain:+.2f}: as much as the paper's or more.")
                continue
            if ratio < 0.9 and start_gap > flat and p_gain > flat:   # the start hides the pace: judge by the gains
                g = gain / p_gain
                out.append(head + f"{lower}; since iteration 0 ours gained {gain:+.2f}, the paper's {p_gain:+.2f} "
                                  f"({g:.0%} of its gain): {_pace(g)}, by the gains.")
                continue
            pace = _pace(ratio)
            since = "" if math.isnan(gain) or math.isnan(p_gain) else \
                f" Since iteration 0 ours gained {gain:+.2f}, the paper's {p_gain:+.2f}."
            out.append(head + f" ({ratio:.0%}): {pace}.{since}")
    return out


def transfer_tables(transfer: pd.DataFrame, zeroshot: pd.DataFrame, train: pd.DataFrame,
                    metric: str = "stochastic") -> dict[str, pd.DataFrame]:
    """The tables notebook 02 writes, by file name: ``table_transfer`` (:func:`transfer_table`) and,
    where there are zero-shot rows, ``table_zero_shot`` (:func:`zero_shot_table`) and
    ``table_zero_shot_per_body`` (:func:`zero_shot_per_body` in ``metric``)."""
    out = {"table_transfer": transfer_table(transfer)}
    if not zeroshot.empty:
        out["table_zero_shot"] = zero_shot_table(zeroshot, train)
        per_body = zero_shot_per_body(zeroshot, metric)
        if not per_body.empty:
            out["table_zero_shot_per_body"] = per_body
    return out


def zero_shot_per_body(zs: pd.DataFrame, metric: str = "stochastic") -> pd.DataFrame:
    """Which unseen bodies a controller fails on: one row per (task, method, robots, seed, body) at
    that run's last zero-shot iteration. ``zs``: zero-shot rows (``results/zeroshot/``). Columns:
    task, method, robots, seed, iteration, body, grid (the body's rows, top first), voxels (non-empty
    cells), actuators (cells of type 3 or 4), return (``metric``: "stochastic" or "deterministic")."""
    from hmlib.robots import load_robot_set

    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    cols = ["task", "method", "robots", "seed", "iteration", "body", "grid", "voxels", "actuators", "return"]
    col = METRICS[metric]
    zs = zs[zs[col].notna()] if col in zs else zs.iloc[0:0]
    if zs.empty:
        return pd.DataFrame(columns=cols)
    last = zs.groupby(["task", "method", "robots", "seed"])["iteration"].transform("max")
    zs = zs[zs["iteration"] == last]
    sets: dict[tuple[str, str], list[np.ndarray]] = {}
    rows = []
    for r in zs.itertuples(index=False):
        key = (r.task, r.robots)
        if key not in sets:
            sets[key] = [np.asarray(b) for b in load_robot_set(r.task, robots=r.robots).unseen]
        body = sets[key][int(r.body)]
        rows.append(dict(task=r.task, method=r.method, robots=r.robots, seed=int(r.seed), iteration=int(r.iteration),
                         body=int(r.body), grid=" ".join("".join(str(int(v)) for v in row) for row in body),
                         voxels=int((body != 0).sum()), actuators=int(np.isin(body, (3, 4)).sum()),
                         **{"return": float(getattr(r, col))}))
    out = pd.DataFrame(rows, columns=cols)
    return out.sort_values(["task", "method", "seed", "body"], key=_method_key).reset_index(drop=True)


def _method_key(col: pd.Series) -> pd.Series:
    if col.name == "method":
        return col.map({m: i for i, m in enumerate(METHODS)}).fillna(len(METHODS))
    if col.name == "task":
        return col.map({t: i for i, t in enumerate(TASKS)}).fillna(len(TASKS))
    return col


def transfer_table(df: pd.DataFrame, paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """Zero-shot (iteration 0) and fine-tuned (last iteration) returns on the unseen bodies, ours
    (deterministic ``ours_*`` and stochastic ``ours_stoch_*``) vs the paper's (its iteration 0, its
    curve at our last iteration ``paper_at_iteration``, and its iteration 500 ``paper_finetuned``):
    one row per (task, method, robots, ``from_train_iteration``), the training iteration the
    fine-tuning started from (:func:`row_starts`), so runs from different starts are never averaged."""
    df = _with_optional_columns(df)
    if paper is None:
        paper = load_paper_curves("finetune")
    rows = []
    keys = ["task", "method", "robots", "_start"]
    for (task, method, robots, start), raw in df.assign(_start=row_starts(df)).groupby(keys, sort=False,
                                                                                         dropna=False):
        c, cs = per_seed_curves(raw, "deterministic"), per_seed_curves(raw, "stochastic")
        z, zs = c[c["iteration"] == 0]["mean_return"], cs[cs["iteration"] == 0]["mean_return"]
        last = int(c.groupby("seed")["iteration"].max().min())
        f, fs = c[c["iteration"] == last]["mean_return"], cs[cs["iteration"] == last]["mean_return"]
        p = paper[(paper["task"] == task) & (paper["method"] == method)]
        pz = p[p["iteration"] == 0]["mean_return"]
        rows.append(dict(
            task=task, method=method, robots=robots, seeds=int(c["seed"].nunique()),
            from_train_iteration=float(start),
            ours_zero_shot=float(z.mean()) if len(z) else math.nan, ours_zero_shot_std=_std(z),
            ours_stoch_zero_shot=float(zs.mean()) if len(zs) else math.nan,
            ours_stoch_zero_shot_std=_std(zs) if len(zs) else math.nan,
            paper_zero_shot=float(pz.iloc[0]) if len(pz) else math.nan,
            iteration=last, ours_finetuned=float(f.mean()), ours_finetuned_std=_std(f),
            ours_stoch_finetuned=float(fs.mean()) if len(fs) else math.nan,
            ours_stoch_finetuned_std=_std(fs) if len(fs) else math.nan,
            paper_at_iteration=paper_at(p, last),
            paper_finetuned=float(p.loc[p["iteration"].idxmax(), "mean_return"]) if len(p) else math.nan,
        ))
    if not rows:  # no transfer rows (yet): the table's columns, no row
        return pd.DataFrame(columns=TRANSFER_TABLE_COLUMNS)
    return _order(pd.DataFrame(rows, columns=TRANSFER_TABLE_COLUMNS))


def row_starts(rows: pd.DataFrame) -> pd.Series:
    """Per fine-tuning row, the training iteration it started from: ``train_iteration``, or for rows
    written before that column existed their profile's last training iteration (the only start
    there was); NaN where unknown. Same index as ``rows``."""
    col = rows["train_iteration"] if "train_iteration" in rows.columns else pd.Series(math.nan, index=rows.index)
    started = pd.to_numeric(col, errors="coerce").astype(float)
    if started.isna().any():
        last = rows["profile"].map(lambda p: float(getattr(profile_config(str(p)), "iterations", math.nan)))
        started = started.fillna(last)
    return started


def start_iteration(rows: pd.DataFrame) -> float:
    """The training iteration fine-tuning rows started from (:func:`row_starts`): the latest where
    runs differ, NaN where unknown or ``rows`` is empty."""
    return math.nan if rows.empty else float(row_starts(rows).max())


def check_start(start: Any) -> str | int:
    """Validate notebook 02's ``from_iteration``: "common" or a training iteration (an int >= 0)."""
    if isinstance(start, str) and start == "common":
        return start
    if isinstance(start, (int, np.integer)) and not isinstance(start, (bool, np.bool_)) and start >= 0:
        return int(start)
    raise ValueError(f"from_iteration must be \"common\" or a training iteration (an integer >= 0), got {start!r}")


def common_starts(df: pd.DataFrame) -> dict[str, float]:
    """Per task, the training iteration that the most methods' fine-tuning started from (ties: the
    latest): the start at which that task's methods are compared. ``df``: fine-tuning rows."""
    return {} if df.empty else _common_starts(df, row_starts(df))


def _common_starts(df: pd.DataFrame, starts: pd.Series) -> dict[str, float]:
    """:func:`common_starts` of ``df`` whose :func:`row_starts` are ``starts``."""
    counts = df.assign(_start=starts).groupby(["task", "_start"])["method"].nunique().reset_index()
    out = {}
    for task, c in counts.groupby("task", sort=False):
        out[str(task)] = float(c[c["method"] == c["method"].max()]["_start"].max())
    return out


def select_start(df: pd.DataFrame, start: str | int = "common") -> pd.DataFrame:
    """The fine-tuning rows of one start per task, so that methods are compared from the same
    training iteration: ``start`` "common" (per task, :func:`common_starts`) or a training iteration
    (the rows that started there; a task without such rows drops out)."""
    start = check_start(start)
    if df.empty:
        return df
    starts = row_starts(df)
    if start == "common":
        wanted = df["task"].map(_common_starts(df, starts)).to_numpy(dtype=float)
    else:
        wanted = np.full(len(df), float(start))
    return df[starts.to_numpy() == wanted]


def transfer_sentences(table: pd.DataFrame, metric: str = "stochastic") -> list[str]:
    """Fig. 4's claims in words, from :func:`transfer_table` rows of one start per task
    (:func:`select_start`): per task, which method has the best zero-shot return, ours and the
    paper's (the paper: MetaMorph's on Walker-v0 and UpStepper-v0, HM's on the manipulation tasks),
    then per method the fine-tuning gain since zero-shot, ours against the paper's over the same
    iterations, then the methods ordered by that gain (:func:`_fine_tuning_ranking`). ``metric``:
    "stochastic" (the paper's protocol) or "deterministic"."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    pre = "ours_stoch_" if metric == "stochastic" else "ours_"
    out = []
    for task, t in _order(table).groupby("task", sort=False):
        starts = sorted({int(v) for v in t["from_train_iteration"].dropna()})
        start = ", ".join(str(v) for v in starts) or "unknown"
        zero = {m: float(v) for m, v in zip(t["method"], t[pre + "zero_shot"]) if not math.isnan(float(v))}
        paper = {m: float(v) for m, v in zip(t["method"], t["paper_zero_shot"]) if not math.isnan(float(v))}
        if zero:
            listed = ", ".join(f"{METHOD_LABELS.get(m, m)} {v:.2f}" for m, v in zero.items())
            theirs = ", ".join(f"{METHOD_LABELS.get(m, m)} {v:.2f}" for m, v in paper.items() if m in zero)
            line = f"{task} zero-shot ({metric}, from training iteration {start}): {listed}"
            if len(zero) == 1:
                line += f" (the paper's {theirs}, after 1000 training iterations); " \
                        f"no other method has fine-tuning rows from this start yet" if theirs else ""
            else:
                best = max(zero, key=zero.get)
                line += f"; best {METHOD_LABELS.get(best, best)}"
                if len(paper) == len(zero):
                    p_best = max(paper, key=paper.get)
                    line += ", as in the paper" if p_best == best else \
                        f", the paper's best among these is {METHOD_LABELS.get(p_best, p_best)}"
                    line += f" ({theirs}, after 1000 training iterations)"
            out.append(line + ".")
        for r in t.itertuples(index=False):
            z, f = float(getattr(r, pre + "zero_shot")), float(getattr(r, pre + "finetuned"))
            label, it = METHOD_LABELS.get(r.method, r.method), int(r.iteration)
            seeds = f"{int(r.seeds)} seed{'s' if int(r.seeds) > 1 else ''}"
            line = f"{task} {label} fine-tuning ({seeds}, from training iteration {r.from_train_iteration:.0f}): "
            if it == 0:
                out.append(line + f"zero-shot only so far ({z:.2f}), no fine-tuning evaluation yet.")
                continue
            line += f"{z:.2f} -> {f:.2f} in {it} iterations ({f - z:+.2f})"
            pz, pa = float(r.paper_zero_shot), float(r.paper_at_iteration)
            if not (math.isnan(pz) or math.isnan(pa)):
                line += f"; the paper's {pz:.2f} -> {pa:.2f} over the same iterations ({pa - pz:+.2f})"
            out.append(line + ".")
        ranking = _fine_tuning_ranking(task, t, pre)
        if ranking:
            out.append(ranking)
    return out


def _fine_tuning_ranking(task: str, t: pd.DataFrame, pre: str) -> str | None:
    """The methods of one task ordered by their fine-tuning gain since zero-shot, ours beside the
    paper's over the same iterations, saying where every method has one seed; None with fewer than
    two methods, and a sentence saying so where they have reached different fine-tuning iterations
    (gains are compared only at one)."""
    t = t[t["iteration"] > 0]
    if t["method"].nunique() < 2:
        return None
    iters = {m: int(i) for m, i in zip(t["method"], t["iteration"])}
    if len(set(iters.values())) > 1:
        reached = ", ".join(f"{METHOD_LABELS.get(m, m)} {i}" for m, i in iters.items())
        return f"{task} fine-tuning ranking: not yet, the methods have reached different iterations ({reached})."
    ours = dict(zip(t["method"], t[pre + "finetuned"].astype(float) - t[pre + "zero_shot"].astype(float)))
    paper = dict(zip(t["method"], t["paper_at_iteration"].astype(float) - t["paper_zero_shot"].astype(float)))
    line = (f"{task} fine-tuning ranking over {next(iter(iters.values()))} iterations (gain since zero-shot): "
            f"{_ranked(ours)}")
    if not any(math.isnan(v) for v in paper.values()):
        same = sorted(ours, key=ours.get) == sorted(paper, key=paper.get)
        line += f"; the paper's {_ranked(paper)}" + (", the same order" if same else ", another order")
    if (t["seeds"].astype(int) == 1).all():
        line += " (one seed per method: close gains may change places with more seeds)"
    return line + "."


def _ranked(gains: dict[str, float]) -> str:
    """``{"hm-d": 2.0, "metamorph": 1.0}`` -> "HM-D +2.00 > MetaMorph +1.00"."""
    return " > ".join(f"{METHOD_LABELS.get(m, m)} {gains[m]:+.2f}" for m in sorted(gains, key=gains.get, reverse=True))


def _order(table: pd.DataFrame) -> pd.DataFrame:
    if table.empty:
        return table
    t_rank = {t: i for i, t in enumerate(TASKS)}
    m_rank = {m: i for i, m in enumerate(METHODS + EXTENSION_METHODS)}
    table = table.sort_values(["task", "method"], key=lambda s: s.map(t_rank if s.name == "task" else m_rank))
    return table.reset_index(drop=True)


def save_table(table: pd.DataFrame, figures_dir: str | Path, name: str) -> list[Path]:
    """Write ``table`` as ``<name>.csv`` and ``<name>.md`` (a Markdown table, 2 decimals)."""
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    csv = figures_dir / f"{name}.csv"
    md = figures_dir / f"{name}.md"
    table.to_csv(csv, index=False)
    md.write_text(to_markdown(table) + "\n")
    return [csv, md]


#: columns of iteration numbers that are float only because they may be empty (NaN)
WHOLE_NUMBER_COLUMNS: tuple[str, ...] = ("continued_from", "from_train_iteration")


def to_markdown(table: pd.DataFrame, digits: int = 2) -> str:
    """A GitHub Markdown table (no tabulate dependency)."""
    def fmt(v: Any, whole: bool) -> str:
        if isinstance(v, (float, np.floating)):
            return "" if math.isnan(v) else f"{v:.0f}" if whole else f"{v:.{digits}f}"
        return str(v)
    whole = [c in WHOLE_NUMBER_COLUMNS for c in table.columns]
    head = "| " + " | ".join(map(str, table.columns)) + " |"
    sep = "|" + "|".join("---" for _ in table.columns) + "|"
    body = ["| " + " | ".join(fmt(v, w) for v, w in zip(row, whole)) + " |" for row in table.itertuples(index=False)]
    return "\n".join([head, sep, *body])
