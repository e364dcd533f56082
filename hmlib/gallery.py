"""The gallery: every exported policy moving on two training and two unseen bodies, as a small GIF.

``figures/gallery/<task>_<method>_seed<S>[-finetune]_<profile>_<robots>.gif`` (+ ``.mp4`` where
imageio-ffmpeg is installed) per policy file under ``results/policies/<profile>/<robots>/``
(:mod:`hmlib.policies`; ``robots`` "default": each task's default set, as the runs resolve it):
the four bodies side by side, each panel titled with its split, index and episode return
(deterministic evaluation, the project's protocol, first episode). Made from the policy files
alone, no training: ``python -m hmlib gallery`` and the gallery cells of notebooks 01 and 02
(:func:`for_notebook`, :func:`show`) call :func:`make_gallery`, which keeps a GIF made from the same
policy file: each GIF records its policy's sha256 in a GIF comment (:func:`stamp_gif`), so a fresh
clone, whose checkout writes files in any order, keeps the committed GIFs.
Each GIF is kept under :data:`MAX_GIF_BYTES` (frame stride doubled until it fits; 32 colours); one
gallery cell embeds at most :data:`MAX_EMBED_BYTES` of them and names the rest (:func:`html`).
"""
from __future__ import annotations

import argparse
import base64
import hashlib
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import hmlib
from hmlib.device import add_device_argument, check_device
from hmlib.precision import add_precision_argument
from hmlib.params import shown_path
from hmlib.robots import resolve_robots
from hmlib.storage import policy_path

GALLERY_DIR = "gallery"
MAX_GIF_BYTES = 600_000   # one GIF
MAX_EMBED_BYTES = 3_300_000  # GIFs embedded (base64, 4/3 larger) by one html(): keeps an executed notebook under 5 MB
PANEL_SIZE = (2.8, 1.9)   # inches per body panel
PANEL_DPI = 80
TEXT_PT = 10.0            # panel titles and header: 10 pt at 80 dpi = 11 px
MAX_VIEW_WIDTH = 4.0      # sim units: the camera follows the robot with at most this wide a view
STAMP_PREFIX = b"hmlib-gallery policy-sha256="   # the GIF comment naming the policy file it was made from


def gallery_name(task: str, method: str, seed: int, profile: str, finetune: bool = False,
                 robots: str | None = None) -> str:
    """File stem of a policy's gallery GIF: ``<task>_<method>_seed<S>[-finetune]_<profile>_<robots>``
    (``robots`` None / "default": the task's default set)."""
    return f"{task}_{method}_seed{int(seed)}{'-finetune' if finetune else ''}_{profile}_{resolve_robots(task, robots)}"


def find_policies(results_dir: str | Path, profile: str, tasks: Sequence[str] | None = None,
                  methods: Sequence[str] | None = None, seeds: Sequence[int] | None = None,
                  finetune: bool | None = None, robots: str | None = "default"
                  ) -> list[tuple[str, str, int, bool, Path]]:
    """Exported policies under ``<results_dir>/policies/<profile>/<robots>/``: (task, method, seed,
    finetune, path), in task order then method then seed; None filters = all found. ``robots``: one
    set per task ("default": the task's default set, "paper", "hmlib"), as the notebooks choose it."""
    root = Path(results_dir) / "policies" / profile
    out = []
    for task in (tasks or hmlib.TASKS):
        rset = resolve_robots(task, robots)
        tdir = root / rset / task
        if not tdir.is_dir():
            continue
        for mdir in sorted(p for p in tdir.iterdir() if p.is_dir()):
            if methods is not None and mdir.name not in methods:
                continue
            for f in sorted(mdir.glob("seed*.pt")):
                stem = f.stem[4:]
                ft = stem.endswith("-finetune")
                try:
                    seed = int(stem[: -len("-finetune")] if ft else stem)
                except ValueError:
                    continue
                if (seeds is not None and seed not in seeds) or (finetune is not None and ft != finetune):
                    continue
                if f == policy_path(results_dir, profile, task, mdir.name, seed, ft, robots=rset):
                    out.append((task, mdir.name, seed, ft, f))
    return out


