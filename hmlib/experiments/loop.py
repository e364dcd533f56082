"""The one evaluate-record-checkpoint loop of training and fine-tuning, and the stage it runs.

:func:`ppo_loop` iterates a :class:`hmlib.ppo.PPOTrainer`; at iteration 0 and every
``eval_interval`` it evaluates (:class:`Evaluation`), hands the evaluation to the recording
(``record``, as Brax hands in ``progress_fn``: :class:`ResultsRecorder` appends the results rows
and diagnostics and logs), then checkpoints and resets the envs; after every iteration in between
it checkpoints the stage's ``partial`` file with the envs' state. Resuming drops the stage's rows
past its checkpoint, so a killed and resumed run ends with exactly the rows of an uninterrupted one.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

import hmlib
from hmlib.config import Profile
from hmlib.experiments.common import derived_seed
from hmlib.experiments.export import policy_exported
from hmlib.experiments.identity import RunIdentity
from hmlib.robots import resolve_robots
from hmlib.storage import (RESULT_COLUMNS, STATS_COLUMNS, append_rows, drop_rows_after, load_checkpoint, read_rows,
                           result_path, save_checkpoint, write_status)

CHECKPOINT_FORMAT = 1


@dataclass
class Stage:
    """Where one stage (training or fine-tuning) of a run writes, and how long it runs."""

    kind: str              # "train" | "finetune"
    phase: str             # results "phase" column
    split: str             # results "split" column
    csv_path: Path         # evaluation rows (``columns``)
    latest: Path           # checkpoint after every evaluation
    best: Path             # checkpoint of the best evaluation
    status: Path           # JSON sidecar (storage.write_status)
    iterations: int
    seed_code: int         # separates env-reset seeds of train and fine-tune
    stats_path: Path       # per-iteration PPO diagnostics (STATS_COLUMNS)
    zeroshot_path: Path | None = None  # zero-shot rows at each evaluation (train only; None: not measured)
    partial: Path | None = None  # checkpoint after every iteration between two evaluations (None: none)
    columns: tuple[str, ...] = RESULT_COLUMNS  # of csv_path (storage.result_columns of the stage's kind)


@dataclass
class Evaluation:
    """One evaluation of the policy at a boundary of the loop."""

    iteration: int
    env_steps: int
    wall_s: float
    deterministic: np.ndarray             # [n_bodies] mean return per body, mean actions
    stochastic: np.ndarray | None         # [n_bodies] with sampled actions (None: not measured)
    zero_shot: np.ndarray | None = None   # [n_unseen] deterministic, the unseen bodies (None: not measured)
    zero_shot_stochastic: np.ndarray | None = None  # [n_unseen]
    mean: float = 0.0                     # the selection metric (eval_select) over the bodies
    best_mean: float = 0.0                # the best mean so far, this one included
    stats: list[dict[str, Any]] = field(default_factory=list)  # STATS_COLUMNS rows since the last evaluation


def stats_row(st: Any, identity: RunIdentity, stage: Stage, continued_from: int | None = None) -> dict[str, Any]:
    """One :data:`hmlib.storage.STATS_COLUMNS` row from a trainer's ``IterationStats``
    (``continued_from``: the policy file's iteration a continued run went on from, None: none)."""
    return dict(task=identity.task, method=identity.method, seed=identity.seed, profile=identity.profile,
                robots=identity.robots, phase=stage.phase, iteration=st.iteration, env_steps=st.env_steps,
                pg_loss=repr(st.pg_loss), v_loss=repr(st.v_loss), approx_kl=repr(st.approx_kl),
                clipfrac=repr(st.clipfrac), explained_variance=repr(st.explained_variance),
                grad_norm=repr(st.grad_norm), mean_raw_reward=repr(st.mean_raw_reward),
                episodes_done=st.episodes_done, rollout_s=round(st.rollout_s, 3), update_s=round(st.update_s, 3),
                precision=identity.precision, continued_from=_mark(continued_from), version=hmlib.__version__)


def _mark(continued_from: int | None) -> str:
    return "" if continued_from is None else str(int(continued_from))


def eval_rows(identity: RunIdentity, phase: str, split: str, it: int, env_steps: int, det: np.ndarray,
              stoch: np.ndarray | None, wall_s: float, continued_from: int | None = None) -> list[dict[str, Any]]:
    """The :data:`hmlib.storage.RESULT_COLUMNS` rows of one evaluation: det / stoch [n_bodies]
    (stoch None: not measured; ``continued_from`` as :func:`stats_row`), with ``train_iteration``
    (:data:`hmlib.storage.TRANSFER_COLUMNS`) for a fine-tuning's identity."""
    extra = {} if identity.train_iteration is None else {"train_iteration": str(int(identity.train_iteration))}
    return [dict(task=identity.task, method=identity.method, seed=identity.seed, profile=identity.profile,
                 robots=identity.robots, phase=phase, iteration=it, env_steps=env_steps, body=b,
                 split=split, eval_return=repr(float(det[b])),
                 eval_return_stochastic="" if stoch is None else repr(float(stoch[b])),
                 precision=identity.precision, wall_s=wall_s, continued_from=_mark(continued_from),
                 version=hmlib.__version__, **extra)
            for b in range(len(det))]


class ResultsRecorder:
    """The recording of a stage's evaluations: rows to ``stage.csv_path`` (and the zero-shot rows to
    ``stage.zeroshot_path``), the diagnostics since the last evaluation to ``stage.stats_path``,
    and one log line. ``continued_from``: the iteration a continued run went on from (its rows say so)."""

    def __init__(self, stage: Stage, identity: RunIdentity, profile: Profile,
                 continued_from: int | None = None) -> None:
        self.stage, self.identity, self.profile = stage, identity, profile
        self.continued_from = continued_from

    def __call__(self, ev: Evaluation) -> None:
        stage, ident, cont = self.stage, self.identity, self.continued_from
        w = round(ev.wall_s, 3)
        append_rows(stage.csv_path, eval_rows(ident, stage.phase, stage.split, ev.iteration, ev.env_steps,
                                              ev.deterministic, ev.stochastic, w, cont), stage.columns)
        if ev.zero_shot is not None and stage.zeroshot_path is not None:
            append_rows(stage.zeroshot_path, eval_rows(ident, "zeroshot", "unseen", ev.iteration, ev.env_steps,
                                                       ev.zero_shot, ev.zero_shot_stochastic, w, cont),
                        RESULT_COLUMNS)
        if ev.stats:
            append_rows(stage.stats_path, ev.stats, STATS_COLUMNS)

    def log(self, ev: Evaluation, wall_s: float) -> None:
        """The evaluation's log line (after its checkpoint is written)."""
        from tqdm.auto import tqdm

        extra = "" if ev.stochastic is None else f", stochastic {float(ev.stochastic.mean()):.4f}"
        if ev.zero_shot is not None:
            extra += f"; zero-shot {float(ev.zero_shot.mean()):.4f}" + \
                ("" if ev.zero_shot_stochastic is None else f", stochastic {float(ev.zero_shot_stochastic.mean()):.4f}")
        ident = self.identity
        tqdm.write(f"[{self.stage.kind} {ident.task} {ident.method} seed{ident.seed} {ident.profile} {ident.robots}] "
                   f"iteration {ev.iteration}: mean eval return {ev.mean:.4f} ({self.profile.ppo.eval_select}; "
                   f"best {ev.best_mean:.4f}{extra}), {wall_s:.0f} s")


def ppo_loop(stage: Stage, trainer: Any, evaluator: Any, identity: RunIdentity, profile: Profile, device: str,
             resume_state: dict[str, Any] | None, progress: bool, zero_shot: Any = None,
             record: Callable[[Evaluation], None] | None = None, stop_at: int | None = None) -> None:
    """Evaluate at 0 (unless resumed), then iterate to ``stage.iterations``; at every boundary
    evaluate (and, with ``zero_shot`` (a :class:`hmlib.zeroshot.ZeroShot`), the unseen bodies),
    ``record`` the :class:`Evaluation` (default: a :class:`ResultsRecorder` of the stage),
    checkpoint ``latest`` (and ``best``), write the status, log, reset the envs. Between boundaries
    (where the trainer's env can hand over its state) every iteration checkpoints ``stage.partial``
    with the envs' state and the diagnostics rows not yet written, so that a run killed between
    evaluations loses at most one iteration. ``resume_state``: either checkpoint, or the start a
    policy file gives (:func:`hmlib.experiments.continuation.continuation_state`); its
    ``continued_from`` goes into every row and checkpoint from here. ``stop_at``: pause after that
    iteration (see :func:`check_stop_at`), the run left resumable."""
    import torch
    from tqdm.auto import tqdm

    continued_from = None if resume_state is None else resume_state.get("continued_from")
    recorder = ResultsRecorder(stage, identity, profile, continued_from)
    record = record or recorder
    seed = identity.seed
    best_mean, wall0 = -float("inf"), 0.0
    pending: list[dict[str, Any]] = []  # diagnostics rows since the last boundary (written with its checkpoint)
    if resume_state is not None:
        trainer.load_state_dict(resume_state["trainer"])
        best_mean, wall0 = float(resume_state["best_mean"]), float(resume_state["wall_s"])
        pending.extend(dict(r) for r in resume_state.get("pending", []))
        warn_if_other_threads(resume_state, stage)
    last_mean = float(resume_state["eval_mean"]) if resume_state is not None else 0.0
    start = trainer.iteration
    save_partial = stage.partial is not None and bool(getattr(trainer, "can_save_envs", False))
    t_start = time.perf_counter()

    def status(it: int, complete: bool, mean: float, wall_s: float) -> dict[str, Any]:
        return dict(kind=stage.kind, task=identity.task, method=identity.method, seed=seed, profile=profile.name,
                    iteration=it, iterations=stage.iterations, complete=complete, eval_mean=mean,
                    best_mean=best_mean, wall_s=wall_s)

    if resume_state is not None and bool(resume_state.get("complete")):
        write_status(stage.status, status(start, True, float(resume_state["eval_mean"]), wall0))
        return

    def wall() -> float:
        return wall0 + time.perf_counter() - t_start

    def payload(it: int, complete: bool, eval_mean: float) -> dict[str, Any]:
        return dict(identity.to_dict(), format=CHECKPOINT_FORMAT, iteration=it, complete=complete,
                    best_mean=best_mean, eval_mean=eval_mean, wall_s=wall(), version=hmlib.__version__,
                    torch_threads=torch.get_num_threads(), trainer=trainer.state_dict(),
                    **({} if continued_from is None else {"continued_from": int(continued_from)}))

    def evaluate(it: int) -> Evaluation:
        returns = evaluator.evaluate(trainer.model, trainer.obs_norm, device)  # [NB, episodes]
        det = returns.mean(axis=1)
        stoch = None
        if profile.ppo.eval_stochastic:  # the paper's protocol; its own generator, not the training RNG
            stoch = evaluator.evaluate(trainer.model, trainer.obs_norm, device, stochastic=True,
                                       iteration=it).mean(axis=1)
        zs_det = zs_stoch = None
        if zero_shot is not None:  # its own envs and generators: the training's state is not touched
            zs_det, zs_stoch = zero_shot.evaluate(trainer.model, trainer.obs_norm, profile.ppo.eval_stochastic)
        mean = float((stoch if profile.ppo.eval_select == "stochastic" else det).mean())
        ev = Evaluation(it, trainer.env_steps, wall(), det, stoch, zs_det, zs_stoch, mean,
                        max(best_mean, mean), list(pending))
        pending.clear()
        return ev

    def boundary(it: int) -> None:
        nonlocal best_mean, last_mean
        ev = evaluate(it)
        record(ev)
        is_best = ev.mean > best_mean
        best_mean, last_mean = ev.best_mean, ev.mean
        complete = it >= stage.iterations
        state = payload(it, complete, ev.mean)
        if is_best:
            save_checkpoint(stage.best, state)
        save_checkpoint(stage.latest, state)
        if stage.partial is not None:
            stage.partial.unlink(missing_ok=True)
        write_status(stage.status, status(it, complete, ev.mean, wall()))
        bar.set_postfix(eval=f"{ev.mean:.3f}", best=f"{best_mean:.3f}")
        recorder.log(ev, wall())
        if not complete:
            trainer.reset_envs(derived_seed(seed, stage.seed_code, it))

    bar = tqdm(total=stage.iterations, initial=start, desc=f"{stage.kind} {identity.task} {identity.method} s{seed}",
               disable=not progress, mininterval=2.0, dynamic_ncols=True)
    try:
        if resume_state is None:
            boundary(0)
        elif not stage.latest.exists():  # a start without a checkpoint (a policy file's): it becomes the first
            save_checkpoint(stage.latest, payload(start, False, last_mean))
        if resume_state is not None and start < stage.iterations:
            if "envs" in resume_state:  # a checkpoint between evaluations: the envs go on
                trainer.load_env_state(resume_state["envs"])
            else:
                trainer.reset_envs(derived_seed(seed, stage.seed_code, start))
        end = stage.iterations if stop_at is None else min(stop_at, stage.iterations)
        while trainer.iteration < end:
            pending.append(stats_row(trainer.iterate(), identity, stage, continued_from))
            bar.update(1)
            it = trainer.iteration
            if it % profile.eval_interval == 0 or it == stage.iterations:
                boundary(it)
            elif save_partial:
                save_checkpoint(stage.partial, dict(payload(it, False, last_mean), envs=trainer.env_state(),
                                                    pending=list(pending)))
                write_status(stage.status, status(it, False, last_mean, wall()))
    finally:
        bar.close()


def warn_if_other_threads(state: dict[str, Any], stage: Stage) -> None:
    """Say so when a run resumes at another torch thread count than its checkpoint's: the sums
    of a matmul's backward pass split differently, so from here its numbers differ in the last
    bits from those of a run kept at one count (the rows stay a valid run, not a bitwise replay)."""
    import torch

    before = state.get("torch_threads")
    if before is not None and int(before) != torch.get_num_threads():
        print(f"note: {stage.kind} resumes at {torch.get_num_threads()} torch threads, its checkpoint ran at "
              f"{int(before)}; from here its numbers differ in the last bits from a run kept at {int(before)} "
              f"(--threads {int(before)} keeps them)")


def check_stop_at(stop_at: int | None, stage: Stage, profile: Profile) -> None:
    """ValueError unless ``stop_at`` (None: run to the end) is an iteration with a checkpoint: any
    in 1..``stage.iterations`` for a stage with ``partial`` checkpoints, else a multiple of
    ``profile.eval_interval`` or the stage's last."""
    if stop_at is None:
        return
    n, every = stage.iterations, profile.eval_interval
    if not isinstance(stop_at, int) or isinstance(stop_at, bool) or not 1 <= stop_at <= n:
        raise ValueError(f"--stop-at must be an iteration in 1..{n} (the {stage.kind} run's length), got {stop_at!r}")
    if stage.partial is None and stop_at % every and stop_at != n:
        raise ValueError(f"--stop-at {stop_at} is not an evaluation iteration: a run checkpoints only every "
                         f"{every} iterations (profile {profile.name}) and at its last ({n}); "
                         f"try {max(every, stop_at // every * every)}")


def stopped_early(stage: Stage, state: dict[str, Any] | None, stop_at: int | None) -> bool:
    """Whether a resumed run (its checkpoint ``state``) already stands at or past ``stop_at``, and
    says so: then there is nothing to run."""
    if stop_at is None or state is None or int(state["iteration"]) < stop_at or state.get("complete"):
        return False
    print(f"{stage.kind} is at iteration {int(state['iteration'])} of {stage.iterations}, at or past "
          f"--stop-at {stop_at}: nothing to do")
    return True


def paused_note(stage: Stage, iteration: int) -> None:
    """Say that a run paused before its end (``--stop-at``) and how to continue it."""
    if iteration < stage.iterations:
        at = stage.partial if stage.partial is not None and stage.partial.exists() else stage.latest
        print(f"{stage.kind} paused at iteration {iteration} of {stage.iterations} (its checkpoint: "
              f"{at}); the same command with --resume continues it")


def newer_partial(stage: Stage, identity: RunIdentity, latest: dict[str, Any]) -> dict[str, Any]:
    """The stage's ``partial`` checkpoint where it is past ``latest`` (the last evaluation's),
    else ``latest``. One that cannot be read, or stands at or before ``latest``, is removed (it
    saved only iterations that ``latest`` has, or that will run again): the run goes on from ``latest``.
    ValueError for one of another run's config."""
    path = stage.partial
    if path is None or not path.exists():
        return latest
    try:
        state = load_checkpoint(path)
        iteration = int(state["iteration"])
        ok = "envs" in state and "trainer" in state
    except Exception as e:  # a torn or foreign file: the evaluation checkpoint still holds the run
        print(f"{path} cannot be read ({type(e).__name__}: {e}); going on from {stage.latest}")
        ok, iteration = False, -1
    if ok and iteration > int(latest["iteration"]):
        identity.check(state, path)
        return state
    path.unlink(missing_ok=True)
    return latest


def prepare_stage(stage: Stage, identity: RunIdentity, resume: bool, overwrite: bool) -> dict[str, Any] | None:
    """Decide fresh start vs resume and fix up the stage's CSVs accordingly; returns the resume
    state (the latest checkpoint, or the partial one past it, checked against ``identity``) or None."""
    profile, robots = identity.profile, identity.robots
    if overwrite:
        for p in (stage.latest, stage.best, stage.status, stage.partial):
            if p is not None:
                p.unlink(missing_ok=True)
    if stage.latest.exists():
        if not resume:
            raise ValueError(f"{stage.latest} exists (a {stage.kind} run of this profile was started): pass "
                             "--resume to continue it or --overwrite to start over")
        state = load_checkpoint(stage.latest)
        identity.check(state, stage.latest)
        state = newer_partial(stage, identity, state)
        # a partial checkpoint carries the diagnostics rows since the last evaluation, one per iteration
        evaluated = int(state["iteration"]) - len(state.get("pending", ()))
        for path, columns in ((stage.csv_path, stage.columns), (stage.stats_path, STATS_COLUMNS),
                              (stage.zeroshot_path, RESULT_COLUMNS)):
            if path is not None:
                drop_rows_after(path, profile, robots, evaluated, columns)
        return state
    if stage.partial is not None:  # left by a run whose evaluation checkpoints are gone: it cannot go on
        stage.partial.unlink(missing_ok=True)
    dropped = drop_rows_after(stage.csv_path, profile, robots, -1, stage.columns)
    drop_rows_after(stage.stats_path, profile, robots, -1, STATS_COLUMNS)
    if stage.zeroshot_path is not None:
        drop_rows_after(stage.zeroshot_path, profile, robots, -1)
    if dropped:
        print(f"{stage.kind} starts over (no checkpoint {stage.latest} to resume from): the {dropped} rows of "
              f"this run in {stage.csv_path} are rewritten as it goes")
    return None


def rows_complete(results_dir: str | Path, kind: str, task: str, method: str, seed: int, prof: Profile,
                  robots: str | None = None) -> bool:
    """Whether ``<results>/<kind>/...`` (kind "train" or "transfer") holds rows of this profile
    (its name, which carries any PPO overrides) and robot set (``robots`` None: the task's default)
    at the final iteration for every body of the stage."""
    if kind not in ("train", "transfer"):
        raise ValueError(f"kind must be 'train' or 'transfer', got {kind!r}")
    final = prof.iterations if kind == "train" else prof.finetune_iterations
    n = prof.n_train_bodies if kind == "train" else prof.n_unseen_bodies
    phase = "train" if kind == "train" else "finetune"
    robots = resolve_robots(task, robots)
    bodies = set()
    for r in read_rows(result_path(results_dir, kind, task, method, seed)):
        if r.get("profile") == prof.name and r.get("robots") == robots and r.get("phase") == phase \
                and r.get("iteration") == str(final):
            bodies.add(r.get("body"))
    return bodies >= {str(b) for b in range(n)}


def complete_in_results(stage: Stage, results_dir: str | Path, kind: str, prof: Profile, task: str, method: str,
                        seed: int, robots: str, overwrite: bool) -> bool:
    """A run without its checkpoint whose committed results already hold its final rows (a fresh
    clone): say so and leave them (True), unless ``overwrite``. Starting it over would replace
    committed rows with a rerun's."""
    if overwrite or stage.latest.exists() or not rows_complete(results_dir, kind, task, method, seed, prof, robots):
        return False
    policy = "" if policy_exported(results_dir, prof.name, task, method, seed, kind == "transfer", robots) else \
        " Its policy file is missing and cannot be exported without the checkpoint."
    print(f"{kind} {task} {method} seed{seed} ({prof.name}, {robots} robots) is complete in {stage.csv_path} "
          f"(no checkpoint here): nothing to do.{policy} --overwrite starts it over (rewrites its rows).")
    return True
