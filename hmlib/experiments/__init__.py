"""The runners: the paper's three experiments as resumable runs, one module each.

Python API (the CLI commands ``train``, ``transfer``, ``zeroshot``, ``attention``, ``export`` call
these, :mod:`hmlib.experiments.commands`; the grid of runs is :mod:`hmlib.sweep`):

- :func:`train`: PPO on the task's training bodies; evaluation every ``eval_interval`` iterations
  (and at iteration 0) on every training body, deterministic (``eval_return``) and, unless
  ``eval_stochastic`` is off, with sampled actions as the paper (``eval_return_stochastic``); rows
  appended to ``<results>/train/<task>/<method>/seed<S>.csv``; checkpoints ``latest.pt`` /
  ``best.pt`` under :func:`checkpoint_path` = ``<checkpoints>/<profile>/<robots>/<task>/<method>/seed<S>/``,
  and ``partial.pt`` after every iteration between evaluations (with the envs' state: a killed run
  loses at most one iteration).
  At each evaluation the same policy is also evaluated zero-shot on the unseen bodies
  (:mod:`hmlib.zeroshot`; ``zero_shot=False`` / ``--no-zero-shot`` skips it): rows to
  ``<results>/zeroshot/...`` with the training iteration (the zero-shot curve).
- :func:`zero_shot`: the same zero-shot evaluation of one checkpoint (latest or best), for runs
  whose curve lacks it (rows for the checkpoint's iteration).
- :func:`transfer`: the trained policy (final, or at ``from_iteration``) evaluated zero-shot on the unseen bodies (iteration 0,
  no update, frozen observation statistics; with node_stats="body" the unseen bodies' own
  statistics are first gathered from a rollout of the frozen policy), then fine-tuned on them
  (shared statistics stay frozen; per-body ones keep updating, as the original's VecNormalize);
  rows to ``<results>/transfer/...``; checkpoints ``finetune_latest.pt`` / ``finetune_best.pt``.
- :func:`attention`: a deterministic rollout of a trained policy (by default its committed policy
  file) on one body; per step every layer's attention (heads averaged, edge types summed:
  [25, 25]) and its stable rank ``||A||_F^2 / ||A||_2^2``; CSV + NPZ under
  ``<results>/attention/<task>/<method>/``.
- :func:`export_policy`: a run's policy file (``<results>/policies/<profile>/<robots>/<task>/<method>/
  seed<S>[-finetune].pt``, :mod:`hmlib.policies`) from its checkpoint; train and transfer call it
  when they finish (and, with ``--resume``, for a complete run whose file is missing).

``device`` ("cpu" | "cuda", :mod:`hmlib.device`) selects both the simulator's Taichi arch and
torch's device.

Results CSV columns: :data:`hmlib.storage.RESULT_COLUMNS` (transfer: :data:`hmlib.storage.TRANSFER_COLUMNS`,
with the training iteration the fine-tuning started from; one row per evaluation and body; ``eval_return`` is
the mean over that body's evaluation episodes: 1, or ``catcher_eval_episodes`` on Catcher-v0).
A CSV may hold rows of several profiles and robot sets (filter on ``profile`` and ``robots``); a
run only ever rewrites the rows of its own (profile, robots). Every run records its robot set
(``robots``: "paper" or "hmlib", the default resolved per task by
:func:`hmlib.robots.resolve_robots`) and its profile name, which carries any PPO overrides
(``cpu+node_stats=body``, see :func:`hmlib.config.profile_with_overrides`). Resuming drops this profile's rows past the checkpoint and continues, so a killed
and resumed run ends with exactly the rows of an uninterrupted one (``wall_s`` aside).

Modules: :mod:`~hmlib.experiments.common` (names, profile, seeds, bodies, simulators, models,
evaluators, the prologue that opens a trained run), :mod:`~hmlib.experiments.identity` (a run's
identity and the checkpoint check), :mod:`~hmlib.experiments.loop` (the evaluate-record-checkpoint
loop), one module per runner (``training``, ``finetuning`` (transfer), ``zeroshot``, ``export``,
``attention_analysis``), and :mod:`~hmlib.experiments.commands` (argparse).

Determinism: the training envs are reset (with a seed derived from the run seed and the
iteration) right after every checkpoint, and the checkpoint holds every RNG state, so the
environments never need saving.
"""
from __future__ import annotations

from hmlib.experiments.attention_analysis import attention
from hmlib.experiments.common import (HM_METHODS, KNOWN_METHODS, build_model, make_vecenv, robot_bodies, run_evaluator,
                                      run_profile, validate)
from hmlib.experiments.continuation import continuation_point
from hmlib.experiments.export import export_policy, policy_exported, policy_fine_tunable
from hmlib.experiments.identity import RunIdentity
from hmlib.experiments.loop import rows_complete
from hmlib.experiments.training import train
from hmlib.experiments.finetuning import transfer
from hmlib.experiments.zeroshot import zero_shot

__all__ = ["HM_METHODS", "KNOWN_METHODS", "RunIdentity", "attention", "build_model", "continuation_point",
           "export_policy", "make_vecenv", "policy_exported", "policy_fine_tunable", "robot_bodies", "rows_complete",
           "run_evaluator", "run_profile", "train", "transfer", "validate", "zero_shot"]
