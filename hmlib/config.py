"""Typed configuration of the PPO runs and the profiles ``smoke`` / ``quick`` / ``cpu`` / ``paper``.

``PPOConfig`` holds every hyperparameter of :mod:`hmlib.ppo`; ``Profile`` adds the run-level
protocol (how many bodies, iterations, evaluation interval, seeds, fine-tuning length).
``get_profile(name)`` returns the profile; unknown names raise ValueError.

The ``paper`` profile is the paper's protocol (docs/deviations.md lists where we differ). ``cpu`` is the paper's protocol
iteration for iteration (15 bodies x 16 envs x 128 steps, 4 epochs of minibatch 170, lr 1e-4,
clip 0.1), truncated to 100 iterations, so that our curves lie on the paper's own x-axis.
``quick`` is the former reduced cpu profile (2 envs per body, 2 epochs of 256, lr 3e-4, clip 0.2,
70 iterations: about 1% of the paper's data per body; quick looks only). ``smoke`` exists for CI
(about a minute per run) and proves the plumbing only.

Ablations: :func:`profile_with_overrides` (CLI ``--set field=value``) returns a profile whose
PPO fields are overridden and whose NAME says so, ``<base>+<field>=<value>[+...]`` (fields sorted),
e.g. ``cpu+node_stats=body``; :func:`get_profile` accepts such names, so the name alone identifies
the run (rows, checkpoint paths, notebooks) and ablations never mix with the real runs.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Sequence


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
    """Normalise advantages to mean 0, std 1 (see ``adv_norm_scope``)."""
    adv_norm_scope: str = "batch"
    """Over what advantages are normalised: "batch" = the whole pooled batch of every body; "body" =
    each body's own samples (the original: each robot's worker normalises its own 2048 samples)."""
    norm_obs: bool = True
    """Running observation normalisation per feature kind (8 node features shared across cells
    and bodies, counted over non-empty cells only; each global feature on its own)."""
    norm_reward: bool = True
    """Scale rewards per body by the running std of that body's discounted return."""
    node_stats: str = "kind"
    """Node-feature statistics: "kind" = one mean/std per feature shared by all cells and bodies
    (the design's choice; used by smoke and quick); "cell" = one per (cell slot, feature), shared
    by bodies (closer to the original's per-dimension normalisation, which removes each cell's
    static offset from the COM);
    "body" = one per body and (cell slot, feature), global features per body too: the original's
    one VecNormalize per robot, the cpu and paper profiles' setting (it learnt far faster at the
    paper's protocol: docs/fidelity.md). With "body", an unseen body's statistics are gathered from a
    rollout of the FROZEN policy on it before zero-shot (no update, no weight change), and keep
    updating during fine-tuning (see :func:`hmlib.ppo.gather_obs_stats`)."""
    empty_inputs: str = "zero"
    """Node inputs of EMPTY cells: "zero" = 0 after normalisation, left out of the statistics (ours);
    "paper" = the paper's code's, minus the robot's absolute COM (x four times, then y four times:
    the corners are left at 0 before the COM is subtracted), counted in the statistics and
    normalised like any other cell's (see :meth:`hmlib.ppo.ObsNormalizer.inputs`). With
    ``model.mask_empty=False`` MetaMorph then sees the absolute position as the paper's does."""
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
    eval_stochastic: bool = True
    """Also evaluate with sampled actions (the paper's protocol: fixed std 0.9, one episode per
    body, seeded from the evaluation seed + iteration): results column ``eval_return_stochastic``
    (False: that column is left empty, evaluation costs half)."""
    eval_select: str = "deterministic"
    """Which evaluation picks ``best.pt`` and is logged: "deterministic" (mean action, ours) or
    "stochastic" (the paper's; needs eval_stochastic)."""
    precision: str = "fp32"
    """Compute precision of the networks in rollouts, evaluation and updates: "fp32", "bf16"
    (bfloat16 compute, float32 master weights, Adam state, losses and statistics) or "auto" (bf16
    where the CPU has bf16 matrix units or the GPU supports it, else fp32); see :mod:`hmlib.precision`.
    Runs record the resolved value (checkpoint identity, results column ``precision``)."""

    def __post_init__(self) -> None:
        for name in ("n_envs", "n_steps", "n_epochs", "minibatch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"PPOConfig.lr must be > 0, got {self.lr}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("PPOConfig.gamma must be in (0, 1] and gae_lambda in [0, 1]")
        if self.node_stats not in NODE_STATS:
            raise ValueError(f"PPOConfig.node_stats must be one of {', '.join(NODE_STATS)}, got {self.node_stats!r}")
        if self.empty_inputs not in EMPTY_INPUTS:
            raise ValueError(f"PPOConfig.empty_inputs must be one of {', '.join(EMPTY_INPUTS)}, "
                             f"got {self.empty_inputs!r}")
        if self.adv_norm_scope not in ADV_NORM_SCOPES:
            raise ValueError(f"PPOConfig.adv_norm_scope must be one of {', '.join(ADV_NORM_SCOPES)}, "
                             f"got {self.adv_norm_scope!r}")
        if self.eval_select not in ("deterministic", "stochastic"):
            raise ValueError(f"PPOConfig.eval_select must be 'deterministic' or 'stochastic', got {self.eval_select!r}")
        if self.eval_select == "stochastic" and not self.eval_stochastic:
            raise ValueError("PPOConfig.eval_select='stochastic' needs eval_stochastic=True")
        if self.precision not in PRECISION_CHOICES:
            raise ValueError(f"PPOConfig.precision must be one of {', '.join(PRECISION_CHOICES)}, "
                             f"got {self.precision!r}")


NODE_STATS: tuple[str, ...] = ("kind", "cell", "body")
EMPTY_INPUTS: tuple[str, ...] = ("zero", "paper")
ADV_NORM_SCOPES: tuple[str, ...] = ("batch", "body")
PRECISION_CHOICES: tuple[str, ...] = ("fp32", "bf16", "auto")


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
    """Keyword overrides passed to :func:`hmlib.models.build` (empty: the paper's sizes); they apply
    to every method and over :attr:`method_model_defaults`."""
    method_model_defaults: dict[str, dict[str, Any]] = field(default_factory=dict)
    """This protocol's own model options per method (method -> :func:`hmlib.models.build` keywords),
    for a setting that belongs to one method's protocol only. A run folds its method's entry into
    ``model_overrides`` (:meth:`for_method`), so its checkpoints record what its network was built
    with and a changed entry shows as a changed configuration (``python -m hmlib relabel
    --methods``). Profile names do not depend on the method: ``--set model.<option>=<value>`` is named
    even where it equals a method's entry."""
    threads: int = 2
    """Default threads when env HMLIB_THREADS is unset: of one run for train/transfer/attention;
    in total for sweep, which gives each of its workers max(1, threads // workers)."""

    def for_method(self, method: str) -> "Profile":
        """This profile as a run of ``method`` uses it: its :attr:`method_model_defaults` entry for
        ``method`` under :attr:`model_overrides`, no per-method table left (idempotent)."""
        if not self.method_model_defaults:
            return self
        own = self.method_model_defaults.get(method, {})
        return dataclasses.replace(self, model_overrides={**own, **self.model_overrides}, method_model_defaults={})

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (nested PPO config) for checkpoints and logs."""
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        return d


#: MetaMorph as the paper's code builds it, where that is no bug (docs/deviations.md): the position
#: embedding drawn with std 1, PyTorch's default bias on the input embedding, and the encoder's
#: blocks deep-copied from one. Its key-padding mask on empty cells (the original MetaMorph's),
#: zero inputs for empty cells and dropout 0 stay ours. Runs made before are named
#: cpu+model.embed_bias=zero+model.identical_layers=False+model.pos_std=0.02.
FAITHFUL_BASELINE_OPTIONS: dict[str, dict[str, Any]] = {
    "metamorph": {"pos_std": 1.0, "embed_bias": "default", "identical_layers": True},
}

# node_stats="body" (one set of observation statistics per body, as the original's one VecNormalize
# per robot): at the cpu protocol it learnt far faster than the shared statistics on Walker-v0
# (docs/fidelity.md); runs made with the shared ones are relabelled cpu+node_stats=kind.
PAPER = Profile(
    name="paper",
    ppo=PPOConfig(n_envs=16, n_steps=128, n_epochs=4, minibatch_size=170, lr=1e-4, clip_coef=0.1,
                  precision="auto", node_stats="body"),
    n_train_bodies=15, n_unseen_bodies=10, iterations=1000, eval_interval=50,
    finetune_iterations=500, seeds=(0, 1, 2, 3, 4), catcher_eval_episodes=4,
    method_model_defaults=FAITHFUL_BASELINE_OPTIONS,
)

# The paper's iteration (PAPER's PPO config unchanged), truncated to 100 iterations: one of our
# iterations is one of the paper's (15 bodies x 16 envs x 128 steps = 2048 env steps per body).
# Its measured cost per CPU kind: hmlib/data/measured_cost.csv.
CPU = Profile(
    name="cpu",
    ppo=PAPER.ppo,
    n_train_bodies=15, n_unseen_bodies=10, iterations=100, eval_interval=10,
    finetune_iterations=50, seeds=(0,), catcher_eval_episodes=2,
    method_model_defaults=FAITHFUL_BASELINE_OPTIONS,
)

# The former reduced `cpu` profile (quick looks, not comparable per iteration with the paper):
# sized from `python -m hmlib bench train --profile quick --threads 1` (Walker-v0), 15-50 s per
# iteration (hmlib/data/measured_cost.csv).
QUICK = Profile(
    name="quick",
    ppo=PPOConfig(n_envs=2, n_steps=128, n_epochs=2, minibatch_size=256, lr=3e-4, clip_coef=0.2,
                  precision="auto"),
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

PROFILES: dict[str, Profile] = {p.name: p for p in (SMOKE, QUICK, CPU, PAPER)}
#: profiles made to be read against the paper per iteration (the others are reduced)
REDUCED_PROFILES: tuple[str, ...] = ("smoke", "quick")
OVERRIDE_SEP = "+"



def get_profile(name: str) -> Profile:
    """The profile called ``name``: a base profile (``smoke``, ``quick``, ``cpu``, ``paper``) or a
    base with PPO overrides, ``<base>+<field>=<value>[+...]`` (see :func:`profile_with_overrides`).
    ValueError listing the known profiles (or the PPO fields) otherwise."""
    if not isinstance(name, str):
        raise ValueError(f"profile must be a name, got {name!r}")
    base, *parts = name.split(OVERRIDE_SEP)
    if base not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)} "
                         f"(optionally with PPO overrides, e.g. cpu{OVERRIDE_SEP}node_stats=body)")
    if not parts:
        return PROFILES[base]
    return profile_with_overrides(base, parse_overrides(parts))


def base_profile_name(name: str) -> str:
    """``cpu+node_stats=body`` -> ``cpu`` (the name before the first override)."""
    return str(name).split(OVERRIDE_SEP)[0]


def ppo_fields() -> dict[str, str]:
    """PPOConfig field name -> its annotation (a string such as "int", "float | None")."""
    return {f.name: str(f.type) for f in dataclasses.fields(PPOConfig)}


def _parse_value(name: str, annotation: str, text: str, owner: str = "PPOConfig") -> Any:
    kinds = [k.strip() for k in annotation.split("|")]
    if "None" in kinds and text.strip().lower() == "none":
        return None
    kind = next(k for k in kinds if k != "None")
    t = text.strip()
    try:
        if kind == "bool":
            low = t.lower()
            if low in ("true", "1", "yes", "on"):
                return True
            if low in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if kind == "int":
            return int(t)
        if kind == "float":
            return float(t)
        if kind == "str":
            if not t or OVERRIDE_SEP in t or "=" in t or "/" in t:
                raise ValueError
            return t
    except ValueError:
        raise ValueError(f"{owner}.{name} takes a {annotation} value, got {text!r}") from None
    raise ValueError(f"{owner}.{name} ({annotation}) cannot be set from the command line")


#: Profile fields that ``--set`` may change besides PPOConfig's (the body counts, e.g. the
#: original's 12 training robots: ``n_train_bodies=12``; the fine-tuning's length)
PROFILE_OVERRIDES: dict[str, str] = {"n_train_bodies": "int", "n_unseen_bodies": "int",
                                     "finetune_iterations": "int"}
#: ``--set model.<option>=<value>``: an option of the method's network (``hmlib.models.build``
#: checks the name), e.g. ``model.pos_std=1.0`` (the original's position-embedding scale)
MODEL_PREFIX = "model."


def _parse_model_value(key: str, text: str) -> Any:
    t = text.strip()
    low = t.lower()
    if low == "none":
        return None
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(t)
        except ValueError:
            pass
    if not t or OVERRIDE_SEP in t or "=" in t or "/" in t:
        raise ValueError(f"model option {key!r} takes a number, true/false, None or a plain word, got {text!r}")
    return t


def parse_overrides(items: Sequence[str] | None) -> dict[str, Any]:
    """``["node_stats=body", "lr=3e-4"]`` -> ``{"node_stats": "body", "lr": 0.0003}``, each value
    parsed by the PPOConfig field's type (bool: true/false; ``float | None``: a number or None).
    Also :data:`PROFILE_OVERRIDES` (``n_train_bodies=12``) and model options
    (``model.pos_std=1.0`` -> key ``"model.pos_std"``: number, bool, None or word).
    ValueError on a malformed item, an unknown field (the message lists the fields) or a bad value."""
    fields = {**ppo_fields(), **PROFILE_OVERRIDES}
    out: dict[str, Any] = {}
    for item in items or ():
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"override {item!r} must read field=value (e.g. node_stats=body)")
        key, value = item.split("=", 1)
        key = key.strip()
        if key.startswith(MODEL_PREFIX) and len(key) > len(MODEL_PREFIX):
            out[key] = _parse_model_value(key, value)
            continue
        if key not in fields:
            raise ValueError(f"unknown PPOConfig field {key!r} in override {item!r}; fields: {', '.join(fields)} "
                             f"(or {MODEL_PREFIX}<option> for the network)")
        out[key] = _parse_value(key, fields[key], value, "Profile" if key in PROFILE_OVERRIDES else "PPOConfig")
        if key in PROFILE_OVERRIDES and out[key] < 1:
            raise ValueError(f"Profile.{key} must be >= 1, got {out[key]}")
    return out


def _fmt(value: Any) -> str:
    return "None" if value is None else str(value)


_UNSET = object()


def _base_value(base: Profile, key: str) -> Any:
    """The base profile's value of an override key (``_UNSET`` for a model option it does not set)."""
    if key.startswith(MODEL_PREFIX):
        return base.model_overrides.get(key[len(MODEL_PREFIX):], _UNSET)
    return getattr(base, key) if key in PROFILE_OVERRIDES else getattr(base.ppo, key)


def profile_with_overrides(profile: str | Profile, overrides: dict[str, Any] | None) -> Profile:
    """``profile`` with PPOConfig fields (and :data:`PROFILE_OVERRIDES`, ``model.<option>``)
    replaced by ``overrides`` (already parsed values; see :func:`parse_overrides`), named
    ``<base>+<field>=<value>...`` (fields sorted) so its rows and checkpoints are kept apart.
    Overrides equal to the base's values are dropped (no suffix for them); no overrides: the profile
    itself. The PPOConfig's own checks apply (ValueError)."""
    prof = get_profile(profile) if isinstance(profile, str) else profile
    base = PROFILES[base_profile_name(prof.name)]
    fields = ppo_fields()
    for k in overrides or {}:
        if k not in fields and k not in PROFILE_OVERRIDES and not k.startswith(MODEL_PREFIX):
            raise ValueError(f"unknown PPOConfig field {k!r}; fields: {', '.join(fields)}")
    current = {**{k: getattr(prof.ppo, k) for k in fields}, **{k: getattr(prof, k) for k in PROFILE_OVERRIDES},
               **{MODEL_PREFIX + k: v for k, v in prof.model_overrides.items()}, **(overrides or {})}
    merged = {k: v for k, v in current.items() if v != _base_value(base, k)}
    ppo = dataclasses.replace(base.ppo, **{k: v for k, v in merged.items() if k in fields})
    model = {**base.model_overrides,
             **{k[len(MODEL_PREFIX):]: v for k, v in merged.items() if k.startswith(MODEL_PREFIX)}}
    counts = {k: merged.get(k, getattr(base, k)) for k in PROFILE_OVERRIDES}
    name = OVERRIDE_SEP.join([base.name] + [f"{k}={_fmt(merged[k])}" for k in sorted(merged)])
    return dataclasses.replace(prof, name=name, ppo=ppo, model_overrides=model, **counts)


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
