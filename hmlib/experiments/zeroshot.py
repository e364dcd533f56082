"""Zero-shot of one training checkpoint on the unseen bodies (a point of the zero-shot curve)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from hmlib.experiments.common import model_with, open_trained, zero_shot_evaluator
from hmlib.experiments.loop import eval_rows
from hmlib.storage import RESULT_COLUMNS, read_rows, result_path, results_lock, rewrite_rows


def zero_shot(task: str, method: str, seed: int = 0, profile: str = "cpu", results_dir: str | Path = "results",
              checkpoint_dir: str | Path = "checkpoints", source: str = "latest", threads: int | None = None,
              device: str = "cpu", iterations: int | None = None, robots: str | None = None,
              overrides: Any = None, precision: str = "auto") -> Path:
    """Zero-shot evaluation of a training checkpoint (``source``: "latest" or "best") on the unseen
    bodies, as training does at each evaluation (:mod:`hmlib.zeroshot`); the rows, for the
    checkpoint's iteration, go to ``<results>/zeroshot/...`` (replacing any of that iteration, profile
    and robot set). For runs whose zero-shot curve lacks that iteration (trained with
    ``--no-zero-shot`` or before the curve existed). ``precision``: what the model computes in
    ("auto": the best of this machine, :func:`hmlib.precision.for_use`), recorded in the rows.
    Returns the CSV path."""
    import torch

    from hmlib.precision import check as check_precision
    from hmlib.precision import for_use

    check_precision(precision)
    run = open_trained(task, method, seed, profile, checkpoint_dir=checkpoint_dir, overrides=overrides,
                       iterations=iterations, robots=robots, threads=threads, device=device)
    ck, _ = run.checkpoint(source, "zero-shot")
    identity = dataclasses.replace(run.identity, precision=for_use(precision, device, str(ck.get("precision", "fp32"))))
    prof, robots = run.prof, run.robots
    unseen = zero_shot_evaluator(task, prof, seed, robots, run.threads, device)
    try:
        model, obs_norm = model_with(ck["trainer"]["model"], ck["trainer"]["obs_norm"], method,
                                     unseen.evaluator.env.global_dim, prof, device)
        if hasattr(model, "set_precision"):
            model.set_precision(identity.precision)
        with torch.no_grad():
            det, stoch = unseen.evaluate(model, obs_norm, prof.ppo.eval_stochastic)
    finally:
        unseen.close()
    it = int(ck["iteration"])
    rows = eval_rows(identity, "zeroshot", "unseen", it, int(ck["trainer"]["env_steps"]), det, stoch,
                     round(float(ck.get("wall_s", 0.0)), 3), ck.get("continued_from"))
    path = result_path(results_dir, "zeroshot", task, method, seed)
    with results_lock(path):
        kept = [r for r in read_rows(path) if r["profile"] != prof.name or r["robots"] != robots
                or int(r["iteration"]) != it]
        rewrite_rows(path, sorted(kept + rows, key=lambda r: (r["profile"], r["robots"], int(r["iteration"]),
                                                                 int(r["body"]))), RESULT_COLUMNS)
    extra = "" if stoch is None else f", stochastic {float(stoch.mean()):.4f}"
    print(f"[zeroshot {task} {method} seed{seed} {prof.name} {robots}] {source}.pt (iteration {it}): mean return "
          f"{float(det.mean()):.4f}{extra} on {len(det)} unseen bodies -> {path}")
    return path
