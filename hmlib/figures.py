"""Figures: every plot of the notebooks, drawn from what :mod:`hmlib.results` loads and
:mod:`hmlib.tables` aggregates (matplotlib).

Training and transfer curves (Fig. 3, 4), zero-shot bars, the attention figures and rollout GIF
(Fig. 5), the tasks, robot sets and simulator-vs-Evogym replays (Fig. 2). ``save_figure`` writes
PNG + SVG (SVG bytes reproducible). No torch; Taichi only where a replay runs the simulator.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

import hmlib
from hmlib import TASKS
from hmlib.attention_results import AttentionRun, stable_rank
from hmlib.labels import METHOD_COLORS, METHOD_LABELS
from hmlib.params import METRICS, PROJECT_ROOT
from hmlib.tables import paper_through


# --------------------------------------------------------------------------- figures

def _plt():
    import matplotlib.pyplot as plt  # headless machines pick Agg; notebooks use the inline backend
    return plt


def save_figure(fig: Any, figures_dir: str | Path, name: str, formats: Sequence[str] = ("png", "svg"),
                dpi: int = 150) -> list[Path]:
    """Save ``fig`` as ``<figures_dir>/<name>.png`` and ``.svg``; returns the paths."""
    import matplotlib

    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in formats:
        p = figures_dir / f"{name}.{ext}"
        with matplotlib.rc_context({"svg.hashsalt": name}):  # same results -> same SVG bytes
            fig.savefig(p, dpi=dpi, bbox_inches="tight", metadata={"Date": None} if ext == "svg" else None)
        paths.append(p)
    return paths


def _task_axes(tasks: Sequence[str], height: float = 3.0, width: float = 3.6):
    plt = _plt()
    n = max(1, len(tasks))
    cols = min(n, 3) if n > 3 else n
    rows = math.ceil(n / cols)
    if n == 1:
        width, height = 6.0, 3.6
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, dict(zip(tasks, flat[:n])), flat


def _paper_x(paper_iter: np.ndarray, paper_max: float, ours_max: float, mode: str) -> np.ndarray:
    if mode == "scaled" and paper_max > 0 and ours_max > 0:
        return paper_iter * (ours_max / paper_max)
    return paper_iter


def _seed_set_segments(s: pd.DataFrame) -> list[tuple[int, int]]:
    """[lo, hi) index ranges of consecutive rows of ``s`` (sorted by iteration) that average the
    same seeds (``seed_set``); one range when the column is absent."""
    if "seed_set" not in s.columns or not len(s):
        return [(0, len(s))]
    seed_sets = s["seed_set"].astype(str).to_list()
    starts = [0] + [i for i in range(1, len(seed_sets)) if seed_sets[i] != seed_sets[i - 1]]
    return list(zip(starts, starts[1:] + [len(seed_sets)]))


def plot_curves(summary: pd.DataFrame, paper: pd.DataFrame | None, tasks: Sequence[str], methods: Sequence[str],
                *, ylabel: str = "mean eval return", xlabel: str = "PPO iteration", title: str = "",
                paper_x: str = "iteration", mark_zero: bool = False, x_max: float | None = None):
    """One panel per task: our mean over seeds (line) ± std (band), the paper's mean faintly (dashed).

    ``x_max`` (the profile's last iteration, :meth:`hmlib.params.Params.horizon`): every panel spans
    0..x_max and shows the paper's curve over that range only, with or without results of ours
    (``paper_x`` "iteration"); None: each panel spans its own results.

    ``summary``: :func:`seed_summary` rows. ``paper_x``: "scaled" stretches the paper's iterations
    (0..1000 or 0..500) over our iteration range (our profiles train far shorter; the axis then
    reads "fraction of the run"), "iteration" draws them on their own iterations, up to the
    paper's first digitised point at or past our last iteration (so a partial run is not squeezed
    against a 1000-iteration axis).
    ``mark_zero`` draws iteration 0 as a marker (zero-shot). Where the seeds averaged change along a
    curve (``seed_set``, e.g. seeds 0, 1 to 50 and seed 0 alone after), the line breaks there: a
    faint dotted join and a "seed(s) ..." label mark the change. Where a run went on from its
    policy file after its checkpoints were lost (``continued_from``,
    :mod:`hmlib.experiments.continuation`), an open diamond marks the iteration it went on from.
    Returns the matplotlib Figure.
    """
    if paper_x not in ("scaled", "iteration"):
        raise ValueError(f"paper_x must be 'scaled' or 'iteration', got {paper_x!r}")
    fig, by_task, flat = _task_axes(tasks)
    handles = {}
    seed_set_changes = continuations = False
    for task, ax in by_task.items():
        s_t = summary[summary["task"] == task]
        ours_max = float(x_max) if x_max else (float(s_t["iteration"].max()) if len(s_t) else 0.0)
        sets = sorted(set(s_t["robots"])) if "robots" in s_t.columns else [None]
        for method in methods:
            color = METHOD_COLORS.get(method, None)
            for k, rset in enumerate(sets):  # one curve per robot set: sets are never averaged together
                s = s_t[s_t["method"] == method]
                if rset is not None:
                    s = s[s["robots"] == rset]
                s = s.sort_values("iteration")
                if not len(s):
                    continue
                label = METHOD_LABELS.get(method, method) + (f" ({rset} robots)" if len(sets) > 1 else "")
                x, y, e = s["iteration"].to_numpy(float), s["mean"].to_numpy(float), s["std"].to_numpy(float)
                segments = _seed_set_segments(s)
                for j, (lo, hi) in enumerate(segments):  # a change of seed set breaks the line
                    (h,) = ax.plot(x[lo:hi], y[lo:hi], color=color, lw=1.8, ls=("-", ":", "-.")[k % 3],
                                   label=label, marker="o" if hi - lo == 1 else None, ms=5)  # one evaluation: a point
                    ax.fill_between(x[lo:hi], (y - e)[lo:hi], (y + e)[lo:hi], color=color, alpha=0.2, lw=0)
                    if j:
                        ax.plot(x[lo - 1:lo + 1], y[lo - 1:lo + 1], color=color, lw=1.0, ls=(0, (1, 2)), alpha=0.7)
                        seed_set_changes = True
                    if len(segments) > 1:  # every segment names its seeds, the first one too
                        seeds = str(s["seed_set"].iloc[lo])
                        ax.annotate(("seeds " if "," in seeds else "seed ") + seeds, (x[lo], y[lo]),
                                    textcoords="offset points",
                                    xytext=(3, -9), fontsize=7, color=color)
                    if j == 0:
                        key = (list(methods).index(method), label)   # one legend entry per label
                        if key not in handles or (handles[key].get_marker() not in (None, "None", "")
                                                  and hi - lo > 1):
                            handles[key] = h                             # a line rather than a lone point
                starts = s["continued_from"].dropna().unique() if "continued_from" in s.columns else []
                for n in starts:  # where a run went on from its policy file (a fresh optimiser)
                    if (x == float(n)).any():
                        ax.plot([float(n)], y[x == float(n)][:1], "D", color=color, mfc="white", ms=6, zorder=3)
                        continuations = True
                if mark_zero and (x == 0).any():
                    ax.plot([0], y[x == 0][:1], "o", color=color, ms=5)
            if paper is not None:
                p = paper[(paper["task"] == task) & (paper["method"] == method)].sort_values("iteration")
                if paper_x == "iteration" and ours_max > 0:
                    p = paper_through(p, ours_max)   # on the paper's own iterations
                if len(p):
                    pi = p["iteration"].to_numpy(float)
                    ax.plot(_paper_x(pi, pi.max(), ours_max, paper_x), p["mean_return"], color=color,
                            lw=1.2, ls="--", alpha=0.45)
        ax.set_title(task)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        if x_max:
            ax.set_xlim(-0.02 * float(x_max), 1.02 * float(x_max))
        if not len(s_t):  # out of the way of the paper's curves
            ax.text(0.02, 0.97, "no results of ours yet", ha="left", va="top", transform=ax.transAxes, color="0.45",
                    fontsize=8)
    cols = flat[0].get_gridspec().ncols
    if len(tasks) > cols:  # several rows: one label for the figure (per row, long labels overlap)
        fig.supylabel(ylabel, fontsize="medium")
    elif len(tasks):  # one row: on its first panel (on every panel it would run into the neighbour)
        flat[0].set_ylabel(ylabel)
    from matplotlib.lines import Line2D
    legend = [h for _, h in sorted(handles.items(), key=lambda kv: kv[0])]
    if seed_set_changes:
        legend.append(Line2D([], [], color="0.4", lw=1.0, ls=(0, (1, 2)), label="seed set changes"))
    if continuations:
        legend.append(Line2D([], [], color="0.4", marker="D", mfc="white", ls="none",
                             label="continued from its policy file"))
    if paper is not None:
        legend.append(Line2D([], [], color="0.4", ls="--", alpha=0.6,
                             label="paper" + (" (iterations rescaled to our run)" if paper_x == "scaled" else "")))
    fig.legend(handles=legend, loc="lower center", ncol=len(legend), frameon=False, bbox_to_anchor=(0.5, -0.02))
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return fig


def plot_zero_shot(table: pd.DataFrame, tasks: Sequence[str], methods: Sequence[str], title: str = "",
                   metric: str = "deterministic", paper: pd.DataFrame | None = None):
    """Bars per task: our zero-shot return (± std over seeds) beside the paper's (faint, hatched).

    ``metric``: "deterministic" (``ours_zero_shot``) or "stochastic" (``ours_stoch_zero_shot``,
    the paper's protocol). ``paper``: the paper's fine-tuning curves (iteration 0 is its zero-shot),
    so that its bars show for every task and method, ours or not (default: ``table``'s
    ``paper_zero_shot``, rows of ours only). A task without bars of ours says so."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    pre = "ours_stoch_" if metric == "stochastic" else "ours_"
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6.0, 1.8 * len(tasks)), 3.4))
    width = 0.8 / max(1, len(methods))
    for j, method in enumerate(methods):
        color = METHOD_COLORS.get(method)
        rows = [table[(table["task"] == t) & (table["method"] == method)] for t in tasks]
        ours = [float(r[pre + "zero_shot"].iloc[0]) if len(r) else np.nan for r in rows]
        err = [float(np.nan_to_num(r[pre + "zero_shot_std"].iloc[0])) if len(r) else 0.0 for r in rows]
        if paper is None:
            theirs = [float(r["paper_zero_shot"].iloc[0]) if len(r) else np.nan for r in rows]
        else:
            p0 = paper[(paper["method"] == method) & (paper["iteration"] == 0)]
            theirs = [float(p0[p0["task"] == t]["mean_return"].iloc[0]) if (p0["task"] == t).any() else np.nan
                      for t in tasks]
        x = np.arange(len(tasks)) - 0.4 + width * (j + 0.5)
        ax.bar(x - width * 0.2, ours, width * 0.55, yerr=err, color=color, label=METHOD_LABELS.get(method, method),
               capsize=2)
        ax.bar(x + width * 0.3, theirs, width * 0.35, color=color, alpha=0.3, hatch="//", edgecolor=color)
    for i, t in enumerate(tasks):
        if not (table["task"] == t).any():
            ax.text(i, 0, "no results\nof ours yet", ha="center", va="bottom", fontsize=7, color="0.45")
    ax.axhline(0, color="0.3", lw=0.8)
    ax.set_xticks(np.arange(len(tasks)))
    ax.set_xticklabels(tasks)
    ax.set_ylabel(f"zero-shot return, {metric} (unseen bodies)")
    from matplotlib.patches import Patch
    h, _ = ax.get_legend_handles_labels()
    h.append(Patch(facecolor="0.6", alpha=0.3, hatch="//", label="paper (narrow, hatched)"))
    ax.legend(handles=h, ncol=len(h), fontsize=8, frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    ax.grid(alpha=0.3, axis="y")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def plot_zero_shot_per_body(per_body: pd.DataFrame, tasks: Sequence[str], methods: Sequence[str],
                            title: str = "", ylabel: str = "zero-shot return (unseen body)"):
    """Per task, two panels: each unseen body's zero-shot return against its voxels and against its
    actuators, one colour per method (seeds as separate points). ``per_body``:
    :func:`hmlib.tables.zero_shot_per_body`. A task without rows says so in its panels."""
    plt = _plt()
    fig, axes = plt.subplots(len(tasks), 2, figsize=(8.0, 2.6 * len(tasks)), squeeze=False)
    for i, task in enumerate(tasks):
        t = per_body[per_body["task"] == task]
        for j, size in enumerate(("voxels", "actuators")):
            ax = axes[i, j]
            if t.empty:
                ax.text(0.5, 0.5, f"{task}: no zero-shot rows", ha="center", va="center", transform=ax.transAxes,
                        color="0.4")
            for k, method in enumerate(methods):
                m = t[t["method"] == method]
                if m.empty:
                    continue
                jitter = (k - (len(methods) - 1) / 2) * 0.12
                ax.scatter(m[size] + jitter, m["return"], s=18, color=METHOD_COLORS.get(method), alpha=0.8,
                           label=METHOD_LABELS.get(method, method))
            ax.axhline(0, color="0.7", lw=0.6)
            ax.set_xlabel(f"{size} of the body")
            ax.set_title(task, fontsize=9)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(ylabel, fontsize=8)
    handles = {}
    for ax in axes.ravel():
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    if handles:
        fig.legend(list(handles.values()), list(handles), ncol=len(handles), fontsize=8, frameon=False,
                   loc="lower center")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.04 if handles else 0, 1, 1))
    return fig


