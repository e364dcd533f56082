"""Exported policies: the file format, loading, and evaluating a trained controller on any bodies.

A policy file (``results/policies/<profile>/<robots>/<task>/<method>/seed<S>[-finetune].pt``, see
:func:`hmlib.storage.policy_path`; written by :func:`hmlib.experiments.export_policy` at the end of
every finished training and fine-tuning run) is a dict of plain tensors / str / int / float /
lists / dicts, loadable with ``torch.load(weights_only=True)``:

- ``kind`` = "hmlib-policy", ``format`` (int, :data:`FORMAT`), ``version`` (hmlib version that wrote it);
- identity: ``task``, ``method``, ``seed``, ``profile`` (overrides included, ``cpu+node_stats=body``),
  ``robots`` (the run's robot set, "paper" | "hmlib"; files written before it read as "hmlib"),
  ``phase`` ("train" | "finetune"), ``iteration``, ``env_steps``, ``global_dim``, ``model_overrides``
  (dict), ``exported_from`` (checkpoint name), and ``identity``: every identity field of the run's
  checkpoint (kind, task, method, seed, profile, robots, config, source, ... whatever the run
  records) except its body tensor;
- ``train_bodies`` [n_train, 5, 5] and ``unseen_bodies`` [n_unseen, 5, 5] (int8) of the run;
- ``actor``: the actor network's state dict, floating tensors in ``actor_dtype`` (bfloat16:
  hm-d's 0.97M actor parameters take 1.9 MB);
- format 2 on: ``critic``, the critic's state dict in the same dtype, and ``model_rest``, the
  model's other entries (the fixed action log-std), so that a file can be fine-tuned
  (:func:`start_weights`); the optimiser state stays in ``checkpoints/`` (fine-tuning starts a
  fresh one). Format-1 files (actor only) still load for evaluation;
- ``obs_norm``: the frozen observation statistics (:class:`hmlib.ppo.ObsNormalizer` state, float64).
  With per-body statistics (node_stats="body") they are those of the run's own bodies (``train_bodies``
  for phase "train", ``unseen_bodies`` for "finetune"); evaluating other bodies first gathers theirs
  from a rollout of the frozen policy (:func:`hmlib.ppo.gather_obs_stats`, as ``transfer`` does).
  The state also says what empty cells are given (``empty_inputs``: "zero", or "paper", minus the
  robot's COM; files without it: "zero"), so evaluation feeds the policy the inputs it trained on;
- optional (files exported since it was added): ``reward_scaler``, the run's per-body reward
  statistics (:class:`hmlib.ppo.RewardScaler` state), which a training continued from the file
  (``train --from-policy``, :mod:`hmlib.experiments.continuation`) starts from; and
  ``continued_from``, the iteration such a continued run went on from.

Python API::

    pol = load("results/policies/cpu/paper/Walker-v0/hm-d/seed0.pt")  # -> Policy (refuses bad files)
    df = evaluate(pol, "Walker-v0", pol.bodies("unseen"), episodes=1, stochastic=False)
    bodies = read_bodies("my_bodies.json")                         # robot-set file or a JSON list of grids

``python -m hmlib evaluate`` is the command line of :func:`evaluate`.
"""
from __future__ import annotations

import argparse
import json
import random
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import hmlib
from hmlib.device import add_device_argument, check_device, sim_arch
from hmlib.precision import add_precision_argument

FORMAT = 2
KIND = "hmlib-policy"
EVAL_SEED = 20240801  # evaluation envs' reset seed (fixed: Catcher offsets per episode index)
#: checkpoint keys that are run state, not identity (everything else of a checkpoint is identity)
NON_IDENTITY_KEYS = frozenset({"trainer", "bodies", "format", "iteration", "complete", "best_mean", "eval_mean",
                               "wall_s", "version", "torch_threads", "envs", "pending", "continued_from"})
_REQUIRED = ("task", "method", "seed", "profile", "phase", "iteration", "env_steps", "global_dim",
             "model_overrides", "identity", "train_bodies", "unseen_bodies", "actor", "actor_dtype", "obs_norm")
_DTYPES = ("bfloat16", "float16", "float32")
LEGACY_ROBOTS = "hmlib"  # the robot set of runs (and files) from before robot sets were recorded


# ----------------------------------------------------------------------------- writing


