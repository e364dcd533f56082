"""Notebook parameters: what the first code cell of every notebook checks, and the paths they name.

:func:`check_params` turns a notebook's papermill parameters into a :class:`Params` (profile,
tasks, methods, seeds, robot set, metric, folders) or raises ``ValueError`` saying which parameter
is bad and what it may be. Relative paths mean the project root (:func:`resolve_path`) and print
relative to it (:func:`shown_path`); the profiles come from :mod:`hmlib.config`, imported only when
asked (numpy only here: no pandas, torch or Taichi).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import hmlib
from hmlib import EXTENSION_METHODS, METHODS, TASKS
# the robot sets and how a run resolves "default" (hmlib.robots is numpy-only: no torch, no Taichi)
from hmlib.robots import ROBOT_SETS, resolve_robots

PROJECT_ROOT = Path(hmlib.__file__).resolve().parent.parent
FALLBACK_PROFILES: tuple[str, ...] = ("smoke", "quick", "cpu", "paper")
#: notebook ``metric`` -> results column
METRICS: dict[str, str] = {"stochastic": "eval_return_stochastic", "deterministic": "eval_return"}


def known_profiles() -> tuple[str, ...]:
    """Profile names of :mod:`hmlib.config` (``smoke``, ``cpu``, ``paper`` until it exists)."""
    try:
        from hmlib import config  # type: ignore[attr-defined]
    except ImportError:
        return FALLBACK_PROFILES
    for name in ("PROFILES", "profiles"):
        obj = getattr(config, name, None)
        if isinstance(obj, dict) and obj:
            return tuple(obj)
        if isinstance(obj, (list, tuple)) and obj:
            return tuple(str(p) for p in obj)
    return FALLBACK_PROFILES


def profile_config(profile: str) -> Any | None:
    """The config object of ``profile`` from :mod:`hmlib.config`, or None where it cannot be had."""
    try:
        from hmlib import config  # type: ignore[attr-defined]
    except ImportError:
        return None
    for name in ("get_profile", "profile", "load_profile"):
        fn = getattr(config, name, None)
        if callable(fn):
            try:
                return fn(profile)
            except Exception:  # noqa: BLE001 - any failure means "unknown here"
                return None
    obj = getattr(config, "PROFILES", None)
    if isinstance(obj, dict):
        return obj.get(profile)
    return None


def resolve_path(path: str | Path) -> Path:
    """An absolute path; a relative one is taken relative to the project root (the folder holding hmlib/).

    This makes ``results_dir="results"`` mean the same folder whether a notebook runs from the
    project root (``make``, ``python -m hmlib notebooks``) or from ``notebooks/`` (Jupyter).
    """
    p = Path(path).expanduser()
    return p if p.is_absolute() else (PROJECT_ROOT / p)


def _split_list(text: str) -> list[Any]:
    """ "a,b" or '["a", "b"]' (what `papermill -p` passes) -> ["a", "b"]."""
    text = text.strip()
    if text.startswith("[") or text.startswith("("):
        import ast
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise ValueError(f"cannot read {text!r} as a list") from None
        return list(value) if isinstance(value, (list, tuple)) else [value]
    return [v.strip() for v in text.split(",") if v.strip()]


def _as_names(value: Any, known: Sequence[str], what: str) -> tuple[str, ...]:
    if value is None or (isinstance(value, str) and value.lower() == "all"):
        return tuple(known)
    if isinstance(value, str):
        value = _split_list(value)
    try:
        names = [str(v) for v in value]
    except TypeError:
        raise ValueError(f"{what}s must be a list of names or 'all', got {value!r}") from None
    if not names:
        raise ValueError(f"no {what} given; known {what}s: {', '.join(known)}")
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"unknown {what}{'s' if len(bad) > 1 else ''} {', '.join(map(repr, bad))}; "
                         f"known {what}s: {', '.join(known)}")
    return tuple(dict.fromkeys(names))


def _as_seeds(value: Any) -> tuple[int, ...] | None:
    if value is None or (isinstance(value, str) and value.lower() == "all"):
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        value = [value]
    if isinstance(value, str):
        value = _split_list(value)
    try:
        seeds = [int(v) for v in value]
        ok = all(float(v) == int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"seeds must be a list of non-negative integers or 'all', got {value!r}") from None
    if not ok or any(s < 0 for s in seeds) or not seeds:
        raise ValueError(f"seeds must be a list of non-negative integers or 'all', got {value!r}")
    return tuple(dict.fromkeys(seeds))


@dataclass(frozen=True)
class Params:
    """The validated parameters of a notebook (see :func:`check_params`)."""

    profile: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...] | None  # None = every seed the results hold
    results_dir: Path
    figures_dir: Path
    run: bool
    extra: dict[str, Any] = field(default_factory=dict)
    robots: str = "default"  # "default" (each task's default set) | "paper" | "hmlib"
    metric: str = "stochastic"  # curves: "stochastic" (the paper's protocol) | "deterministic"

    def robots_of(self, task: str) -> str:
        """The concrete robot set shown for ``task``."""
        return resolve_robots(task, self.robots)

    def horizon(self, phase: str = "train") -> int:
        """The profile's last iteration of ``phase`` ("train" | "finetune"): the x range its curves span."""
        from hmlib.config import get_profile

        prof = get_profile(self.profile)
        return int(prof.iterations if phase == "train" else prof.finetune_iterations)

    def describe(self) -> str:
        seeds = "all found" if self.seeds is None else ", ".join(map(str, self.seeds))
        sets = ", ".join(f"{t}: {self.robots_of(t)}" for t in self.tasks)
        return (f"profile={self.profile}  run={self.run}  metric={self.metric}\nrobots:  {sets}\n"
                f"tasks:   {', '.join(self.tasks)}\nmethods: {', '.join(self.methods)}\nseeds:   {seeds}\n"
                f"results: {shown_path(self.results_dir)}\nfigures: {shown_path(self.figures_dir)}")


