"""Typed configuration of the PPO runs and the three profiles ``smoke`` / ``cpu`` / ``paper``.

``PPOConfig`` holds every hyperparameter of :mod:`hmlib.ppo`; ``Profile`` adds the run-level
protocol (how many bodies, iterations, evaluation interval, seeds, fine-tuning length).
``get_profile(name)`` returns a fresh copy; unknown names raise ValueError.

The ``paper`` profile is the paper's protocol (design.md §6); ``cpu`` is sized by measurement
(``python -m hmlib bench train``) so that the whole grid of 5 tasks x 4 methods x 1 seed, training
plus transfer, fits in about 10 hours on a 2-core machine; ``smoke`` exists for CI (about a minute
per run) and proves the plumbing only.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of synchronous multi-morphology PPO (:class:`hmlib.ppo.PPOTrainer`)."""

    n_envs: int = 16
    """Environment copies per training body; the VecEnv holds ``n_bodies * n_envs`` envs."""
    n_steps: int = 128
    """Rollout length per env and iteration; batch = n_bodies * n_envs * n_steps transitions."""
    n_epochs: int = 4
    """Passes over the pooled batch per update."""
    minibatch_size: int = 170
    """Samples per gradient step; minibatches are random permutations mixing bodies; the
    remainder of a permutation that does not fill a minibatch is dropped (as the original)."""
    lr: float = 1e-4
    """Adam learning rate (constant: the original's linear decay is inert over 1000 iterations)."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    anneal_lr: bool = False
    """Decay the learning rate linearly to 0 over the run's iterations (off in every profile)."""
    gamma: float = 0.99
    """Discount factor (also of the reward scaler's running discounted return)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_coef: float = 0.1
    """PPO ratio clip epsilon; also the value-clipping range."""
    clip_value_loss: bool = True
    """Clipped value loss: max of the plain and the clipped squared error."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus (a no-op with the fixed std 0.9 of the policies)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip over actor and critic parameters."""
    norm_adv: bool = True
    """Normalise advantages (mean 0, std 1) over the whole pooled batch (as the original)."""
    norm_obs: bool = True
    """Running observation normalisation per feature kind (8 node features shared across cells
    and bodies, counted over non-empty cells only; each global feature on its own)."""
    norm_reward: bool = True
    """Scale rewards per body by the running std of that body's discounted return."""
    node_stats: str = "kind"
    """Node-feature statistics: "kind" = one mean/std per feature shared by all cells and bodies
    (the design's default); "cell" = one per (cell slot, feature), shared by bodies (closer to the
    original's per-dimension normalisation, which removes each cell's static offset from the COM)."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to +-obs_clip."""
    reward_clip: float = 10.0
    """Scaled rewards are clipped to +-reward_clip."""
    norm_eps: float = 1e-8
    """Epsilon of the running variances."""
    bootstrap_truncation: bool = True
    """On time-limit truncation add gamma * V(final_obs) to the reward instead of treating the
    step as terminal (the original treats truncation as terminal)."""
    target_kl: float | None = None
    """Stop the epoch loop early when the approximate KL exceeds this (None: never)."""

    def __post_init__(self) -> None:
        for name in ("n_envs", "n_steps", "n_epochs", "minibatch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"PPOConfig.lr must be > 0, got {self.lr}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("PPOConfig.gamma must be in (0, 1] and gae_lambda in [0, 1]")


@dataclass(frozen=True)
class Profile:
    """A named protocol: the PPO config plus the run schedule."""

    name: str
    """Profile name (recorded in every results row and checkpoint)."""
    ppo: PPOConfig
    """PPO hyperparameters."""
    n_train_bodies: int = 15
    """Training bodies used (the first n of the task's robot set; the paper uses all 15)."""
    n_unseen_bodies: int = 10
    """Unseen bodies for zero-shot and fine-tuning (the paper uses all 10)."""
    iterations: int = 1000
    """PPO iterations of training (one iteration = one rollout + one update)."""
    eval_interval: int = 50
    """Evaluate (and checkpoint) every this many iterations; iteration 0 is evaluated too."""
    finetune_iterations: int = 500
    """PPO iterations of fine-tuning on the unseen bodies."""
    finetune_n_envs: int | None = None
    """Env copies per body during fine-tuning (None: same as ppo.n_envs)."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds of the grid (``sweep`` default)."""
    catcher_eval_episodes: int = 4
    """Catcher-v0 evaluation episodes per body (fixed package offsets per episode index)."""
    eval_max_steps: int | None = None
    """Cap on evaluation episode length (None: the task's episode limit)."""
    model_overrides: dict[str, Any] = field(default_factory=dict)
    """Keyword overrides passed to :func:`hmlib.models.build` (empty: the paper's sizes)."""
    threads: int = 2
    """Default threads when env HMLIB_THREADS is unset: of one run for train/transfer/attention;
    in total for sweep, which gives each of its workers max(1, threads // workers)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (nested PPO config) for checkpoints and logs."""
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        return d


PAPER = Profile(
    name="paper",
    ppo=PPOConfig(n_envs=16, n_steps=128, n_epochs=4, minibatch_size=170, lr=1e-4, clip_coef=0.1),
    n_train_bodies=15, n_unseen_bodies=10, iterations=1000, eval_interval=50,
    finetune_iterations=500, seeds=(0, 1, 2, 3, 4), catcher_eval_episodes=4,
)

# Sized from `python -m hmlib bench train --profile cpu --threads 1` (Walker-v0, robot set; README
# table). Seconds per iteration, 1 thread, near-idle 2-core machine (load < 1): hm-d 15.5,
# metamorph 47.8 (one evaluation of the 15 bodies: 4.2 / 7.6 s); under load 3-5: amorpheus 18.6,
# hm-n 23.7, hm-d 26.0, metamorph 57.7. One run (70 training + 35 fine-tuning iterations) =
# 0.3-1.3 h single-threaded; the grid of 20 runs ~12 h of single-thread time, ~6-7 h with
# `sweep --workers 2` (1 thread each: better than 1 worker x 2 threads on 2 cores).
CPU = Profile(
    name="cpu",
    ppo=PPOConfig(n_envs=2, n_steps=128, n_epochs=2, minibatch_size=256, lr=3e-4, clip_coef=0.2),
    n_train_bodies=15, n_unseen_bodies=10, iterations=70, eval_interval=10,
    finetune_iterations=35, seeds=(0,), catcher_eval_episodes=2,
)

SMOKE = Profile(
    name="smoke",
    ppo=PPOConfig(n_envs=1, n_steps=16, n_epochs=1, minibatch_size=32, lr=3e-4, clip_coef=0.2),
    n_train_bodies=3, n_unseen_bodies=2, iterations=4, eval_interval=2,
    finetune_iterations=2, seeds=(0,), catcher_eval_episodes=1, eval_max_steps=20,
    model_overrides={},
)

PROFILES: dict[str, Profile] = {p.name: p for p in (SMOKE, CPU, PAPER)}

# The one table `sweep` plans with (its plan's estimated hours; hmlib.sweep.stage_seconds):
# (profile, method) -> (seconds per PPO iteration, seconds per deterministic evaluation of the 15
# training bodies), Walker-v0, 1 thread unless noted. MEASURED, not modelled: rerun
#   python -m hmlib bench train --profile P --method M --threads 1     (seconds_per_iteration, eval_s)
# on an idle machine and update the row. cpu: idle 2-core x86-64 VM, 2026-12-14 (README "Profiles").
# paper hm-d: 233 s per iteration with 2 threads (issue 10; its evaluation is the cpu profile's: same
# bodies, same episode length). smoke amorpheus: wall_s of the test runs (tests/test_sweep.py, 1 thread,
# loaded 2-core VM, 2026-12-16; 3 bodies, evaluation capped at 20 steps: 0.4 s, i.e. 2.0 s per 15 bodies).
# A (profile, method) missing here is estimated from the profile's hm-d row scaled by the method's
# cpu-profile ratio to hm-d, and marked "~" in the plan.
MEASURED_COST: dict[tuple[str, str], tuple[float, float]] = {
    ("cpu", "hm-d"): (16.7, 4.5),
    ("cpu", "hm-n"): (20.4, 5.4),
    ("cpu", "metamorph"): (50.1, 8.4),
    ("cpu", "amorpheus"): (14.5, 3.9),
    ("paper", "hm-d"): (233.0, 4.5),
    ("smoke", "amorpheus"): (0.4, 2.0),
}
STAGE_STARTUP_S: float = 15.0
"""Seconds each stage's process spends starting (imports, Taichi start-up, kernel cache)."""


def get_profile(name: str) -> Profile:
    """The profile called ``name`` (ValueError listing the known ones otherwise)."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return PROFILES[name]


def threads_from_env(default: int = 2) -> int:
    """Thread count of this process: env HMLIB_THREADS, else ``default`` (>= 1)."""
    raw = os.environ.get("HMLIB_THREADS")
    if raw is None or raw == "":
        return max(1, int(default))
    try:
        n = int(raw)
    except ValueError as exc:
        raise ValueError(f"HMLIB_THREADS must be an integer, got {raw!r}") from exc
    if n < 1:
        raise ValueError(f"HMLIB_THREADS must be >= 1, got {n}")
    return n