def from_checkpoint(ck: dict[str, Any], train_bodies: Sequence[np.ndarray], unseen_bodies: Sequence[np.ndarray],
                    exported_from: str = "latest", dtype: str = "bfloat16") -> dict[str, Any]:
    """The policy-file dict of a run's checkpoint (as :mod:`hmlib.experiments` saves it).

    ck: the checkpoint payload (identity fields + ``trainer`` with ``model``, ``obs_norm``,
    ``env_steps``); train_bodies / unseen_bodies: the run's two splits, each [n, 5, 5] ints.
    ``dtype``: storage of the actor's floating tensors ("bfloat16", "float16" or "float32")."""
    import torch

    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(_DTYPES)}, got {dtype!r}")
    trainer = ck.get("trainer")
    if not isinstance(trainer, dict) or "model" not in trainer or "obs_norm" not in trainer:
        raise ValueError("not a run checkpoint: it holds no trainer state (model, obs_norm)")
    cast = getattr(torch, dtype)

    def part(prefix: str) -> dict[str, Any]:
        return {k[len(prefix):]: (v.detach().to(cast) if v.is_floating_point() else v.detach()).clone()
                for k, v in trainer["model"].items() if k.startswith(prefix)}

    actor, critic = part("actor."), part("critic.")
    if not actor or not critic:
        raise ValueError("the checkpoint's model has no actor.* or no critic.* weights")
    rest = {k: v.detach().clone() for k, v in trainer["model"].items()
            if not k.startswith(("actor.", "critic."))}
    identity = {k: v for k, v in ck.items() if k not in NON_IDENTITY_KEYS}
    config = identity.get("config") or {}
    obs_norm = trainer["obs_norm"]
    return dict(
        kind=KIND, format=FORMAT, version=hmlib.__version__,
        task=str(ck["task"]), method=str(ck["method"]), seed=int(ck["seed"]), profile=str(ck["profile"]),
        robots=str(ck.get("robots", LEGACY_ROBOTS)), precision=str(ck.get("precision", "fp32")),
        phase="finetune" if ck.get("kind") == "finetune" else "train",
        iteration=int(ck["iteration"]), env_steps=int(trainer.get("env_steps", 0)),
        global_dim=int(obs_norm["global_dim"]), model_overrides=dict(config.get("model_overrides") or {}),
        exported_from=str(exported_from), identity=identity,
        train_bodies=_bodies_tensor(train_bodies), unseen_bodies=_bodies_tensor(unseen_bodies),
        actor=actor, critic=critic, model_rest=rest, actor_dtype=dtype, obs_norm=obs_norm,
        **({"reward_scaler": trainer["reward_scaler"]} if "reward_scaler" in trainer else {}),
        **({"continued_from": int(ck["continued_from"])} if ck.get("continued_from") is not None else {}),
    )


def as_exported(model: Any, dtype: str = "bfloat16") -> Any:
    """A copy of ``model`` (an ``ActorCritic``) whose actor and critic weights are rounded to
    ``dtype`` as :func:`from_checkpoint` stores them (kept in their own dtype): the policy a file
    of this model would hold, and what fine-tuning starts from. ``model`` is not changed."""
    import copy

    import torch

    out = copy.deepcopy(model)
    cast = getattr(torch, dtype)
    with torch.no_grad():
        for name, p in out.state_dict().items():
            if name.startswith(("actor.", "critic.")) and p.is_floating_point():
                p.copy_(p.to(cast).to(p.dtype))
    return out


def _bodies_tensor(bodies: Sequence[np.ndarray]) -> Any:
    import torch

    arr = np.stack([np.asarray(b, dtype=np.int64) for b in bodies]) if len(bodies) else np.zeros((0, 5, 5))
    return torch.as_tensor(arr.astype(np.int8))


# ----------------------------------------------------------------------------- loading