def _mark_peak_and_valley(ax: Any, run: AttentionRun, sr: np.ndarray, *, vlines: bool,
                          ylabel: str) -> tuple[tuple[str, int, str], ...]:
    """Mark the run's peak and valley steps on a stable-rank-vs-step axis (dot, label inside the
    frame, optionally a vertical line), shade the start-up left out of their search, then label and
    grid the axis. Returns the marks as (name, step, colour)."""
    marks = (("peak", run.peak_step, "#d62728"), ("valley", run.valley_step, "#1f77b4"))
    n = max(len(sr), 1)
    if run.start_up:
        ax.axvspan(-0.5, min(run.start_up, n) - 0.5, color="0.85", alpha=0.6, lw=0, zorder=0,
                   label=f"start-up (first {run.start_up} steps, not searched)")
    for name, step, c in marks:
        if vlines:
            ax.axvline(step, color=c, ls=":", lw=1.2)
        ax.plot([step], [sr[step]], "o", color=c)
        right = step > 0.7 * n                       # keep the label inside the frame
        ax.annotate(f"{name} (step {step})", (step, sr[step]), textcoords="offset points",
                    xytext=(-5 if right else 5, 6 if name == "peak" else -12), ha="right" if right else "left",
                    color=c, fontsize=8, annotation_clip=True)
    ax.margins(x=0.01, y=0.18)
    ax.set_xlabel("rollout step")
    ax.set_ylabel(ylabel)
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.grid(alpha=0.3)
    return marks