def shown_path(path: str | Path) -> str:
    """``path`` as printed in notebooks and logs: relative to the project root when inside it
    (so an executed notebook does not carry the machine's checkout path), else as given."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(PROJECT_ROOT))
    except ValueError:
        return str(p)


def check_params(profile: str, tasks: Any = None, methods: Any = None, seeds: Any = None,
                 results_dir: str | Path = "results", figures_dir: str | Path = "figures",
                 run: bool = False, *, task_choices: Sequence[str] | None = None,
                 method_choices: Sequence[str] | None = None, robots: str = "default",
                 metric: str = "stochastic", **extra: Any) -> Params:
    """Validate a notebook's parameters; the first code cell of every notebook calls this.

    ``tasks``/``methods``: a list, a comma-separated string or None/"all" (all of them);
    ``seeds``: a list of ints or None/"all" (every seed found in results_dir);
    ``task_choices``/``method_choices`` narrow the allowed names (e.g. the HM methods for attention).
    ``results_dir`` must exist unless ``run`` is true (then it is created); ``figures_dir`` is created.
    ``profile`` may carry PPO overrides (``cpu+node_stats=body``, an ablation's name).
    ``robots``: "default" (each task's default set: paper where it has one), "paper" or "hmlib".
    ``metric``: which evaluation the curves show, "stochastic" (the paper's protocol, default) or
    "deterministic". Raises ValueError naming the bad parameter and the allowed values.
    """
    profiles = known_profiles()
    if not isinstance(profile, str) or profile.split("+")[0] not in profiles:
        raise ValueError(f"unknown profile {profile!r}; known profiles: {', '.join(profiles)}")
    if "+" in profile:
        from hmlib.config import get_profile

        get_profile(profile)  # the overrides must parse (ValueError naming the field)
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    if robots not in ("default", *ROBOT_SETS):
        raise ValueError(f"unknown robots {robots!r}; known: default, {', '.join(ROBOT_SETS)}")
    if not isinstance(run, (bool, np.bool_)):
        raise ValueError(f"run must be True or False, got {run!r}")
    t = _as_names(tasks, tuple(task_choices) if task_choices else TASKS, "task")
    if methods is None or (isinstance(methods, str) and methods.lower() == "all"):
        m = tuple(method_choices) if method_choices else METHODS  # "all" = the paper's four
    else:
        m = _as_names(methods, tuple(method_choices) if method_choices else METHODS + EXTENSION_METHODS, "method")
    s = _as_seeds(seeds)
    rdir = resolve_path(results_dir)
    if not rdir.is_dir():
        if rdir.exists():
            raise ValueError(f"results_dir {str(rdir)!r} is not a folder")
        if not run:
            raise ValueError(f"results_dir {str(rdir)!r} does not exist: run the experiments first "
                             f"(`make reproduce PROFILE={profile}`) or set run=True")
        rdir.mkdir(parents=True)
    for task in t:
        resolve_robots(task, robots)  # "paper" on a task without it: ValueError listing those that have one
    fdir = resolve_path(figures_dir)
    fdir.mkdir(parents=True, exist_ok=True)
    return Params(profile, t, m, s, rdir, fdir, bool(run), dict(extra), str(robots), str(metric))