def gallery_gif(policy: Any, path: str | Path, n_train: int = 2, n_unseen: int = 2, every: int = 5,
                fps: float = 20.0, max_steps: int | None = None, colors: int = 32, mp4: bool = True,
                max_bytes: int = MAX_GIF_BYTES, threads: int | None = None, device: str = "cpu") -> list[Path]:
    """One GIF of ``policy`` (a :class:`hmlib.policies.Policy`) on its first ``n_train`` training and
    ``n_unseen`` unseen bodies side by side; returns the written paths (GIF, then MP4 when
    imageio-ffmpeg is installed and ``mp4``). A header names task, method, seed, training iteration,
    profile and robot set and counts the steps; each panel says which body and its return (both in
    11-px text); every panel has the same zoom, its camera follows its robot, and faint marks fixed
    to the floor show the motion. ``device``: where the rollout simulates and runs the model
    ("cpu" | "cuda", :mod:`hmlib.device`)."""
    from hmlib.policies import rollout
    from hmlib.sim.render import (has_ffmpeg, hstack_frames, rollout_extent, rollout_frames, save_gif, save_mp4,
                                  text_strip)

    chosen = [("train", i, b) for i, b in enumerate(policy.bodies("train")[:n_train])] + \
             [("unseen", i, b) for i, b in enumerate(policy.bodies("unseen")[:n_unseen])]
    if not chosen:
        raise ValueError("no bodies to show")
    r = rollout(policy, policy.task, [b for _, _, b in chosen], episodes=1, max_steps=max_steps, record=True,
                threads=threads, device=device)
    path = Path(path)
    every = max(1, int(every))
    aspect = PANEL_SIZE[0] / PANEL_SIZE[1]
    extents = [rollout_extent(policy.task, b, r.robot_pos[j], r.package_pos[j]) for j, (_, _, b) in enumerate(chosen)]
    width = min(MAX_VIEW_WIDTH, max(max(1.2 * w, h * aspect) for w, h in extents))   # one zoom for every panel
    what = (f"{policy.task} · {policy.method} · seed {policy.seed} · {policy.phase} iteration {policy.iteration} "
            f"({policy.profile}, {policy.robots} robots)")
    while True:
        panels = []
        for j, (split, i, body) in enumerate(chosen):
            T = len(r.robot_pos[j])
            titles = [f"{split} body {i}: return {r.returns[j, 0]:.2f}"] * T
            panels.append(rollout_frames(policy.task, body, r.robot_pos[j], r.package_pos[j], every=every,
                                         titles=titles, size=PANEL_SIZE, dpi=PANEL_DPI, follow=width,
                                         title_size=TEXT_PT, floor_marks=0.5))
        frames = hstack_frames(panels)
        head = text_strip([f"{what} · step {k * every}" for k in range(len(frames))], frames[0].shape[1],
                          dpi=PANEL_DPI, size=TEXT_PT)
        frames = [np.concatenate([h, f], axis=0) for h, f in zip(head, frames)]
        save_gif(frames, path, fps=fps, colors=colors)
        if path.stat().st_size <= max_bytes or len(frames) <= 2:
            break
        every *= 2
    out = [path]
    if mp4 and has_ffmpeg():
        p = save_mp4(frames, path.with_suffix(".mp4"), fps=fps)
        if p is not None:
            out.append(p)
    return out


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _gif_blocks_start(raw: bytes) -> int:
    """Offset of the first block after a GIF's header, screen descriptor and global colour table."""
    if len(raw) < 13 or raw[:6] not in (b"GIF87a", b"GIF89a"):
        raise ValueError("not a GIF file")
    flags = raw[10]
    return 13 + (3 * 2 ** ((flags & 7) + 1) if flags & 0x80 else 0)


def _first_comment(raw: bytes, at: int) -> tuple[bytes, int] | None:
    """(text, end offset) of a comment extension starting at ``at``; None when none starts there."""
    if raw[at:at + 2] != b"\x21\xfe":
        return None
    i, text = at + 2, b""
    while i < len(raw) and raw[i]:
        text += raw[i + 1:i + 1 + raw[i]]
        i += 1 + raw[i]
    return text, i + 1