def plot_stable_rank(run: AttentionRun, title: str = ""):
    """Stable rank vs rollout step, one line per layer (the layer of the npz's matrices bold), the
    peak and valley of that layer marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    wide = run.stable_rank_layers                   # [T, L]
    chosen = run.layer
    for j, layer in enumerate(run.layers):
        bold = layer == chosen
        ax.plot(np.arange(len(wide)), wide[:, j], lw=1.6 if bold else 1.0, alpha=1.0 if bold else 0.55,
                color="k" if bold else None, label=f"layer {layer}" + (" (matrices below)" if bold else ""))
    sr = np.atleast_1d(stable_rank(run.attention))
    _mark_peak_and_valley(ax, run, sr, vlines=True, ylabel="stable rank  $\\|A\\|_F^2 / \\|A\\|_2^2$")
    ax.legend(fontsize=7, frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=4)
    ax.set_title(title + (f"\n{run.where()}" if run.where() else ""), fontsize=9)
    fig.tight_layout()
    return fig


def plot_attention_pair(run: AttentionRun, title: str = ""):
    """The 25 x 25 attention matrices at the peak and the valley (rows = targets, columns = sources)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.9))
    vmax = float(max(run.attention[run.peak_step].max(), run.attention[run.valley_step].max(), 1e-12))
    for ax, step, name in ((axes[0], run.peak_step, "peak"), (axes[1], run.valley_step, "valley")):
        a = run.attention[step]
        im = ax.imshow(a, cmap="viridis", vmin=0, vmax=vmax)
        ax.set_title(f"{name}: step {step}, sr = {stable_rank(a):.2f}", fontsize=10)
        ax.set_xlabel("source cell")
        if name == "peak":
            ax.set_ylabel("target cell")
        ax.set_xticks(range(0, 25, 5))
        ax.set_yticks(range(0, 25, 5))
        empty = np.flatnonzero(run.body.ravel() == 0)
        for c in empty:  # empty cells: hatch their row (never targets)
            ax.axhspan(c - 0.5, c + 0.5, color="w", alpha=0.25, lw=0)
    fig.colorbar(im, ax=list(axes), shrink=0.85, label="attention weight")
    if title:
        fig.suptitle(title)
    return fig


