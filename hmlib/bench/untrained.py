"""Where a task's curve starts: the return of an untrained policy's actions on a set of bodies.

``python -m hmlib bench untrained --task T [--robots hmlib|paper | --bodies FILE] [--split train]
[--episodes 8] [--std 0.9] [--catcher-offsets eval|random|grid]`` runs the actions an untrained
policy takes (its mean is near 0 at init, models/policy.py): independent N(0, std^2) per cell,
applied as ``clip(1 + a, 0.6, 1.6)`` (std 0.9 is the policy's fixed noise: the stochastic
protocol; ``--std 0``: the mean action, the deterministic one). No model is involved, so it
separates what a body set and an evaluation give at iteration 0 from what learning gives.

Catcher-v0 ``--catcher-offsets``: ``eval``, the fixed package offsets of the runs' evaluation
(``hmlib.policies.catcher_eval_offsets``: episode j of every body draws from ``Random(EVAL_SEED + j)``);
``random``, Evogym's draw at every reset; ``grid``, every offset of Evogym's range once per body
(``--episodes`` ignored; the JSON adds the mean return per offset).

Prints one line per body, then, as its last line, one JSON object: the mean return over bodies
and episodes, the per-body means, the fraction of episodes the task terminated before its time
limit (a failure such as flipping over, or the goal; docs/simulator.md has each task's rules).
"""
from __future__ import annotations

import argparse
import json
from typing import Any, Sequence

import numpy as np

from hmlib import TASKS


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--task", required=True, choices=list(TASKS))
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--robots", default="default",
                        help="robot set: hmlib, paper or default (the task's default set)")
    source.add_argument("--bodies", default=None,
                        help="a JSON file of bodies (a robot-set file or a list of grids; see `evaluate --help`)")
    parser.add_argument("--split", default=None, choices=["train", "unseen"],
                        help="default: train of a robot set; every body of a --bodies file")
    parser.add_argument("--episodes", type=int, default=8, help="episodes per body (default 8)")
    parser.add_argument("--std", type=float, default=0.9, help="action noise (default 0.9: the policy's)")
    parser.add_argument("--catcher-offsets", default="eval", choices=["eval", "random", "grid"])
    parser.add_argument("--seed", type=int, default=0, help="noise and reset seed (default 0)")
    parser.add_argument("--threads", type=int, default=None, help="simulator threads (default HMLIB_THREADS)")


def offset_grid() -> np.ndarray:
    """Every Catcher-v0 package offset Evogym can draw: [66, 2] int64 (ox, oy)."""
    from hmlib.sim.env import CATCHER_OX, CATCHER_OY

    return np.array([(ox, oy) for ox in range(CATCHER_OX[0], CATCHER_OX[1] + 1)
                     for oy in range(CATCHER_OY[0], CATCHER_OY[1] + 1)], dtype=np.int64)


def noise_returns(task: str, bodies: Sequence[np.ndarray], episodes: int = 8, std: float = 0.9, seed: int = 0,
                  offsets: np.ndarray | None = None, threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Returns of the first episode of ``episodes`` copies of every body under actions N(0, std^2):
    (returns [n_bodies, episodes] float64, ended_early [n_bodies, episodes] bool). ``offsets``
    [episodes, 2] fixes the Catcher-v0 package offset of episode j of every body (None: Evogym's
    random draw, seeded by ``seed``)."""
    from hmlib.policies import catcher_reset_options
    from hmlib.ppo import Evaluator
    from hmlib.sim import VecEnv

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if std < 0:
        raise ValueError(f"std must be >= 0, got {std}")
    n = len(bodies)
    options = None
    if offsets is not None:
        if task != "Catcher-v0":
            raise ValueError(f"package offsets apply to Catcher-v0 only, not {task}")
        offsets = np.asarray(offsets, dtype=np.int64)
        if offsets.shape != (episodes, 2):
            raise ValueError(f"offsets must be [episodes={episodes}, 2], got {list(offsets.shape)}")
        options = catcher_reset_options(offsets, n)
    env = VecEnv(task, list(bodies), copies=episodes, seed=seed, threads=threads)
    evaluator = Evaluator(env, list(bodies), episodes=episodes, seed=seed, reset_options=options)
    rng = np.random.default_rng(seed)

    def noise(_obs: Any) -> np.ndarray:                              # drawn every step, std 0 included
        return std * rng.standard_normal((env.num_envs, 25))

    returns = evaluator.play(noise)
    return returns, evaluator.terminated


def _bodies(args: argparse.Namespace) -> tuple[list[np.ndarray], str]:
    if args.bodies:
        from hmlib.policies import read_bodies

        return read_bodies(args.bodies, args.split), args.bodies
    from hmlib.robots import load_robot_set, resolve_robots

    robots = resolve_robots(args.task, args.robots)
    rs = load_robot_set(args.task, robots=robots)
    return (rs.unseen if args.split == "unseen" else rs.train), f"robot set {robots}"


def run(args: argparse.Namespace) -> int:
    import sys

    try:
        bodies, source = _bodies(args)
        offsets, episodes = None, args.episodes
        if args.task == "Catcher-v0" and args.catcher_offsets != "random":
            from hmlib.policies import catcher_eval_offsets

            offsets = offset_grid() if args.catcher_offsets == "grid" else catcher_eval_offsets(args.episodes)
            episodes = len(offsets)
        ret, early = noise_returns(args.task, bodies, episodes, args.std, args.seed, offsets, args.threads)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for i, (body, r) in enumerate(zip(bodies, ret)):
        print(f"body {i:2d} {' '.join(''.join(map(str, row)) for row in body)}: mean return {r.mean():+.3f}")
    out: dict[str, Any] = {
        "bench": "untrained", "task": args.task, "bodies": source, "split": args.split or ("all" if args.bodies else "train"),
        "n_bodies": len(bodies),
        "std": args.std, "episodes": int(episodes), "seed": args.seed,
        "catcher_offsets": args.catcher_offsets if args.task == "Catcher-v0" else None,
        "mean_return": round(float(ret.mean()), 4), "body_std": round(float(ret.mean(1).std()), 4),
        "ended_early": round(float(early.mean()), 4),
        "body_mean_returns": [round(float(v), 4) for v in ret.mean(1)]}
    if offsets is not None:
        out["offsets"] = {f"{ox},{oy}": round(float(v), 4) for (ox, oy), v in zip(offsets.tolist(), ret.mean(0))}
    print(json.dumps(out))
    return 0
