"""PPO throughput: rollout (simulator + policy inference) and update, end to end.

``python -m hmlib bench train --method hm-d --profile cpu [--task Walker-v0] [--iterations 1]
[--precision fp32|bf16|both] [--timed-epochs E | --timed-steps K]`` builds the profile's training
setup (its bodies, envs, rollout length, epochs, minibatch), runs one short warm-up, then times ``--iterations`` full
PPO iterations and one deterministic evaluation of the training bodies. ``--precision`` overrides
the profile's (default: the profile's, resolved on this machine); ``both`` runs fp32 then bf16 in
one process on the same setup and ends with the bf16 line plus ``speedup_vs_fp32``. Where the CPU
(or GPU) has no bf16 units, bf16 is dropped with a one-line note (``--force-bf16`` keeps it).
``--timed-epochs E`` (< the profile's epochs) times only E update epochs and scales the update
time to the profile's epoch count (an update's cost is linear in its gradient steps), to keep
slow fp32 baselines short. ``--timed-steps K`` times about K gradient steps instead: one epoch over
the rollout's first ``ceil(K * minibatch / envs)`` time steps (every body is in every time step, so
each minibatch mixes bodies as in the full update), scaled to the full update's gradient steps; for
models whose one fp32 epoch alone takes many minutes (metamorph). The last line printed is one JSON
object (with ``precision``):

- ``env_steps_per_s``: env steps / rollout seconds (simulator + policy inference + normalisers);
- ``samples_per_s``: batch size / (rollout + update) seconds, end to end;
- ``seconds_per_iteration``; ``rollout_s``, ``update_s``, ``eval_s`` (one evaluation);
- ``est_train_hours`` / ``est_transfer_hours`` / ``est_run_hours``: the profile's training run,
  fine-tuning (10/15 of the bodies) and their sum, from these timings (evaluations included);
- ``cells``: "occupied" (the default path: MetaMorph's blocks on the occupied cells only) or "all"
  (``--full-pass``: the reference pass over all 25 cells, for an A/B of the two);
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
from hmlib.bench import FULL_PASS_ERROR, add_full_pass_argument
from hmlib.config import get_profile, threads_from_env


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--method", default="hm-d", choices=list(hmlib.ALL_METHODS))
    parser.add_argument("--profile", default="cpu", help="profile (smoke, quick, cpu, paper; may carry overrides)")
    parser.add_argument("--task", default="Walker-v0", choices=list(hmlib.TASKS))
    parser.add_argument("--iterations", type=int, default=1, help="timed PPO iterations (default 1)")
    parser.add_argument("--threads", type=int, default=None, help="torch/Taichi threads (default HMLIB_THREADS or 2)")
    parser.add_argument("--no-eval", action="store_true", help="skip timing one evaluation")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--precision", default=None, choices=["fp32", "bf16", "auto", "both"],
                        help="compute precision (default: the profile's); both: fp32 then bf16 side by side")
    parser.add_argument("--timed-epochs", type=int, default=None,
                        help="time only this many update epochs and scale to the profile's (default: all)")
    parser.add_argument("--timed-steps", type=int, default=None,
                        help="time only about this many gradient steps (one epoch over the rollout's first "
                             "time steps) and scale to the full update's")
    add_full_pass_argument(parser)
    from hmlib.device import add_device_argument
    from hmlib.precision import add_force_bf16_argument

    add_force_bf16_argument(parser)
    add_device_argument(parser)


def _bodies(task: str, n: int, split: str = "train") -> tuple[list[np.ndarray], str]:
    try:
        from hmlib.experiments import robot_bodies

        return robot_bodies(task, split, n), "robot set"
    except (ImportError, FileNotFoundError, ValueError, OSError):
        from hmlib.morphology import sample_body

        rng = random.Random(1000 + (split == "unseen"))
        return [sample_body(rng) for _ in range(n)], "sampled bodies (robot set unavailable)"


def _first_steps(ro: Any, t: int) -> Any:
    """The rollout's first ``t`` time steps ([T, E, ...] fields cut to [t, E, ...]; last_value [E]
    kept: the update's cost does not depend on it)."""
    if t >= ro.rewards.shape[0]:
        return ro
    return type(ro)(*(f if name == "last_value" else f[:t] for name, f in zip(ro._fields, ro)))


def run(args: argparse.Namespace) -> int:
    import os

    from hmlib.device import check_device
    from hmlib.ppo import set_threads
    from hmlib.precision import measurable, resolve

    prof = get_profile(args.profile).for_method(args.method)
    if args.iterations < 1:
        raise SystemExit("error: --iterations must be >= 1")
    if args.timed_epochs is not None and not 1 <= args.timed_epochs <= prof.ppo.n_epochs:
        raise SystemExit(f"error: --timed-epochs must be in 1..{prof.ppo.n_epochs}")
    if args.timed_steps is not None:
        if args.timed_epochs is not None:
            raise SystemExit("error: give --timed-epochs or --timed-steps, not both")
        if args.timed_steps < 1:
            raise SystemExit("error: --timed-steps must be >= 1")
    if args.full_pass:
        from hmlib.experiments import build_model
        from hmlib.models import use_full_pass

        if not use_full_pass(build_model(args.method, 2, dict(prof.model_overrides))):
            raise SystemExit("error: " + FULL_PASS_ERROR.format(method=args.method))
    try:
        device = check_device(args.device)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    threads = int(args.threads) if args.threads else threads_from_env(prof.threads)
    os.environ["HMLIB_THREADS"] = str(threads)
    set_threads(threads)
    wanted = args.precision or prof.ppo.precision
    precisions = measurable(["fp32", "bf16"] if wanted == "both" else [resolve(wanted, device)], device,
                            force=bool(getattr(args, "force_bf16", False)))
    rows = [_measure(args, prof, threads, p, device) for p in precisions]
    for r in rows[:-1]:
        print(json.dumps(r))
    last = rows[-1]
    if len(rows) == 2:
        last = dict(last, fp32_seconds_per_iteration=rows[0]["seconds_per_iteration"],
                    speedup_vs_fp32=round(rows[0]["seconds_per_iteration"] / last["seconds_per_iteration"], 2))
    print(json.dumps(last))
    return 0


