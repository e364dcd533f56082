"""Simulator throughput: ``python -m hmlib bench sim --task Walker-v0 --batch 256 --steps 200``.

Random 5x5 bodies (``hmlib.morphology.sample_body``, seeded) and uniform random actions in
[0.6, 1.6]. ``--scope engine`` (default) times ``Engine.step`` alone (full physics: 30 substeps per
env step); ``--scope vecenv`` times ``VecEnv.step`` (task observations, rewards, auto-reset
included). Warm-up steps (kernel compilation included) are not timed. Besides the wall-clock
rate, ``cpu_us_per_env_step`` gives this process's CPU time per env step (all threads), which
other processes competing for the cores do not inflate much. Envs that go unstable are
reset outside the timed region (engine scope). The last line is one JSON object; env_steps_per_s
is the median over ``--repeats``.
"""
from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from typing import Any

import numpy as np

from hmlib import TASKS
from hmlib.morphology import sample_body


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--task", default="Walker-v0", choices=TASKS)
    parser.add_argument("--batch", type=int, default=256, help="number of environments E")
    parser.add_argument("--steps", type=int, default=200, help="timed env steps per repeat")
    parser.add_argument("--warmup", type=int, default=10, help="untimed env steps before timing")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default HMLIB_THREADS or 2)")
    from hmlib.device import add_device_argument

    add_device_argument(parser)
    parser.add_argument("--scope", default="engine", choices=("engine", "vecenv"),
                        help="engine: Engine.step alone; vecenv: VecEnv.step with task logic")
    parser.add_argument("--bodies", type=int, default=None, help="distinct bodies (default: batch)")
    parser.add_argument("--seed", type=int, default=0)


def sample_bodies(n: int, seed: int) -> list[np.ndarray]:
    """``n`` random 5x5 bodies drawn like Evogym's sample_robot from ``random.Random(seed)``."""
    rng = random.Random(seed)
    return [sample_body(rng, (5, 5)) for _ in range(n)]


def _bench_engine(args: argparse.Namespace, bodies: list[np.ndarray]) -> tuple[list[float], dict[str, Any]]:
    from hmlib.sim.build import build_scene
    from hmlib.sim.engine import Engine

    scenes = [build_scene(args.task, bodies[e % len(bodies)]) for e in range(args.batch)]
    t0 = time.perf_counter()
    eng = Engine(scenes, arch=args.device, threads=args.threads)
    rng = np.random.default_rng(args.seed)
    acts = rng.uniform(0.6, 1.6, size=(args.warmup + args.steps, args.batch, eng.max_actuators))
    resets = 0
    for t in range(args.warmup):
        bad = eng.step(acts[t])
        if bad.any():
            eng.reset(np.flatnonzero(bad))
    setup_s = time.perf_counter() - t0
    rates = []
    cpu = 0.0
    for _ in range(args.repeats):
        elapsed = 0.0
        for t in range(args.steps):
            a = acts[args.warmup + t]
            t1 = time.perf_counter()
            c1 = time.process_time()
            bad = eng.step(a)
            elapsed += time.perf_counter() - t1
            cpu += time.process_time() - c1
            if bad.any():
                resets += int(bad.sum())
                eng.reset(np.flatnonzero(bad))
        rates.append(args.batch * args.steps / elapsed)
    eng.close()
    extra = {"setup_s": round(setup_s, 3), "unstable_resets": resets, "storage": eng.storage,
             # CPU seconds of this process (all threads) per env step: insensitive to other
             # processes competing for the cores, unlike the wall-clock rate
             "cpu_us_per_env_step": round(cpu / (args.batch * args.steps * args.repeats) * 1e6, 2),
             "points_per_env": float(np.mean(eng.n_points)),
             "dynamic_points_per_env": float(np.mean([int((~s.fixed).sum()) for s in scenes]))}
    return rates, extra


def _bench_vecenv(args: argparse.Namespace, bodies: list[np.ndarray]) -> tuple[list[float], dict[str, Any]]:
    from hmlib.sim import VecEnv

    t0 = time.perf_counter()
    env = VecEnv(args.task, bodies, copies=max(1, args.batch // len(bodies)), seed=args.seed,
                 arch=args.device, threads=args.threads)
    env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    E = env.num_envs
    acts = rng.uniform(0.6, 1.6, size=(args.warmup + args.steps, E, 25))
    for t in range(args.warmup):
        env.step(acts[t], raw=True)
    setup_s = time.perf_counter() - t0
    rates = []
    c0 = time.process_time()
    for _ in range(args.repeats):
        t1 = time.perf_counter()
        for t in range(args.steps):
            env.step(acts[args.warmup + t], raw=True)
        rates.append(E * args.steps / (time.perf_counter() - t1))
    cpu = time.process_time() - c0
    env.close()
    return rates, {"setup_s": round(setup_s, 3), "num_envs": E,
                   "cpu_us_per_env_step": round(cpu / (E * args.steps * args.repeats) * 1e6, 2)}


def run(args: argparse.Namespace) -> int:
    if args.batch < 1 or args.steps < 1 or args.repeats < 1 or args.warmup < 0:
        raise ValueError("batch, steps and repeats must be >= 1 and warmup >= 0")
    from hmlib.sim import backend

    try:
        backend.init(args.device, args.threads)
    except ValueError as exc:  # e.g. --device cuda without a CUDA device
        print(f"error: {exc}", file=sys.stderr)
        return 2
    threads = backend.current()[1]
    n_bodies = args.bodies or args.batch
    if args.scope == "vecenv" and args.batch % n_bodies:
        raise ValueError("--scope vecenv needs --batch to be a multiple of --bodies")
    bodies = sample_bodies(n_bodies, args.seed)
    rates, extra = (_bench_engine if args.scope == "engine" else _bench_vecenv)(args, bodies)
    for i, r in enumerate(rates):
        print(f"repeat {i}: {r:,.0f} env-steps/s")
    result = {"task": args.task, "batch": args.batch, "threads": threads, "arch": args.device,
              "steps": args.steps, "scope": args.scope, "bodies": n_bodies,
              "env_steps_per_s": round(statistics.median(rates), 1),
              "per_repeat": [round(r, 1) for r in rates],
              "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **extra}
    print(json.dumps(result))
    return 0
