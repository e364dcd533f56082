"""Does bf16 learn like fp32? Three short training runs and their curves.

``python -m hmlib bench learning [--iterations 30] [--profile quick] [--fp32-seeds 0 1]
[--bf16-seeds 0]`` trains Walker-v0 x hm-d for ``--iterations`` iterations: fp32 seeds 0 and 1 (the
seed-to-seed spread) and bf16 seed 0 by default, each as the profile with a ``precision`` override (profile names ``quick+precision=fp32``
and ``quick+precision=bf16``; an override equal to the profile's own value leaves its name), into ``--results-dir`` (default ``results/precision-check``, a tree
of its own so these reduced runs never mix with the notebooks' results). Runs already complete
there are not rerun (resumable: an interrupted run continues from its checkpoint). Then it plots
the mean evaluation return over the training bodies against the iteration (both metrics) to
``figures/precision_check.{png,svg}`` and prints, as its last line, one JSON object: per run and
evaluation the mean deterministic and stochastic returns, and whether the bf16 curve lies within
the fp32 seed-to-seed band: each bf16 seed at every evaluation, with a margin of that band's
width / 2 (``inside_band_seed<S>``, ``all_inside``), and the mean over the bf16 seeds, without
margin (``bf16_mean``, ``mean_inside_band``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

METRIC_COLUMNS: dict[str, str] = {"deterministic": "eval_return", "stochastic": "eval_return_stochastic"}


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--profile", default="quick", help="base profile (default quick: the reduced settings)")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--task", default="Walker-v0")
    parser.add_argument("--method", default="hm-d")
    parser.add_argument("--fp32-seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--bf16-seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--results-dir", default="results/precision-check")
    parser.add_argument("--checkpoint-dir", default="checkpoints/precision-check")
    parser.add_argument("--figures-dir", default="figures")
    parser.add_argument("--threads", type=int, default=None, help="threads per run (default HMLIB_THREADS)")
    parser.add_argument("--plot-only", action="store_true", help="only read the results and plot")


def curves(results_dir: str | Path, task: str, method: str, profile: str) -> Any:
    """Mean return over the training bodies per (precision, seed, iteration): a DataFrame with
    columns precision, seed, iteration, deterministic, stochastic."""
    from hmlib.experiments import run_profile
    from hmlib.results import read_results

    df = read_results(results_dir, "train", [task], [method])
    names = {run_profile(task, method, 0, profile, [f"precision={p}"]).name: p for p in ("fp32", "bf16")}
    df = df[df["profile"].isin(list(names))]
    if df.empty:
        raise ValueError(f"{results_dir}: no rows of {sorted(names)} for {task} {method}: run the comparison first")
    out = (df.groupby(["precision", "seed", "iteration"])[list(METRIC_COLUMNS.values())].mean()
           .rename(columns={v: k for k, v in METRIC_COLUMNS.items()}).reset_index())
    return out


def within_spread(cv: Any, metric: str) -> dict[str, Any]:
    """Each bf16 seed (with a margin of half the band's width) and the mean over the bf16 seeds
    (no margin) against the band spanned by the fp32 seeds at every common iteration."""
    f = cv[cv["precision"] == "fp32"].pivot(index="iteration", columns="seed", values=metric)
    b = cv[cv["precision"] == "bf16"].pivot(index="iteration", columns="seed", values=metric)
    its = [i for i in b.index if i in f.index and f.loc[i].notna().all() and b.loc[i].notna().all()]
    lo, hi = f.loc[its].min(axis=1), f.loc[its].max(axis=1)
    margin = (hi - lo) / 2
    out: dict[str, Any] = {"iterations": [int(i) for i in its], "fp32_min": [round(float(lo[i]), 4) for i in its],
                           "fp32_max": [round(float(hi[i]), 4) for i in its]}
    inside_all = True
    for seed in b.columns:
        inside = [bool(lo[i] - margin[i] <= b.loc[i, seed] <= hi[i] + margin[i]) for i in its]
        out[f"bf16_seed{seed}"] = [round(float(b.loc[i, seed]), 4) for i in its]
        out[f"inside_band_seed{seed}"] = inside
        inside_all &= all(inside)
    out["all_inside"] = inside_all
    mean = b.loc[its].mean(axis=1)
    out["bf16_mean"] = [round(float(mean[i]), 4) for i in its]
    out["mean_inside_band"] = [bool(lo[i] <= mean[i] <= hi[i]) for i in its]
    return out


def plot(cv: Any, task: str, method: str, profile: str, iterations: int):
    from hmlib.figures import _plt

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharex=True)
    colors = {"fp32": "#1f77b4", "bf16": "#d62728"}
    for ax, metric in zip(axes, METRIC_COLUMNS):
        for (prec, seed), d in cv.groupby(["precision", "seed"]):
            ax.plot(d["iteration"], d[metric], ("-", "--", ":", "-.")[int(seed) % 4], color=colors[prec],
                    marker="o", ms=3, label=f"{prec} seed {seed}")
        ax.set_title(f"{metric} evaluation")
        ax.set_xlabel("PPO iteration")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean return (training bodies)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{task} {method}: bf16 vs fp32, {iterations} iterations of {profile} (reduced run)", fontsize=10)
    fig.tight_layout()
    return fig


def run(args: argparse.Namespace) -> int:
    from hmlib import experiments as ex
    from hmlib.figures import save_figure

    if args.iterations < 1:
        raise SystemExit("error: --iterations must be >= 1")
    if not args.plot_only:
        runs = [("fp32", s) for s in args.fp32_seeds] + [("bf16", s) for s in args.bf16_seeds]
        for prec, seed in runs:
            ex.train(args.task, args.method, seed, profile=args.profile, overrides=[f"precision={prec}"],
                     results_dir=args.results_dir, checkpoint_dir=args.checkpoint_dir, resume=True,
                     threads=args.threads, iterations=args.iterations)
    cv = curves(args.results_dir, args.task, args.method, args.profile)
    fig = plot(cv, args.task, args.method, args.profile, args.iterations)
    paths = save_figure(fig, args.figures_dir, "precision_check")
    out = {"bench": "learning", "task": args.task, "method": args.method, "profile": args.profile,
           "iterations": args.iterations, "figures": [str(p) for p in paths],
           **{m: within_spread(cv, m) for m in METRIC_COLUMNS}}
    print(json.dumps(out))
    return 0