class Policy:
    """A loaded policy: the actor (float32 master weights, from the stored bf16 ones), its frozen
    observation statistics and the run's identity.

    Attributes: ``model`` (an ``ActorCritic``; its critic is the run's where the file has one,
    ``has_critic``, else untrained),
    ``obs_norm``, ``task``, ``method``, ``seed``, ``profile``, ``robots``, ``phase``, ``iteration``, ``env_steps``,
    ``global_dim``, ``identity`` (dict), ``meta`` (every non-tensor field of the file), ``path``;
    ``precision``: what the model computes in on this machine ("fp32" | "bf16", see :func:`load`);
    ``trained_precision``: what the run trained in (the file's ``precision``).
    """

    def __init__(self, data: dict[str, Any], model: Any, obs_norm: Any, path: Path | None = None) -> None:
        self.model, self.obs_norm, self.path = model, obs_norm, path
        self.task, self.method = str(data["task"]), str(data["method"])
        self.seed, self.profile, self.phase = int(data["seed"]), str(data["profile"]), str(data["phase"])
        self.robots = str(data.get("robots", dict(data["identity"]).get("robots", LEGACY_ROBOTS)))
        self.iteration, self.env_steps = int(data["iteration"]), int(data["env_steps"])
        self.global_dim = int(data["global_dim"])
        self.trained_precision = str(data.get("precision", "fp32"))
        self.has_critic = "critic" in data
        self.identity = dict(data["identity"])
        self._bodies = {"train": data["train_bodies"].numpy().astype(np.int64),
                        "unseen": data["unseen_bodies"].numpy().astype(np.int64)}
        self.meta = {k: v for k, v in data.items()
                     if k not in ("actor", "critic", "model_rest", "obs_norm", "train_bodies", "unseen_bodies")}

    @property
    def precision(self) -> str:
        """The precision the model computes in ("fp32" | "bf16")."""
        return str(self.model.precision)

    def set_precision(self, precision: str = "auto", device: str = "cpu") -> "Policy":
        """Compute in ``precision`` ("auto": the best of ``device``, :func:`hmlib.precision.for_use`);
        returns self."""
        from hmlib.precision import for_use

        self.model.set_precision(for_use(precision, device, self.trained_precision))
        return self

    def bodies(self, split: str) -> list[np.ndarray]:
        """The run's bodies of ``split`` ("train" | "unseen"), each [5, 5] int64."""
        if split not in self._bodies:
            raise ValueError(f"split must be 'train' or 'unseen', got {split!r}")
        return [b.copy() for b in self._bodies[split]]

    @property
    def own_split(self) -> str:
        """The split the policy was trained on ("train", or "unseen" for a fine-tuned policy): the
        bodies its per-body statistics (node_stats="body") belong to."""
        return "unseen" if self.phase == "finetune" else "train"

    def _own_index(self, bodies: Sequence[np.ndarray]) -> list[int | None]:
        own = self._bodies[self.own_split]
        return [next((j for j, o in enumerate(own) if np.array_equal(o, np.asarray(b))), None) for b in bodies]

    def normalizer(self, bodies: Sequence[np.ndarray], task: str | None = None, threads: int | None = None,
                   device: str = "cpu") -> Any:
        """The observation normaliser for evaluating ``bodies``: the frozen one; with per-body
        statistics (node_stats="body") a copy holding one set per body in ``bodies`` (its
        ``body_index`` is the position in ``bodies``): the run's own for its own bodies, the others
        gathered from a rollout of the frozen policy (:func:`hmlib.ppo.gather_obs_stats`, the
        run's ``n_steps`` steps of ``finetune_n_envs`` (or ``n_envs``) copies per body, reset with
        :data:`EVAL_SEED`, as ``transfer`` does for the unseen bodies). ``device`` ("cpu" | "cuda",
        :mod:`hmlib.device`): the simulator's arch and torch's device of that rollout (the model
        must be there: :func:`rollout` moves it)."""
        norm = self.obs_norm
        if norm.node_stats != "body":
            return norm
        from hmlib.ppo import gather_obs_stats
        from hmlib.sim import VecEnv

        out = norm.for_new_bodies(len(bodies))
        index = self._own_index(bodies)
        for i, j in enumerate(index):
            if j is not None:
                out.body_nodes[i].load_state_dict(norm.body_nodes[j].state_dict())
                out.body_globals[i].load_state_dict(norm.body_globals[j].state_dict())
        new = [i for i, j in enumerate(index) if j is None]
        if new:
            cfg = dict(self.identity.get("config") or {})
            ppo = dict(cfg.get("ppo") or {})
            copies = int(cfg.get("finetune_n_envs") or ppo.get("n_envs") or 1)
            fresh = [np.asarray(bodies[i]) for i in new]
            tmp = norm.for_new_bodies(len(fresh))
            env = VecEnv(task or self.task, fresh, copies=copies, seed=EVAL_SEED, arch=sim_arch(device),
                         threads=threads)
            try:
                gather_obs_stats(env, self.model, tmp, fresh, int(ppo.get("n_steps", 128)), EVAL_SEED, device)
            finally:
                env.close()
            for k, i in enumerate(new):
                out.body_nodes[i].load_state_dict(tmp.body_nodes[k].state_dict())
                out.body_globals[i].load_state_dict(tmp.body_globals[k].state_dict())
        return out

    def act(self, nodes: np.ndarray, globals_: np.ndarray, bodies: Sequence[np.ndarray],
            com: np.ndarray | None = None) -> np.ndarray:
        """Mean action [E, 25] (0 off the actuators) for raw observations nodes [E, 25, 8] and
        globals [E, G] of envs running ``bodies`` (one [5, 5] body per env), normalised with the
        frozen statistics. ``com`` [E, 2]: the robots' COM (``Obs.com``), needed by a policy trained
        with empty_inputs="paper" (``obs_norm.empty_inputs``), whose empty cells carry minus it.
        The env applies ``clip(1 + a, 0.6, 1.6)`` (``VecEnv.step``)."""
        import torch

        from hmlib.ppo import cell_masks, deterministic_action

        nodes, globals_ = np.asarray(nodes), np.asarray(globals_)
        if nodes.ndim != 3 or nodes.shape[1:] != (25, 8) or globals_.shape != (len(nodes), self.global_dim):
            raise ValueError(f"need nodes [E, 25, 8] and globals [E, {self.global_dim}], got {nodes.shape} and "
                             f"{globals_.shape}")
        if len(bodies) != len(nodes):
            raise ValueError(f"need one body per env: {len(bodies)} bodies for {len(nodes)} observations")
        body_index = None
        if self.obs_norm.node_stats == "body":  # per-body statistics: only the run's own bodies have them
            index = self._own_index(bodies)
            if any(j is None for j in index):
                raise ValueError(f"this policy normalises per body (node_stats=body) and has statistics only for "
                                 f"its {self.own_split} bodies; use evaluate() / normalizer(), which gather "
                                 f"them for other bodies")
            body_index = np.asarray(index, dtype=np.int64)
        n, g = self.obs_norm.normalize(nodes, globals_, cell_masks(bodies), body_index, com=com)
        with torch.no_grad():
            return deterministic_action(self.model, n, g, self.model.graphs(list(bodies))).numpy().astype(np.float64)

    def __repr__(self) -> str:
        return (f"Policy({self.task}, {self.method}, seed {self.seed}, profile {self.profile}, {self.robots} "
                f"robots, {self.phase} "
                f"iteration {self.iteration}, {self.env_steps} env steps, computing in {self.precision})")


