"""Transfer: zero-shot on the unseen bodies (iteration 0), then fine-tuning on them."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from hmlib.config import Profile
from hmlib.device import check_device, sim_arch
from hmlib.experiments.common import (check_source, close_envs, derived_seed, make_vecenv, model_with, robot_bodies,
                                      run_command, run_evaluator, run_profile, seed_everything, setup_threads,
                                      train_identity, unseen_seeds)
from hmlib.experiments.export import export_if_missing, export_policy
from hmlib.experiments.identity import RunIdentity
from hmlib.experiments.loop import (Stage, check_stop_at, complete_in_results, paused_note, ppo_loop,
                                    prepare_stage, stopped_early)
from hmlib.robots import resolve_robots
from hmlib.storage import checkpoint_path, load_checkpoint, policy_path, read_status, result_path, stats_path


def transfer(task: str, method: str, seed: int = 0, profile: str = "cpu", results_dir: str | Path = "results",
             checkpoint_dir: str | Path = "checkpoints", resume: bool = False, overwrite: bool = False,
             source: str = "latest", threads: int | None = None, device: str = "cpu",
             progress: bool = True, iterations: int | None = None, robots: str | None = None,
             overrides: Any = None, stop_at: int | None = None) -> Path:
    """Zero-shot + fine-tuning of a complete training run on the unseen bodies; returns the CSV path.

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
    ``stop_at``: pause at that fine-tuning iteration, as there."""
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
                  partial=ck / "finetune_partial.pt")
    check_stop_at(stop_at, stage, prof)
    if complete_in_results(stage, results_dir, "transfer", prof, task, method, seed, robots, overwrite):
        return stage.csv_path
    st = read_status(stage.status)
    if resume and st and st.get("complete") and stage.latest.exists():
        print(f"transfer {task} {method} seed{seed} ({prof.name}, {robots} robots) is complete: nothing to do")
        export_if_missing(results_dir, checkpoint_dir, prof, task, method, seed, finetune=True, robots=robots)
        return stage.csv_path
    start = finetune_start(ck, source, results_dir, prof, task, method, seed, robots,
                           train_identity(task, method, seed, prof, robots, device))
    bodies = robot_bodies(task, "unseen", prof.n_unseen_bodies, robots)
    identity = RunIdentity.of("finetune", task, method, seed, prof, bodies, robots, device, source=source)
    state = prepare_stage(stage, identity, resume, overwrite)
    if stopped_early(stage, state, stop_at):
        return stage.csv_path
    ft_seed = derived_seed(seed, 2)
    env_seed, stats_seed = unseen_seeds(seed)
    seed_everything(env_seed)
    copies = prof.finetune_n_envs or prof.ppo.n_envs
    env = make_vecenv(task, bodies, copies, env_seed, n_threads, arch)
    model, obs_norm = model_with(start_weights(start), start["obs_norm"], method, env.global_dim, prof, device)
    per_body = obs_norm.node_stats == "body"
    if per_body:
        obs_norm = obs_norm.for_new_bodies(len(bodies))
    trainer = PPOTrainer(env, model, bodies, prof.ppo, seed=ft_seed, obs_norm=obs_norm, freeze_obs=not per_body,
                         total_iterations=prof.finetune_iterations, device=device)
    if per_body and state is None:  # a resumed run has these statistics in its checkpoint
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


def finetune_start(ck: Path, source: str, results_dir: str | Path, prof: Profile, task: str, method: str,
                   seed: int, robots: str, train_identity: RunIdentity) -> dict[str, Any]:
    """The policy dict fine-tuning starts from (:mod:`hmlib.policies`, with its critic): made from the
    complete training checkpoint ``<ck>/<source>.pt`` where it exists, else read from the committed
    policy file of the finished run (``source`` "latest" only). ValueError saying what to run when
    there is neither."""
    from hmlib.policies import from_checkpoint, read

    train_status = read_status(ck / "train.json")
    src = ck / f"{source}.pt"
    if src.exists() and (train_status or {}).get("complete"):
        trained = load_checkpoint(src)
        train_identity.check(trained, src)
        unseen = robot_bodies(task, "unseen", prof.n_unseen_bodies, robots)
        return from_checkpoint(trained, [b for b in trained["bodies"].numpy()], unseen, exported_from=source)
    file = policy_path(results_dir, prof.name, task, method, seed, False, robots=robots)
    retrain = f"run `{run_command('train', task, method, seed, prof.name, robots)}` first"
    if source != "latest" or not file.is_file():
        where = f"{ck} has no complete training checkpoint" + ("" if source != "latest" else
                                                               f" and there is no policy file {file}")
        raise ValueError(f"transfer needs a complete training run ({source} weights): {where}; {retrain}")
    data = read(file, method=method, task=task)
    if "critic" not in data:
        raise ValueError(f"transfer needs the trained critic: {file} (policy format {data['format']}) holds the "
                         f"actor only and {ck} has no checkpoint to take it from; {retrain}")
    if int(data["iteration"]) != prof.iterations or data["phase"] != "train":
        raise ValueError(f"{file} holds training iteration {data['iteration']} ({data['phase']}), not the finished "
                         f"run's {prof.iterations}: fine-tuning starts from a complete training; {retrain}")
    train_identity.check(dict(data["identity"], bodies=data["train_bodies"].long()), file)
    print(f"transfer {task} {method} seed{seed}: no training checkpoint in {ck}; starting from the policy file "
          f"{file} (its bf16 actor and critic and frozen statistics, as a checkpoint start gives them; a fresh "
          f"optimiser, as always)")
    return data