def gif_policy_digest(path: str | Path) -> str | None:
    """The policy sha256 a gallery GIF records (:func:`stamp_gif`); None for a GIF without one."""
    raw = Path(path).read_bytes()
    try:
        start = _gif_blocks_start(raw)
    except ValueError:
        raise ValueError(f"{path} is not a GIF file") from None
    found = _first_comment(raw, start)
    if found is None or not found[0].startswith(STAMP_PREFIX):
        return None
    return found[0][len(STAMP_PREFIX):].decode("ascii")


def stamp_gif(path: str | Path, digest: str) -> Path:
    """Record ``digest`` (a policy file's sha256) in the GIF at ``path`` as a comment extension
    before its first frame, replacing an earlier stamp; the frames are untouched."""
    path = Path(path)
    raw = path.read_bytes()
    at = _gif_blocks_start(raw)
    rest = raw[at:]
    found = _first_comment(raw, at)
    if found is not None and found[0].startswith(STAMP_PREFIX):
        rest = raw[found[1]:]
    text = STAMP_PREFIX + digest.encode("ascii")
    block = b"\x21\xfe" + b"".join(bytes([len(text[i:i + 255])]) + text[i:i + 255]
                                    for i in range(0, len(text), 255)) + b"\x00"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(b"GIF89a" + raw[6:at] + block + rest)
    tmp.replace(path)
    return path


def gif_is_current(gif: str | Path, policy_file: str | Path, digest: str | None = None) -> bool:
    """Whether the gallery GIF was made from this policy file: its stamp equals the file's sha256
    (``digest``, computed when None); a GIF without a stamp counts when it is newer than the file,
    a file that is not a GIF never."""
    gif, policy_file = Path(gif), Path(policy_file)
    if not gif.is_file():
        return False
    try:
        stamp = gif_policy_digest(gif)
    except ValueError:   # a damaged file: made again
        return False
    if stamp is None:
        return gif.stat().st_mtime >= policy_file.stat().st_mtime
    return stamp == (digest or file_sha256(policy_file))


def make_gallery(results_dir: str | Path = "results", figures_dir: str | Path = "figures", profile: str = "cpu",
                 tasks: Sequence[str] | None = None, methods: Sequence[str] | None = None,
                 seeds: Sequence[int] | None = None, finetune: bool | None = None, force: bool = False,
                 max_steps: int | None = None, threads: int | None = None, quiet: bool = False,
                 robots: str | None = "default", device: str = "cpu", precision: str = "auto") -> list[Path]:
    """GIFs of the exported policies found (see :func:`find_policies`, ``robots`` as there) in
    ``<figures_dir>/gallery/``; a GIF made from the same policy file (:func:`gif_is_current`) is kept
    unless ``force``; a GIF made here is stamped with its policy's sha256. Returns
    the GIF paths, in order. ``precision``: the policies compute in it (default auto: the best of
    this machine, :func:`hmlib.policies.load`)."""
    from hmlib.policies import load

    out = []
    for task, method, seed, ft, src in find_policies(results_dir, profile, tasks, methods, seeds, finetune, robots):
        gif = Path(figures_dir) / GALLERY_DIR / f"{gallery_name(task, method, seed, profile, ft, robots)}.gif"
        digest = file_sha256(src)
        if not force and gif_is_current(gif, src, digest):
            out.append(gif)
            continue
        policy = load(src, method=method, task=task, precision=precision, device=device)
        gallery_gif(policy, gif, max_steps=max_steps, threads=threads, device=device)
        stamp_gif(gif, digest)
        if not quiet:
            print(f"gallery: {shown_path(gif)} ({gif.stat().st_size / 1e6:.2f} MB) from {shown_path(src)}")
        out.append(gif)
    return out