def _refuse(path: Any, why: str) -> ValueError:
    return ValueError(f"{path}: {why}")


def check(data: Any, path: Any = "policy", *, method: str | None = None, task: str | None = None,
          global_dim: int | None = None) -> dict[str, Any]:
    """Check a loaded policy dict; returns it. ValueError naming the difference: not a policy file,
    a newer format, missing fields, or another method / task / global dimension than asked."""
    if not isinstance(data, dict) or data.get("kind") != KIND:
        hint = " (a run checkpoint? export it with `python -m hmlib export`)" if isinstance(data, dict) \
            and "trainer" in data else ""
        raise _refuse(path, f"not an hmlib policy file{hint}")
    fmt = data.get("format")
    if not isinstance(fmt, int) or fmt < 1:
        raise _refuse(path, f"bad format field {fmt!r}")
    if fmt > FORMAT:
        raise _refuse(path, f"written in policy format {fmt} by hmlib {data.get('version')}, newer than this "
                            f"hmlib {hmlib.__version__} reads (format {FORMAT}): update hmlib")
    missing = [k for k in _REQUIRED + (("critic", "model_rest") if fmt >= 2 else ()) if k not in data]
    if missing:
        raise _refuse(path, f"corrupt policy file: missing field(s) {', '.join(missing)}")
    for key, want in (("method", method), ("task", task), ("global_dim", global_dim)):
        if want is not None and data[key] != want:
            raise _refuse(path, f"{key} differs: the file holds a policy with {key} {data[key]!r}, "
                                f"{want!r} was asked for")
    if data["actor_dtype"] not in _DTYPES:
        raise _refuse(path, f"unknown actor_dtype {data['actor_dtype']!r}")
    return data


def load(path: str | Path, *, method: str | None = None, task: str | None = None,
         global_dim: int | None = None, precision: str = "auto", device: str = "cpu") -> Policy:
    """Load a policy file (``torch.load(weights_only=True)``, CPU) into a :class:`Policy`.

    ``method`` / ``task`` / ``global_dim``: when given, a file with another value is refused.
    ``precision``: what the model computes in, "auto" (default: bf16 where ``device`` has bf16
    units, else fp32, whatever the run trained in), "fp32" or "bf16"
    (:func:`hmlib.precision.for_use`); the file's own ``precision`` stays ``trained_precision``.
    ValueError (naming the problem) for a missing, unreadable, corrupt, non-policy or newer file."""
    from hmlib.precision import check as check_precision

    check_precision(precision)
    path = Path(path)
    data = read(path, method=method, task=task, global_dim=global_dim)
    return _build(data, path).set_precision(precision, device)


