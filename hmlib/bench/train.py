"""PPO throughput: rollout (simulator + policy inference) and update, end to end.

``python -m hmlib bench train --method hm-d --profile cpu [--task Walker-v0] [--iterations 1]``
builds the profile's training setup (its bodies, envs, rollout length, epochs, minibatch), runs
one short warm-up, then times ``--iterations`` full PPO iterations and one deterministic
evaluation of the training bodies. The last line printed is one JSON object:

- ``env_steps_per_s``: env steps / rollout seconds (simulator + policy inference + normalisers);
- ``samples_per_s``: batch size / (rollout + update) seconds, end to end;
- ``seconds_per_iteration``; ``rollout_s``, ``update_s``, ``eval_s`` (one evaluation);
- ``est_train_hours`` / ``est_transfer_hours`` / ``est_run_hours``: the profile's training run,
  fine-tuning (10/15 of the bodies) and their sum, from these timings (evaluations included);
- ``threads``, ``method``, ``profile``, ``task``, ``num_envs``, ``batch``, ``gradient_steps``.
"""
from __future__ import annotations

import argparse
import json
import random
import time
from typing import Any

import numpy as np

import hmlib
from hmlib.config import get_profile, threads_from_env


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--method", default="hm-d", choices=list(hmlib.METHODS) + ["hm-nd"])
    parser.add_argument("--profile", default="cpu", help="profile (smoke, quick, cpu, paper; may carry overrides)")
    parser.add_argument("--task", default="Walker-v0", choices=list(hmlib.TASKS))
    parser.add_argument("--iterations", type=int, default=1, help="timed PPO iterations (default 1)")
    parser.add_argument("--threads", type=int, default=None, help="torch/Taichi threads (default HMLIB_THREADS or 2)")
    parser.add_argument("--no-eval", action="store_true", help="skip timing one evaluation")
    parser.add_argument("--seed", type=int, default=0)
    from hmlib.device import add_device_argument

    add_device_argument(parser)


def _bodies(task: str, n: int, split: str = "train") -> tuple[list[np.ndarray], str]:
    try:
        from hmlib.experiments import robot_bodies

        return robot_bodies(task, split, n), "robot set"
    except (ImportError, FileNotFoundError, ValueError, OSError):
        from hmlib.morphology import sample_body

        rng = random.Random(1000 + (split == "unseen"))
        return [sample_body(rng) for _ in range(n)], "sampled bodies (robot set unavailable)"


def run(args: argparse.Namespace) -> int:
    import os

    import torch

    from hmlib.device import check_device, sim_arch
    from hmlib.experiments import build_model, make_vecenv, _make_evaluator
    from hmlib.ppo import PPOTrainer, set_threads

    prof = get_profile(args.profile)
    if args.iterations < 1:
        raise SystemExit("error: --iterations must be >= 1")
    try:
        device = check_device(args.device)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    arch = sim_arch(device)
    threads = int(args.threads) if args.threads else threads_from_env(prof.threads)
    os.environ["HMLIB_THREADS"] = str(threads)
    set_threads(threads)
    torch.manual_seed(args.seed)
    bodies, source = _bodies(args.task, prof.n_train_bodies)
    cfg = prof.ppo
    env = make_vecenv(args.task, bodies, cfg.n_envs, args.seed, threads, arch)
    model = build_model(args.method, env.global_dim, dict(prof.model_overrides)).to(device)
    trainer = PPOTrainer(env, model, bodies, cfg, seed=args.seed, device=device)
    trainer.reset_envs(args.seed)
    # warm-up: compile the simulator kernels and touch every code path once
    from dataclasses import replace

    trainer.cfg = replace(cfg, n_steps=2, n_epochs=1)
    trainer.update(trainer.collect())
    trainer.cfg = cfg
    rollout_s = update_s = 0.0
    steps = 0
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        ro = trainer.collect()
        t1 = time.perf_counter()
        stats = trainer.update(ro)
        t2 = time.perf_counter()
        rollout_s += t1 - t0
        update_s += t2 - t1
        steps = int(stats["gradient_steps"])
    n_iter = args.iterations
    batch = cfg.n_steps * env.num_envs
    spi = (rollout_s + update_s) / n_iter
    eval_s = 0.0
    if not args.no_eval:
        ev = _make_evaluator(args.task, bodies, prof, threads, device)
        ev.evaluate(model, trainer.obs_norm, device)  # warm-up compile
        t0 = time.perf_counter()
        ev.evaluate(model, trainer.obs_norm, device)
        eval_s = time.perf_counter() - t0
    n_evals = prof.iterations // prof.eval_interval + 1
    n_evals_ft = prof.finetune_iterations // prof.eval_interval + 1
    frac = prof.n_unseen_bodies / prof.n_train_bodies
    train_h = (prof.iterations * spi + n_evals * eval_s) / 3600
    transfer_h = (prof.finetune_iterations * spi * frac + n_evals_ft * eval_s * frac) / 3600
    out: dict[str, Any] = {
        "bench": "train", "method": args.method, "profile": prof.name, "task": args.task,
        "bodies": len(bodies), "body_source": source, "num_envs": env.num_envs, "n_steps": cfg.n_steps,
        "batch": batch, "n_epochs": cfg.n_epochs, "minibatch_size": cfg.minibatch_size, "gradient_steps": steps,
        "iterations_timed": n_iter,
        "env_steps_per_s": round(batch * n_iter / rollout_s, 1),
        "samples_per_s": round(batch * n_iter / (rollout_s + update_s), 1),
        "seconds_per_iteration": round(spi, 3), "rollout_s": round(rollout_s / n_iter, 3),
        "update_s": round(update_s / n_iter, 3), "eval_s": round(eval_s, 3),
        "est_train_hours": round(train_h, 4), "est_transfer_hours": round(transfer_h, 4),
        "est_run_hours": round(train_h + transfer_h, 4),
        "threads": threads, "device": device, "torch": torch.__version__, "version": hmlib.__version__,
    }
    print(json.dumps(out))
    return 0
