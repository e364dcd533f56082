"""The attention analysis (the paper's Fig. 5): a deterministic rollout of a trained policy on one
body, with every layer's attention and its stable rank at every step."""
from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any

import numpy as np

import hmlib
from hmlib.attention_results import stable_rank
from hmlib.device import sim_arch
from hmlib.experiments.common import (build_model, close_envs, make_vecenv, model_with, open_trained, robot_bodies,
                                      seed_everything, unseen_seeds)
from hmlib.policies import EVAL_SEED
from hmlib.storage import (ATTENTION_COLUMNS, atomic_write_bytes, policy_path, read_rows, result_path, results_lock,
                           rewrite_rows)

#: where the analysed weights come from: the committed policy file of the finished training (every
#: clone has it), or one of the training checkpoints (this work tree's ``checkpoints/``)
ATTENTION_SOURCES: tuple[str, ...] = ("policy", "latest", "best")
#: steps at the start of the rollout left out when picking the peak and the valley (the robot
#: settles from its initial pose there; a transient, not the behaviour the figure is about)
START_UP_STEPS = 25


def attention(task: str = "Pusher-v0", method: str = "hm-d", seed: int = 0, profile: str = "cpu",
              results_dir: str | Path = "results", checkpoint_dir: str | Path = "checkpoints", body: int = 0,
              split: str = "train", layer: int = -1, net: str = "actor", source: str = "policy",
              max_steps: int | None = None, threads: int | None = None, device: str = "cpu",
              iterations: int | None = None, robots: str | None = None, overrides: Any = None,
              precision: str = "auto", start_up: int = START_UP_STEPS) -> Path:
    """Deterministic rollout of a trained policy on one body with per-step attention; returns the CSV.

    ``source``: "policy" (default: the committed policy file of the finished training, bf16 weights
    as stored; ``net="critic"`` needs a file with the critic) or a training checkpoint ("latest" |
    "best"). CSV rows (:data:`hmlib.storage.ATTENTION_COLUMNS`): one per step and layer, every layer.
    NPZ alongside: ``attention`` [T, 25, 25] of ``layer`` (heads averaged, edge types summed),
    ``stable_rank`` [T] of ``layer``, ``stable_rank_layers`` [T, L] (every layer), ``reward`` [T],
    ``body`` [5, 5], ``robot_pos`` [T, 2, n] (robot point positions at the state each step's
    attention was computed on), ``package_pos`` [T, 2, m] (tasks with a package), ``peak_step``,
    ``valley_step`` (argmax / argmin of ``layer``'s stable rank from step ``start_up`` on), ``start_up``,
    ``layer``, ``n_layers``, ``net``, ``split``, ``body_index``, ``profile``, ``robots``,
    ``train_iteration`` (how far the run had trained when analysed; also in every CSV row),
    ``checkpoint_iteration`` (the iteration of the weights analysed), ``source``. ``robots``,
    ``overrides``, ``iterations``: those of the training run (see :func:`hmlib.experiments.train`).
    The CSV keeps the rows of other (profile, robots); the NPZ is the latest analysis's (it names its
    profile and robots). With per-body statistics (node_stats="body"), a training body uses its own;
    an unseen body's are gathered from a rollout of the frozen policy
    (:func:`hmlib.ppo.gather_obs_stats`). ``precision``: what the model computes in ("auto": the
    best of this machine, :func:`hmlib.precision.for_use`)."""
    import torch

    from hmlib.ppo import _to_device, cell_masks, deterministic_action, gather_obs_stats
    from hmlib.precision import check as check_precision
    from hmlib.precision import for_use

    check_precision(precision)
    if split not in ("train", "unseen"):
        raise ValueError(f"split must be 'train' or 'unseen', got {split!r}")
    if net not in ("actor", "critic"):
        raise ValueError(f"net must be 'actor' or 'critic', got {net!r}")
    if source not in ATTENTION_SOURCES:
        raise ValueError(f"source must be one of {', '.join(ATTENTION_SOURCES)}, got {source!r}")
    if not isinstance(start_up, (int, np.integer)) or start_up < 0:
        raise ValueError(f"start_up must be an integer >= 0, got {start_up!r}")
    run = open_trained(task, method, seed, profile, checkpoint_dir=checkpoint_dir, overrides=overrides,
                       iterations=iterations, robots=robots, threads=threads, device=device)
    prof, robots = run.prof, run.robots
    n_bodies = prof.n_train_bodies if split == "train" else prof.n_unseen_bodies
    if not 0 <= body < n_bodies:
        raise ValueError(f"body must be in 0..{n_bodies - 1} for split {split!r}, got {body}")
    weights, norm_state, trained_precision, weights_iteration = _trained_weights(run, source, results_dir, net)
    the_body = robot_bodies(task, split, n_bodies, robots)[body]
    seed_everything(seed)
    env = make_vecenv(task, [the_body], 1, EVAL_SEED, run.threads, sim_arch(device))
    model, obs_norm = model_with(weights, norm_state, method, env.global_dim, prof, device)
    model.set_precision(for_use(precision, device, trained_precision))
    model.eval()
    body_ix = None
    if obs_norm.node_stats == "body":
        if split == "train":
            body_ix = np.array([body])
        else:
            obs_norm = obs_norm.for_new_bodies(1)
            body_ix = np.array([0])
            gather_obs_stats(env, model, obs_norm, [the_body], prof.ppo.n_steps, unseen_seeds(seed)[1], device)
    graph = _to_device(model.graphs([the_body]), torch.device(device))[torch.zeros(1, dtype=torch.long, device=device)]
    mask = cell_masks([the_body])
    limit = int(env.max_episode_steps)
    steps = limit if max_steps is None else min(int(max_steps), limit)
    if prof.eval_max_steps is not None and max_steps is None:
        steps = min(steps, prof.eval_max_steps)
    obs = env.reset(seed=EVAL_SEED)
    mats, ranks, rewards, positions, package = [], [], [], [], []
    has_package = task in ("Pusher-v0", "Carrier-v0", "Catcher-v0")
    n_layers = 0
    layer_idx = layer
    with torch.no_grad():
        for _t in range(steps):
            n, g = obs_norm.normalize(obs.nodes, obs.globals, mask, body_ix, com=obs.com)
            n, g = n.to(device), g.to(device)
            maps = model.attention(n, g, graph, net=net)    # per layer [1, heads, 25, 25]
            n_layers = len(maps)
            if not -n_layers <= layer < n_layers:
                raise ValueError(f"layer must be in {-n_layers}..{n_layers - 1} ({method} has {n_layers}), got {layer}")
            layer_idx = layer % n_layers
            per_layer = [_heads_averaged(m) for m in maps]  # [25, 25] each
            mats.append(per_layer[layer_idx])
            ranks.append([float(stable_rank(a)) for a in per_layer])
            positions.append(_robot_positions(env, obs))
            if has_package:
                package.append(np.asarray(env.object_positions("package", 0), dtype=np.float64))
            action = deterministic_action(model, n, g, graph)
            obs, reward, terminated, truncated, _ = env.step(action.cpu().numpy().astype(np.float64))
            rewards.append(float(np.asarray(reward)[0]))
            if bool(np.asarray(terminated)[0] or np.asarray(truncated)[0]):
                break
    close_envs(env)
    train_iteration = run.trained_iteration(weights_iteration)
    sr_layers = np.asarray(ranks)                       # [T, L]
    sr = sr_layers[:, layer_idx]                        # [T]
    peak, valley = peak_and_valley(sr, start_up)
    rows = [dict(task=task, method=method, seed=seed, profile=prof.name, robots=robots,
                 train_iteration=train_iteration, body=body, step=t, layer=k, stable_rank=repr(float(sr_layers[t, k])),
                 reward=repr(rewards[t]), version=hmlib.__version__)
            for t in range(len(sr)) for k in range(n_layers)]
    csv_path = result_path(results_dir, "attention", task, method, seed)
    with results_lock(csv_path):
        others = [r for r in read_rows(csv_path) if r["profile"] != prof.name or r["robots"] != robots]
        rewrite_rows(csv_path, others + rows, ATTENTION_COLUMNS)
    extra = {"package_pos": np.stack(package)} if package else {}
    buf = io.BytesIO()
    np.savez_compressed(buf, attention=np.stack(mats).astype(np.float32), stable_rank=sr,
                        stable_rank_layers=sr_layers, reward=np.asarray(rewards),
                        body=np.asarray(the_body, dtype=np.int64), robot_pos=np.stack(positions), peak_step=peak,
                        valley_step=valley, start_up=int(start_up), layer=layer_idx, n_layers=n_layers, net=net,
                        split=split, body_index=body, profile=prof.name, robots=robots,
                        train_iteration=train_iteration, checkpoint_iteration=weights_iteration, source=source,
                        **extra)
    atomic_write_bytes(result_path(results_dir, "attention", task, method, seed, "npz"), buf.getvalue())
    print(f"attention {task} {method} seed{seed} (trained to iteration {train_iteration}; {source}: iteration "
          f"{weights_iteration}): {len(sr)} steps, {n_layers} layers ({net}); layer {layer_idx} stable rank "
          f"peak {sr[peak]:.3f} at step {peak}, valley {sr[valley]:.3f} at step {valley} (from step {start_up})")
    return csv_path