def _build(data: dict[str, Any], path: Path | None) -> Policy:
    import torch

    from hmlib.models import build
    from hmlib.ppo import ObsNormalizer

    try:
        with torch.random.fork_rng(devices=[]):  # building initialises weights: leave the global RNG as it was
            model = build(str(data["method"]), int(data["global_dim"]), **dict(data["model_overrides"]))
        model.load_state_dict(model_state(data, model.state_dict()))
        model.eval()
        obs_norm = ObsNormalizer(int(data["global_dim"]))
        obs_norm.load_state_dict(data["obs_norm"])
    except (RuntimeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise _refuse(path, f"corrupt policy file: its weights or statistics do not fit a {data['method']} "
                            f"actor ({exc})") from exc
    return Policy(data, model, obs_norm, path)


def _floats(part: dict[str, Any]) -> dict[str, Any]:
    return {k: (v.float() if v.is_floating_point() else v) for k, v in part.items()}


def start_weights(data: dict[str, Any]) -> dict[str, Any]:
    """The full model state dict (actor, critic, rest; floating tensors float32) of a policy dict of
    format >= 2: what fine-tuning starts from. ValueError for a file without a critic."""
    if "critic" not in data:
        raise ValueError(f"this policy file (format {data.get('format')}) holds no critic, which fine-tuning needs: "
                         "re-export it from its training checkpoint (`python -m hmlib export`) or retrain the run")
    return {**{f"actor.{k}": v for k, v in _floats(data["actor"]).items()},
            **{f"critic.{k}": v for k, v in _floats(data["critic"]).items()},
            **{k: v.clone() for k, v in dict(data.get("model_rest") or {}).items()}}


def model_state(data: dict[str, Any], initial: dict[str, Any]) -> dict[str, Any]:
    """The model state dict a policy dict gives (floating tensors float32): :func:`start_weights`
    for a file with its critic; for an actor-only file (format 1) ``initial`` (a freshly built
    model's state dict: its critic stays untrained) with the file's actor."""
    if "critic" in data:
        return start_weights(data)
    return {**initial, **{f"actor.{k}": v for k, v in _floats(data["actor"]).items()}}


def read(path: str | Path, **expect: Any) -> dict[str, Any]:
    """The checked dict of a policy file (``torch.load(weights_only=True)``, CPU; ``expect``:
    ``method`` / ``task`` / ``global_dim`` as :func:`check` takes them). ValueError (naming the
    problem) for a missing, unreadable, corrupt, non-policy or newer file."""
    import pickle
    import zipfile

    import torch

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such policy file (export one with `python -m hmlib export ...`)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        raise _refuse(path, f"cannot be read as a policy file (corrupt or not a torch file): {exc}") from exc
    return check(data, path, **expect)


# ----------------------------------------------------------------------------- bodies


def parse_bodies(entries: Any, source: str = "bodies") -> list[np.ndarray]:
    """A list of 5x5 bodies from JSON data: each entry a 5x5 list of ints, five digit strings such as
    "33300" (top row first), or a robot-set entry ``{"body": ...}``. Every body is validated
    (:func:`hmlib.morphology.validate_body`); ValueError names the index and the problem."""
    from hmlib.morphology import validate_body

    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{source}: expected a non-empty JSON list of 5x5 bodies")
    out = []
    for i, entry in enumerate(entries):
        try:
            grid = entry.get("body") if isinstance(entry, dict) else entry
            if isinstance(grid, list) and grid and all(isinstance(r, str) for r in grid):
                if len(grid) != 5 or any(len(r) != 5 or not r.isdigit() for r in grid):
                    raise ValueError(f"as strings a body must be 5 rows of 5 digits, got {grid!r}")
                grid = [[int(c) for c in r] for r in grid]
            if not isinstance(grid, list) or not all(isinstance(r, list) for r in grid) \
                    or not all(isinstance(v, int) and not isinstance(v, bool) for r in grid for v in r):
                raise ValueError(f"a body must be 5 lists of 5 ints or 5 strings of 5 digits, got {grid!r}")
            if len(grid) != 5 or any(len(r) != 5 for r in grid):
                raise ValueError(f"body must be 5x5, got rows of lengths {[len(r) for r in grid]}")
            out.append(validate_body(np.array(grid, dtype=np.int64), shape=(5, 5)))
        except ValueError as exc:
            raise ValueError(f"{source}: body {i}: {exc}") from None
    return out


def read_bodies(path: str | Path, split: str | None = None) -> list[np.ndarray]:
    """Bodies of a JSON file: a robot-set file (``hmlib/data/robots/*.json``: its ``split``, or train
    then unseen when None) or a plain JSON list of grids (see :func:`parse_bodies`)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read bodies as JSON ({exc})") from None
    if isinstance(doc, dict):
        if "train" not in doc and "unseen" not in doc:
            raise ValueError(f"{path}: a JSON object must be a robot-set file (with 'train' / 'unseen' lists)")
        splits = [split] if split else ["train", "unseen"]
        bad = [s for s in splits if s not in ("train", "unseen")]
        if bad:
            raise ValueError(f"split must be 'train' or 'unseen', got {bad[0]!r}")
        entries = [e for s in splits for e in doc.get(s, [])]
        return parse_bodies(entries, f"{path} ({'+'.join(splits)})")
    if split:
        raise ValueError(f"{path} is a plain list of bodies: it has no {split!r} split")
    return parse_bodies(doc, str(path))


def body_strings(body: np.ndarray) -> str:
    """A 5x5 body as its five rows of digits, top row first, separated by spaces ("33333 33033 ...")."""
    return " ".join("".join(str(int(v)) for v in row) for row in np.asarray(body))


# ----------------------------------------------------------------------------- evaluation


def catcher_eval_offsets(episodes: int) -> np.ndarray:
    """The Catcher-v0 package offsets of evaluation episodes 0..episodes-1 (episode j: Evogym's draw
    from ``Random(EVAL_SEED + j)``): [episodes, 2] int64 (ox, oy)."""
    from hmlib.sim.env import draw_catcher_offsets

    return np.array([draw_catcher_offsets(random.Random(EVAL_SEED + j)) for j in range(int(episodes))],
                    dtype=np.int64).reshape(-1, 2)


def catcher_reset_options(offsets: np.ndarray, n_bodies: int) -> dict[str, np.ndarray]:
    """The ``env.reset`` keywords that give episode j of every body the package offset ``offsets[j]``
    ([episodes, 2]) in a VecEnv of ``n_bodies`` bodies x ``episodes`` copies (env e: body e // episodes,
    episode e % episodes)."""
    return {"catcher_offsets": np.tile(np.asarray(offsets, dtype=np.int64), (int(n_bodies), 1))}


def make_evaluator(task: str, bodies: Sequence[np.ndarray], episodes: int = 1, max_steps: int | None = None,
                   threads: int | None = None, device: str = "cpu") -> Any:
    """The project's evaluation (:class:`hmlib.ppo.Evaluator`) of ``bodies``: one VecEnv with
    ``episodes`` copies per body reset with :data:`EVAL_SEED`; on Catcher-v0 episode index j of every
    body gets the package offsets drawn like Evogym from ``Random(EVAL_SEED + j)``."""
    from hmlib.ppo import Evaluator
    from hmlib.sim import VecEnv

    k = int(episodes)
    env = VecEnv(task, list(bodies), copies=k, seed=EVAL_SEED, arch=sim_arch(device), threads=threads)
    options = None
    if task == "Catcher-v0":
        options = catcher_reset_options(catcher_eval_offsets(k), len(bodies))
    return Evaluator(env, list(bodies), episodes=k, seed=EVAL_SEED, max_steps=max_steps, reset_options=options)


@dataclass
class Rollouts:
    """What :func:`rollout` measured: returns / lengths [n_bodies, episodes]; per body, its first
    episode's robot positions [T, 2, n] and package positions [T, 2, m] (None without a package)."""
    returns: np.ndarray
    lengths: np.ndarray
    robot_pos: list[np.ndarray]
    package_pos: list[np.ndarray | None]


def _check_eval_args(policy: Policy, task: str | None, bodies: Any, episodes: int) -> tuple[str, list[np.ndarray]]:
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a hmlib.policies.Policy (see load), got {type(policy).__name__}")
    task = policy.task if task is None else task
    if task not in hmlib.TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(hmlib.TASKS)}")
    if task != policy.task:
        raise ValueError(f"the policy was trained on {policy.task}, not {task}")
    if isinstance(bodies, str):
        bodies = policy.bodies(bodies)
    from hmlib.morphology import validate_body

    if bodies is None or len(bodies) == 0:
        raise ValueError("no bodies to evaluate")
    checked = []
    for i, b in enumerate(bodies):
        try:
            checked.append(validate_body(b, shape=(5, 5)))
        except ValueError as exc:
            raise ValueError(f"body {i}: {exc}") from None
    if not isinstance(episodes, (int, np.integer)) or isinstance(episodes, bool) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    return task, checked


