"""Does our run learn like the paper's, iteration for iteration? Curves of a run and its ablations
beside the paper's curve, and the fidelity gate.

``python -m hmlib fidelity [--task Walker-v0] [--method hm-d] [--robots paper] [--seeds 0]
[--profiles cpu cpu+node_stats=kind ...]`` reads the training rows of each profile (a profile with
``--set`` overrides is an ablation of its base profile), averages them over the training bodies,
sets them beside the paper's digitised curve (``hmlib/data/paper_curves.csv``, linearly
interpolated between its points, which are 50 iterations apart) and writes
``figures/fidelity_<task>_<method>.{png,svg}`` plus a markdown table
``figures/fidelity_<task>_<method>.md``. The last line printed is one JSON object: per profile and
seed, the mean returns (both metrics) at every evaluation, the precision its rows were computed in
(a run continued on another kind of CPU may change it), the paper's value there, the gate, and
the PPO diagnostics of the iterations before each evaluation (``results/stats/``, when the run wrote them).
``--all`` makes every comparison of :data:`COMPARISONS` that has rows (``make figures``), and its
last line lists them.

Only profiles whose iteration is the paper's (``cpu``, ``paper`` and their ablations) are compared
per iteration; reduced profiles (``smoke``, ``quick``) are refused. The gate: at
iteration :data:`GATE_ITERATION`, the mean stochastic return (the paper's protocol) must reach
:data:`GATE_FRACTION` of the paper's value; before a run gets there the gate reads "not reached".
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Sequence

import pandas as pd

from hmlib.config import REDUCED_PROFILES, base_profile_name
from hmlib.labels import profile_label
from hmlib.results import load_paper_curves, read_results, read_stats
from hmlib.tables import paper_at, paper_through, per_seed_curves, to_markdown

GATE_ITERATION: int = 50
GATE_FRACTION: float = 0.5
METRICS: tuple[str, ...] = ("deterministic", "stochastic")


def variant_curves(df: pd.DataFrame, profiles: Sequence[str]) -> pd.DataFrame:
    """Mean over the training bodies per (profile, seed, iteration), both metrics.

    ``df``: training rows (:func:`hmlib.results.read_results`) of one task, method and robot set.
    Returns columns profile, seed, iteration, env_steps, deterministic, stochastic, n_bodies,
    precision (stochastic NaN where a row has no stochastic evaluation; precision: what the run
    computed in when it wrote the rows, ``bf16``, ``fp32``, both joined by ``/`` where they differ,
    empty where the rows do not say)."""
    frames = []
    train = df[(df["phase"] == "train") & (df["split"] == "train")]
    for profile in profiles:
        rows = train[train["profile"] == profile]
        if rows.empty:
            continue
        det = per_seed_curves(rows, "deterministic")
        sto = per_seed_curves(rows, "stochastic")[["seed", "iteration", "mean_return"]]
        out = det.rename(columns={"mean_return": "deterministic"}).merge(
            sto.rename(columns={"mean_return": "stochastic"}), on=["seed", "iteration"], how="left")
        out = out.merge(_precisions(rows), on=["seed", "iteration"], how="left")
        frames.append(out.assign(profile=profile))
    cols = ["profile", "seed", "iteration", "env_steps", "deterministic", "stochastic", "n_bodies", "precision"]
    if not frames:
        return pd.DataFrame(columns=cols)
    return pd.concat(frames, ignore_index=True)[cols]


def _precisions(rows: pd.DataFrame) -> pd.DataFrame:
    """Per (seed, iteration) of ``rows``: the precisions its rows name, sorted, joined by ``/``
    (files from before the column read as the loader's legacy default, :func:`hmlib.results.validate_results`)."""
    return (rows.groupby(["seed", "iteration"])["precision"]
            .agg(lambda s: "/".join(sorted({str(v) for v in s.dropna() if str(v)}))).reset_index())


def paper_curve(task: str, method: str) -> pd.DataFrame:
    """The paper's training curve (iteration, mean_return) of ``task`` x ``method`` (maybe empty)."""
    p = load_paper_curves("train")
    return p[(p["task"] == task) & (p["method"] == method)].sort_values("iteration").reset_index(drop=True)


def fidelity_table(cv: pd.DataFrame, paper: pd.DataFrame) -> pd.DataFrame:
    """One row per (profile, seed, iteration): our two mean returns, the paper's interpolated value
    and stochastic / paper."""
    t = cv.copy()
    t["paper"] = [paper_at(paper, float(i)) for i in t["iteration"]]
    t["stochastic / paper"] = t["stochastic"] / t["paper"]
    return t.sort_values(["profile", "seed", "iteration"]).reset_index(drop=True)


DIAGNOSTICS: tuple[str, ...] = ("approx_kl", "clipfrac", "explained_variance", "grad_norm", "mean_raw_reward")


def diagnostics_by_block(stats: pd.DataFrame, profiles: Sequence[str], robots: str,
                         eval_interval: int = 10) -> pd.DataFrame:
    """Means of the per-iteration PPO diagnostics (:data:`DIAGNOSTICS`) over each block of
    iterations that ends at an evaluation: the row of evaluation ``i`` averages iterations
    ``i - eval_interval + 1 .. i``. ``stats``: :func:`hmlib.results.read_stats` rows (any seeds).
    Columns: profile, seed, iteration, the diagnostics, n_iterations."""
    cols = ["profile", "seed", "iteration", *DIAGNOSTICS, "n_iterations"]
    s = stats[(stats["profile"].isin(list(profiles))) & (stats["robots"] == robots) & (stats["phase"] == "train")]
    if s.empty:
        return pd.DataFrame(columns=cols)
    s = s.assign(iteration=((s["iteration"] + eval_interval - 1) // eval_interval) * eval_interval)
    out = s.groupby(["profile", "seed", "iteration"])[list(DIAGNOSTICS)].mean()
    out["n_iterations"] = s.groupby(["profile", "seed", "iteration"]).size()
    return out.reset_index()[cols]


def gate(cv: pd.DataFrame, paper: pd.DataFrame, profile: str, seed: int) -> dict[str, Any]:
    """The fidelity gate of one run: its mean stochastic return at :data:`GATE_ITERATION` against
    :data:`GATE_FRACTION` x the paper's value there. ``status``: "passed", "failed" or "not reached"."""
    run = cv[(cv["profile"] == profile) & (cv["seed"] == seed)]
    bar = GATE_FRACTION * paper_at(paper, GATE_ITERATION)
    at = run[run["iteration"] == GATE_ITERATION]["stochastic"]
    last = int(run["iteration"].max()) if len(run) else None
    if math.isnan(bar):
        status = "no paper curve"
    elif at.empty or at.isna().all():
        status = "not reached"
    else:
        status = "passed" if float(at.iloc[0]) >= bar else "failed"
    return {"iteration": GATE_ITERATION, "bar": None if math.isnan(bar) else round(bar, 3),
            "value": None if at.empty else round(float(at.iloc[0]), 4), "status": status, "last_iteration": last}


def plot_fidelity(cv: pd.DataFrame, paper: pd.DataFrame, task: str, method: str, title: str = ""):
    """Two panels (deterministic, stochastic): one line per (profile, seed); the paper's curve
    (stochastic, its own protocol) dashed on both, on the paper's own x-axis. Returns the Figure."""
    from hmlib.figures import _plt

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharex=True)
    runs = list(cv.groupby(["profile", "seed"], sort=True).groups) if len(cv) else []
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    x_max = float(cv["iteration"].max()) if len(cv) else 100.0
    p = paper_through(paper, x_max)
    for ax, metric in zip(axes, METRICS):
        for k, (profile, seed) in enumerate(runs):
            r = cv[(cv["profile"] == profile) & (cv["seed"] == seed)].sort_values("iteration")
            ax.plot(r["iteration"], r[metric], "o-", ms=3, lw=1.6, color=colors[k % len(colors)],
                    label=f"{profile_label(profile)}, seed {seed}")
        if len(p):
            ax.plot(p["iteration"], p["mean_return"], "k--", lw=1.2, alpha=0.6,
                    label="paper (stochastic, digitised every 50 iterations)")
        ax.set_title(f"{metric} evaluation" + (" (the paper's protocol)" if metric == "stochastic" else ""))
        ax.set_xlabel("PPO iteration (= the paper's: 2048 env steps per body)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean return over training bodies")
    handles, labels = axes[1].get_legend_handles_labels()
    ncol = 1 if max(map(len, labels), default=0) > 50 else max(min(len(labels), 3), 1)  # long names: one per line
    legend_h = 0.25 * math.ceil(len(labels) / ncol) + 0.2                     # inches under the axes
    fig.set_figheight(3.6 + legend_h)
    fig.legend(handles, labels, loc="lower center", ncol=ncol, frameon=False, bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(title or f"{task} {method}: our runs against the paper's curve")
    fig.tight_layout(rect=(0, legend_h / (3.6 + legend_h), 1, 1))
    return fig


#: The comparisons ``--all`` (``make figures``, ``make fidelity``) regenerates: (task, method,
#: robot set, profiles: the run and its ablations). A profile without rows is left out of its
#: figure; a comparison without any rows is skipped, and says so.
COMPARISONS: tuple[tuple[str, str, str, tuple[str, ...]], ...] = (
    ("Walker-v0", "hm-d", "paper", ("cpu", "cpu+node_stats=kind", "cpu+model.pos_std=1.0")),
    # MetaMorph: the paper's code's options (the default), each reverted alone, ours before them
    # (all three reverted; the run made before they became the default), the paper's empty cells,
    # and each precision forced (the default's seed 0 computed in fp32 to iteration 30, its seed 1
    # and most ablations in bf16)
    ("Walker-v0", "metamorph", "paper", ("cpu",
                                         "cpu+model.embed_bias=zero+model.identical_layers=False+model.pos_std=0.02",
                                         "cpu+model.embed_bias=zero+model.identical_layers=False",
                                         "cpu+model.pos_std=0.02", "cpu+model.embed_bias=zero",
                                         "cpu+model.identical_layers=False",
                                         "cpu+empty_inputs=paper+model.mask_empty=False", "cpu+precision=fp32",
                                         "cpu+precision=bf16")),
    ("Pusher-v0", "hm-d", "paper", ("cpu",)),
)


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--task", default="Walker-v0")
    parser.add_argument("--method", default="hm-d")
    parser.add_argument("--robots", default="paper", help="robot set of the runs (default paper)")
    parser.add_argument("--profiles", nargs="+", default=["cpu", "cpu+node_stats=kind"],
                        help="profiles to compare (the paper's iteration: cpu, paper and their --set ablations)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (default: all found)")
    parser.add_argument("--all", action="store_true",
                        help="every comparison of hmlib.fidelity.COMPARISONS that has rows (ignores --task, "
                             "--method, --robots, --profiles)")
    parser.add_argument("--results-dir", default="results")
    parser.add_argument("--figures-dir", default="figures")


def canonical_profiles(names: Sequence[str]) -> list[str]:
    """The names the rows carry (``cpu+lr=1e-4`` is ``cpu``), in order, without repeats; ValueError
    for an unknown profile, a bad override or a reduced profile (its iterations are not the paper's)."""
    from hmlib.config import get_profile

    canonical = []
    for name in names:
        canonical.append(get_profile(name).name)
        if base_profile_name(name) in REDUCED_PROFILES:
            raise ValueError(f"{name!r} is a reduced profile; its iterations are not the paper's "
                             f"(compare cpu, paper or their ablations)")
    return list(dict.fromkeys(canonical))


class NoRows(ValueError):
    """A comparison whose profiles have no training rows."""


def compare(task: str, method: str, robots: str, profiles: Sequence[str], seeds: Sequence[int] | None = None,
            results_dir: str | Path = "results", figures_dir: str | Path = "figures") -> dict[str, Any]:
    """One comparison: writes ``figures/fidelity_<task>_<method>.{png,svg,md}``, prints the markdown
    table and returns the JSON summary (see the module docstring). :class:`NoRows` where
    ``profiles`` have no training rows of ``task`` x ``method`` x ``robots``; ValueError for a bad profile."""
    from hmlib.config import get_profile
    from hmlib.figures import save_figure

    profiles = canonical_profiles(profiles)
    df = read_results(results_dir, "train", [task], [method], seeds=seeds, robots=robots)
    cv = variant_curves(df, profiles)
    if cv.empty:
        raise NoRows(f"no training rows of {profiles} for {task} {method} ({robots} robots) under {results_dir}")
    paper = paper_curve(task, method)
    table = fidelity_table(cv, paper)
    stem = f"fidelity_{task}_{method}"
    fig = plot_fidelity(cv, paper, task, method, title=f"{task} {method} ({robots} robots): our runs against the paper's")
    written = save_figure(fig, figures_dir, stem)
    shown = table.drop(columns=["env_steps"])
    found = sorted(int(x) for x in set(cv["seed"]))
    stats = pd.concat([read_stats(results_dir, "train", task, method, sd) for sd in found], ignore_index=True)
    diag = diagnostics_by_block(stats, profiles, robots, get_profile(profiles[0]).eval_interval)
    text = to_markdown(shown, digits=3)
    if len(diag):
        text += ("\n\nPPO diagnostics, means over the iterations since the previous evaluation "
                 "(results/stats/):\n\n" + to_markdown(diag, digits=4))
    Path(figures_dir).mkdir(parents=True, exist_ok=True)
    (Path(figures_dir) / f"{stem}.md").write_text(text + "\n")
    print(text)
    out: dict[str, Any] = {"task": task, "method": method, "robots": robots, "runs": []}
    for (profile, seed), r in table.groupby(["profile", "seed"], sort=True):
        out["runs"].append({
            "profile": profile, "seed": int(seed), "iterations": [int(i) for i in r["iteration"]],
            "deterministic": [round(float(v), 4) for v in r["deterministic"]],
            "stochastic": [None if math.isnan(v) else round(float(v), 4) for v in r["stochastic"]],
            "precision": [str(v) for v in r["precision"]],
            "paper": [None if math.isnan(v) else round(float(v), 3) for v in r["paper"]],
            "gate": gate(cv, paper, profile, int(seed)),
            "diagnostics": diag[(diag["profile"] == profile) & (diag["seed"] == seed)]
            .drop(columns=["profile", "seed"]).round(5).to_dict(orient="list")})
    out["figures"] = [str(p) for p in written]
    return out


def run(args: argparse.Namespace) -> int:
    if not args.all:
        try:
            out = compare(args.task, args.method, args.robots, args.profiles, args.seeds, args.results_dir,
                          args.figures_dir)
        except ValueError as e:
            raise SystemExit(f"fidelity: {e}")
        print(json.dumps(out))
        return 0
    done, skipped = [], []
    for task, method, robots, profiles in COMPARISONS:
        try:
            out = compare(task, method, robots, profiles, args.seeds, args.results_dir, args.figures_dir)
        except NoRows as e:
            print(f"fidelity: {task} {method}: skipped ({e})")
            skipped.append(f"{task} {method}")
            continue
        done.append(out)
    print(json.dumps({"comparisons": done, "skipped": skipped}))
    return 0