def attention_positions(run: AttentionRun) -> tuple[Any, np.ndarray, tuple[str, ...]]:
    """(scene, positions [T, N, 2], hidden object names) of an attention rollout, for drawing.

    Uses the npz's ``robot_pos`` and, when the run saved it, ``package_pos``; without it the
    package is hidden (its recorded path is unknown). Numpy scene only, no Taichi.
    ValueError when the npz holds no robot point positions in the scene's layout.
    """
    from hmlib.sim.build import build_scene
    from hmlib.sim.render import scene_positions

    if run.robot_pos is None:
        raise ValueError(f"{run.source.with_suffix('.npz')}: no robot_pos array, cannot draw the robot")
    task = str(run.table["task"].iloc[0]) if len(run.table) else "Pusher-v0"
    scene = build_scene(task, run.body)
    if run.robot_pos.shape[2] != scene.n_robot_points:
        raise ValueError(f"{run.source.with_suffix('.npz')}: robot_pos holds {run.robot_pos.shape[2]} points, "
                         f"the body has {scene.n_robot_points} (the run recorded cell corners, not points)")
    pkg = run.arrays.get("package_pos")
    hide = () if pkg is not None else ("package",)
    return scene, scene_positions(scene, run.robot_pos, pkg), hide


def plot_attention_figure(run: AttentionRun, title: str = ""):
    """Fig. 5: the stable rank over the rollout (top), the robot at the peak and the valley (middle),
    their attention matrices (bottom)."""
    from hmlib.sim.render import draw_scene, view_box
    plt = _plt()
    fig = plt.figure(figsize=(9.0, 9.6))
    gs = fig.add_gridspec(3, 2, height_ratios=(1.0, 1.0, 1.5), hspace=0.4)
    ax = fig.add_subplot(gs[0, :])
    sr = np.atleast_1d(stable_rank(run.attention))
    ax.plot(np.arange(len(sr)), sr, color="k", lw=1.4)
    marks = _mark_peak_and_valley(ax, run, sr, vlines=False,
                                  ylabel="stable rank" + ("" if run.layer is None else f", layer {run.layer}"))
    try:
        scene, pos, hide = attention_positions(run)
    except (ImportError, ValueError) as exc:
        scene, pos, hide = None, None, ()
        note = f"robot not drawn: {exc}"
    view = None
    if scene is not None:
        steps = [min(s, len(pos) - 1) for _, s, _ in marks]
        view = view_box(scene, pos[steps], margin=0.25)
    vmax = float(max(run.attention[run.peak_step].max(), run.attention[run.valley_step].max(), 1e-12))
    att_axes = []
    for j, (name, step, c) in enumerate(marks):
        ax_r = fig.add_subplot(gs[1, j])
        if scene is not None:
            draw_scene(ax_r, scene, pos[min(step, len(pos) - 1)], view=view, hide=hide)
        else:
            ax_r.text(0.5, 0.5, note, ha="center", va="center", wrap=True, fontsize=8, transform=ax_r.transAxes)
            ax_r.set_axis_off()
        ax_r.set_title(f"{name}: step {step}", color=c, fontsize=10)
        ax_a = fig.add_subplot(gs[2, j])
        att_axes.append(ax_a)
        im = ax_a.imshow(run.attention[step], cmap="viridis", vmin=0, vmax=vmax)
        ax_a.set_title(f"attention at step {step}, sr = {sr[step]:.2f}", fontsize=9)
        ax_a.set_xlabel("source cell")
        if j == 0:
            ax_a.set_ylabel("target cell")
        ax_a.set_xticks(range(0, 25, 5))
        ax_a.set_yticks(range(0, 25, 5))
    fig.colorbar(im, ax=att_axes, shrink=0.8, label="attention weight")
    if title or run.where():
        fig.suptitle("\n".join(t for t in (title, run.where()) if t), fontsize=10)
    return fig