def rollout(policy: Policy, task: str | None, bodies: Sequence[np.ndarray] | str, episodes: int = 1,
            stochastic: bool = False, seed: int = 0, max_steps: int | None = None, record: bool = False,
            threads: int | None = None, device: str = "cpu") -> Rollouts:
    """Run the project's Evaluator with ``policy`` (see :func:`evaluate`); with ``record`` also keep
    every body's first-episode positions. ``bodies`` may be "train" / "unseen" (the policy's).
    ``device`` ("cpu" | "cuda"): simulator and model there (the policy's model is moved back to
    the CPU afterwards)."""
    task, bodies = _check_eval_args(policy, task, bodies, episodes)
    device = check_device(device)
    if device != "cpu":
        policy.model.to(device)
    try:
        return _rollout(policy, task, bodies, episodes, stochastic, seed, max_steps, record, threads, device)
    finally:
        if device != "cpu":
            policy.model.to("cpu")


def _rollout(policy: Policy, task: str, bodies: list[np.ndarray], episodes: int, stochastic: bool, seed: int,
             max_steps: int | None, record: bool, threads: int | None, device: str) -> Rollouts:
    import torch

    obs_norm = policy.normalizer(bodies, task, threads=threads, device=device)
    ev = make_evaluator(task, bodies, episodes, max_steps=max_steps, threads=threads, device=device)
    env = ev.env
    firsts = [b * int(episodes) for b in range(len(bodies))]  # env of each body's episode 0
    has_pkg = task in ("Pusher-v0", "Carrier-v0", "Catcher-v0")
    robot: list[list[np.ndarray]] = [[] for _ in bodies]
    pkg: list[list[np.ndarray]] = [[] for _ in bodies]

    def observe(_t: int, live: np.ndarray) -> None:
        for b, e in enumerate(firsts):
            if live[e] or _t == 0:
                robot[b].append(env.object_positions("robot", e))
                if has_pkg:
                    pkg[b].append(env.object_positions("package", e))

    gen = torch.Generator(device=device).manual_seed(int(seed)) if stochastic else None
    try:
        returns = ev.evaluate(policy.model, obs_norm, device, stochastic=bool(stochastic), generator=gen,
                              observer=observe if record else None)
        lengths = ev.episode_lengths.copy()
    finally:
        env.close()
    return Rollouts(returns, lengths, [np.stack(r) for r in robot] if record else [],
                    [np.stack(p) if p else None for p in pkg] if record else [])


