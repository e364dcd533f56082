"""Results -> tables and figures: what the notebooks call (pandas + matplotlib, no torch, no Taichi).

Layout read here (written by :mod:`hmlib.experiments`; one tidy row per (evaluation, body)):

- ``results/train/<task>/<method>/seed<S>.csv``     phase "train",    split "train"
- ``results/transfer/<task>/<method>/seed<S>.csv``  phase "finetune", split "unseen"; iteration 0 = zero-shot
- ``results/attention/<task>/<method>/seed<S>.csv`` (+ ``.npz``): stable rank per rollout step and layer

The paper's digitised mean curves are package data (``hmlib/data/paper_curves.csv``); they are
stochastic returns (sampled actions), so curves compare against ``eval_return_stochastic`` by
default (``metric="stochastic"``; ``"deterministic"`` shows ``eval_return``).
Rows of different robot sets (``robots``) are never averaged together: loading keeps one set per
task (``robots="default"``: the task's default set, as the runs resolve it) and aggregation groups
by it. Files written before the ``robots`` / ``eval_return_stochastic`` columns existed read as
robots "hmlib" (they were made with the generated sets) and NaN.
Every function that can meet bad input raises ``ValueError`` with a message that says what to fix.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pandas as pd

import hmlib
from hmlib import TASKS, METHODS

PROJECT_ROOT = Path(hmlib.__file__).resolve().parent.parent
PAPER_CURVES = Path(hmlib.__file__).resolve().parent / "data" / "paper_curves.csv"

#: methods beyond the paper's four that the models also provide (future-work extensions)
EXTENSION_METHODS: tuple[str, ...] = ("hm-nd",)
FALLBACK_PROFILES: tuple[str, ...] = ("smoke", "quick", "cpu", "paper")

KINDS: dict[str, tuple[str, str]] = {  # kind -> (phase, split)
    "train": ("train", "train"),
    "transfer": ("finetune", "unseen"),
}
RESULT_COLUMNS: tuple[str, ...] = (
    "task", "method", "seed", "profile", "phase", "iteration", "env_steps", "body", "split",
    "eval_return", "wall_s", "version",
)
#: columns added later: a file without them is accepted, its rows take these values
OPTIONAL_COLUMNS: dict[str, Any] = {"robots": "hmlib", "eval_return_stochastic": math.nan}
ROBOT_SETS: tuple[str, ...] = ("paper", "hmlib")
#: notebook ``metric`` -> results column
METRICS: dict[str, str] = {"stochastic": "eval_return_stochastic", "deterministic": "eval_return"}
ATTENTION_COLUMNS: tuple[str, ...] = (
    "task", "method", "seed", "profile", "body", "step", "layer", "stable_rank", "reward", "version",
)
METHOD_LABELS: dict[str, str] = {
    "hm-d": "HM-D", "hm-n": "HM-N", "hm-nd": "HM-ND", "metamorph": "MetaMorph", "amorpheus": "Amorpheus",
}
METHOD_COLORS: dict[str, str] = {
    "hm-d": "#d62728", "hm-n": "#ff7f0e", "hm-nd": "#8c564b", "metamorph": "#1f77b4", "amorpheus": "#2ca02c",
}


# --------------------------------------------------------------------------- parameters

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

    def describe(self) -> str:
        seeds = "all found" if self.seeds is None else ", ".join(map(str, self.seeds))
        sets = ", ".join(f"{t}: {self.robots_of(t)}" for t in self.tasks)
        return (f"profile={self.profile}  run={self.run}  metric={self.metric}\nrobots:  {sets}\n"
                f"tasks:   {', '.join(self.tasks)}\nmethods: {', '.join(self.methods)}\nseeds:   {seeds}\n"
                f"results: {self.results_dir}\nfigures: {self.figures_dir}")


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


def resolve_robots(task: str, robots: str | None = "default") -> str:
    """The concrete robot set of ``task`` for ``robots`` ("default" / None: the runs' default;
    :func:`hmlib.robots.resolve_robots`)."""
    from hmlib.robots import resolve_robots as resolve

    return resolve(task, robots)


# --------------------------------------------------------------------------- loading

def result_path(results_dir: str | Path, kind: str, task: str, method: str, seed: int, ext: str = "csv") -> Path:
    """``<results_dir>/<kind>/<task>/<method>/seed<seed>.<ext>``."""
    if kind not in (*KINDS, "attention"):
        raise ValueError(f"unknown results kind {kind!r}; known: train, transfer, attention")
    from hmlib.experiments import result_path as layout  # the writer owns the layout (lazy: it imports us)

    return layout(results_dir, kind, task, method, int(seed), ext)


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
    missing = [c for c in RESULT_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{source}: missing column(s) {', '.join(missing)}; expected {', '.join(RESULT_COLUMNS)}")
    df = df.copy()
    for col, default in OPTIONAL_COLUMNS.items():  # files from before these columns existed
        if col not in df.columns:
            df[col] = default
    if df.empty:
        return df.loc[:, list(RESULT_COLUMNS) + list(OPTIONAL_COLUMNS)].copy()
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


# --------------------------------------------------------------------------- aggregation

def _with_robots(df: pd.DataFrame) -> pd.DataFrame:
    return df if "robots" in df.columns else df.assign(robots=OPTIONAL_COLUMNS["robots"])


def per_seed_curves(df: pd.DataFrame, metric: str = "deterministic") -> pd.DataFrame:
    """Mean return over bodies per evaluation: one row per (task, method, robots, seed, iteration).

    ``metric``: "deterministic" (``eval_return``) or "stochastic" (``eval_return_stochastic``;
    evaluations without it are left out). Columns: task, method, robots, seed, iteration,
    env_steps, mean_return, n_bodies.
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    cols = ["task", "method", "robots", "seed", "iteration", "env_steps", "mean_return", "n_bodies"]
    col = METRICS[metric]
    if df.empty or col not in df.columns:
        return pd.DataFrame(columns=cols)
    df = _with_robots(df)
    df = df[df[col].notna()]
    if df.empty:
        return pd.DataFrame(columns=cols)
    g = df.groupby(["task", "method", "robots", "seed", "iteration"], sort=True)
    out = g.agg(env_steps=("env_steps", "max"), mean_return=(col, "mean"),
                n_bodies=("body", "nunique")).reset_index()
    return out[cols]


