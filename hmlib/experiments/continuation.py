"""Continuing a training or a fine-tuning from its exported policy file where its checkpoints are gone.

A policy file (:mod:`hmlib.policies`, format 2) holds what a run's evaluation left: actor and
critic (rounded to bf16), the observation statistics of the run's bodies and, in files exported
since it was added, the reward scaler. It does not hold the optimiser's moments, the random
generators or the full-precision weights. A run continued from it is therefore a valid run of the
same protocol with one perturbation at the file's iteration N, not the rows an uninterrupted run
would give: its rows past N record ``continued_from = N``, the figures mark it, and a later exact
resume (``--resume``) keeps the mark. ``train --from-policy`` continues a training from
``seed<S>.pt``, ``transfer --from-policy`` a fine-tuning from ``seed<S>-finetune.pt`` (paused with
``--stop-at``): the same rules, the fine-tuning's own file, rows and statistics.
"""
from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Any

from hmlib.config import Profile
from hmlib.experiments.common import derived_seed, robot_bodies, run_command
from hmlib.experiments.identity import RunIdentity
from hmlib.storage import (RESULT_COLUMNS, STATS_COLUMNS, drop_rows_after, policy_path, read_rows, result_columns,
                           result_path)

#: separates the continuation's random streams from the run's others (hmlib.experiments.common.derived_seed)
CONTINUATION_SEED_CODE = 7
#: per phase, the extra parts of the two continuation seeds (torch's global generator, the trainer's)
_SEED_PARTS = {"train": ((), (1,)), "finetune": ((2,), (3,))}


def read_continuation(results_dir: str | Path, prof: Profile, task: str, method: str, seed: int, robots: str,
                      identity: RunIdentity, csv_path: Path) -> dict[str, Any]:
    """The checked policy dict a run continues from: its committed policy file of the phase
    ``identity.kind`` ("train": ``seed<S>.pt``; "finetune": ``seed<S>-finetune.pt``, fine-tuned from
    ``identity.train_iteration``), format 2 with its critic, at an evaluation iteration N before the
    stage's end, whose rows at N are in ``csv_path``. ValueError saying what is wrong and what to
    run instead."""
    from hmlib.policies import read

    phase = identity.kind
    finetune = phase == "finetune"
    file = policy_path(results_dir, prof.name, task, method, seed, finetune, robots=robots)
    command = run_command("transfer" if finetune else "train", task, method, seed, prof.name, robots)
    retrain = f"`{command} --overwrite` starts it over"
    if not file.is_file():
        raise ValueError(f"--from-policy: no checkpoint and no policy file {file} to continue from; {retrain}")
    data = read(file, method=method, task=task)
    if data["phase"] != phase:
        raise ValueError(f"--from-policy: {file} holds a {data['phase']} policy, not a {phase} one")
    if "critic" not in data:
        raise ValueError(f"--from-policy: {file} (policy format {data['format']}) holds the actor only; "
                         f"continuing needs the critic too; {retrain}")
    own = data["unseen_bodies"] if finetune else data["train_bodies"]
    identity.check(dict(data["identity"], bodies=own.long()), file)
    n = int(data["iteration"])
    length = prof.finetune_iterations if finetune else prof.iterations
    if n >= length:
        raise ValueError(f"--from-policy: {file} holds the finished {phase} run (iteration {n} of "
                         f"{length}): nothing to continue")
    if n % prof.eval_interval:
        raise ValueError(f"--from-policy: {file} stands at iteration {n}, not an evaluation of profile "
                         f"{prof.name} (every {prof.eval_interval})")
    n_bodies = prof.n_unseen_bodies if finetune else prof.n_train_bodies
    bodies = {r["body"] for r in read_rows(csv_path) if r.get("profile") == prof.name
              and r.get("robots") == robots and r.get("iteration") == str(n)
              and (not finetune or r.get("train_iteration") in ("", str(identity.train_iteration)))}
    if bodies < {str(b) for b in range(n_bodies)}:
        raise ValueError(f"--from-policy: {csv_path} lacks this run's rows at iteration {n}, the policy file's: "
                         f"the continuation would have no curve to continue; {retrain}")
    return data


def check_continuation_stop(data: dict[str, Any], stop_at: int | None, partial: Path | None) -> None:
    """Before a run continues from the policy dict ``data``: ValueError unless ``stop_at`` (None:
    run to the end) is past the file's iteration; then remove the stage's ``partial`` checkpoint
    (left by a run whose evaluation checkpoints are gone, it cannot go on)."""
    if stop_at is not None and stop_at <= int(data["iteration"]):
        raise ValueError(f"--stop-at {stop_at} is not past the policy file's iteration {data['iteration']}")
    if partial is not None:
        partial.unlink(missing_ok=True)