def evaluate(policy: Policy, task: str | None = None, bodies: Sequence[np.ndarray] | str = "train",
             episodes: int = 1, stochastic: bool = False, seed: int = 0, gif_dir: str | Path | None = None,
             max_steps: int | None = None, threads: int | None = None, gif_every: int = 5,
             device: str = "cpu") -> Any:
    """Evaluate ``policy`` on ``bodies`` (list of 5x5 grids, or "train" / "unseen": the run's own);
    returns a pandas DataFrame, one row per body.

    The protocol is the project's (:class:`hmlib.ppo.Evaluator`): ``episodes`` episodes per body
    from resets with :data:`EVAL_SEED` (Catcher-v0: the fixed package offsets per episode index),
    frozen observation statistics (per-body ones for bodies not the run's own: see
    :meth:`Policy.normalizer`), mean actions, or with ``stochastic`` actions sampled with the
    policy's fixed std (0.9) from a torch Generator seeded with ``seed``. ``task`` defaults to the
    policy's (another task is refused). ``gif_dir``: one GIF per body of its first episode.
    Columns: body, grid (the body's rows), return (mean over episodes), return_std, episode_length
    (mean), episodes, stochastic, task, method, seed, profile, robots, phase, iteration, precision
    (what the model computed in, :attr:`Policy.precision`). Bad bodies raise
    ValueError naming their index before any simulation. ``device`` ("cpu" | "cuda",
    :mod:`hmlib.device`): the simulator's arch and torch's device."""
    import pandas as pd

    r = rollout(policy, task, bodies, episodes, stochastic, seed, max_steps, record=gif_dir is not None,
                threads=threads, device=device)
    task = policy.task if task is None else task
    grids = policy.bodies(bodies) if isinstance(bodies, str) else [np.asarray(b) for b in bodies]
    df = pd.DataFrame(dict(
        body=np.arange(len(grids)), grid=[body_strings(b) for b in grids], **{"return": r.returns.mean(axis=1)},
        return_std=r.returns.std(axis=1), episode_length=r.lengths.mean(axis=1), episodes=int(episodes),
        stochastic=bool(stochastic), task=task, method=policy.method, seed=policy.seed, profile=policy.profile,
        robots=policy.robots, phase=policy.phase, iteration=policy.iteration, precision=policy.precision))
    if gif_dir is not None:
        from hmlib.sim.render import rollout_frames, save_gif

        for b, grid in enumerate(grids):
            titles = [f"body {b}  return {r.returns[b, 0]:.2f}  step {t}" for t in range(len(r.robot_pos[b]))]
            frames = rollout_frames(task, grid, r.robot_pos[b], r.package_pos[b], every=gif_every, titles=titles)
            save_gif(frames, Path(gif_dir) / f"body{b}.gif", fps=20, colors=32)
    return df


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    """Options of ``evaluate``."""
    parser.add_argument("--policy", default=None,
                        help="policy file (else found from --task/--method/--seed/--profile/--robots)")
    parser.add_argument("--task", default=None, choices=list(hmlib.TASKS))
    parser.add_argument("--method", default=None, help="method of the exported run (hm-d, hm-n, ...)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    parser.add_argument("--profile", default="cpu",
                        help="run profile (default cpu), overrides included as the run named it (cpu+node_stats=body)")
    parser.add_argument("--robots", default=None, choices=["default", "paper", "hmlib"],
                        help="the run's robot set (default: the task's default, as the runs resolve it)")
    parser.add_argument("--finetune", action="store_true", help="the fine-tuned policy (seed<S>-finetune.pt)")
    parser.add_argument("--results-dir", default="results", help="results root holding policies/ (default results/)")
    parser.add_argument("--bodies", default=None, metavar="FILE.json",
                        help="robot-set file or JSON list of 5x5 grids (lists of ints or 5 strings like \"33300\")")
    parser.add_argument("--split", default=None, choices=["train", "unseen"],
                        help="the policy's own bodies of this split (default train), or this split of a robot-set "
                             "--bodies file")
    parser.add_argument("--episodes", type=int, default=1, help="episodes per body (default 1)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions with the fixed std 0.9")
    parser.add_argument("--action-seed", type=int, default=0, help="seed of the sampled actions (default 0)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap on episode length (default: the task's)")
    parser.add_argument("--gif", default=None, metavar="DIR", help="write one GIF per body (first episode) here")
    parser.add_argument("--csv", default=None, metavar="FILE", help="write the per-body table as CSV")
    parser.add_argument("--threads", type=int, default=None, help="simulator threads (default HMLIB_THREADS or 2)")
    add_precision_argument(parser)
    add_device_argument(parser)


