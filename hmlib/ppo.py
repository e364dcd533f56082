"""Synchronous multi-morphology PPO (CleanRL style: every step of the algorithm is visible here).

One batched VecEnv holds every training body (``n_bodies * n_envs`` envs, env ``e`` runs body
``env.body_index[e]``). An iteration collects ``n_steps`` transitions from every env with the
current policy, computes GAE advantages (time-limit truncations bootstrap from ``V(final_obs)``),
then runs ``n_epochs`` passes of clipped-PPO minibatch updates over the pooled batch, minibatches
drawn from one permutation of all samples, so they mix bodies.

Normalisers:
- :class:`ObsNormalizer`: running mean/std per feature KIND: the 8 node features are shared by
  every cell of every body (only non-empty cells are counted and normalised; empty cells stay 0;
  ``empty_inputs="paper"``: empty cells carry minus the robot's COM, counted and normalised like
  the others, as in the paper's code); each global feature has its own. Clipped to +-10. Frozen
  (not updated) for evaluation and during transfer/fine-tuning. ``node_stats="cell"``: per (cell
  slot, feature), shared by bodies; ``node_stats="body"``: per body and (cell slot, feature),
  globals per body (the original's one VecNormalize per robot); an unseen body's statistics then
  come from :func:`gather_obs_stats`, a rollout of the frozen policy (no update), and keep updating
  while fine-tuning on it.
- :class:`RewardScaler`: per body, rewards are divided by the running std of the discounted return
  of that body's envs (SB3 VecNormalize rule, pooled over the body's copies), clipped to +-10.

Nothing here knows how the simulator or the model are built: the trainer takes a VecEnv-like
object (``hmlib.sim.VecEnv`` contract) and an ``ActorCritic`` (``hmlib.models`` contract).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import torch
from torch import nn

from hmlib.config import EMPTY_INPUTS, PPOConfig
from hmlib.precision import resolve as resolve_precision
from hmlib.precision import warn_if_emulated

N_CELLS = 25
NODE_DIM = 8


def set_threads(n: int) -> None:
    """Torch intra-op threads of this process (the runs always call this; see HMLIB_THREADS)."""
    n = max(1, int(n))
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


# ----------------------------------------------------------------------------- normalisers


class RunningMeanStd:
    """Running mean and (population) variance of ``shape``-sized samples, float64.

    Batched parallel update (Chan et al.), as SB3's ``RunningMeanStd``: ``count`` starts at
    ``epsilon`` so the first update is well defined.
    """

    def __init__(self, shape: tuple[int, ...] | int, epsilon: float = 1e-4) -> None:
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = float(epsilon)

    def update(self, x: np.ndarray) -> None:
        """Add a batch ``x``: [N, *shape] (N = 0 is a no-op)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[0] == 0:
            return
        self.update_from_moments(x.mean(axis=0), x.var(axis=0), x.shape[0])

    def update_from_moments(self, batch_mean: np.ndarray, batch_var: np.ndarray, batch_count: int) -> None:
        delta = batch_mean - self.mean
        tot = self.count + batch_count
        new_mean = self.mean + delta * batch_count / tot
        m2 = self.var * self.count + batch_var * batch_count + delta ** 2 * self.count * batch_count / tot
        self.mean = np.array(new_mean, dtype=np.float64)
        self.var = np.array(m2 / tot, dtype=np.float64)
        self.count = float(tot)

    def state_dict(self) -> dict[str, Any]:
        return {"mean": torch.from_numpy(self.mean.copy()), "var": torch.from_numpy(self.var.copy()),
                "count": float(self.count)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.mean = state["mean"].numpy().astype(np.float64).copy()
        self.var = state["var"].numpy().astype(np.float64).copy()
        self.count = float(state["count"])


class ObsNormalizer:
    """Observation normaliser, per feature kind shared across bodies (default) or finer.

    ``nodes``: one RunningMeanStd over the 8 node features, fed with every non-empty cell of every
    env; ``globals``: one over the G global features. ``node_stats="cell"`` normalises nodes with
    one RunningMeanStd per cell slot instead ([25, 8] moments); ``node_stats="body"`` with one
    RunningMeanStd([25, 8]) and one RunningMeanStd([G]) per body (``n_bodies`` of them; ``update``
    and ``normalize`` then need ``body_index`` [E], the body of each env). ``normalize`` returns
    float32 tensors, clipped to +-clip, with empty cells set to exactly 0.

    ``empty_inputs`` (``PPOConfig.empty_inputs``, kept in the state so that checkpoints and policy
    files carry it): "zero" as above; "paper": the node inputs are first made the paper's code's
    (:meth:`inputs`: an empty cell's 8 features are minus the robot's COM, ``com`` [E, 2], which
    ``update`` and ``normalize`` then need), and every cell, empty or not, is counted and normalised.
    """

    def __init__(self, global_dim: int, clip: float = 10.0, eps: float = 1e-8, enabled: bool = True,
                 node_stats: str = "kind", n_bodies: int | None = None, empty_inputs: str = "zero") -> None:
        if node_stats not in ("kind", "cell", "body"):
            raise ValueError(f"node_stats must be 'kind', 'cell' or 'body', got {node_stats!r}")
        if node_stats == "body" and (n_bodies is None or int(n_bodies) < 1):
            raise ValueError(f"node_stats='body' needs n_bodies >= 1, got {n_bodies!r}")
        self.node_stats = node_stats
        self.empty_inputs = _check_empty_inputs(empty_inputs)
        self.nodes = RunningMeanStd(NODE_DIM)
        self.cells = [RunningMeanStd(NODE_DIM) for _ in range(N_CELLS)] if node_stats == "cell" else []
        self.globals = RunningMeanStd(global_dim)
        self.global_dim = int(global_dim)
        self.clip, self.eps, self.enabled = float(clip), float(eps), bool(enabled)
        self._make_body_stats(int(n_bodies) if node_stats == "body" else 0)

    # -- per-body statistics (node_stats="body") -----------------------------------------------
    def _make_body_stats(self, n_bodies: int) -> None:
        self.body_nodes = [RunningMeanStd((N_CELLS, NODE_DIM)) for _ in range(n_bodies)]  # [25, 8] each
        self.body_globals = [RunningMeanStd(self.global_dim) for _ in range(n_bodies)]

    @property
    def n_bodies(self) -> int:
        """Bodies with their own statistics (0 unless node_stats="body")."""
        return len(self.body_nodes)

    def for_new_bodies(self, n_bodies: int) -> "ObsNormalizer":
        """A copy for another set of bodies: per-body statistics (node_stats "body") fresh for
        ``n_bodies`` bodies, to be filled by :func:`gather_obs_stats`; everything else copied."""
        other = ObsNormalizer(self.global_dim, self.clip, self.eps, self.enabled, node_stats=self.node_stats,
                              n_bodies=n_bodies if self.node_stats == "body" else None,
                              empty_inputs=self.empty_inputs)
        state = self.state_dict()
        state["body_nodes"], state["body_globals"] = other.state_dict()["body_nodes"], other.state_dict()["body_globals"]
        other.load_state_dict(state)
        return other

    def _bodies(self, body_index: np.ndarray | None, n_envs: int) -> np.ndarray:
        if body_index is None:
            raise ValueError("node_stats='body' needs body_index (the body of each env)")
        bi = np.asarray(body_index, dtype=np.int64).reshape(-1)
        if bi.shape[0] != n_envs or (bi.size and (bi.min() < 0 or bi.max() >= self.n_bodies)):
            raise ValueError(f"body_index must hold {n_envs} indices in 0..{self.n_bodies - 1}, got {bi.tolist()[:8]}")
        return bi

    def inputs(self, nodes: np.ndarray, cell_mask: np.ndarray, com: np.ndarray | None = None) -> np.ndarray:
        """The raw node inputs [E, 25, 8] of the policy, before normalisation: ``nodes`` (the env's
        ``Obs.nodes``: corners relative to the COM, 0 for empty cells) itself with
        ``empty_inputs="zero"``; with "paper" a copy whose empty cells (``cell_mask`` [E, 25] False)
        hold the paper's code's ``0 - COM``: ``-com[:, 0]`` four times, then ``-com[:, 1]`` four
        times, ``com`` [E, 2] the robot's absolute COM (``Obs.com``)."""
        if self.empty_inputs == "zero":
            return nodes
        nodes = np.asarray(nodes)
        if com is None:
            raise ValueError("empty_inputs='paper' needs the robots' COM (com [E, 2], the env's Obs.com)")
        com = np.asarray(com, dtype=np.float64)
        if com.shape != (nodes.shape[0], 2):
            raise ValueError(f"com must have shape ({nodes.shape[0]}, 2), got {com.shape}")
        empty = np.repeat(-com, NODE_DIM // 2, axis=1)                  # [E, 8]: -x x4, -y x4
        return np.where(np.asarray(cell_mask, dtype=bool)[..., None], nodes, empty[:, None, :])

    def update(self, nodes: np.ndarray, globals_: np.ndarray, cell_mask: np.ndarray,
               body_index: np.ndarray | None = None, com: np.ndarray | None = None) -> None:
        """nodes: [E, 25, 8]; globals_: [E, G]; cell_mask: [E, 25] bool (non-empty cells);
        body_index: [E] body of each env (needed by node_stats="body", ignored otherwise);
        com: [E, 2] the robots' COM (needed by empty_inputs="paper", ignored otherwise)."""
        if not self.enabled:
            return
        nodes = self.inputs(np.asarray(nodes), cell_mask, com)
        if self.node_stats == "body":  # only the per-body statistics (the shared ones are not used)
            bi = self._bodies(body_index, nodes.shape[0])
            for b in np.unique(bi):  # "zero": a body's empty cells are always 0, their moments stay unused
                self.body_nodes[b].update(nodes[bi == b])
                self.body_globals[b].update(np.asarray(globals_)[bi == b])
            return
        mask = np.asarray(cell_mask, dtype=bool)
        if self.empty_inputs == "paper":  # every cell counts
            mask = np.ones_like(mask)
        self.nodes.update(nodes[mask])  # [M, 8]
        for c, rms in enumerate(self.cells):
            rms.update(nodes[mask[:, c], c])
        self.globals.update(np.asarray(globals_))

    def _node_moments(self) -> tuple[np.ndarray, np.ndarray]:
        if self.node_stats == "cell":  # [25, 8]
            return np.stack([r.mean for r in self.cells]), np.stack([r.var for r in self.cells])
        return self.nodes.mean, self.nodes.var

    def _moments(self, n_envs: int, body_index: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(node mean, node var, global mean, global var), broadcastable to [E, 25, 8] / [E, G]."""
        if self.node_stats == "body":
            bi = self._bodies(body_index, n_envs)
            nm = np.stack([r.mean for r in self.body_nodes])[bi]   # [E, 25, 8]
            nv = np.stack([r.var for r in self.body_nodes])[bi]
            gm = np.stack([r.mean for r in self.body_globals])[bi]  # [E, G]
            gv = np.stack([r.var for r in self.body_globals])[bi]
            return nm, nv, gm, gv
        nm, nv = self._node_moments()
        return nm, nv, self.globals.mean, self.globals.var

    def normalize(self, nodes: np.ndarray, globals_: np.ndarray, cell_mask: np.ndarray,
                  body_index: np.ndarray | None = None,
                  com: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised (nodes [E, 25, 8] float32, globals [E, G] float32); ``body_index`` [E] and
        ``com`` [E, 2] as in :meth:`update` (empty cells 0 with empty_inputs="zero", normalised
        ``-COM`` with "paper")."""
        nodes = self.inputs(np.asarray(nodes, dtype=np.float64), cell_mask, com)
        globals_ = np.asarray(globals_, dtype=np.float64)
        if self.enabled:
            mean, var, gmean, gvar = self._moments(nodes.shape[0], body_index)
            n = np.clip((nodes - mean) / np.sqrt(var + self.eps), -self.clip, self.clip)
            g = np.clip((globals_ - gmean) / np.sqrt(gvar + self.eps), -self.clip, self.clip)
        else:
            n, g = nodes, globals_
        if self.empty_inputs == "zero":
            n = n * np.asarray(cell_mask, dtype=np.float64)[..., None]
        return torch.from_numpy(n.astype(np.float32)), torch.from_numpy(g.astype(np.float32))

    def state_dict(self) -> dict[str, Any]:
        return {"nodes": self.nodes.state_dict(), "globals": self.globals.state_dict(),
                "cells": [r.state_dict() for r in self.cells], "node_stats": self.node_stats,
                "body_nodes": [r.state_dict() for r in self.body_nodes],
                "body_globals": [r.state_dict() for r in self.body_globals],
                "global_dim": self.global_dim, "clip": self.clip, "eps": self.eps, "enabled": self.enabled,
                "empty_inputs": self.empty_inputs}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["global_dim"]) != self.global_dim:
            raise ValueError(f"observation statistics are for {state['global_dim']} global features, "
                             f"this task has {self.global_dim}")
        self.node_stats = state.get("node_stats", "kind")
        self.empty_inputs = _check_empty_inputs(state.get("empty_inputs", "zero"))  # older states: "zero"
        self.cells = [RunningMeanStd(NODE_DIM) for _ in state.get("cells", [])]
        for r, st in zip(self.cells, state.get("cells", [])):
            r.load_state_dict(st)
        self._make_body_stats(len(state.get("body_nodes", [])))
        for r, st in zip(self.body_nodes, state.get("body_nodes", [])):
            r.load_state_dict(st)
        for r, st in zip(self.body_globals, state.get("body_globals", [])):
            r.load_state_dict(st)
        self.nodes.load_state_dict(state["nodes"])
        self.globals.load_state_dict(state["globals"])
        self.clip, self.eps, self.enabled = float(state["clip"]), float(state["eps"]), bool(state["enabled"])


def _check_empty_inputs(value: str) -> str:
    if value not in EMPTY_INPUTS:
        raise ValueError(f"empty_inputs must be one of {', '.join(EMPTY_INPUTS)}, got {value!r}")
    return value


class RewardScaler:
    """Per-body reward scaling by the running std of the discounted return (SB3 VecNormalize rule).

    ``returns[e] = returns[e] * gamma + r[e]``; body b's RunningMeanStd is updated with the returns
    of its envs; ``r / sqrt(var_b + eps)`` clipped to +-clip; ``returns[e] = 0`` where done.
    """

    def __init__(self, body_index: np.ndarray, n_bodies: int, gamma: float, clip: float = 10.0,
                 eps: float = 1e-8, enabled: bool = True) -> None:
        self.body_index = np.asarray(body_index, dtype=np.int64)       # [E]
        self.n_bodies = int(n_bodies)
        self.gamma, self.clip, self.eps, self.enabled = float(gamma), float(clip), float(eps), bool(enabled)
        self.rms = [RunningMeanStd(()) for _ in range(self.n_bodies)]
        self.returns = np.zeros(len(self.body_index), dtype=np.float64)  # [E]

    def reset_returns(self) -> None:
        self.returns[:] = 0.0

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        """reward, done: [E]; returns the scaled reward [E] float64 (updates the statistics)."""
        reward = np.asarray(reward, dtype=np.float64)
        if not self.enabled:
            return reward.copy()
        self.returns = self.returns * self.gamma + reward
        std = np.empty(self.n_bodies)
        for b in range(self.n_bodies):
            self.rms[b].update(self.returns[self.body_index == b])
            std[b] = np.sqrt(self.rms[b].var + self.eps)
        out = np.clip(reward / std[self.body_index], -self.clip, self.clip)
        self.returns[np.asarray(done, dtype=bool)] = 0.0
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"rms": [r.state_dict() for r in self.rms], "returns": torch.from_numpy(self.returns.copy())}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state["rms"]) != self.n_bodies:
            raise ValueError(f"reward statistics are for {len(state['rms'])} bodies, not {self.n_bodies}")
        for r, s in zip(self.rms, state["rms"]):
            r.load_state_dict(s)
        self.returns = state["returns"].numpy().astype(np.float64).copy()


