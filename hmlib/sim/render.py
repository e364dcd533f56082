"""Headless pictures of scenes and rollouts: matplotlib (Agg) frames, GIF, MP4 (numpy only, no Taichi).

Draws a :class:`hmlib.sim.build.Scene` (its boxels ``box_corners`` TL, TR, BR, BL, coloured by
``box_type`` and object) at any point positions: the scene's ``pos0`` or a snapshot of the
simulator (``[N, 2]`` sim units, 1 voxel = 0.1). Robot bodies alone are drawn as grids with
:func:`draw_body`.

    frames = render_frames(scene, positions)      # positions: [T, N, 2] -> list of [h, w, 3] uint8
    save_gif(frames, "figures/rollout.gif", fps=25)
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: voxel colours (Evogym's palette): 0 empty, 1 rigid, 2 soft, 3 H-actuator, 4 V-actuator, 5 fixed
VOXEL_COLORS: dict[int, str] = {
    0: "#ffffff", 1: "#262626", 2: "#bfbfbf", 3: "#fd8e3e", 4: "#6daed6", 5: "#5a5048",
}
VOXEL_NAMES: dict[int, str] = {0: "empty", 1: "rigid", 2: "soft", 3: "H actuator", 4: "V actuator", 5: "fixed"}
PACKAGE_COLOR = "#b8860b"
EDGE_COLOR = "#111111"


def draw_body(ax: Any, body: np.ndarray, grid: bool = True) -> None:
    """Draw a robot body (row 0 = top) as a grid of coloured squares on ``ax``.

    body: [H, W] ints 0..4. Empty cells stay white (with a faint outline when ``grid``).
    """
    from matplotlib.patches import Rectangle

    body = np.asarray(body)
    if body.ndim != 2:
        raise ValueError(f"body must be a 2-D grid, got shape {body.shape}")
    h, w = body.shape
    for r in range(h):
        for c in range(w):
            t = int(body[r, c])
            if t not in VOXEL_COLORS:
                raise ValueError(f"unknown voxel type {t} at ({r}, {c})")
            y = h - 1 - r
            if t == 0:
                if grid:
                    ax.add_patch(Rectangle((c, y), 1, 1, facecolor="none", edgecolor="0.85", lw=0.5))
                continue
            ax.add_patch(Rectangle((c, y), 1, 1, facecolor=VOXEL_COLORS[t], edgecolor="k", lw=0.6))
    ax.set_xlim(-0.1, w + 0.1)
    ax.set_ylim(-0.1, h + 0.1)
    ax.set_aspect("equal")
    ax.set_axis_off()


def voxel_legend(ax: Any, types: Sequence[int] = (1, 2, 3, 4), **kwargs: Any) -> Any:
    """A legend of voxel colours on ``ax`` (returns the Legend)."""
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=VOXEL_COLORS[t], edgecolor="k", label=VOXEL_NAMES[t]) for t in types]
    kwargs.setdefault("frameon", False)
    return ax.legend(handles=handles, **kwargs)


def _object_index(scene: Any, name: str) -> int | None:
    for i, obj in enumerate(scene.objects):
        if obj.name == name:
            return i
    return None


def scene_positions(scene: Any, robot_pos: np.ndarray | None = None,
                    package_pos: np.ndarray | None = None) -> np.ndarray:
    """All points of ``scene`` with the robot's (and package's) replaced by recorded ones.

    robot_pos: [T, 2, n] or [2, n] (Evogym's layout, as in results/attention npz and the golden
    recordings); package_pos likewise. Returns [T, N, 2] (or [N, 2] for one snapshot); points not
    given stay at ``scene.pos0``.
    """
    pos0 = np.asarray(scene.pos0, dtype=np.float64)
    single = robot_pos is not None and np.ndim(robot_pos) == 2
    series = []
    for name, arr in (("robot", robot_pos), ("package", package_pos)):
        if arr is None:
            continue
        arr = np.asarray(arr, dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[1] != 2:
            raise ValueError(f"{name} positions must be [T, 2, n], got {arr.shape}")
        i = _object_index(scene, name)
        if i is None:
            raise ValueError(f"scene of {scene.task} has no {name!r} object")
        obj = scene.objects[i]
        if arr.shape[2] != obj.p1 - obj.p0:
            raise ValueError(f"{name} positions have {arr.shape[2]} points, the scene's {name} has {obj.p1 - obj.p0}")
        series.append((obj.p0, obj.p1, arr))
    T = max((a.shape[0] for _, _, a in series), default=1)
    out = np.repeat(pos0[None], T, axis=0)
    for p0, p1, arr in series:
        if arr.shape[0] not in (1, T):
            raise ValueError(f"robot and package positions cover different step counts ({arr.shape[0]} vs {T})")
        out[:, p0:p1] = np.transpose(arr, (0, 2, 1))
    return out[0] if single or (robot_pos is None and package_pos is None) else out


def _box_colors(scene: Any) -> list[str]:
    colors = []
    pkg = _object_index(scene, "package")
    for t, o in zip(np.asarray(scene.box_type), np.asarray(scene.box_object)):
        colors.append(PACKAGE_COLOR if (pkg is not None and int(o) == pkg) else VOXEL_COLORS.get(int(t), "#ff00ff"))
    return colors


def _moving_mask(scene: Any) -> np.ndarray:
    """[Bx] bool: boxels of objects that can move (robot, package)."""
    movable = np.array([not obj.all_fixed for obj in scene.objects], dtype=bool)
    return movable[np.asarray(scene.box_object)]


def view_box(scene: Any, positions: np.ndarray, margin: float = 0.3, min_width: float = 1.6,
             min_height: float = 0.9) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) holding every moving point of ``positions`` ([T, N, 2] or [N, 2]) + a margin,
    extended downwards to the lowest terrain point under it and to the minimum size."""
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim == 2:
        pos = pos[None]
    fixed = np.asarray(scene.fixed, dtype=bool)
    moving = pos[:, ~fixed] if (~fixed).any() else pos
    x0, x1 = float(moving[..., 0].min()) - margin, float(moving[..., 0].max()) + margin
    y0, y1 = float(moving[..., 1].min()) - margin, float(moving[..., 1].max()) + margin
    if fixed.any():
        fp = np.asarray(scene.pos0)[fixed]
        under = fp[(fp[:, 0] >= x0) & (fp[:, 0] <= x1)]
        if len(under):
            y0 = min(y0, float(under[:, 1].min()) - 0.05)
    if x1 - x0 < min_width:
        c = 0.5 * (x0 + x1)
        x0, x1 = c - min_width / 2, c + min_width / 2
    if y1 - y0 < min_height:
        y1 = y0 + min_height
    return x0, x1, y0, y1