def for_notebook(params: Any, finetune: bool, max_steps: int | None = None) -> list[Path]:
    """The gallery of the runs a notebook plots (``params``: :class:`hmlib.params.Params`): made or
    updated under ``params.figures_dir/gallery``, of the notebook's robot sets (``params.robots``);
    prints a note when there is no exported policy."""
    robots = getattr(params, "robots", "default")
    gifs = make_gallery(params.results_dir, params.figures_dir, params.profile, params.tasks, params.methods,
                        params.seeds, finetune=finetune, max_steps=max_steps, robots=robots)
    if not gifs:
        kind = "fine-tuned" if finetune else "trained"
        sets = ", ".join(f"{t}: {resolve_robots(t, robots)}" for t in params.tasks)
        print(f"no exported {kind} policies of profile {params.profile} and robots ({sets}) in "
              f"{shown_path(Path(params.results_dir) / 'policies')} "
              f"(runs export them when they finish; `python -m hmlib export` makes one from a checkpoint)")
    return gifs


def html(paths: Sequence[str | Path], width: int | None = None, budget: int = MAX_EMBED_BYTES) -> str:
    """HTML with the GIFs embedded (base64), each under its name: motion in the notebook and its HTML.
    Once ``budget`` bytes of GIFs are embedded, the rest are named with their path, not embedded."""
    parts, spent = [], 0
    for p in paths:
        p = Path(p)
        raw = p.read_bytes()
        spent += len(raw)
        if spent > budget:
            parts.append(f'<p><code>{p.stem}</code>: not embedded (this gallery passed its '
                         f'{budget / 1e6:.1f} MB budget): <code>{shown_path(p)}</code></p>')
            continue
        data = base64.b64encode(raw).decode("ascii")
        style = f' width="{int(width)}"' if width else ""
        parts.append(f'<figure style="margin:0 0 1em 0"><img src="data:image/gif;base64,{data}"{style} '
                     f'alt="{p.stem}"/><figcaption><code>{p.stem}</code></figcaption></figure>')
    return "\n".join(parts)


def show(paths: Sequence[str | Path], width: int | None = None) -> Any:
    """An ``IPython.display.HTML`` of :func:`html` (None when there is nothing to show)."""
    if not paths:
        return None
    from IPython.display import HTML

    return HTML(html(paths, width))


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    """Options of ``gallery``."""
    parser.add_argument("--profile", default="cpu",
                        help="policies of this profile (default cpu; overrides as the runs name them, "
                             "cpu+node_stats=body)")
    parser.add_argument("--robots", default="default", choices=["default", "paper", "hmlib"],
                        help="robot set of the policies (default: each task's default set)")
    parser.add_argument("--results-dir", default="results", help="results root holding policies/ (default results/)")
    parser.add_argument("--figures-dir", default="figures", help="GIFs go to FIGURES_DIR/gallery (default figures/)")
    parser.add_argument("--tasks", nargs="+", default=None, choices=list(hmlib.TASKS))
    parser.add_argument("--methods", nargs="+", default=None)
    parser.add_argument("--seeds", nargs="+", type=int, default=None)
    parser.add_argument("--finetune", choices=["yes", "no", "both"], default="both",
                        help="fine-tuned policies, trained ones, or both (default)")
    parser.add_argument("--force", action="store_true", help="remake GIFs even where they were made from the same policy file")
    parser.add_argument("--max-steps", type=int, default=None, help="cap on episode length (default: the task's)")
    parser.add_argument("--threads", type=int, default=None, help="simulator threads")
    add_precision_argument(parser)
    add_device_argument(parser)


def run(args: argparse.Namespace) -> int:
    """``python -m hmlib gallery``; ValueError -> message on stderr, exit 2."""
    ft = {"yes": True, "no": False, "both": None}[args.finetune]
    try:
        from hmlib.config import get_profile

        profile = get_profile(args.profile).name  # the runs' spelling of any overrides (ValueError if bad)
        device = check_device(getattr(args, "device", "cpu"))
        gifs = make_gallery(args.results_dir, args.figures_dir, profile, args.tasks, args.methods, args.seeds,
                            finetune=ft, force=args.force, max_steps=args.max_steps, threads=args.threads,
                            robots=args.robots, device=device, precision=args.precision)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"gallery: {len(gifs)} GIF(s) in {Path(args.figures_dir) / GALLERY_DIR}")
    return 0