def run(args: argparse.Namespace) -> int:
    """``python -m hmlib evaluate``; ValueError -> message on stderr, exit 2."""
    from hmlib.storage import policy_path

    try:
        device = check_device(getattr(args, "device", "cpu"))
        if args.policy:
            path = Path(args.policy)
        else:
            if not args.task or not args.method:
                raise ValueError("give --policy FILE, or --task and --method (with --seed, --profile, --robots) of an "
                                 "exported run")
            from hmlib.config import get_profile

            profile = get_profile(args.profile).name  # the run's spelling of any overrides (ValueError if bad)
            path = policy_path(args.results_dir, profile, args.task, args.method, args.seed, args.finetune,
                               robots=args.robots)
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        if args.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {args.seed}")
        if args.bodies:
            bodies: Any = read_bodies(args.bodies, args.split)
        else:
            bodies = args.split or "train"
        policy = load(path, method=args.method, task=args.task, precision=getattr(args, "precision", "auto"),
                      device=device)
        if args.threads:
            from hmlib.ppo import set_threads

            set_threads(args.threads)
        df = evaluate(policy, args.task, bodies, episodes=args.episodes, stochastic=args.stochastic,
                      seed=args.action_seed, gif_dir=args.gif, max_steps=args.max_steps, threads=args.threads,
                      device=device)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{policy} on {len(df)} bodies, {args.episodes} episode(s) each, "
          f"{'sampled' if args.stochastic else 'mean'} actions")
    print(df[["body", "grid", "return", "return_std", "episode_length"]].to_string(index=False))
    print(f"mean return {df['return'].mean():.4f}")
    if args.csv:
        Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
        df.to_csv(args.csv, index=False)
        print(f"wrote {args.csv}")
    if args.gif:
        print(f"GIFs in {args.gif}")
    return 0