def fit_aspect(view: tuple[float, float, float, float], aspect: float) -> tuple[float, float, float, float]:
    """Grow the shorter side of ``view`` (x0, x1, y0, y1) so that width / height = ``aspect``
    (keeps the bottom edge, so terrain stays at the bottom of the picture)."""
    x0, x1, y0, y1 = view
    w, h = x1 - x0, y1 - y0
    if w / h < aspect:
        c, w = 0.5 * (x0 + x1), h * aspect
        return c - w / 2, c + w / 2, y0, y1
    return x0, x1, y0, y0 + w / aspect


def task_view(scene: Any, ahead: float = 2.0, margin: float = 0.3) -> tuple[float, float, float, float]:
    """A view of a task's start: every moving object plus ``ahead`` sim units of terrain to the right."""
    x0, x1, y0, y1 = view_box(scene, np.asarray(scene.pos0), margin=margin)
    x1 += ahead
    fp = np.asarray(scene.pos0)[np.asarray(scene.fixed, dtype=bool)]
    under = fp[(fp[:, 0] >= x0) & (fp[:, 0] <= x1)]
    if len(under):
        y0 = min(y0, float(under[:, 1].min()) - 0.05)
        y1 = max(y1, float(under[:, 1].max()) + margin)
    return fit_aspect((x0, x1, y0, y1), max(1.0, (x1 - x0) / (y1 - y0)))  # never taller than wide


def draw_scene(ax: Any, scene: Any, pos: np.ndarray | None = None,
               view: tuple[float, float, float, float] | None = None, edges: bool = True,
               hide: Sequence[str] = ()) -> dict[str, Any]:
    """Draw ``scene`` at point positions ``pos`` ([N, 2], default ``scene.pos0``) on ``ax``.

    ``hide``: names of objects left out (e.g. "package" when its positions were not recorded).
    Terrain (fixed objects) and moving objects are two PolyCollections; returns them as
    ``{"static": ..., "moving": ...}`` so a caller can update ``moving`` per frame
    (see :func:`render_frames`).
    """
    from matplotlib.collections import PolyCollection

    pos = np.asarray(scene.pos0 if pos is None else pos, dtype=np.float64)
    if pos.shape != np.asarray(scene.pos0).shape:
        raise ValueError(f"pos must be [N, 2] = {np.asarray(scene.pos0).shape}, got {pos.shape}")
    corners = np.asarray(scene.box_corners)
    shown = np.ones(len(corners), dtype=bool)
    for name in hide:
        i = _object_index(scene, name)
        if i is not None:
            shown &= np.asarray(scene.box_object) != i
    moving = _moving_mask(scene) & shown
    still = ~_moving_mask(scene) & shown
    colors = np.array(_box_colors(scene), dtype=object)
    lw = 0.3 if edges else 0.0
    static = PolyCollection(pos[corners[still]], facecolors=list(colors[still]), edgecolors="#2b2520",
                            linewidths=lw)
    dyn = PolyCollection(pos[corners[moving]], facecolors=list(colors[moving]), edgecolors=EDGE_COLOR,
                         linewidths=lw)
    ax.add_collection(static)
    ax.add_collection(dyn)
    x0, x1, y0, y1 = view if view is not None else view_box(scene, pos)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_facecolor("#f4f6f8")
    return {"static": static, "moving": dyn, "moving_mask": moving}


