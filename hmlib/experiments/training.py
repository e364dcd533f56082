"""Training: PPO on a task's training bodies, evaluated (and zero-shot on the unseen ones) as it goes."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from hmlib.device import check_device, sim_arch
from hmlib.experiments.common import (build_model, close_envs, make_vecenv, robot_bodies, run_evaluator, run_profile,
                                      seed_everything, setup_threads, train_identity, zero_shot_evaluator)
from hmlib.experiments.continuation import check_continuation_stop, continuation_state, read_continuation
from hmlib.experiments.export import export_if_missing, export_policy
from hmlib.experiments.identity import RunIdentity
from hmlib.experiments.loop import (Stage, check_stop_at, complete_in_results, paused_note, ppo_loop,
                                    prepare_stage, stopped_early)
from hmlib.robots import resolve_robots
from hmlib.storage import checkpoint_path, load_checkpoint, read_status, result_path, stats_path


def train(task: str, method: str, seed: int = 0, profile: str = "cpu", results_dir: str | Path = "results",
          checkpoint_dir: str | Path = "checkpoints", resume: bool = False, overwrite: bool = False,
          threads: int | None = None, device: str = "cpu", progress: bool = True,
          iterations: int | None = None, robots: str | None = None, overrides: Any = None,
          zero_shot: bool = True, stop_at: int | None = None, from_policy: bool = False) -> Path:
    """Train one (task, method, seed) run at ``profile``; returns the results CSV path.

    ``zero_shot``: also evaluate the policy on the unseen bodies at every evaluation (rows to
    ``<results>/zeroshot/``, :mod:`hmlib.zeroshot`; it does not change the training's numbers).

    ``iterations`` overrides the profile's training length (it becomes part of the run's config).
    ``robots``: "paper" | "hmlib" | None (the task's default: paper where it has one). ``overrides``:
    PPOConfig fields (``["node_stats=body", "lr=3e-4"]`` or a dict); the profile name recorded in
    rows and checkpoint paths then carries them (``cpu+lr=0.0003+node_stats=body``). ``stop_at``: pause
    after the checkpoint of that iteration (any: between evaluations ``partial.pt`` holds the envs
    too), export the policy of the last evaluation, and leave the run to ``resume``; its rows are
    those an uninterrupted run has up to there.

    ``from_policy``: where the run has no checkpoint, continue it from its committed policy file
    (an evaluation iteration N before the end, with its critic) instead of starting over: the
    rows up to N stay, a fresh optimiser starts, and the rows past N record ``continued_from`` N
    (:mod:`hmlib.experiments.continuation`). Where a checkpoint exists the run resumes from it
    exactly, as with ``resume``."""
    from hmlib.ppo import PPOTrainer

    prof = run_profile(task, method, seed, profile, overrides, iterations)
    robots = resolve_robots(task, robots)
    arch = sim_arch(check_device(device))
    n_threads = setup_threads(threads, prof)
    ck = checkpoint_path(checkpoint_dir, prof.name, task, method, seed, robots)
    stage = Stage("train", "train", "train", result_path(results_dir, "train", task, method, seed),
                  ck / "latest.pt", ck / "best.pt", ck / "train.json", iterations=prof.iterations, seed_code=1,
                  stats_path=stats_path(results_dir, "train", task, method, seed),
                  zeroshot_path=result_path(results_dir, "zeroshot", task, method, seed) if zero_shot else None,
                  partial=ck / "partial.pt")
    check_stop_at(stop_at, stage, prof)
    st = read_status(stage.status)
    if resume and st and st.get("complete") and stage.latest.exists():
        train_identity(task, method, seed, prof, robots, device).check(load_checkpoint(stage.latest), stage.latest)
        print(f"train {task} {method} seed{seed} ({prof.name}, {robots} robots) is complete: nothing to do")
        export_if_missing(results_dir, checkpoint_dir, prof, task, method, seed, finetune=False, robots=robots)
        return stage.csv_path
    if complete_in_results(stage, results_dir, "train", prof, task, method, seed, robots, overwrite):
        return stage.csv_path
    bodies = robot_bodies(task, "train", prof.n_train_bodies, robots)
    identity = RunIdentity.of("train", task, method, seed, prof, bodies, robots, device)
    start = None
    if from_policy and not overwrite and not stage.latest.exists():
        start = read_continuation(results_dir, prof, task, method, seed, robots, identity, stage.csv_path)
        state = None
        check_continuation_stop(start, stop_at, stage.partial)
    else:
        state = prepare_stage(stage, identity, resume or from_policy, overwrite)
    if stopped_early(stage, state, stop_at):
        return stage.csv_path
    seed_everything(seed)
    env = make_vecenv(task, bodies, prof.ppo.n_envs, seed, n_threads, arch)
    model = build_model(method, env.global_dim, prof.model_overrides).to(device)
    trainer = PPOTrainer(env, model, bodies, prof.ppo, seed=seed, total_iterations=prof.iterations, device=device)
    evaluator = run_evaluator(task, bodies, prof, n_threads, device)
    unseen = zero_shot_evaluator(task, prof, seed, robots, n_threads, device) if zero_shot else None
    if start is not None:
        state = continuation_state(trainer, start, stage.csv_path, stage.stats_path, stage.zeroshot_path, prof,
                                   robots, seed, prof.ppo.eval_select)
        print(f"train {task} {method} seed{seed}: no checkpoint in {ck}; continuing from its policy file at "
              f"iteration {state['continued_from']} (bf16 weights, observation statistics"
              f"{', reward statistics' if 'reward_scaler' in start else ''}; a fresh optimiser): its rows past "
              f"{state['continued_from']} record continued_from={state['continued_from']}")
    try:
        ppo_loop(stage, trainer, evaluator, identity, prof, device, state, progress, unseen, stop_at=stop_at)
    finally:
        close_envs(env, evaluator.env)
        if unseen is not None:
            unseen.close()
    export_policy(task, method, seed, prof.name, finetune=False, results_dir=results_dir,
                  checkpoint_dir=checkpoint_dir, robots=robots)
    paused_note(stage, trainer.iteration)
    return stage.csv_path