def seed_summary(curves: pd.DataFrame) -> pd.DataFrame:
    """Mean and spread over seeds of :func:`per_seed_curves`: one row per (task, method, robots, iteration).

    Columns: task, method, robots, iteration, env_steps, mean, std (sample std over seeds; 0 for
    one seed), min, max, n_seeds.
    """
    cols = ["task", "method", "robots", "iteration", "env_steps", "mean", "std", "min", "max", "n_seeds"]
    if curves.empty:
        return pd.DataFrame(columns=cols)
    curves = _with_robots(curves)
    g = curves.groupby(["task", "method", "robots", "iteration"], sort=True)
    out = g.agg(env_steps=("env_steps", "mean"), mean=("mean_return", "mean"), std=("mean_return", "std"),
                min=("mean_return", "min"), max=("mean_return", "max"),
                n_seeds=("seed", "nunique")).reset_index()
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


def _paper_at(p: pd.DataFrame, iteration: float) -> float:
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


def _final(c: pd.DataFrame) -> tuple[int, pd.Series, float]:
    """(last iteration every seed reached, the per-seed values there, mean over the last 20%)."""
    last = int(c.groupby("seed")["iteration"].max().min())
    seedwise = c.groupby("iteration")["mean_return"].mean()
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
            paper_at_iteration=_paper_at(p, last),
            paper_final=float(p.loc[p["iteration"].idxmax(), "mean_return"]) if len(p) else math.nan,
            paper_last20=_last_fraction(p["mean_return"].reset_index(drop=True),
                                        p["iteration"].reset_index(drop=True)) if len(p) else math.nan,
        ))
    return _order(pd.DataFrame(rows))