def attention_gif(run: AttentionRun, path: str | Path, every: int = 2, fps: float = 25.0,
                  mp4: bool = True) -> list[Path]:
    """The rollout of an attention run as a GIF (and an MP4 when imageio-ffmpeg is installed),
    each frame titled with its step and stable rank. Returns the written paths."""
    from hmlib.sim.render import render_frames, save_gif, save_mp4

    scene, pos, hide = attention_positions(run)
    sr = np.atleast_1d(stable_rank(run.attention))
    titles = [f"step {t}" + (f"   stable rank {sr[t]:.2f}" if t < len(sr) else "") for t in range(len(pos))]
    frames = render_frames(scene, pos, every=every, titles=titles, hide=hide)
    out = [save_gif(frames, path, fps=fps)]
    if mp4:
        p = save_mp4(frames, Path(path).with_suffix(".mp4"), fps=fps)
        if p is not None:
            out.append(p)
    return out


def plot_task_frames(tasks: Sequence[str], bodies: dict[str, np.ndarray] | None = None, title: str = ""):
    """Fig. 2 (left): the start of each task with a robot (``bodies[task]``, default a 5x5 walker)."""
    from hmlib.sim.build import build_scene
    from hmlib.sim.render import draw_scene, task_view, voxel_legend
    plt = _plt()
    default = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]])
    n = len(tasks)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 2.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        body = (bodies or {}).get(task, default)
        scene = build_scene(task, body)
        draw_scene(ax, scene, view=task_view(scene, ahead=1.5))
        ax.set_title(task)
    voxel_legend(fig.axes[0], loc="upper center", bbox_to_anchor=(0.5, 0.02), ncol=4, fontsize=8,
                 bbox_transform=fig.transFigure)
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.12, top=0.85, wspace=0.08)
    return fig