def finetune_file_start(results_dir: str | Path, prof: Profile, task: str, method: str, seed: int,
                        robots: str) -> int | None:
    """The training iteration the committed fine-tuning policy file of this run started from
    (its identity's ``train_iteration``; the training's end for files from before the field), or
    None where there is no readable fine-tuning file."""
    from hmlib.policies import read

    file = policy_path(results_dir, prof.name, task, method, seed, True, robots=robots)
    if not file.is_file():
        return None
    try:
        data = read(file, method=method, task=task)
    except ValueError:
        return None
    ident = dict(data["identity"])
    return int(ident.get("train_iteration", (ident.get("config") or {}).get("iterations", prof.iterations)))


def continuation_point(results_dir: str | Path, prof: Profile, task: str, method: str, seed: int, robots: str,
                       device: str = "cpu", stage: str = "train") -> int | None:
    """The evaluation iteration N that ``<stage> --from-policy`` (``stage`` "train" | "transfer")
    would continue this run from when it has no checkpoint (its committed policy file of that
    stage passes every check of :func:`read_continuation`), or None where it would refuse."""
    if stage not in ("train", "transfer"):
        raise ValueError(f"stage must be 'train' or 'transfer', got {stage!r}")
    if stage == "train":
        bodies = robot_bodies(task, "train", prof.n_train_bodies, robots)
        identity = RunIdentity.of("train", task, method, seed, prof, bodies, robots, device)
    else:
        start = finetune_file_start(results_dir, prof, task, method, seed, robots)
        if start is None:
            return None
        bodies = robot_bodies(task, "unseen", prof.n_unseen_bodies, robots)
        identity = RunIdentity.of("finetune", task, method, seed, prof, bodies, robots, device, source="latest",
                                  train_iteration=start)
    try:
        with contextlib.redirect_stdout(io.StringIO()):   # a query: the precision note is the run's to print
            data = read_continuation(results_dir, prof, task, method, seed, robots, identity,
                                     result_path(results_dir, stage, task, method, seed))
    except ValueError:
        return None
    return int(data["iteration"])


def continuation_state(trainer: Any, data: dict[str, Any], csv_path: Path, stats_path: Path,
                       zeroshot_path: Path | None, prof: Profile, robots: str, seed: int,
                       select: str) -> dict[str, Any]:
    """Put ``trainer`` where the policy dict ``data`` left its run (weights, statistics, reward
    scaler where the file has it, iteration, env steps; a fresh optimiser; random generators
    seeded from (``seed``, N, the file's phase)), drop the run's rows past N (``csv_path``: the
    phase's results CSV), and return the state :func:`hmlib.experiments.loop.ppo_loop` resumes
    from (``continued_from`` = N)."""
    import torch

    from hmlib.policies import start_weights

    n = int(data["iteration"])
    trainer.model.load_state_dict(start_weights(data))
    trainer.obs_norm.load_state_dict(data["obs_norm"])
    if trainer.obs_norm.n_bodies not in (0, trainer.n_bodies):
        raise ValueError(f"the policy file's observation statistics hold {trainer.obs_norm.n_bodies} bodies, "
                         f"the run trains {trainer.n_bodies}")
    if "reward_scaler" in data:
        trainer.reward_scaler.load_state_dict(data["reward_scaler"])
    trainer.iteration, trainer.env_steps = n, int(data["env_steps"])
    global_parts, trainer_parts = _SEED_PARTS[str(data["phase"])]
    torch.manual_seed(derived_seed(seed, CONTINUATION_SEED_CODE, n, *global_parts))
    trainer.generator.manual_seed(derived_seed(seed, CONTINUATION_SEED_CODE, n, *trainer_parts))
    rows = [r for r in read_rows(csv_path) if r.get("profile") == prof.name and r.get("robots") == robots
            and int(r["iteration"]) <= n]
    column = "eval_return_stochastic" if select == "stochastic" else "eval_return"
    means: dict[int, list[float]] = {}
    for r in rows:  # the selection metric of each evaluation, as the run computed it (best.pt's choice)
        means.setdefault(int(r["iteration"]), []).append(float(r[column] or r["eval_return"]))
    at_n = [r for r in rows if int(r["iteration"]) == n]
    dropped = 0
    csv_columns = result_columns("transfer") if data["phase"] == "finetune" else RESULT_COLUMNS
    for path, columns in ((csv_path, csv_columns), (stats_path, STATS_COLUMNS), (zeroshot_path, RESULT_COLUMNS)):
        if path is not None:
            dropped += drop_rows_after(path, prof.name, robots, n, columns)
    if dropped:
        print(f"--from-policy: {dropped} rows past iteration {n} (the policy file's) dropped; they are rewritten "
              "as the run goes on")
    mean_of = {it: sum(v) / len(v) for it, v in means.items()}
    return dict(trainer=trainer.state_dict(), best_mean=max(mean_of.values()), eval_mean=mean_of[n],
                wall_s=max(float(r["wall_s"]) for r in at_n), continued_from=n)
