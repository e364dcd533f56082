"""The README's generated blocks: the headline results, made from ``results/`` alone, and the
measured costs, made from ``hmlib/data/measured_cost.csv``.

``python -m hmlib readme`` (run by ``make figures``) rewrites the part of ``README.md`` between
:data:`BEGIN` and :data:`END` with :func:`results_block`, and between :data:`COSTS_BEGIN` and
:data:`COSTS_END` with :func:`costs_block`; ``--check`` only says whether they are up to date
(exit 1 when not). The block is the ``cpu`` profile on each task's default robot set: mean
return over the training bodies at training iterations 50 and 100, both evaluation protocols,
against the paper's curve at the same iteration, and the zero-shot return on the unseen bodies;
then how far every run of the profile has gone (:func:`progress_table`).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import pandas as pd

from hmlib import METHODS, TASKS

BEGIN = "<!-- results: made by `make figures` (python -m hmlib readme) from results/; do not edit by hand -->"
END = "<!-- /results -->"
COSTS_BEGIN = "<!-- costs: made by `make figures` (python -m hmlib readme) from hmlib/data/measured_cost.csv -->"
COSTS_END = "<!-- /costs -->"
ITERATIONS = (50, 100)
PROFILE = "cpu"
README = Path(__file__).resolve().parents[1] / "README.md"


def headline_table(results_dir: str | Path = "results", profile: str = PROFILE) -> pd.DataFrame:
    """One row per (task, method, robots, iteration in :data:`ITERATIONS`) that a ``profile`` run of
    the task's default robot set reached. Columns: task, method, robots, iteration, seeds,
    stochastic (the paper's protocol, mean over seeds), paper (its curve there), ratio
    (stochastic / paper), deterministic, zero_shot_stochastic, zero_shot_deterministic (the frozen
    policy on the unseen bodies at that iteration; empty where not measured)."""
    from hmlib import results as R, tables as T

    train = R.read_results(results_dir, "train", TASKS, METHODS, None, profile, "default")
    cols = ["task", "method", "robots", "iteration", "seeds", "stochastic", "paper", "ratio", "deterministic",
            "zero_shot_stochastic", "zero_shot_deterministic"]
    if train.empty:
        return pd.DataFrame(columns=cols)
    at = T.at_iterations_table(train, ITERATIONS)
    zs = T.zero_shot_table(R.read_results(results_dir, "zeroshot", TASKS, METHODS, None, profile, "default"),
                           None, ITERATIONS).set_index(["task", "method", "robots", "iteration"])
    out = []
    for r in at.itertuples(index=False):
        key = (r.task, r.method, r.robots, r.iteration)
        z = zs.loc[key] if key in zs.index else None
        out.append(dict(task=r.task, method=r.method, robots=r.robots, iteration=r.iteration, seeds=r.seeds,
                        stochastic=r.ours_stoch, paper=r.paper, ratio=r.stoch_vs_paper, deterministic=r.ours,
                        zero_shot_stochastic=math.nan if z is None else float(z["zero_shot_stoch"]),
                        zero_shot_deterministic=math.nan if z is None else float(z["zero_shot"])))
    return pd.DataFrame(out, columns=cols)


def progress_table(results_dir: str | Path = "results", profile: str = PROFILE) -> pd.DataFrame:
    """Which runs of ``profile`` on each task's default robot set exist and how far they went: one
    row per task, one column per method (columns: task, robots, then :data:`hmlib.METHODS`); a cell
    names, per seed, the last evaluated training iteration ("s0 100") and, after a ";", that of
    the seed's fine-tuning ("fine-tuned s0 30"; where one of a cell's fine-tunings started from a
    training iteration before the profile's last, every seed names its start: "fine-tuned s0 30
    (from 100), s1 10 (from 50)"), and where a training went on from its policy file
    after its checkpoints were lost, from which iteration ("s0 100 (continued from 90)"); "-"
    where there is no row."""
    from hmlib import results as R
    from hmlib.config import get_profile
    from hmlib.robots import resolve_robots
    from hmlib.tables import start_iteration

    final = get_profile(profile).iterations

    reached: dict[tuple[str, str], list[str]] = {}
    for kind, prefix in (("train", ""), ("transfer", "fine-tuned ")):
        df = R.read_results(results_dir, kind, TASKS, METHODS, None, profile, "default")
        if kind == "transfer":
            df = df[df["phase"] == "finetune"]
        last = df.groupby(["task", "method", "seed"])["iteration"].max()
        continued = df.groupby(["task", "method", "seed"])["continued_from"].agg(
            lambda v: ", ".join(str(int(n)) for n in sorted(v.dropna().unique())))
        started = {key: start_iteration(g) for key, g in df.groupby(["task", "method", "seed"])}
        for (task, method), seeds in last.groupby(level=[0, 1]):
            name_starts = kind == "transfer" and any(started[key] != final for key in seeds.index)
            parts = []
            for key, it in seeds.items():
                note = f" (continued from {continued[key]})" if continued[key] else ""
                if name_starts:
                    note += f" (from {started[key]:.0f})"
                parts.append(f"s{key[2]} {int(it)}{note}")
            cell = ", ".join(parts)
            reached.setdefault((task, method), []).append(prefix + cell)
    rows = [dict(task=task, robots=resolve_robots(task, "default"),
                 **{m: "; ".join(reached.get((task, m), [])) or "-" for m in METHODS}) for task in TASKS]
    return pd.DataFrame(rows, columns=["task", "robots", *METHODS])


def results_block(results_dir: str | Path = "results", profile: str = PROFILE) -> str:
    """The Markdown between :data:`BEGIN` and :data:`END` (markers included)."""
    from hmlib.tables import RATIO_MIN_PAPER, to_markdown

    table = headline_table(results_dir, profile)
    head = ("| task | method | robots | iteration | seeds | ours, stochastic | paper | ours / paper | "
            "ours, deterministic | zero-shot, stochastic | zero-shot, deterministic |")
    body = to_markdown(table).splitlines()[2:] if len(table) else []
    lines = [BEGIN, "", f"Profile `{profile}` (the paper's iteration, one seed unless `seeds` says more), each "
             "task's default robot set; mean return over the 15 training bodies (zero-shot: the frozen "
             "policy on the 10 unseen bodies at that training iteration, mean over the seeds whose zero-shot "
             "curve has it); `paper`: the paper's curve at the same iteration (hmlib/data/paper_curves.csv); "
             f"`ours / paper` is left empty where that curve is below {RATIO_MIN_PAPER} (notebook 01 "
             "compares the gains since iteration 0 there).", "", head,
             "|" + "|".join("---" for _ in range(11)) + "|", *body]
    if not body:
        lines.append("| (no run of this profile has reached iteration 50 yet) |" + " |" * 10)
    lines += ["", f"How far each `{profile}` run has gone: per seed, the last evaluated training iteration "
              "(`s0 100`) and that of its fine-tuning on the unseen bodies; `-`: not run yet.", "",
              to_markdown(progress_table(results_dir, profile))]
    claims = transfer_claims(results_dir, profile)
    if claims:
        lines += ["", "Transfer to the unseen bodies (Fig. 4, notebook 02; stochastic, one fine-tuning start per "
                  "task, the paper's after 1000 training iterations):", "", *(f"- {c}" for c in claims)]
    return "\n".join(lines + ["", END])


def transfer_claims(results_dir: str | Path = "results", profile: str = PROFILE) -> list[str]:
    """:func:`hmlib.tables.transfer_sentences` of ``profile``'s fine-tuning rows on each task's
    default robot set, from the start most of a task's methods share (notebook 02's default)."""
    from hmlib import results as R, tables as T

    rows = R.read_results(results_dir, "transfer", TASKS, METHODS, None, profile, "default")
    return T.transfer_sentences(T.transfer_table(T.select_start(rows)), "stochastic") if len(rows) else []


def costs_block() -> str:
    """The Markdown between :data:`COSTS_BEGIN` and :data:`COSTS_END` (markers included): one row
    per CPU kind, one column per method, each cell the seconds per ``cpu`` iteration and the hours
    of one training run (100 iterations with their evaluations) and of its fine-tuning (50), one
    thread."""
    from hmlib.config import get_profile
    from hmlib.costs import CPU_KINDS, cost
    from hmlib.grid import stage_seconds

    cpu = get_profile("cpu")
    kinds = "; ".join(f"`{k}`: {what}" for k, what in CPU_KINDS.items())
    lines = [COSTS_BEGIN, "", f"One thread, Walker-v0 ({kinds}). {_spread_sentence()} Each cell: "
             "seconds per `cpu` iteration; hours of a training run (100 iterations) + its fine-tuning (50).", "",
             "| CPU kind | " + " | ".join(METHODS) + " |", "|---|" + "---|" * len(METHODS)]
    for kind in CPU_KINDS:
        cells = []
        for method in METHODS:
            c = cost("cpu", method, kind)
            train, _ = stage_seconds(cpu, method, "train", kind=kind)
            tune, _ = stage_seconds(cpu, method, "transfer", kind=kind)
            mark = " (extrapolated)" if not c.measured else ""
            cells.append(f"{c.s_per_iteration:.0f} s{mark}; {train / 3600:.1f} h + {tune / 3600:.1f} h")
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    return "\n".join(lines + ["", COSTS_END])


def _spread_sentence() -> str:
    """How far apart the CPU kinds are: the method whose ``cpu`` iteration differs most between
    its cheapest and its dearest kind, with both figures."""
    from hmlib.costs import CPU_KINDS, cost

    spreads = []
    for method in METHODS:
        secs = {kind: cost("cpu", method, kind).s_per_iteration for kind in CPU_KINDS}
        lo, hi = min(secs, key=secs.get), max(secs, key=secs.get)
        spreads.append((secs[hi] / secs[lo], method, secs[lo], lo, secs[hi], hi))
    ratio, method, s_lo, lo, s_hi, hi = max(spreads)
    return (f"The cost of one method differs by up to {ratio:.1f}x between the kinds ({method}: "
            f"{s_lo:.0f} s on `{lo}` against {s_hi:.0f} s on `{hi}`).")


def _replace(text: str, begin: str, end: str, block: str, readme: Path) -> str:
    if begin not in text or end not in text:
        raise ValueError(f"{readme} lacks a generated block (the lines {begin!r} ... {end!r})")
    a, b = text.index(begin), text.index(end) + len(end)
    return text[:a] + block + text[b:]


def update(readme: str | Path = README, results_dir: str | Path = "results", check: bool = False) -> bool:
    """Rewrite (or with ``check`` only compare) the generated blocks of ``readme``; True when they
    were up to date. ValueError when the file lacks the markers."""
    readme = Path(readme)
    text = readme.read_text(encoding="utf-8")
    new = _replace(text, BEGIN, END, results_block(results_dir), readme)
    new = _replace(new, COSTS_BEGIN, COSTS_END, costs_block(), readme)
    if new == text:
        return True
    if not check:
        readme.write_text(new, encoding="utf-8")
    return False


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--readme", default=str(README), help="the README to update (default: the project's)")
    parser.add_argument("--results-dir", default="results", help="results root (default results/)")
    parser.add_argument("--check", action="store_true", help="only check; exit 1 when the block is out of date")


def run(args: argparse.Namespace) -> int:
    try:
        same = update(args.readme, args.results_dir, check=args.check)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        print(f"{args.readme}: results block {'up to date' if same else 'out of date (run make figures)'}")
        return 0 if same else 1
    print(f"{args.readme}: results block {'unchanged' if same else 'rewritten'} from {args.results_dir}")
    return 0