def render_frames(scene: Any, positions: np.ndarray, *, view: tuple[float, float, float, float] | None = None,
                  follow: float | None = None, max_width: float = 4.0, size: tuple[float, float] = (6.0, 3.0),
                  dpi: int = 80, every: int = 1, titles: Sequence[str] | None = None,
                  hide: Sequence[str] = (), title_size: float = 8.0,
                  floor_marks: float | None = None) -> list[np.ndarray]:
    """Frames of a rollout: positions [T, N, 2] -> list of RGB arrays [h, w, 3] uint8 (one per ``every`` steps).

    Camera: ``view`` fixed (x0, x1, y0, y1); else ``follow`` = window width centred on the robot's
    mean x per frame; else a fixed view fitting the whole rollout, switching to following with
    width ``max_width`` when the rollout spans more. ``titles``: one text per step (optional, in
    ``title_size`` points); ``hide``: objects left out (see :func:`draw_scene`); ``floor_marks``:
    faint vertical lines every that many sim units, fixed to the world, so that motion shows when
    the camera follows the robot over a uniform floor.
    """
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim == 2:
        pos = pos[None]
    if pos.ndim != 3 or pos.shape[1:] != np.asarray(scene.pos0).shape:
        raise ValueError(f"positions must be [T, N, 2] with N = {len(scene.pos0)}, got {pos.shape}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if titles is not None and len(titles) != len(pos):
        raise ValueError(f"titles must have one entry per step ({len(pos)}), got {len(titles)}")
    fit = view if view is not None else view_box(scene, pos)
    if view is None and follow is None and fit[1] - fit[0] > max_width:
        follow = max_width
    aspect = size[0] / size[1]
    if follow is not None:
        cy = 0.5 * (fit[2] + fit[3])
        h = max(follow / aspect, fit[3] - fit[2])
        fit = (fit[0], fit[0] + h * aspect, cy - h / 2, cy + h / 2)
        follow = h * aspect
    fit = fit_aspect(fit, aspect)
    robot = _object_index(scene, "robot")
    r0, r1 = (scene.objects[robot].p0, scene.objects[robot].p1) if robot is not None else (0, len(scene.pos0))
    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    with matplotlib.rc_context({"path.simplify": False}):
        arts = draw_scene(ax, scene, pos[0], view=fit, hide=hide)
    if floor_marks:
        lo = float(np.floor((float(pos[..., 0].min()) - 2 * fit[1] + 2 * fit[0]) / floor_marks)) * floor_marks
        hi = float(pos[..., 0].max()) + 2 * (fit[1] - fit[0])
        for x in np.arange(lo, hi, floor_marks):
            ax.axvline(x, color="#8a96a3", lw=0.6, alpha=0.45, zorder=0)
    text = ax.text(0.01, 0.97, "", transform=ax.transAxes, va="top", fontsize=title_size)
    corners = np.asarray(scene.box_corners)[arts["moving_mask"]]
    frames = []
    for t in range(0, len(pos), every):
        arts["moving"].set_verts(pos[t][corners])
        if follow is not None:
            cx = float(pos[t, r0:r1, 0].mean())
            ax.set_xlim(cx - follow / 2, cx + follow / 2)
        if titles is not None:
            text.set_text(titles[t])
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    return frames


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 25.0, loop: int = 0,
             colors: int | None = None) -> Path:
    """Write ``frames`` (RGB uint8 [h, w, 3]) as an animated GIF; returns the path.

    ``colors``: quantise every frame to one shared palette of that many colours (no dithering,
    drawn from a sample of the frames) to keep the file small; None: imageio's per-frame palette."""
    if not len(frames):
        raise ValueError("no frames to save")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if colors is None:
        import imageio.v2 as imageio

        imageio.mimsave(path, [np.asarray(f) for f in frames], duration=1000.0 / fps, loop=loop)
        return path
    from PIL import Image

    if not 2 <= int(colors) <= 256:
        raise ValueError(f"colors must be in 2..256, got {colors}")
    sample = np.concatenate([np.asarray(f) for f in frames[:: max(1, len(frames) // 8)]], axis=0)
    palette = Image.fromarray(sample).quantize(colors=int(colors), method=Image.Quantize.MEDIANCUT,
                                               dither=Image.Dither.NONE)
    images = [Image.fromarray(np.asarray(f)).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    tmp = path.with_name(f".{path.name}.tmp")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000.0 / fps)),
                   loop=loop, optimize=False)
    tmp.replace(path)
    return path


def hstack_frames(panels: Sequence[Sequence[np.ndarray]], gap: int = 3) -> list[np.ndarray]:
    """Side-by-side frames: ``panels`` = one frame list per panel (RGB [h, w, 3], same h) ->
    one list of [h, sum(w) + gaps, 3]; shorter panels repeat their last frame."""
    if not panels or any(len(p) == 0 for p in panels):
        raise ValueError("every panel needs at least one frame")
    n = max(len(p) for p in panels)
    h = panels[0][0].shape[0]
    if any(p[0].shape[0] != h for p in panels):
        raise ValueError("panels must have the same frame height")
    sep = np.full((h, gap, 3), 255, dtype=np.uint8)
    out = []
    for t in range(n):
        row: list[np.ndarray] = []
        for j, p in enumerate(panels):
            if j:
                row.append(sep)
            row.append(np.asarray(p[min(t, len(p) - 1)], dtype=np.uint8))
        out.append(np.concatenate(row, axis=1))
    return out


def _rollout_scene(task: str, body: np.ndarray, robot_pos: np.ndarray,
                   package_pos: np.ndarray | None) -> tuple[Any, np.ndarray, tuple[str, ...]]:
    from hmlib.sim.build import build_scene

    scene = build_scene(task, np.asarray(body))
    hide = ("package",) if package_pos is None and _object_index(scene, "package") is not None else ()
    pos = scene_positions(scene, np.asarray(robot_pos), package_pos)
    return scene, (pos[None] if pos.ndim == 2 else pos), hide


def rollout_extent(task: str, body: np.ndarray, robot_pos: np.ndarray,
                   package_pos: np.ndarray | None = None) -> tuple[float, float]:
    """(width, height) in sim units for a camera that follows one body's recorded rollout: the widest
    view any single frame needs (:func:`view_box` of that frame) and the height of the view fitting
    the whole rollout. What a caller needs to show several rollouts at one zoom."""
    scene, pos, _ = _rollout_scene(task, body, robot_pos, package_pos)
    frames = (view_box(scene, pos[t]) for t in range(0, len(pos), 5))
    width = max(x1 - x0 for x0, x1, _, _ in frames)
    x0, x1, y0, y1 = view_box(scene, pos)
    return width, y1 - y0


def rollout_frames(task: str, body: np.ndarray, robot_pos: np.ndarray, package_pos: np.ndarray | None = None,
                   *, every: int = 1, titles: Sequence[str] | None = None, size: tuple[float, float] = (3.0, 2.0),
                   dpi: int = 80, follow: float | None = None, title_size: float = 8.0,
                   floor_marks: float | None = None) -> list[np.ndarray]:
    """Frames of one body's recorded rollout: robot_pos [T, 2, n] (Evogym layout, as
    ``VecEnv.object_positions``), package_pos [T, 2, m] or None (then the package is hidden);
    ``titles`` one per step; ``follow``, ``title_size``, ``floor_marks`` as :func:`render_frames`
    takes them. Builds the numpy scene (no Taichi) and calls :func:`render_frames`."""
    scene, pos, hide = _rollout_scene(task, body, robot_pos, package_pos)
    return render_frames(scene, pos, every=every, titles=titles, size=size, dpi=dpi, hide=hide, follow=follow,
                         title_size=title_size, floor_marks=floor_marks)


def text_strip(texts: Sequence[str], width: int, height: int = 24, dpi: int = 80,
               size: float = 10.0) -> list[np.ndarray]:
    """One RGB strip [height, width, 3] uint8 per text: the text in ``size`` points on white (a
    header to stack above frames)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    label = fig.text(0.01, 0.5, "", va="center", ha="left", fontsize=size)
    out, cache = [], {}
    for t in texts:
        if t not in cache:
            label.set_text(t)
            fig.canvas.draw()
            cache[t] = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        out.append(cache[t])
    return out


def has_ffmpeg() -> bool:
    """Whether imageio can write MP4 (the optional ``imageio-ffmpeg`` package is installed)."""
    import importlib.util

    return importlib.util.find_spec("imageio_ffmpeg") is not None


def save_mp4(frames: Sequence[np.ndarray], path: str | Path, fps: float = 25.0) -> Path | None:
    """Write ``frames`` as MP4 when imageio-ffmpeg is installed; returns the path, or None without it."""
    if not has_ffmpeg():
        return None
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    even = [np.asarray(f)[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2] for f in frames]  # yuv420 needs even sizes
    imageio.mimsave(path, even, fps=fps, macro_block_size=1)
    return path