def transfer_table(df: pd.DataFrame, paper: pd.DataFrame | None = None) -> pd.DataFrame:
    """Zero-shot (iteration 0) and fine-tuned (last iteration) returns on the unseen bodies, ours
    (deterministic ``ours_*`` and stochastic ``ours_stoch_*``) vs the paper's (its iteration 0, its
    curve at our last iteration ``paper_at_iteration``, and its iteration 500 ``paper_finetuned``)."""
    det, sto = per_seed_curves(df, "deterministic"), per_seed_curves(df, "stochastic")
    if paper is None:
        paper = load_paper_curves("finetune")
    rows = []
    for (task, method, robots), c in det.groupby(["task", "method", "robots"], sort=False):
        cs = sto[(sto["task"] == task) & (sto["method"] == method) & (sto["robots"] == robots)]
        z, zs = c[c["iteration"] == 0]["mean_return"], cs[cs["iteration"] == 0]["mean_return"]
        last = int(c.groupby("seed")["iteration"].max().min())
        f, fs = c[c["iteration"] == last]["mean_return"], cs[cs["iteration"] == last]["mean_return"]
        p = paper[(paper["task"] == task) & (paper["method"] == method)]
        pz = p[p["iteration"] == 0]["mean_return"]
        rows.append(dict(
            task=task, method=method, robots=robots, seeds=int(c["seed"].nunique()),
            ours_zero_shot=float(z.mean()) if len(z) else math.nan, ours_zero_shot_std=_std(z),
            ours_stoch_zero_shot=float(zs.mean()) if len(zs) else math.nan,
            ours_stoch_zero_shot_std=_std(zs) if len(zs) else math.nan,
            paper_zero_shot=float(pz.iloc[0]) if len(pz) else math.nan,
            iteration=last, ours_finetuned=float(f.mean()), ours_finetuned_std=_std(f),
            ours_stoch_finetuned=float(fs.mean()) if len(fs) else math.nan,
            ours_stoch_finetuned_std=_std(fs) if len(fs) else math.nan,
            paper_at_iteration=_paper_at(p, last),
            paper_finetuned=float(p.loc[p["iteration"].idxmax(), "mean_return"]) if len(p) else math.nan,
        ))
    return _order(pd.DataFrame(rows))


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