def plot_bodies(bodies: Sequence[np.ndarray], ncols: int = 5, titles: Sequence[str] | None = None,
                title: str = "", size: float = 1.2, legend: bool = False):
    """Robot bodies drawn as coloured 5x5 grids (voxel colours of :mod:`hmlib.sim.render`);
    ``legend``: a legend of the voxel types under the grid."""
    from matplotlib.patches import Patch

    from hmlib.sim.render import VOXEL_COLORS, VOXEL_NAMES, draw_body
    plt = _plt()
    n = max(1, len(bodies))
    ncols = min(ncols, n)
    nrows = math.ceil(n / ncols)
    extra = (0.4 if title else 0) + (0.35 if legend else 0)
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, size * nrows + extra), squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        ax.set_axis_off()
        if i < len(bodies):
            draw_body(ax, np.asarray(bodies[i]))
            if titles is not None:
                ax.set_title(titles[i], fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    bottom = 0.0
    if legend:
        handles = [Patch(facecolor=VOXEL_COLORS[t], edgecolor="k", label=VOXEL_NAMES[t]) for t in (1, 2, 3, 4)]
        fig.legend(handles=handles, ncol=4, fontsize=8, frameon=False, loc="lower center")
        bottom = 0.35 / (size * nrows + extra)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return fig


def robot_sets(tasks: Sequence[str], missing_ok: bool = False, robots: str = "default") -> dict[str, Any]:
    """``{task: RobotSet}`` from :func:`hmlib.robots.load_robot_set`, of the set ``robots``
    ("default": the paper's where the task has it, as the runs use; "paper"; "hmlib").

    ValueError when a set cannot be loaded; with ``missing_ok`` such a task is left out and a note
    printed instead (ValueError still when hmlib.robots itself is missing).
    """
    try:
        from hmlib.robots import load_robot_set  # type: ignore[import-not-found]
    except ImportError as exc:
        raise ValueError(f"hmlib.robots cannot be imported ({exc}); "
                         "the sets are generated with `python -m hmlib robots`") from exc
    out = {}
    for t in tasks:
        try:
            out[t] = load_robot_set(t, robots=robots)
        except (ValueError, OSError) as exc:
            if not missing_ok:
                raise ValueError(f"no robot set for {t}: {exc}") from exc
            print(f"note: no robot set for {t}: {exc}")
    return out


def body_titles(robot_set: Any) -> list[str]:
    """"train i" / "unseen i" per body of a RobotSet, with its screening score when it has one."""
    out = []
    for split in ("train", "unseen"):
        scores = getattr(robot_set, f"{split}_scores", None)
        for i, _ in enumerate(getattr(robot_set, split)):
            has = scores is not None and i < len(scores) and not math.isnan(float(scores[i]))
            score = f" ({scores[i]:.2f})" if has else ""
            out.append(f"{split} {i}{score}")
    return out


# --------------------------------------------------------------------------- simulator vs Evogym

GOLDEN_DIRS: tuple[Path, ...] = (PROJECT_ROOT / "tests" / "fixtures" / "golden",)


def golden_cases(golden_dir: str | Path | None = None, tasks: Sequence[str] = TASKS) -> list[Path]:
    """Recorded Evogym cases (``<task>__<body>__<actions>.npz``) for ``tasks``, sorted."""
    dirs = [Path(golden_dir)] if golden_dir else list(GOLDEN_DIRS)
    out = []
    for d in dirs:
        for p in sorted(d.glob("*.npz")):
            if p.name.split("__")[0] in tasks:
                out.append(p)
    return out


def replay_golden(path: str | Path, steps: int | None = None) -> dict[str, np.ndarray]:
    """Replay a recorded Evogym case in our simulator (imports Taichi via hmlib.make).

    Returns body, task, Evogym robot_pos ``evogym`` [T+1, 2, n], ``ours`` [T+1, 2, n] (and
    ``evogym_package``/``ours_package`` [T+1, 2, 12] where the task has one), ``error`` [T+1] (max abs
    point difference per step, robot and package), steps T (stopped at the recording's
    termination or ``steps``).
    """
    path = Path(path)
    with np.load(path) as z:
        rec = {k: z[k] for k in z.files}
    task = path.name.split("__")[0]
    body = rec["body"].astype(np.int64)
    actions = rec["actions"]
    T = len(actions) if steps is None else min(int(steps), len(actions))
    env = hmlib.make(task, body)
    options = None
    if task == "Catcher-v0" and "offsets" in rec:
        options = {"catcher_offsets": tuple(int(v) for v in rec["offsets"])}
    env.reset(seed=int(rec["seed"]), options=options)
    has_pkg = "package_pos" in rec
    u = env.unwrapped

    def snap() -> tuple[np.ndarray, np.ndarray | None]:
        pkg = np.asarray(u.object_positions("package"), dtype=np.float64) if has_pkg else None
        return np.asarray(u.object_positions("robot"), dtype=np.float64), pkg

    ours, ours_pkg = [], []
    r, pk = snap()
    ours.append(r)
    ours_pkg.append(pk)
    done_at = T
    for t in range(T):
        _, _, term, trunc, _ = env.step(actions[t])
        r, pk = snap()
        ours.append(r)
        ours_pkg.append(pk)
        if term:
            done_at = t + 1
            break
    ours_a = np.stack(ours)
    ref = rec["robot_pos"][: len(ours_a)]
    err = np.abs(ours_a - ref).reshape(len(ours_a), -1).max(axis=1)
    out = dict(task=task, body=body, name=path.stem, evogym=ref, ours=ours_a, error=err, steps=done_at)
    if has_pkg:
        out["ours_package"] = np.stack(ours_pkg)
        out["evogym_package"] = rec["package_pos"][: len(ours_a)]
        err_p = np.abs(out["ours_package"] - out["evogym_package"]).reshape(len(ours_a), -1).max(axis=1)
        out["error"] = np.maximum(err, err_p)
    env.close()
    return out


def plot_golden(replays: Sequence[dict[str, np.ndarray]], title: str = ""):
    """Per case: robot centre of mass (x, y) over steps, Evogym vs ours, and the max point error (log)."""
    plt = _plt()
    n = len(replays)
    fig, axes = plt.subplots(3, max(n, 1), figsize=(3.4 * max(n, 1), 7.6), squeeze=False)
    for j, r in enumerate(replays):
        ax = axes[0, j]
        steps = np.arange(len(r["ours"]))
        com0 = r["evogym"][0].mean(-1)
        for d, ls in ((0, "-"), (1, "--")):
            ax.plot(steps, r["evogym"][:, d].mean(-1) - com0[d], color="0.2", lw=3, alpha=0.35, ls=ls,
                    label=f"Evogym {'xy'[d]}")
            ax.plot(steps, r["ours"][:, d].mean(-1) - com0[d], color="#d62728", lw=1.0, ls=ls,
                    label=f"ours {'xy'[d]}")
        ax.set_title(str(r["name"]).replace("__", "\n"), fontsize=8)
        ax.set_xlabel("env step")
        ax.grid(alpha=0.3)
        if j == 0:
            ax.set_ylabel("robot COM - start (sim units)")
            ax.legend(fontsize=6, frameon=False)
        ax = axes[1, j]
        ax.semilogy(steps, np.maximum(r["error"], 1e-17), color="k", lw=1)
        ax.axhline(1e-9, color="#1f77b4", ls=":", lw=1)
        ax.axhline(1e-6, color="#d62728", ls=":", lw=1)
        ax.set_xlabel("env step")
        ax.grid(alpha=0.3)
        if j == 0:
            ax.set_ylabel("max |ours - Evogym| per point")
        ax = axes[2, j]
        try:
            from hmlib.sim.build import build_scene
            from hmlib.sim.render import draw_scene, scene_positions
            scene = build_scene(str(r["task"]), r["body"])
            last = len(r["ours"]) - 1
            pkg = r.get("ours_package")
            pos = scene_positions(scene, r["ours"][last:last + 1], None if pkg is None else pkg[last:last + 1])[0]
            robot = r["ours"][last]
            view = (robot[0].min() - 0.3, robot[0].max() + 0.6, robot[1].min() - 0.15, robot[1].max() + 0.25)
            draw_scene(ax, scene, pos, view=view)
            for key in ("evogym", "evogym_package"):
                if key in r:
                    ax.plot(r[key][last, 0], r[key][last, 1], ".", color="k", ms=3)
            ax.set_title(f"step {last}: ours (voxels), Evogym (dots)", fontsize=8)
        except Exception as exc:  # noqa: BLE001 - the drawing is a bonus
            ax.set_axis_off()
            ax.text(0.5, 0.5, f"no frame: {exc}", ha="center", va="center", fontsize=7, transform=ax.transAxes)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