def _measure(args: argparse.Namespace, prof: Any, threads: int, precision: str, device: str) -> dict[str, Any]:
    """One timed setup at ``precision`` on ``device`` (see the module docstring)."""
    from dataclasses import replace

    import torch

    from hmlib.device import sim_arch
    from hmlib.experiments import build_model, make_vecenv, run_evaluator
    from hmlib.models import use_full_pass
    from hmlib.ppo import PPOTrainer

    torch.manual_seed(args.seed)
    bodies, source = _bodies(args.task, prof.n_train_bodies)
    cfg = replace(prof.ppo, precision=precision)
    timed_cfg = cfg if args.timed_epochs is None else replace(cfg, n_epochs=args.timed_epochs)
    if args.timed_steps is not None:
        timed_cfg = replace(cfg, n_epochs=1)
    env = make_vecenv(args.task, bodies, cfg.n_envs, args.seed, threads, sim_arch(device))
    model = build_model(args.method, env.global_dim, dict(prof.model_overrides)).to(device)
    if args.full_pass:
        use_full_pass(model)
    trainer = PPOTrainer(env, model, bodies, cfg, seed=args.seed, device=device)
    trainer.reset_envs(args.seed)
    # warm-up: compile the simulator kernels and touch every code path once
    trainer.cfg = replace(cfg, n_steps=2, n_epochs=1)
    trainer.update(trainer.collect())
    trainer.cfg = timed_cfg
    rollout_s = update_s = 0.0
    steps = 0
    mb = min(cfg.minibatch_size, cfg.n_steps * env.num_envs)
    full_steps = cfg.n_epochs * ((cfg.n_steps * env.num_envs) // mb)
    t_cut = cfg.n_steps
    if args.timed_steps is not None:  # time steps whose pooled batch holds about K minibatches
        t_cut = min(cfg.n_steps, -(-args.timed_steps * mb // env.num_envs))
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        ro = trainer.collect()
        t1 = time.perf_counter()
        stats = trainer.update(_first_steps(ro, t_cut))
        t2 = time.perf_counter()
        rollout_s += t1 - t0
        scale = (full_steps / max(stats["gradient_steps"], 1) if args.timed_steps is not None
                 else cfg.n_epochs / timed_cfg.n_epochs)
        update_s += (t2 - t1) * scale
        steps = int(round(stats["gradient_steps"] * scale))
    n_iter = args.iterations
    batch = cfg.n_steps * env.num_envs
    spi = (rollout_s + update_s) / n_iter
    eval_s = 0.0
    if not args.no_eval:
        ev = run_evaluator(args.task, bodies, prof, threads, device)
        ev.evaluate(model, trainer.obs_norm, device)  # warm-up compile
        t0 = time.perf_counter()
        ev.evaluate(model, trainer.obs_norm, device)
        eval_s = time.perf_counter() - t0
    env.close()
    n_evals = prof.iterations // prof.eval_interval + 1
    n_evals_ft = prof.finetune_iterations // prof.eval_interval + 1
    frac = prof.n_unseen_bodies / prof.n_train_bodies
    train_h = (prof.iterations * spi + n_evals * eval_s) / 3600
    transfer_h = (prof.finetune_iterations * spi * frac + n_evals_ft * eval_s * frac) / 3600
    return {
        "bench": "train", "method": args.method, "profile": prof.name, "task": args.task, "precision": precision,
        "bodies": len(bodies), "body_source": source, "num_envs": env.num_envs, "n_steps": cfg.n_steps,
        "batch": batch, "n_epochs": cfg.n_epochs, "timed_epochs": timed_cfg.n_epochs,
        "timed_gradient_steps": int(stats["gradient_steps"]),
        "minibatch_size": cfg.minibatch_size, "gradient_steps": steps,
        "iterations_timed": n_iter,
        "env_steps_per_s": round(batch * n_iter / rollout_s, 1),
        "samples_per_s": round(batch * n_iter / (rollout_s + update_s), 1),
        "seconds_per_iteration": round(spi, 3), "rollout_s": round(rollout_s / n_iter, 3),
        "update_s": round(update_s / n_iter, 3), "eval_s": round(eval_s, 3),
        "est_train_hours": round(train_h, 4), "est_transfer_hours": round(transfer_h, 4),
        "est_run_hours": round(train_h + transfer_h, 4),
        "cells": "all" if args.full_pass else "occupied",
        "threads": threads, "device": device, "torch": torch.__version__, "version": hmlib.__version__,
    }