def peak_and_valley(sr: np.ndarray, start_up: int = START_UP_STEPS) -> tuple[int, int]:
    """(argmax, argmin) of the stable rank sr [T] from step ``start_up`` on (all steps when the
    rollout is not longer than that)."""
    sr = np.asarray(sr, dtype=np.float64)
    first = int(start_up) if len(sr) > int(start_up) else 0
    return first + int(sr[first:].argmax()), first + int(sr[first:].argmin())


def _heads_averaged(a: Any) -> np.ndarray:
    """[1, heads, 25, 25] or [1, 25, 25] attention of env 0 -> [25, 25] float64, heads averaged."""
    a = a[0].double().cpu()
    return (a.mean(dim=0) if a.dim() == 3 else a).numpy()


def _trained_weights(run: Any, source: str, results_dir: str | Path,
                     net: str) -> tuple[dict[str, Any], dict[str, Any], str, int]:
    """(model state dict, observation statistics, trained precision, iteration) of the analysed
    weights: the committed policy file (``source`` "policy") or a training checkpoint."""
    if source != "policy":
        ck, _ = run.checkpoint(source, "attention")
        return ck["trainer"]["model"], ck["trainer"]["obs_norm"], str(ck.get("precision", "fp32")), int(ck["iteration"])
    from hmlib.policies import model_state, read

    file = policy_path(results_dir, run.prof.name, run.task, run.method, run.seed, False, robots=run.robots)
    if not file.is_file():
        raise ValueError(f"attention needs a trained run: there is no policy file {file} (run `{run.train_command()}`, "
                         f"or pass --source latest|best to analyse a training checkpoint)")
    data = read(file, method=run.method, task=run.task)
    if data["phase"] != "train":
        raise ValueError(f"{file} holds a {data['phase']} policy, not a training's")
    trained = str(data.get("precision", "fp32"))
    dataclasses.replace(run.identity, precision=trained).check(dict(data["identity"],
                                                                    bodies=data["train_bodies"].long()), file)
    if "critic" not in data and net == "critic":
        raise ValueError(f"{file} (policy format {data['format']}) holds the actor only: analyse the critic from a "
                         f"training checkpoint (--source latest|best)")
    # an actor-only file: the critic keeps its initial weights, which the actor's attention never reads
    initial = {} if "critic" in data else build_model(run.method, int(data["global_dim"]),
                                                      run.prof.model_overrides).state_dict()
    weights = model_state(data, initial)
    return weights, data["obs_norm"], trained, int(data["iteration"])


def _robot_positions(env: Any, obs: Any) -> np.ndarray:
    """[2, n] robot point positions of env 0 (from the env when it exposes them)."""
    for name in ("robot_positions", "object_positions"):
        fn = getattr(env, name, None)
        if callable(fn):
            try:
                pos = fn(0) if name == "robot_positions" else fn("robot", 0)
                return np.asarray(pos, dtype=np.float64).reshape(2, -1)
            except TypeError:
                continue
    nodes = np.asarray(obs.nodes[0], dtype=np.float64)  # [25, 8]: x of 4 corners, then y
    return np.stack([nodes[:, :4].reshape(-1), nodes[:, 4:].reshape(-1)])
