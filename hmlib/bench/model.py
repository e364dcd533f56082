"""Model throughput and size.

``python -m hmlib bench model --method hm-d --batch 170 [--precision fp32|bf16|both]``:
train_samples_per_s (forward + backward + grad clip + Adam step of actor and critic, a PPO-style
loss, minibatches that mix bodies, a fresh mix every step as PPO's shuffled minibatches are, so
the per-type row counts change from step to step) and infer_samples_per_s (actor + critic forward, no grad, batch
``--infer-batch`` = 240); the last line is one JSON object with its ``precision``. ``both``
measures fp32 and bf16 side by side in one process (the same weights and data, ``--repeats``
rounds alternating the two, medians), prints one JSON line per precision, and ends with the bf16
line plus ``speedup_train`` / ``speedup_infer`` over fp32. Where the CPU (or GPU) has no bf16 units,
bf16 is dropped with a one-line note (``--force-bf16`` keeps it). ``--full-pass`` times MetaMorph's
reference pass over all 25 cells instead of its blocks on the occupied cells only (``cells`` in
the row says which).
``python -m hmlib params``: parameter counts of every method (actor + critic and one network).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from typing import Any

import numpy as np
import torch

from hmlib.bench import FULL_PASS_ERROR, add_full_pass_argument
from hmlib.models import METHODS, build, use_full_pass
from hmlib.morphology import sample_body


def _threads(value: int | None) -> int:
    n = int(value if value is not None else os.environ.get("HMLIB_THREADS", 2))
    torch.set_num_threads(max(1, n))
    return torch.get_num_threads()


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--global-dim", type=int, default=2, help="global features G (Walker 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default HMLIB_THREADS or 2)")
    if command == "params":
        return
    parser.add_argument("--method", default="hm-d", choices=METHODS)
    parser.add_argument("--batch", type=int, default=170, help="training minibatch size")
    parser.add_argument("--infer-batch", type=int, default=240, help="inference batch size")
    parser.add_argument("--bodies", type=int, default=15, help="distinct bodies mixed in a batch")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per phase")
    parser.add_argument("--warmup", type=int, default=3, help="untimed iterations per phase")
    parser.add_argument("--seed", type=int, default=0)
    add_full_pass_argument(parser)
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "both"],
                        help="compute precision; both: fp32 and bf16 side by side")
    parser.add_argument("--repeats", type=int, default=5, help="measuring rounds (median; alternating with both)")
    from hmlib.device import add_device_argument
    from hmlib.precision import add_force_bf16_argument

    add_force_bf16_argument(parser)
    add_device_argument(parser)


def param_table(global_dim: int = 2) -> list[dict[str, Any]]:
    """[{method, params (actor + critic), per_network}] for every method."""
    rows = []
    for m in METHODS:
        ac = build(m, global_dim)
        rows.append({"method": m, "params": ac.n_params(),
                     "per_network": sum(p.numel() for p in ac.actor.parameters())})
    return rows


def _timed(fn, warmup: int, seconds: float) -> tuple[float, float, float, int]:
    """(wall s per call, best-of-calls wall s per call, process CPU s per call, calls); runs
    >= 3 calls and >= ``seconds``. The best-of and CPU figures are less sensitive to other
    processes sharing the CPU than the mean wall time."""
    for _ in range(warmup):
        fn()
    n, t0, c0, best = 0, time.perf_counter(), time.process_time(), float("inf")
    while True:
        t1 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t1)
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 3:
            return dt / n, best, (time.process_time() - c0) / n, n


def bench(method: str, batch: int = 170, infer_batch: int = 240, global_dim: int = 2, bodies: int = 15,
          seconds: float = 3.0, warmup: int = 3, seed: int = 0, precision: str = "fp32",
          repeats: int = 1, device: str = "cpu", full_pass: bool = False) -> dict[str, Any]:
    """One benchmark row at ``precision`` (see the module docstring)."""
    return bench_rows(method, batch, infer_batch, global_dim, bodies, seconds, warmup, seed, (precision,), repeats,
                      device, full_pass)[0]


def bench_rows(method: str, batch: int = 170, infer_batch: int = 240, global_dim: int = 2, bodies: int = 15,
               seconds: float = 3.0, warmup: int = 3, seed: int = 0, precisions: tuple[str, ...] = ("fp32",),
               repeats: int = 1, device: str = "cpu", full_pass: bool = False) -> list[dict[str, Any]]:
    """One benchmark row per precision (see the module docstring): ``repeats`` rounds, each timing
    every precision in turn for ``seconds / repeats`` per phase; figures are medians over rounds;
    ``device`` "cpu" or "cuda" (:mod:`hmlib.device`); ``full_pass``: the reference pass over all
    cells where the method skips empty ones (ValueError where it has none to skip)."""
    from hmlib.device import check_device
    from hmlib.ppo import _to_device

    if batch < 1 or infer_batch < 1 or bodies < 1 or repeats < 1:
        raise ValueError("batch, infer-batch, bodies and repeats must be >= 1")
    dev = torch.device(check_device(device))
    torch.manual_seed(seed)
    rng = random.Random(seed)
    ac = build(method, global_dim).to(dev)
    if full_pass and not use_full_pass(ac):
        raise ValueError(FULL_PASS_ERROR.format(method=method))
    graphs = _to_device(ac.graphs([sample_body(rng) for _ in range(bodies)]), dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    gen = np.random.default_rng(seed)
    opt = torch.optim.Adam(ac.parameters(), lr=1e-4, eps=1e-5)

    def body_ids(n: int):  # a random mix of n body ids, as graphs[...] takes them on this device
        ids = gen.integers(0, bodies, n)
        return torch.as_tensor(ids, device=dev) if dev.type != "cpu" else ids

    def data(n: int):
        return torch.randn(n, 25, 8).to(dev), torch.randn(n, global_dim).to(dev), body_ids(n)

    nodes, glob, _ = data(batch)
    actions = torch.randn(batch, 25).to(dev)
    adv, ret = torch.randn(batch).to(dev), torch.randn(batch).to(dev)

    def train_step() -> None:
        g = graphs[body_ids(batch)]   # a new body mix: new per-type row counts
        lp, ent, v = ac.evaluate_actions(nodes, glob, g, actions)
        loss = -(lp * adv).mean() + 0.5 * (v - ret).pow(2).mean() - 0.0 * ent.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(ac.parameters(), 0.5)
        opt.step()
        sync()

    inodes, iglob, iids = data(infer_batch)
    igraph = graphs[iids]

    @torch.no_grad()
    def infer_step() -> None:
        ac.act(inodes, iglob, igraph)
        sync()

    per = {p: {"train": [], "infer": [], "best_train": [], "best_infer": [], "cpu_train": [], "cpu_infer": [],
               "iters": [0, 0]} for p in precisions}
    for _ in range(repeats):
        for p in precisions:
            ac.set_precision(p)
            r = per[p]
            for phase, fn, k in (("train", train_step, 0), ("infer", infer_step, 1)):
                t, b, c, n = _timed(fn, warmup, seconds / repeats)
                r[phase].append(t)
                r[f"best_{phase}"].append(b)
                r[f"cpu_{phase}"].append(c)
                r["iters"][k] += n
    rows = []
    for p in precisions:
        r = {k: (float(np.median(v)) if k != "iters" else v) for k, v in per[p].items()}
        rows.append({"method": method, "precision": p, "batch": batch, "params": ac.n_params(),
                     "train_samples_per_s": round(batch / r["train"], 1), "train_ms_per_step": round(1e3 * r["train"], 2),
                     "infer_batch": infer_batch, "infer_samples_per_s": round(infer_batch / r["infer"], 1),
                     "infer_ms_per_step": round(1e3 * r["infer"], 2),
                     "best_train_samples_per_s": round(batch / r["best_train"], 1),
                     "best_infer_samples_per_s": round(infer_batch / r["best_infer"], 1),
                     "train_cpu_ms_per_step": round(1e3 * r["cpu_train"], 2),
                     "infer_cpu_ms_per_step": round(1e3 * r["cpu_infer"], 2),
                     "threads": torch.get_num_threads(), "device": dev.type, "repeats": repeats,
                     "global_dim": global_dim, "bodies": bodies, "cells": "all" if full_pass else "occupied",
                     "torch": torch.__version__,
                     "iters": r["iters"]})
    return rows


def run(args: argparse.Namespace) -> int:
    threads = _threads(args.threads)
    if getattr(args, "_command", None) == "params":
        rows = param_table(args.global_dim)
        print(f"{'method':<10} {'actor+critic':>13} {'one network':>12}   (G={args.global_dim})")
        for r in rows:
            print(f"{r['method']:<10} {r['params']:>13,} {r['per_network']:>12,}")
        print(json.dumps({"global_dim": args.global_dim, "threads": threads,
                          "params": {r["method"]: r["params"] for r in rows}}))
        return 0
    from hmlib.precision import measurable

    precisions = tuple(measurable(["fp32", "bf16"] if args.precision == "both" else [args.precision],
                                  getattr(args, "device", "cpu"), force=bool(getattr(args, "force_bf16", False))))
    try:
        rows = bench_rows(args.method, args.batch, args.infer_batch, args.global_dim, args.bodies, args.seconds,
                          args.warmup, args.seed, precisions, args.repeats, getattr(args, "device", "cpu"),
                          bool(getattr(args, "full_pass", False)))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for r in rows[:-1]:
        print(json.dumps(r))
    last = rows[-1]
    if len(rows) == 2:
        f32 = rows[0]
        last = dict(last, speedup_train=round(last["train_samples_per_s"] / f32["train_samples_per_s"], 2),
                    speedup_infer=round(last["infer_samples_per_s"] / f32["infer_samples_per_s"], 2))
    print(json.dumps(last))
    return 0