def to_markdown(table: pd.DataFrame, digits: int = 2) -> str:
    """A GitHub Markdown table (no tabulate dependency)."""
    def fmt(v: Any) -> str:
        if isinstance(v, (float, np.floating)):
            return "" if math.isnan(v) else f"{v:.{digits}f}"
        return str(v)
    head = "| " + " | ".join(map(str, table.columns)) + " |"
    sep = "|" + "|".join("---" for _ in table.columns) + "|"
    body = ["| " + " | ".join(fmt(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join([head, sep, *body])


# --------------------------------------------------------------------------- stable rank + attention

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


def load_attention(results_dir: str | Path, task: str, method: str, seed: int) -> AttentionRun:
    """Read ``results/attention/<task>/<method>/seed<S>.{csv,npz}`` and check shapes."""
    csv = result_path(results_dir, "attention", task, method, seed)
    npz = csv.with_suffix(".npz")
    if not csv.is_file() or not npz.is_file():
        raise ValueError(f"no attention results at {csv} (+ .npz): run "
                         f"`python -m hmlib attention --task {task} --method {method} --seed {seed}` or set run=True")
    table = pd.read_csv(csv)
    miss = [c for c in ATTENTION_COLUMNS if c not in table.columns]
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


def plot_curves(summary: pd.DataFrame, paper: pd.DataFrame | None, tasks: Sequence[str], methods: Sequence[str],
                *, ylabel: str = "mean eval return", xlabel: str = "PPO iteration", title: str = "",
                paper_x: str = "iteration", mark_zero: bool = False):
    """One panel per task: our mean over seeds (line) ± std (band), the paper's mean faintly (dashed).

    ``summary``: :func:`seed_summary` rows. ``paper_x``: "scaled" stretches the paper's iterations
    (0..1000 or 0..500) over our iteration range (our profiles train far shorter; the axis then
    reads "fraction of the run"), "iteration" draws them on their own iterations.
    ``mark_zero`` draws iteration 0 as a marker (zero-shot). Returns the matplotlib Figure.
    """
    if paper_x not in ("scaled", "iteration"):
        raise ValueError(f"paper_x must be 'scaled' or 'iteration', got {paper_x!r}")
    fig, by_task, flat = _task_axes(tasks)
    handles = {}
    for task, ax in by_task.items():
        s_t = summary[summary["task"] == task]
        ours_max = float(s_t["iteration"].max()) if len(s_t) else 0.0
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
                (h,) = ax.plot(x, y, color=color, lw=1.8, ls=("-", ":", "-.")[k % 3], label=label)
                ax.fill_between(x, y - e, y + e, color=color, alpha=0.2, lw=0)
                if mark_zero and (x == 0).any():
                    ax.plot([0], y[x == 0][:1], "o", color=color, ms=5)
                handles[(method, rset)] = h
            if paper is not None:
                p = paper[(paper["task"] == task) & (paper["method"] == method)].sort_values("iteration")
                if len(p):
                    pi = p["iteration"].to_numpy(float)
                    ax.plot(_paper_x(pi, pi.max(), ours_max, paper_x), p["mean_return"], color=color,
                            lw=1.2, ls="--", alpha=0.45)
        ax.set_title(task)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        if not len(s_t):
            ax.text(0.5, 0.5, "no results", ha="center", va="center", transform=ax.transAxes, color="0.5")
    for ax in flat[: len(tasks)]:
        ax.set_ylabel(ylabel)
    from matplotlib.lines import Line2D
    legend = [h for (m, _r), h in sorted(handles.items(), key=lambda kv: (list(methods).index(kv[0][0]),
                                                                         str(kv[0][1])))]
    legend.append(Line2D([], [], color="0.4", ls="--", alpha=0.6,
                         label="paper" + (" (iterations rescaled to our run)" if paper_x == "scaled" else "")))
    fig.legend(handles=legend, loc="lower center", ncol=len(legend), frameon=False, bbox_to_anchor=(0.5, -0.02))
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return fig


def plot_zero_shot(table: pd.DataFrame, tasks: Sequence[str], methods: Sequence[str], title: str = "",
                   metric: str = "deterministic"):
    """Bars per task: our zero-shot return (± std over seeds) beside the paper's (faint, hatched).

    ``metric``: "deterministic" (``ours_zero_shot``) or "stochastic" (``ours_stoch_zero_shot``,
    the paper's protocol)."""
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
        paper = [float(r["paper_zero_shot"].iloc[0]) if len(r) else np.nan for r in rows]
        x = np.arange(len(tasks)) - 0.4 + width * (j + 0.5)
        ax.bar(x - width * 0.2, ours, width * 0.55, yerr=err, color=color, label=METHOD_LABELS.get(method, method),
               capsize=2)
        ax.bar(x + width * 0.3, paper, width * 0.35, color=color, alpha=0.3, hatch="//", edgecolor=color)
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


def plot_stable_rank(run: AttentionRun, title: str = ""):
    """Stable rank of the attention matrix vs rollout step (one line per layer of the CSV),
    with the npz's layer (recomputed from its matrices) bold and the peak and valley marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 3.0))
    t = run.table
    for layer, g in t.groupby("layer"):
        g = g.sort_values("step")
        ax.plot(g["step"], g["stable_rank"], lw=1.0, alpha=0.5, label=f"layer {layer} (results csv)")
    sr = np.atleast_1d(stable_rank(run.attention))
    ax.plot(np.arange(len(sr)), sr, color="k", lw=1.6, label="matrices in the npz")
    for step, name, c in ((run.peak_step, "peak", "#d62728"), (run.valley_step, "valley", "#1f77b4")):
        ax.axvline(step, color=c, ls=":", lw=1.2)
        ax.plot([step], [sr[step]], "o", color=c)
        ax.annotate(f"{name} (step {step})", (step, sr[step]), textcoords="offset points", xytext=(4, 6),
                    color=c, fontsize=8)
    ax.set_xlabel("rollout step")
    ax.set_ylabel("stable rank  $\\|A\\|_F^2 / \\|A\\|_2^2$")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, frameon=False, loc="best")
    if title:
        ax.set_title(title)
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
    marks = (("peak", run.peak_step, "#d62728"), ("valley", run.valley_step, "#1f77b4"))
    for name, step, c in marks:
        ax.plot([step], [sr[step]], "o", color=c)
        ax.annotate(f"{name} (step {step})", (step, sr[step]), textcoords="offset points", xytext=(4, 6),
                    color=c, fontsize=8)
    ax.set_xlabel("rollout step")
    ax.set_ylabel("stable rank")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.grid(alpha=0.3)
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
    if title:
        fig.suptitle(title)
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
                title: str = "", size: float = 1.2):
    """Robot bodies drawn as coloured 5x5 grids (voxel colours of :mod:`hmlib.sim.render`)."""
    from hmlib.sim.render import draw_body
    plt = _plt()
    n = max(1, len(bodies))
    ncols = min(ncols, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, size * nrows + (0.4 if title else 0)),
                             squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        ax.set_axis_off()
        if i < len(bodies):
            draw_body(ax, np.asarray(bodies[i]))
            if titles is not None:
                ax.set_title(titles[i], fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def robot_sets(tasks: Sequence[str], missing_ok: bool = False) -> dict[str, Any]:
    """``{task: RobotSet}`` from :func:`hmlib.robots.load_robot_set`.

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
            out[t] = load_robot_set(t)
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
            score = f" ({scores[i]:.2f})" if scores is not None and i < len(scores) else ""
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


# --------------------------------------------------------------------------- running missing experiments

#: sweep stages each kind of results needs (transfer and attention start from a trained run)
STAGES: dict[str, tuple[str, ...]] = {
    "train": ("train",), "transfer": ("train", "transfer"), "attention": ("train", "attention"),
}
#: the sweep analyses attention on these only (hmlib.experiments.sweep)
ATTENTION_TASKS: tuple[str, ...] = ("Pusher-v0",)
ATTENTION_METHODS: tuple[str, ...] = ("hm-d", "hm-n", "hm-nd")


def experiment_command(kind: str, params: Params, *, extra: Sequence[str] = ()) -> list[str] | None:
    """The ``python -m hmlib sweep`` command line that produces ``kind`` results for ``params``
    (None when the sweep has nothing to run for them, e.g. attention outside Pusher/HM).

    The sweep is resumable: it skips complete stages and continues incomplete ones, printing progress.
    Checkpoints go to ``params.extra["checkpoint_dir"]`` (the notebooks' ``checkpoint_dir``
    parameter, relative to the project root) or else the sweep's default ``checkpoints/``.
    """
    import sys
    if kind not in STAGES:
        raise ValueError(f"unknown results kind {kind!r}; known: {', '.join(STAGES)}")
    tasks, methods = list(params.tasks), list(params.methods)
    if kind == "attention":
        tasks = [t for t in tasks if t in ATTENTION_TASKS]
        methods = [m for m in methods if m in ATTENTION_METHODS]
    if not tasks or not methods:
        return None
    cmd = [sys.executable, "-m", "hmlib", "sweep", "--profile", params.profile, "--stages", *STAGES[kind],
           "--tasks", *tasks, "--methods", *methods]
    if params.seeds is not None:
        cmd += ["--seeds", *map(str, params.seeds)]
    if params.robots != "default":
        cmd += ["--robots", params.robots]
    cmd += ["--results-dir", str(params.results_dir)]
    if params.extra.get("checkpoint_dir"):
        cmd += ["--checkpoint-dir", str(resolve_path(params.extra["checkpoint_dir"]))]
    return cmd + list(extra)


def run_missing(params: Params, kind: str, *, dry_run: bool = False) -> list[tuple[str, str, int]]:
    """With ``params.run``: run the resumable sweep for ``kind`` (it skips what is complete and
    continues what is not). Without it only report what is missing. Returns the (task, method,
    seed) that had no results before. Raises RuntimeError when the sweep fails.
    """
    import subprocess
    if kind == "attention":
        seeds = params.seeds or profile_seeds(params.profile) or (0,)
        missing = [(t, m, int(s)) for t in params.tasks for m in params.methods for s in seeds
                   if t in ATTENTION_TASKS and m in ATTENTION_METHODS
                   and not result_path(params.results_dir, "attention", t, m, s, "npz").is_file()]
    elif kind in KINDS:
        missing = missing_runs(params, kind)
    else:
        raise ValueError(f"unknown results kind {kind!r}; known: train, transfer, attention")
    if not params.run:
        if missing:
            print(f"run=False: {len(missing)} {kind} run(s) missing; plotting what {params.results_dir} holds")
        return missing
    cmd = experiment_command(kind, params)
    if cmd is None:
        print(f"run=True: the sweep makes no {kind} results for these tasks/methods; nothing to run")
        return missing
    print("running: python " + " ".join(cmd[1:]), flush=True)
    if dry_run:
        return missing
    proc = subprocess.run(cmd, cwd=PROJECT_ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"`python {' '.join(cmd[1:])}` failed with exit code {proc.returncode} "
                           f"(logs next to the checkpoints, checkpoints/{params.profile}/...)")
    return missing