# ----------------------------------------------------------------------------- GAE and losses


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_value: torch.Tensor,
                gamma: float, gae_lambda: float,
                truncation_values: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout.

    rewards, values, dones: [T, E]; ``dones[t]`` = the episode ended at step t (terminated OR
    truncated), ``values[t]`` = V(s_t); last_value: [E] = V(s_T) of the observation after the last
    step. truncation_values: [T, E], gamma-free V(final_obs) at steps ended by the time limit (and
    not terminated), 0 elsewhere: those steps get ``r + gamma * V(final_obs)`` (bootstrap), the
    chain is still cut there. Returns (advantages [T, E], returns = advantages + values [T, E]).
    """
    T = rewards.shape[0]
    r = rewards if truncation_values is None else rewards + gamma * truncation_values
    not_done = 1.0 - dones.to(values.dtype)
    adv = torch.zeros_like(values)
    last = torch.zeros_like(last_value)
    for t in reversed(range(T)):
        next_v = last_value if t == T - 1 else values[t + 1]
        delta = r[t] + gamma * next_v * not_done[t] - values[t]
        last = delta + gamma * gae_lambda * not_done[t] * last
        adv[t] = last
    return adv, adv + values


def normalize_advantages(adv: torch.Tensor, groups: torch.Tensor | None = None) -> torch.Tensor:
    """(adv - mean) / (std + 1e-8) over all of ``adv`` [N], or within each group when ``groups``
    [N] (int, e.g. the body of each sample) is given (sample std, as torch's ``std``)."""
    if groups is None:
        return (adv - adv.mean()) / (adv.std() + 1e-8)
    out = torch.empty_like(adv)
    for g in torch.unique(groups):
        sel = groups == g
        a = adv[sel]
        out[sel] = (a - a.mean()) / (a.std() + 1e-8)
    return out


def policy_loss(new_logprob: torch.Tensor, old_logprob: torch.Tensor, advantages: torch.Tensor,
                clip_coef: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clipped surrogate: mean(max(-A r, -A clip(r, 1-eps, 1+eps))), r = exp(new - old).

    All inputs [B]. Returns (loss, approx_kl ((r-1) - log r, mean), clip fraction)."""
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    pg1 = -advantages * ratio
    pg2 = -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    loss = torch.max(pg1, pg2).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return loss, approx_kl, clipfrac


def value_loss(new_value: torch.Tensor, old_value: torch.Tensor, returns: torch.Tensor,
               clip_coef: float, clipped: bool = True) -> torch.Tensor:
    """0.5 * mean(max((v - R)^2, (v_old + clip(v - v_old, -eps, eps) - R)^2)) (or the plain
    0.5 * mean((v - R)^2) when ``clipped`` is False). All inputs [B]."""
    unclipped = (new_value - returns) ** 2
    if not clipped:
        return 0.5 * unclipped.mean()
    v_clipped = old_value + torch.clamp(new_value - old_value, -clip_coef, clip_coef)
    return 0.5 * torch.max(unclipped, (v_clipped - returns) ** 2).mean()


# ----------------------------------------------------------------------------- rollout + update


class Rollout(NamedTuple):
    """One iteration's transitions, all [T, E, ...] (normalised inputs, scaled rewards)."""
    nodes: torch.Tensor        # [T, E, 25, 8] float32
    globals: torch.Tensor      # [T, E, G] float32
    actions: torch.Tensor      # [T, E, 25] float32
    logprobs: torch.Tensor     # [T, E]
    values: torch.Tensor       # [T, E]
    rewards: torch.Tensor      # [T, E] scaled
    dones: torch.Tensor        # [T, E] float32
    trunc_values: torch.Tensor  # [T, E] V(final_obs) where truncated, else 0
    last_value: torch.Tensor   # [E]
    raw_rewards: torch.Tensor  # [T, E] unscaled (for logs)


def _to_device(graph: Any, device: torch.device) -> Any:
    """Move a GraphBatch to ``device`` when it supports ``.to`` (CPU runs: no-op)."""
    if device.type != "cpu" and hasattr(graph, "to"):
        return graph.to(device)
    return graph


def cell_masks(bodies: Sequence[np.ndarray]) -> np.ndarray:
    """[NB, 25] bool: non-empty cells (row-major) of each 5x5 body."""
    return np.stack([np.asarray(b).reshape(-1) != 0 for b in bodies]).astype(bool)


@dataclass
class IterationStats:
    """What one PPO iteration reports (means over the update's minibatches)."""
    iteration: int
    env_steps: int
    pg_loss: float
    v_loss: float
    entropy: float
    approx_kl: float
    clipfrac: float
    explained_variance: float
    grad_norm: float
    rollout_s: float
    update_s: float
    mean_raw_reward: float
    episodes_done: int


def _as_tensors(obj: Any) -> Any:
    """numpy arrays -> torch tensors, through dicts and lists (plain values kept)."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, dict):
        return {k: _as_tensors(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_as_tensors(v) for v in obj]
    return obj


def _as_arrays(obj: Any) -> Any:
    """The inverse of :func:`_as_tensors`."""
    if isinstance(obj, torch.Tensor):
        return obj.numpy()
    if isinstance(obj, dict):
        return {k: _as_arrays(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_as_arrays(v) for v in obj]
    return obj


class PPOTrainer:
    """PPO on one VecEnv of many bodies with one ActorCritic.

    ``env`` follows the ``hmlib.sim.VecEnv`` contract (built over ``bodies`` with ``cfg.n_envs``
    copies each); ``model`` the ``ActorCritic`` contract; the trainer sets the model's precision to
    ``cfg.precision`` resolved (``self.precision``: the networks' compute dtype in rollouts,
    evaluations of this model and updates; everything else stays float32). ``obs_norm``: pass one to share/freeze
    statistics (transfer); ``freeze_obs=True`` never updates them. ``total_iterations`` is only used
    by ``cfg.anneal_lr``. Determinism: the trainer's own randomness (minibatch permutations) uses a
    torch.Generator seeded with ``seed``; action sampling uses the global torch RNG (seed it).
    """

    def __init__(self, env: Any, model: nn.Module, bodies: Sequence[np.ndarray], cfg: PPOConfig, seed: int = 0,
                 obs_norm: ObsNormalizer | None = None, freeze_obs: bool = False,
                 total_iterations: int | None = None, device: str | torch.device = "cpu") -> None:
        self.env, self.model, self.cfg = env, model, cfg
        self.bodies = [np.asarray(b) for b in bodies]
        self.device = torch.device(device)
        self.precision = resolve_precision(cfg.precision, self.device.type)  # "fp32" | "bf16"
        warn_if_emulated(self.precision, self.device.type)
        if hasattr(model, "set_precision"):
            model.set_precision(self.precision)
        self.n_bodies = len(self.bodies)
        self.body_index = np.asarray(env.body_index, dtype=np.int64)  # [E]
        self.num_envs = int(env.num_envs)
        if self.body_index.max() >= self.n_bodies:
            raise ValueError("env.body_index refers to more bodies than were given")
        self.cell_mask = cell_masks(self.bodies)[self.body_index]     # [E, 25]
        self.graph_all = _to_device(model.graphs(self.bodies), self.device)  # per body [NB, ...]
        self.body_ids = torch.as_tensor(self.body_index, device=self.device)
        self.graph_env = self.graph_all[self.body_ids]                # per env [E, ...]
        self.obs_norm = obs_norm if obs_norm is not None else ObsNormalizer(
            env.global_dim, cfg.obs_clip, cfg.norm_eps, enabled=cfg.norm_obs, node_stats=cfg.node_stats,
            n_bodies=self.n_bodies, empty_inputs=cfg.empty_inputs)
        if self.obs_norm.empty_inputs != cfg.empty_inputs:
            raise ValueError(f"the observation normaliser gives empty cells {self.obs_norm.empty_inputs!r} inputs, "
                             f"the config asks for empty_inputs={cfg.empty_inputs!r}")
        self.freeze_obs = bool(freeze_obs)
        self.reward_scaler = RewardScaler(self.body_index, self.n_bodies, cfg.gamma, cfg.reward_clip,
                                          cfg.norm_eps, enabled=cfg.norm_reward)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.total_iterations = total_iterations
        self.iteration = 0
        self.env_steps = 0
        self._obs: Any = None

    # -- environment ---------------------------------------------------------------------------
    def reset_envs(self, seed: int) -> None:
        """Reset every training env (``env.reset(seed)``) and the running discounted returns."""
        self._obs = self.env.reset(seed=int(seed))
        self.reward_scaler.reset_returns()

    @property
    def can_save_envs(self) -> bool:
        """Whether the env can hand over its state (``get_state`` / ``set_state``, as VecEnv)."""
        return hasattr(self.env, "get_state") and hasattr(self.env, "set_state")

    def env_state(self) -> dict[str, Any]:
        """The training envs between two iterations, as tensors and plain types (weights_only-safe):
        what :meth:`load_env_state` continues from where a run would otherwise :meth:`reset_envs`."""
        if self._obs is None:
            raise RuntimeError("call reset_envs(seed) before env_state()")
        return _as_tensors(self.env.get_state())

    def load_env_state(self, state: dict[str, Any]) -> None:
        """Continue the envs from :meth:`env_state` (the running discounted returns come with
        :meth:`load_state_dict`)."""
        self.env.set_state(_as_arrays(state))
        self._obs = self.env.observe()

    def _prep(self, obs: Any, update: bool) -> tuple[torch.Tensor, torch.Tensor]:
        if update and not self.freeze_obs:
            self.obs_norm.update(obs.nodes, obs.globals, self.cell_mask, self.body_index, com=obs.com)
        n, g = self.obs_norm.normalize(obs.nodes, obs.globals, self.cell_mask, self.body_index, com=obs.com)
        return n.to(self.device), g.to(self.device)

    @torch.no_grad()
    def collect(self) -> Rollout:
        """Run ``n_steps`` steps of every env with sampled actions; returns the rollout."""
        if self._obs is None:
            raise RuntimeError("call reset_envs(seed) before collect()")
        T, E, G = self.cfg.n_steps, self.num_envs, self.env.global_dim
        dev = self.device
        nodes = torch.zeros(T, E, N_CELLS, NODE_DIM, device=dev)
        glob = torch.zeros(T, E, G, device=dev)
        actions = torch.zeros(T, E, N_CELLS, device=dev)
        logprobs, values, rewards, dones, trunc_values, raw = (torch.zeros(T, E, device=dev) for _ in range(6))
        self.model.eval()
        episodes = 0
        for t in range(T):
            n, g = self._prep(self._obs, update=True)
            action, logp, value = self.model.act(n, g, self.graph_env)
            nodes[t], glob[t], actions[t], logprobs[t], values[t] = n, g, action, logp, value
            obs, reward, terminated, truncated, info = self.env.step(action.cpu().numpy().astype(np.float64))
            terminated = np.asarray(terminated, dtype=bool)
            truncated = np.asarray(truncated, dtype=bool)
            done = terminated | truncated
            scaled = self.reward_scaler(reward, done)
            boot = truncated & ~terminated
            if self.cfg.bootstrap_truncation and boot.any():
                final = info["final_obs"]
                fn, fg = self.obs_norm.normalize(final.nodes, final.globals, self.cell_mask, self.body_index,
                                                 com=final.com)
                idx = torch.as_tensor(np.flatnonzero(boot), device=dev)
                v_final = self.model.value(fn.to(dev)[idx], fg.to(dev)[idx], self.graph_env[idx])
                trunc_values[t, idx] = v_final.float()
            rewards[t] = torch.as_tensor(scaled, dtype=torch.float32, device=dev)
            raw[t] = torch.as_tensor(np.asarray(reward), dtype=torch.float32, device=dev)
            dones[t] = torch.as_tensor(done, dtype=torch.float32, device=dev)
            episodes += int(done.sum())
            self._obs = obs
        n, g = self._prep(self._obs, update=False)
        last_value = self.model.value(n, g, self.graph_env).float()
        self.env_steps += T * E
        self._episodes_done = episodes
        return Rollout(nodes, glob, actions, logprobs, values, rewards, dones, trunc_values, last_value, raw)

    # -- update --------------------------------------------------------------------------------
    def update(self, ro: Rollout) -> dict[str, float]:
        """GAE + ``n_epochs`` of clipped PPO over minibatches of the pooled batch."""
        cfg = self.cfg
        adv, ret = compute_gae(ro.rewards, ro.values, ro.dones, ro.last_value, cfg.gamma, cfg.gae_lambda,
                               ro.trunc_values if cfg.bootstrap_truncation else None)
        T, E = ro.rewards.shape
        N = T * E
        b_nodes = ro.nodes.reshape(N, N_CELLS, NODE_DIM)
        b_glob = ro.globals.reshape(N, -1)
        b_act = ro.actions.reshape(N, N_CELLS)
        b_logp, b_val = ro.logprobs.reshape(N), ro.values.reshape(N)
        b_adv, b_ret = adv.reshape(N), ret.reshape(N)
        b_body = self.body_ids.repeat(T)                               # [N] body of each sample
        if cfg.norm_adv:
            b_adv = normalize_advantages(b_adv, b_body if cfg.adv_norm_scope == "body" else None)
        if cfg.anneal_lr and self.total_iterations:
            frac = 1.0 - self.iteration / float(self.total_iterations)
            for group in self.optimizer.param_groups:
                group["lr"] = frac * cfg.lr
        mb = min(cfg.minibatch_size, N)
        sums = {"pg_loss": 0.0, "v_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0, "grad_norm": 0.0}
        steps = 0
        self.model.train()
        stop = False
        for _epoch in range(cfg.n_epochs):
            perm = torch.randperm(N, generator=self.generator).to(self.device)
            for start in range(0, N - mb + 1, mb):
                idx = perm[start:start + mb]
                new_logp, entropy, new_v = self.model.evaluate_actions(
                    b_nodes[idx], b_glob[idx], self.graph_all[b_body[idx]], b_act[idx])
                pg, kl, cf = policy_loss(new_logp, b_logp[idx], b_adv[idx], cfg.clip_coef)
                vl = value_loss(new_v, b_val[idx], b_ret[idx], cfg.clip_coef, cfg.clip_value_loss)
                ent = entropy.mean()
                loss = pg + cfg.vf_coef * vl - cfg.ent_coef * ent
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                gn = nn.utils.clip_grad_norm_(self.model.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                for k, v in (("pg_loss", pg), ("v_loss", vl), ("entropy", ent), ("approx_kl", kl),
                             ("clipfrac", cf), ("grad_norm", gn)):
                    sums[k] += float(v.detach())
                steps += 1
                if cfg.target_kl is not None and float(kl) > cfg.target_kl:
                    stop = True
                    break
            if stop:
                break
        self.model.eval()
        out = {k: v / max(steps, 1) for k, v in sums.items()}
        var_y = float(b_ret.var())
        out["explained_variance"] = float("nan") if var_y == 0 else 1.0 - float((b_ret - b_val).var()) / var_y
        out["gradient_steps"] = steps
        return out

    def iterate(self) -> IterationStats:
        """One iteration: collect + update; ``self.iteration`` += 1."""
        t0 = time.perf_counter()
        ro = self.collect()
        t1 = time.perf_counter()
        s = self.update(ro)
        t2 = time.perf_counter()
        self.iteration += 1
        return IterationStats(self.iteration, self.env_steps, s["pg_loss"], s["v_loss"], s["entropy"],
                              s["approx_kl"], s["clipfrac"], s["explained_variance"], s["grad_norm"],
                              t1 - t0, t2 - t1, float(ro.raw_rewards.mean()), self._episodes_done)

    # -- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly (tensors / plain types only: weights_only-safe).

        The environments are not in it: :meth:`env_state` holds them where a run goes on between
        evaluations; elsewhere runs reset them right after the checkpoint.
        """
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "obs_norm": self.obs_norm.state_dict(), "reward_scaler": self.reward_scaler.state_dict(),
                "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                "iteration": self.iteration, "env_steps": self.env_steps,
                **({"cuda_rng": torch.cuda.get_rng_state(self.device)} if self.device.type == "cuda" else {})}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.reward_scaler.load_state_dict(state["reward_scaler"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and self.device.type == "cuda":  # actions are sampled on the GPU there
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])


# ----------------------------------------------------------------------------- evaluation


def deterministic_action(model: nn.Module, nodes: torch.Tensor, globals_: torch.Tensor, graph: Any) -> torch.Tensor:
    """Mean action [B, 25]: the model's actor-only ``mean_action`` when it has one, else ``act``."""
    fn = getattr(model, "mean_action", None)
    if callable(fn):
        return fn(nodes, globals_, graph)
    return model.act(nodes, globals_, graph, deterministic=True)[0]


def sampled_action(model: nn.Module, nodes: torch.Tensor, globals_: torch.Tensor, graph: Any,
                   generator: torch.Generator) -> torch.Tensor:
    """Action [B, 25] sampled from the policy (mean + fixed std 0.9 x N(0, 1) noise drawn from
    ``generator``, 0 off the actuators), the same as ``model.act(..., generator=generator)`` without
    the critic's forward pass where the model exposes ``mean_action`` and ``log_std``. The noise is
    drawn on the generator's device (a CPU generator works for a CUDA model) and moved to the model's."""
    fn, log_std = getattr(model, "mean_action", None), getattr(model, "log_std", None)
    if callable(fn) and isinstance(log_std, torch.Tensor) and hasattr(graph, "act_mask"):
        mu = fn(nodes, globals_, graph)
        noise = torch.randn(mu.shape, generator=generator, device=generator.device,
                            dtype=mu.dtype).to(mu.device)
        return (mu + log_std.exp() * noise) * graph.act_mask
    return model.act(nodes, globals_, graph, generator=generator)[0]


@torch.no_grad()
def gather_obs_stats(env: Any, model: nn.Module, obs_norm: ObsNormalizer, bodies: Sequence[np.ndarray],
                     steps: int, seed: int, device: str | torch.device = "cpu") -> int:
    """Fill ``obs_norm``'s statistics of ``bodies`` from a rollout of the FROZEN policy.

    For zero-shot with per-body statistics (node_stats="body"): every env of ``env`` (a VecEnv over
    ``bodies``, env e runs body ``env.body_index[e]``) is reset with ``seed`` and plays ``steps``
    steps with actions sampled from the policy (fixed std 0.9, noise from a torch.Generator seeded
    with ``seed``: the global torch RNG is not touched), the statistics updated before each step as
    in training rollouts. No gradient, no optimiser, no reward scaler: the weights are untouched and
    the rollout's rewards are discarded. Returns the number of observations counted (steps x E)."""
    device = torch.device(device)
    model.eval()
    body_index = np.asarray(env.body_index, dtype=np.int64)
    mask = cell_masks(bodies)[body_index]
    graph = _to_device(model.graphs([np.asarray(b) for b in bodies]), device)[
        torch.as_tensor(body_index, device=device)]
    gen = torch.Generator(device=device).manual_seed(int(seed))
    obs = env.reset(seed=int(seed))
    for _ in range(int(steps)):
        obs_norm.update(obs.nodes, obs.globals, mask, body_index, com=obs.com)
        n, g = obs_norm.normalize(obs.nodes, obs.globals, mask, body_index, com=obs.com)
        action = sampled_action(model, n.to(device), g.to(device), graph, gen)
        obs, _reward, _term, _trunc, _info = env.step(action.cpu().numpy().astype(np.float64))
    return int(steps) * int(env.num_envs)


class Evaluator:
    """Evaluation of a policy on a fixed set of bodies, deterministic (ours) or stochastic (the paper's).

    One VecEnv with ``episodes`` copies per body; every env plays exactly one episode from a reset
    with ``seed`` and the extra ``env.reset`` keywords ``reset_options`` (the same every call, so
    evaluations are repeatable; Catcher: ``{"catcher_offsets": [E, 2]}`` fixes the package offsets
    per episode index), frozen observation statistics; the return is the sum of all (raw) rewards
    of the episode, capped at ``max_steps`` steps if given. Actions: the mean action by default;
    with ``stochastic=True`` sampled with the policy's fixed std (the paper's protocol,
    docs/deviations.md, evaluation), the noise drawn from a torch.Generator seeded with
    :meth:`stochastic_seed` (``seed + iteration``): repeatable, and the training RNG is not touched;
    an explicit ``generator`` is used instead when given (it wins over ``iteration``).
    After each call ``episode_lengths`` [n_bodies, episodes] holds the steps each episode lasted and
    ``terminated`` [n_bodies, episodes] whether the task ended it before its time limit.
    :meth:`play` runs the same episodes with any action function (e.g. noise, hmlib/bench/untrained.py).
    ``observer(t, live)`` is called after the reset (t = 0) and after every step t (``live`` [E]
    bool: the env's state is still that episode's; ended envs have been auto-reset), e.g. to record
    positions.
    """

    def __init__(self, env: Any, bodies: Sequence[np.ndarray], episodes: int = 1, seed: int = 12345,
                 max_steps: int | None = None, reset_options: dict[str, Any] | None = None) -> None:
        self.env = env
        self.bodies = [np.asarray(b) for b in bodies]
        self.episodes = int(episodes)
        self.seed = int(seed)
        self.body_index = np.asarray(env.body_index, dtype=np.int64)
        self.cell_mask = cell_masks(self.bodies)[self.body_index]
        limit = int(getattr(env, "max_episode_steps", 10 ** 9))
        self.max_steps = limit if max_steps is None else min(int(max_steps), limit)
        self.reset_options = reset_options
        self.episode_lengths = np.zeros((len(self.bodies), self.episodes), dtype=np.int64)
        self.terminated = np.zeros((len(self.bodies), self.episodes), dtype=bool)

    def stochastic_seed(self, iteration: int) -> int:
        """Seed of the action noise of the stochastic evaluation at ``iteration``."""
        return self.seed + int(iteration)

    @torch.no_grad()
    def evaluate(self, model: nn.Module, obs_norm: ObsNormalizer, device: str | torch.device = "cpu",
                 stochastic: bool = False, iteration: int = 0, generator: torch.Generator | None = None,
                 observer: Callable[[int, np.ndarray], None] | None = None) -> np.ndarray:
        """Returns per-episode returns [n_bodies, episodes] (float64); ``stochastic``: sampled
        actions, noise from ``generator`` or else seeded by ``iteration`` (see the class
        docstring); otherwise mean actions."""
        device = torch.device(device)
        model.eval()
        graph = _to_device(model.graphs(self.bodies), device)[torch.as_tensor(self.body_index, device=device)]
        gen = None
        if stochastic:
            gen = generator if generator is not None else \
                torch.Generator(device=device).manual_seed(self.stochastic_seed(iteration))

        def act(obs: Any) -> np.ndarray:
            n, g = obs_norm.normalize(obs.nodes, obs.globals, self.cell_mask, self.body_index, com=obs.com)
            if gen is not None:
                action = sampled_action(model, n.to(device), g.to(device), graph, gen)
            else:
                action = deterministic_action(model, n.to(device), g.to(device), graph)
            return action.cpu().numpy().astype(np.float64)

        return self.play(act, observer)

    def play(self, act: Callable[[Any], np.ndarray],
             observer: Callable[[int, np.ndarray], None] | None = None) -> np.ndarray:
        """Plays one episode per env from the evaluation's reset with actions ``act(obs)`` -> [E, 25]
        (obs: the env's batched observation); returns per-episode returns [n_bodies, episodes]
        (float64) and sets ``episode_lengths`` and ``terminated`` [n_bodies, episodes] (the task
        ended the episode before its time limit: a failure such as flipping over, or the goal)."""
        obs = self.env.reset(seed=self.seed, **(self.reset_options or {}))
        E = self.env.num_envs
        ret = np.zeros(E)
        steps = np.zeros(E, dtype=np.int64)
        ended = np.zeros(E, dtype=bool)
        active = np.ones(E, dtype=bool)
        if observer is not None:
            observer(0, active.copy())
        for t in range(self.max_steps):
            obs, reward, terminated, truncated, _info = self.env.step(act(obs))
            terminated = np.asarray(terminated, dtype=bool)
            ret += np.where(active, np.asarray(reward, dtype=np.float64), 0.0)
            steps += active
            ended |= active & terminated
            active &= ~(terminated | np.asarray(truncated, dtype=bool))
            if observer is not None:
                observer(t + 1, active.copy())
            if not active.any():
                break
        out = np.zeros((len(self.bodies), self.episodes))
        lengths = np.zeros((len(self.bodies), self.episodes), dtype=np.int64)
        early = np.zeros((len(self.bodies), self.episodes), dtype=bool)
        count = np.zeros(len(self.bodies), dtype=np.int64)
        for e in range(E):
            b = self.body_index[e]
            out[b, count[b]] = ret[e]
            lengths[b, count[b]] = steps[e]
            early[b, count[b]] = ended[e]
            count[b] += 1
        self.episode_lengths = lengths
        self.terminated = early
        return out
