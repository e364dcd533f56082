"""How fast can a model variant learn a trained controller and its returns? A supervised screen.

``python -m hmlib bench fit --policy FILE --method M [--variants base model.pos_std=1.0 ...]
[--steps 480] [--eval-every 80] [--copies 8] [--holdout 2] [--horizon 128] [--profile cpu]
[--seed 0] [--init-seeds 0 1]``

A screen for model options before paying for RL runs with them (an ablation at the ``cpu``
profile costs hours). One rollout of the teacher (an exported policy, ``--policy``) on its own
training bodies, with its stochastic actions (fixed std 0.9), gives a fixed data set:

- inputs: the observations normalised with the teacher's frozen statistics, [T, E, 25, 8] and
  [T, E, G] (every variant sees the same inputs, so options of the observation normaliser such
  as ``empty_inputs`` are not screened here);
- actor targets: the teacher's mean action [T, E, 25] on the actuator cells;
- critic targets: the discounted reward-to-go with the factor gamma x lambda of the profile
  (0.99 x 0.95 at ``cpu``: a horizon of about 17 steps), cut at episode ends, over ``--horizon``
  further steps (their weight beyond is below 1e-3), standardised: [T, E].

Every variant (``base``: the profile as it is; else comma-separated overrides as for ``train
--set``, e.g. ``model.pos_std=1.0,model.embed_bias=default``) is built from each of the
``--init-seeds`` (default: ``--seed``, which also seeds the rollout's noise), so variants share
their initial weights where their options allow, and the spread over init seeds is the yardstick
for a difference between variants; each is fitted with the profile's optimiser settings (Adam, lr,
eps, gradient-norm clip, minibatch size, precision) on the envs of all but the last ``--holdout``
copies of each body, for ``--steps`` steps: actor loss the mean squared error of the mean action
over actuator cells, critic loss that of the value. Every ``--eval-every`` steps it reports the
held-out R^2 of both (1 - SSE / SST over the held-out copies' samples). It says how fast an
architecture can represent a good controller's cell-specific actions and its returns from the same
states; it does not say how fast PPO learns with it, which only a run can.

Prints one line per variant and evaluation, then, as its last line, one JSON object.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

FIT_SEED = 0


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--policy", required=True, help="the teacher: an exported policy file (results/policies/...)")
    parser.add_argument("--method", required=True, help="the model whose variants are fitted")
    parser.add_argument("--variants", nargs="+", default=["base"],
                        help="'base' or comma-separated overrides (model.pos_std=1.0,...); default: base")
    parser.add_argument("--profile", default="cpu", help="optimiser settings and precision (default cpu)")
    parser.add_argument("--steps", type=int, default=480, help="gradient steps per variant (default 480)")
    parser.add_argument("--eval-every", type=int, default=80, help="held-out evaluation every N steps (default 80)")
    parser.add_argument("--copies", type=int, default=8, help="envs per body in the teacher's rollout (default 8)")
    parser.add_argument("--holdout", type=int, default=2, help="copies per body held out (default 2)")
    parser.add_argument("--rollout-steps", type=int, default=128, help="steps whose samples are fitted (default 128)")
    parser.add_argument("--horizon", type=int, default=128,
                        help="further steps played for the critic targets (default 128)")
    parser.add_argument("--seed", type=int, default=FIT_SEED, help="rollout noise seed (default 0)")
    parser.add_argument("--init-seeds", type=int, nargs="+", default=None,
                        help="model init and minibatch seeds, each variant fitted once per seed (default: --seed)")
    parser.add_argument("--threads", type=int, default=None, help="torch and simulator threads (default HMLIB_THREADS)")


@dataclass
class FitData:
    """The teacher's rollout, flattened over (step, env): inputs nodes [N, 25, 8], globals [N, G];
    actor targets [N, 25]; critic targets [N] (standardised); body [N] (index into the teacher's
    bodies); held_out [N] bool."""
    nodes: Any
    globals: Any
    actions: Any
    returns: Any
    body: Any
    held_out: np.ndarray


def discounted_to_go(rewards: np.ndarray, dones: np.ndarray, factor: float) -> np.ndarray:
    """[S, E] sum over k of factor^k r[t + k], cut after a step whose ``dones`` is set (that
    step's reward counted), 0 beyond the last step: :func:`hmlib.ppo.compute_gae`'s advantages
    with zero values and gamma = ``factor``, lambda = 1."""
    import torch

    from hmlib.ppo import compute_gae

    r = torch.as_tensor(rewards, dtype=torch.float64)
    zeros = torch.zeros_like(r)
    adv, _ = compute_gae(r, zeros, torch.as_tensor(dones, dtype=torch.float64), zeros[0], factor, 1.0)
    return adv.numpy()


def held_out_envs(body_index: np.ndarray, holdout: int) -> np.ndarray:
    """[E] bool: the last ``holdout`` envs of each body (in env order)."""
    body_index = np.asarray(body_index)
    out = np.zeros(len(body_index), dtype=bool)
    for b in np.unique(body_index):
        envs = np.flatnonzero(body_index == b)
        if holdout >= len(envs):
            raise ValueError(f"holdout {holdout} leaves no training copy of body {b} ({len(envs)} copies)")
        out[envs[len(envs) - holdout:]] = True
    return out


def teacher_data(teacher: Any, copies: int, holdout: int, steps: int, horizon: int, factor: float,
                 seed: int, threads: int | None = None) -> FitData:
    """Roll out ``teacher`` (a :class:`hmlib.policies.Policy`) on its training bodies, ``copies``
    envs each, for ``steps + horizon`` steps, and make the data set (see the module docstring)."""
    import torch

    from hmlib.policies import EVAL_SEED
    from hmlib.ppo import cell_masks, sampled_action
    from hmlib.sim import VecEnv

    bodies = teacher.bodies("train")
    norm = teacher.normalizer(bodies, threads=threads)
    env = VecEnv(teacher.task, bodies, copies=copies, seed=EVAL_SEED + seed, threads=threads)
    try:
        body_index = np.asarray(env.body_index, dtype=np.int64)
        mask = cell_masks(bodies)[body_index]
        graph = teacher.model.graphs(bodies)[torch.as_tensor(body_index)]
        gen = torch.Generator().manual_seed(int(seed))
        obs = env.reset(seed=EVAL_SEED + int(seed))
        nodes, globs, targets = [], [], []
        rewards = np.zeros((steps + horizon, env.num_envs))
        dones = np.zeros((steps + horizon, env.num_envs))
        with torch.no_grad():
            for t in range(steps + horizon):
                n, g = norm.normalize(obs.nodes, obs.globals, mask, body_index, com=obs.com)
                if t < steps:
                    nodes.append(n)
                    globs.append(g)
                    targets.append(teacher.model.mean_action(n, g, graph).float())
                action = sampled_action(teacher.model, n, g, graph, gen)
                obs, reward, terminated, truncated, _ = env.step(action.numpy().astype(np.float64))
                rewards[t] = np.asarray(reward)
                dones[t] = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
    finally:
        env.close()
    to_go = discounted_to_go(rewards, dones, factor)[:steps]                       # [T, E]
    held = np.broadcast_to(held_out_envs(body_index, holdout), to_go.shape).reshape(-1)
    flat = to_go.reshape(-1)
    y = (flat - flat[~held].mean()) / max(float(flat[~held].std()), 1e-8)
    return FitData(torch.stack(nodes).reshape(-1, *nodes[0].shape[1:]),           # [T*E, 25, 8]
                   torch.stack(globs).reshape(-1, globs[0].shape[-1]),             # [T*E, G]
                   torch.stack(targets).reshape(-1, targets[0].shape[-1]),         # [T*E, 25]
                   torch.as_tensor(y, dtype=torch.float32),
                   torch.as_tensor(np.tile(body_index, steps)), held.copy())


def r_squared(pred: Any, target: Any, weight: Any | None = None) -> float:
    """1 - SSE / SST of ``pred`` against ``target`` (same shape), over the entries where
    ``weight`` (same shape, 0/1) is 1, or all."""
    import torch

    w = torch.ones_like(target) if weight is None else weight
    mean = float((w * target).sum()) / float(w.sum())
    sst = float((w * (target - mean) ** 2).sum())
    return float("nan") if sst == 0 else 1.0 - float((w * (pred - target) ** 2).sum()) / sst


def fit_variant(method: str, global_dim: int, bodies: Sequence[np.ndarray], data: FitData, prof: Any,
                steps: int, eval_every: int, seed: int) -> dict[str, list[float]]:
    """Fit a fresh ``method`` model built with ``prof.model_overrides`` to ``data`` with
    ``prof.ppo``'s optimiser settings; returns {"step", "actor_r2", "critic_r2", "seconds"} lists,
    one entry per held-out evaluation (step 0 included)."""
    import torch
    from torch import nn

    from hmlib.models import build
    from hmlib.precision import resolve

    torch.manual_seed(int(seed))
    model = build(method, global_dim, **prof.model_overrides)
    model.set_precision(resolve(prof.ppo.precision, "cpu"))
    graph_all = model.graphs(list(bodies))
    opt = torch.optim.Adam(model.parameters(), lr=prof.ppo.lr, eps=prof.ppo.adam_eps)
    gen = torch.Generator().manual_seed(int(seed))
    train_idx = torch.as_tensor(np.flatnonzero(~data.held_out))
    test_idx = torch.as_tensor(np.flatnonzero(data.held_out))
    mb = min(int(prof.ppo.minibatch_size), len(train_idx))
    out: dict[str, list[float]] = {"step": [], "actor_r2": [], "critic_r2": [], "seconds": []}
    t0 = time.perf_counter()

    def evaluate(step: int) -> None:
        model.eval()
        mus, vals = [], []
        with torch.no_grad():
            for chunk in test_idx.split(1024):
                g = graph_all[data.body[chunk]]
                mus.append(model.mean_action(data.nodes[chunk], data.globals[chunk], g))
                vals.append(model.value(data.nodes[chunk], data.globals[chunk], g))
        act_mask = graph_all[data.body[test_idx]].act_mask.float()
        out["step"].append(step)
        out["actor_r2"].append(r_squared(torch.cat(mus), data.actions[test_idx], act_mask))
        out["critic_r2"].append(r_squared(torch.cat(vals), data.returns[test_idx]))
        out["seconds"].append(round(time.perf_counter() - t0, 1))
        model.train()

    evaluate(0)
    perm, pos = torch.randperm(len(train_idx), generator=gen), 0
    for step in range(1, steps + 1):
        if pos + mb > len(perm):
            perm, pos = torch.randperm(len(train_idx), generator=gen), 0
        idx = train_idx[perm[pos:pos + mb]]
        pos += mb
        g = graph_all[data.body[idx]]
        act_mask = g.act_mask.float()
        mu = model.mean_action(data.nodes[idx], data.globals[idx], g)
        actor_loss = (((mu - data.actions[idx]) ** 2) * act_mask).sum() / act_mask.sum()
        critic_loss = ((model.value(data.nodes[idx], data.globals[idx], g) - data.returns[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        (actor_loss + critic_loss).backward()
        nn.utils.clip_grad_norm_(model.parameters(), prof.ppo.max_grad_norm)
        opt.step()
        if step % eval_every == 0 or step == steps:
            evaluate(step)
    return out


def variant_overrides(spec: str) -> list[str]:
    """``"base"`` -> []; ``"a=1,b=2"`` -> ["a=1", "b=2"]."""
    spec = spec.strip()
    return [] if spec == "base" else [s.strip() for s in spec.split(",") if s.strip()]


def run(args: argparse.Namespace) -> int:
    import sys

    from hmlib import policies
    from hmlib.experiments.common import run_profile, setup_threads

    try:
        for name, v in (("steps", args.steps), ("eval-every", args.eval_every), ("copies", args.copies),
                        ("rollout-steps", args.rollout_steps), ("holdout", args.holdout)):
            if v < 1:
                raise ValueError(f"--{name} must be >= 1, got {v}")
        if args.horizon < 0:
            raise ValueError(f"--horizon must be >= 0, got {args.horizon}")
        teacher = policies.load(args.policy)
        profiles = {spec: run_profile(teacher.task, args.method, 0, args.profile, variant_overrides(spec))
                    for spec in args.variants}
        base = run_profile(teacher.task, args.method, 0, args.profile)
        from hmlib.models import build

        for prof in profiles.values():                              # an unknown model option fails here
            build(args.method, teacher.global_dim, **prof.model_overrides)
        threads = setup_threads(args.threads, base)
        teacher.set_precision("auto")
        factor = base.ppo.gamma * base.ppo.gae_lambda
        t0 = time.perf_counter()
        data = teacher_data(teacher, args.copies, args.holdout, args.rollout_steps, args.horizon, factor,
                            args.seed, threads)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    rollout_s = time.perf_counter() - t0
    print(f"teacher {teacher}: {len(data.held_out)} samples ({int(data.held_out.sum())} held out), "
          f"rollout {rollout_s:.0f} s")
    result: dict[str, Any] = {}
    for spec, prof in profiles.items():
        for init in args.init_seeds if args.init_seeds is not None else [args.seed]:
            curve = fit_variant(args.method, teacher.global_dim, teacher.bodies("train"), data, prof,
                                args.steps, args.eval_every, init)
            for i, step in enumerate(curve["step"]):
                print(f"{prof.name} init seed {init}: step {step:4d}  actor R^2 {curve['actor_r2'][i]:+.3f}  "
                      f"critic R^2 {curve['critic_r2'][i]:+.3f}  ({curve['seconds'][i]:.0f} s)", flush=True)
            result.setdefault(prof.name, {})[f"seed{init}"] = {k: [round(float(x), 4) for x in v]
                                                               for k, v in curve.items()}
    print(json.dumps({"bench": "fit", "policy": str(args.policy), "teacher": f"{teacher.task} {teacher.method} "
                      f"seed {teacher.seed} iteration {teacher.iteration}", "method": args.method,
                      "profile": args.profile, "samples": int(len(data.held_out)),
                      "held_out": int(data.held_out.sum()), "factor": factor, "steps": args.steps,
                      "threads": threads, "rollout_s": round(rollout_s, 1), "variants": result}))
    return 0
