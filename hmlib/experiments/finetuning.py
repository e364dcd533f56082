"""Transfer: zero-shot on the unseen bodies (iteration 0), then fine-tuning on them."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hmlib.config import Profile
from hmlib.device import check_device, sim_arch
from hmlib.experiments.common import (check_source, close_envs, derived_seed, make_vecenv, model_with, robot_bodies,
                                      run_command, run_evaluator, run_profile, seed_everything, setup_threads,
                                      train_identity, unseen_seeds)
from hmlib.experiments.continuation import (check_continuation_stop, continuation_state, finetune_file_start,
                                            read_continuation)
from hmlib.experiments.export import export_if_missing, export_policy
from hmlib.experiments.identity import RunIdentity
from hmlib.experiments.loop import (Stage, check_stop_at, complete_in_results, paused_note, ppo_loop,
                                    prepare_stage, stopped_early)
from hmlib.robots import resolve_robots
from hmlib.storage import (checkpoint_path, load_checkpoint, policy_path, read_status, result_columns, result_path,
                           stats_path)


def transfer(task: str, method: str, seed: int = 0, profile: str = "cpu", results_dir: str | Path = "results",
             checkpoint_dir: str | Path = "checkpoints", resume: bool = False, overwrite: bool = False,
             source: str = "latest", threads: int | None = None, device: str = "cpu",
             progress: bool = True, iterations: int | None = None, robots: str | None = None,
             overrides: Any = None, stop_at: int | None = None, from_iteration: int | None = None,
             from_policy: bool = False) -> Path:
    """Zero-shot + fine-tuning of a trained run on the unseen bodies; returns the CSV path.

    ``source``: "latest" (the final weights, default) or "best" (best mean training evaluation).
    Fine-tuning starts from the run's exported policy: its actor and critic rounded to bf16 as the
    policy file stores them (:func:`hmlib.policies.from_checkpoint`) and its observation statistics,
    taken from the training checkpoint where there is one, else (``source`` "latest") from the
    committed policy file (format 2, with its critic): the same start, so the same rows. The
    optimiser (Adam) and the reward scalers start fresh either way. The fine-tuning computes in its
    own precision (the profile's, resolved on this machine), recorded in its rows. Observation
    statistics come from training and stay frozen. With ``node_stats="body"`` (statistics per body)
    the unseen bodies have none yet:
    they are gathered from one rollout (``n_steps`` steps of every fine-tuning env) of the FROZEN
    trained policy on them (:func:`hmlib.ppo.gather_obs_stats`: sampled actions, no update, no
    weight change) before the zero-shot evaluation, and keep updating during fine-tuning, as the
    original's one VecNormalize per robot; the shared statistics stay frozen. ``iterations``,
    ``robots``, ``overrides``: those of the training run (see :func:`hmlib.experiments.train`);
    ``stop_at``: pause at that fine-tuning iteration, as there. ``from_iteration``: the training
    iteration to start from (None: the profile's last, a complete training); an earlier one must be
    an evaluated iteration, and the training checkpoint (``latest``, paused there by ``stop_at``) or
    the policy file must stand at it. Every row records it (``train_iteration``); ``resume`` goes on
    from the start the fine-tuning began with (None) and refuses another.

    ``from_policy``: where the fine-tuning has no checkpoint, continue it from its committed
    fine-tuning policy file (``seed<S>-finetune.pt``, left by a fine-tuning paused with ``stop_at``
    at an evaluation N, with its critic and the unseen bodies' statistics) instead of starting
    over: its rows up to N stay, a fresh optimiser starts, and its rows past N record
    ``continued_from`` N (:mod:`hmlib.experiments.continuation`). Where a checkpoint exists the
    fine-tuning resumes from it exactly, as with ``resume``."""
    from hmlib.policies import start_weights
    from hmlib.ppo import PPOTrainer, gather_obs_stats

    prof = run_profile(task, method, seed, profile, overrides, iterations)
    robots = resolve_robots(task, robots)
    check_source(source)
    arch = sim_arch(check_device(device))
    n_threads = setup_threads(threads, prof)
    ck = checkpoint_path(checkpoint_dir, prof.name, task, method, seed, robots)
    stage = Stage("finetune", "finetune", "unseen", result_path(results_dir, "transfer", task, method, seed),
                  ck / "finetune_latest.pt", ck / "finetune_best.pt", ck / "finetune.json",
                  iterations=prof.finetune_iterations, seed_code=2,
                  stats_path=stats_path(results_dir, "transfer", task, method, seed),
                  partial=ck / "finetune_partial.pt", columns=result_columns("transfer"))
    check_stop_at(stop_at, stage, prof)
    start_iteration = check_from_iteration(from_iteration, source, prof)
    # the training iteration the fine-tuning to resume began from (None: nothing to resume)
    started = int(load_checkpoint(stage.latest).get("train_iteration", prof.iterations)) \
        if (resume or from_policy) and stage.latest.exists() else None
    resuming = started is not None and not overwrite
    if resuming and from_iteration is None:  # --resume goes on with the start the fine-tuning began from
        start_iteration = started
    continuing = from_policy and not overwrite and not stage.latest.exists()
    if continuing and from_iteration is None:  # --from-policy goes on with the start its file began from
        start_iteration = finetune_file_start(results_dir, prof, task, method, seed, robots) or start_iteration
    if complete_in_results(stage, results_dir, "transfer", prof, task, method, seed, robots, overwrite):
        return stage.csv_path
    st = read_status(stage.status)
    if started is not None and st and st.get("complete"):
        if started != start_iteration:
            raise ValueError(f"{stage.latest}: a complete fine-tuning from training iteration {started}, not "
                             f"{start_iteration}; --overwrite starts it over from {start_iteration}")
        print(f"transfer {task} {method} seed{seed} ({prof.name}, {robots} robots) is complete: nothing to do")
        export_if_missing(results_dir, checkpoint_dir, prof, task, method, seed, finetune=True, robots=robots)
        return stage.csv_path
    bodies = robot_bodies(task, "unseen", prof.n_unseen_bodies, robots)
    identity = RunIdentity.of("finetune", task, method, seed, prof, bodies, robots, device, source=source,
                              train_iteration=start_iteration)
    if continuing:  # the fine-tuning's own file: the trained policy is not needed
        start = read_continuation(results_dir, prof, task, method, seed, robots, identity, stage.csv_path)
        check_continuation_stop(start, stop_at, stage.partial)
        state = None
    else:  # a fresh start needs the trained policy (checked before prepare_stage touches any row); a
        # resumed fine-tuning has its weights and statistics in its checkpoint, whatever the training did since
        start = None if resuming else finetune_start(ck, source, results_dir, prof, task, method, seed, robots,
                                                     train_identity(task, method, seed, prof, robots, device),
                                                     start_iteration)
        state = prepare_stage(stage, identity, resume or from_policy, overwrite)
        if stopped_early(stage, state, stop_at):
            return stage.csv_path
    if start is None:  # the model is built from the checkpoint's weights; ppo_loop loads its whole state
        start = resumed_start(state, task, prof, bodies, robots)
    ft_seed = derived_seed(seed, 2)
    env_seed, stats_seed = unseen_seeds(seed)
    seed_everything(env_seed)
    copies = prof.finetune_n_envs or prof.ppo.n_envs
    env = make_vecenv(task, bodies, copies, env_seed, n_threads, arch)
    model, obs_norm = model_with(start_weights(start), start["obs_norm"], method, env.global_dim, prof, device)
    per_body = obs_norm.node_stats == "body"
    if per_body and not continuing:  # a continued fine-tuning's file holds the unseen bodies' statistics
        obs_norm = obs_norm.for_new_bodies(len(bodies))
    trainer = PPOTrainer(env, model, bodies, prof.ppo, seed=ft_seed, obs_norm=obs_norm, freeze_obs=not per_body,
                         total_iterations=prof.finetune_iterations, device=device)
    if continuing:
        state = continuation_state(trainer, start, stage.csv_path, stage.stats_path, None, prof, robots, seed,
                                   prof.ppo.eval_select)
        print(f"transfer {task} {method} seed{seed}: no fine-tuning checkpoint in {ck}; continuing from its "
              f"fine-tuning policy file at iteration {state['continued_from']} (bf16 weights, observation "
              f"statistics{', reward statistics' if 'reward_scaler' in start else ''}; a fresh optimiser): its "
              f"rows past {state['continued_from']} record continued_from={state['continued_from']}")
    elif per_body and state is None:  # a resumed run has these statistics in its checkpoint
        gather_obs_stats(env, model, obs_norm, bodies, prof.ppo.n_steps, stats_seed, device)
    evaluator = run_evaluator(task, bodies, prof, n_threads, device)
    try:
        ppo_loop(stage, trainer, evaluator, identity, prof, device, state, progress, stop_at=stop_at)
    finally:
        close_envs(env, evaluator.env)
    export_policy(task, method, seed, prof.name, finetune=True, results_dir=results_dir,
                  checkpoint_dir=checkpoint_dir, robots=robots)
    paused_note(stage, trainer.iteration)
    return stage.csv_path


def resumed_start(state: dict[str, Any], task: str, prof: Profile, unseen: Sequence[np.ndarray],
                  robots: str) -> dict[str, Any]:
    """The policy dict of a fine-tuning checkpoint ``state`` (its actor, critic and statistics; unseen:
    the fine-tuning's bodies, [n, 5, 5] each): what a resumed fine-tuning builds its model from
    before the checkpoint's trainer state replaces them."""
    from hmlib.policies import from_checkpoint

    return from_checkpoint(state, robot_bodies(task, "train", prof.n_train_bodies, robots), unseen)


def check_from_iteration(from_iteration: int | None, source: str, prof: Profile) -> int:
    """The training iteration a fine-tuning starts from: ``from_iteration`` (None: the profile's
    last). ValueError unless it is an evaluated iteration in 1..``prof.iterations`` (a multiple of
    ``prof.eval_interval`` or the last), and for ``source`` "best" the last (the best weights are
    those of a finished training)."""
    n, every = prof.iterations, prof.eval_interval
    if from_iteration is None:
        return n
    if not isinstance(from_iteration, int) or isinstance(from_iteration, bool) or not 1 <= from_iteration <= n:
        raise ValueError(f"--from-iteration must be a training iteration in 1..{n} (profile {prof.name}), "
                         f"got {from_iteration!r}")
    if from_iteration % every and from_iteration != n:
        raise ValueError(f"--from-iteration {from_iteration} is not an evaluation iteration: a training exports "
                         f"its policy only every {every} iterations (profile {prof.name}) and at its last ({n})")
    if source != "latest" and from_iteration != n:
        raise ValueError(f"--source {source} fine-tunes from a finished training only; --from-iteration "
                         f"{from_iteration} needs --source latest")
    return from_iteration


def finetune_start(ck: Path, source: str, results_dir: str | Path, prof: Profile, task: str, method: str,
                   seed: int, robots: str, train_identity: RunIdentity,
                   train_iteration: int | None = None) -> dict[str, Any]:
    """The policy dict fine-tuning starts from (:mod:`hmlib.policies`, with its critic): made from the
    training checkpoint ``<ck>/<source>.pt`` where it stands at ``train_iteration`` (None: the
    profile's last; the training complete there), else read from the committed policy file of the
    run at that iteration (``source`` "latest" only). ValueError saying what to run when there is
    neither."""
    from hmlib.policies import from_checkpoint, read

    at = prof.iterations if train_iteration is None else int(train_iteration)
    finished = at == prof.iterations
    train_status = read_status(ck / "train.json") or {}
    src = ck / f"{source}.pt"
    if src.exists() and (train_status.get("complete") if finished else train_status.get("iteration") == at):
        trained = load_checkpoint(src)
        train_identity.check(trained, src)
        if int(trained["iteration"]) == at:
            unseen = robot_bodies(task, "unseen", prof.n_unseen_bodies, robots)
            return from_checkpoint(trained, [b for b in trained["bodies"].numpy()], unseen, exported_from=source)
    file = policy_path(results_dir, prof.name, task, method, seed, False, robots=robots)
    stage = "a complete training run" if finished else f"the training at iteration {at}"
    retrain = f"run `{run_command('train', task, method, seed, prof.name, robots)}" + \
        ("` first" if finished else f" --resume --stop-at {at}` first (or fine-tune from where it stands)")
    if source != "latest" or not file.is_file():
        where = f"{ck} has no {'complete training' if finished else f'training checkpoint at iteration {at}'}" + \
            ("" if source != "latest" else f" and there is no policy file {file}")
        raise ValueError(f"transfer needs {stage} ({source} weights): {where}; {retrain}")
    data = read(file, method=method, task=task)
    if "critic" not in data:
        raise ValueError(f"transfer needs the trained critic: {file} (policy format {data['format']}) holds the "
                         f"actor only and {ck} has no checkpoint to take it from; {retrain}")
    if int(data["iteration"]) != at or data["phase"] != "train":
        wanted = f"the finished run's {prof.iterations}" if finished else f"iteration {at} (--from-iteration)"
        raise ValueError(f"{file} holds training iteration {data['iteration']} ({data['phase']}), not {wanted}: "
                         f"fine-tuning starts from {stage}; {retrain}")
    train_identity.check(dict(data["identity"], bodies=data["train_bodies"].long()), file)
    print(f"transfer {task} {method} seed{seed}: no training checkpoint at iteration {at} in {ck}; starting from "
          f"the policy file {file} (its bf16 actor and critic and frozen statistics, as a checkpoint start gives "
          f"them; a fresh optimiser, as always)")
    return data
