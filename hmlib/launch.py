"""Launching the missing experiments from a notebook (``run=True``).

:func:`run_missing` reports the runs a notebook's parameters ask for and the results lack, and with
``params.run`` starts the resumable ``python -m hmlib sweep`` (:func:`experiment_command`) in a
subprocess: nothing of the runners is imported here (no torch, no Taichi).
"""
from __future__ import annotations

from typing import Sequence

import hmlib
from hmlib.params import PROJECT_ROOT, Params, resolve_path, shown_path
from hmlib.results import missing_runs, profile_seeds
from hmlib.storage import KINDS, result_path

#: sweep stages each kind of results needs (transfer and attention start from a trained run)
STAGES_FOR_KIND: dict[str, tuple[str, ...]] = {
    "train": ("train",), "transfer": ("train", "transfer"), "attention": ("train", "attention"),
    "zeroshot": ("train",),  # the zero-shot curve is written by training
}
#: the sweep analyses attention on these only (hmlib.grid.attention_applies)
ATTENTION_TASKS: tuple[str, ...] = hmlib.ATTENTION_TASKS
ATTENTION_METHODS: tuple[str, ...] = hmlib.HM_METHODS


def experiment_command(kind: str, params: Params, *, extra: Sequence[str] = ()) -> list[str] | None:
    """The ``python -m hmlib sweep`` command line that produces ``kind`` results for ``params``
    (None when the sweep has nothing to run for them, e.g. attention outside Pusher/HM).

    The sweep is resumable: it skips complete stages and continues incomplete ones, printing progress.
    Checkpoints go to ``params.extra["checkpoint_dir"]`` (the notebooks' ``checkpoint_dir``
    parameter, relative to the project root) or else the sweep's default ``checkpoints/``.
    """
    import sys
    if kind not in STAGES_FOR_KIND:
        raise ValueError(f"unknown results kind {kind!r}; known: {', '.join(STAGES_FOR_KIND)}")
    tasks, methods = list(params.tasks), list(params.methods)
    if kind == "attention":
        tasks = [t for t in tasks if t in ATTENTION_TASKS]
        methods = [m for m in methods if m in ATTENTION_METHODS]
    if not tasks or not methods:
        return None
    cmd = [sys.executable, "-m", "hmlib", "sweep", "--profile", params.profile, "--stages", *STAGES_FOR_KIND[kind],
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
        raise ValueError(f"unknown results kind {kind!r}; known: {', '.join((*KINDS, 'attention'))}")
    if not params.run:
        if missing:
            print(f"run=False: {len(missing)} {kind} run(s) missing; plotting what {shown_path(params.results_dir)} holds")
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
