"""What every runner shares: name checks, the run's profile, seeds, threads, bodies, simulators,
models and evaluators, and the prologue that opens a trained run."""
from __future__ import annotations

import dataclasses
import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import hmlib
from hmlib.config import Profile, get_profile, parse_overrides, profile_with_overrides, threads_from_env
from hmlib.device import check_device
from hmlib.experiments.identity import RunIdentity
from hmlib.robots import resolve_robots
from hmlib.storage import checkpoint_path, load_checkpoint, read_status

KNOWN_METHODS: tuple[str, ...] = hmlib.ALL_METHODS
HM_METHODS: tuple[str, ...] = hmlib.HM_METHODS
#: the checkpoint sources of a trained run: the final weights, or those of its best evaluation
CHECKPOINT_SOURCES: tuple[str, ...] = ("latest", "best")


def validate(task: str, method: str, seed: int, profile: str) -> Profile:
    """Check the names of a run before any work; returns the profile. ValueError otherwise."""
    if task not in hmlib.TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(hmlib.TASKS)}")
    if method not in KNOWN_METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(KNOWN_METHODS)}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    return get_profile(profile)


def run_profile(task: str, method: str, seed: int, profile: str, overrides: Any = None,
                iterations: int | None = None) -> Profile:
    """:func:`validate`, then the PPO ``overrides`` (``["field=value", ...]`` or a parsed dict;
    the profile's name then carries them) and the ``iterations`` override; the profile as ``method``
    uses it (:meth:`hmlib.config.Profile.for_method`: its model options are the network's)."""
    prof = validate(task, method, seed, profile)
    if overrides:
        prof = profile_with_overrides(prof, parse_overrides(overrides) if not isinstance(overrides, dict)
                                      else overrides)
    return with_iterations(prof, iterations).for_method(method)


def with_iterations(prof: Profile, iterations: int | None) -> Profile:
    """The profile with ``iterations`` training iterations (recorded in the checkpoint's config)."""
    if iterations is None:
        return prof
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    return dataclasses.replace(prof, iterations=int(iterations))


def check_source(source: str, allowed: Sequence[str] = CHECKPOINT_SOURCES) -> str:
    """``source`` if it is one of ``allowed`` (ValueError naming them otherwise)."""
    if source not in allowed:
        raise ValueError(f"source must be {' or '.join(repr(s) for s in allowed)}, got {source!r}")
    return source


def derived_seed(*parts: int) -> int:
    """A 32-bit seed derived from ``parts`` (numpy's SeedSequence): the run's other random streams."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def unseen_seeds(seed: int) -> tuple[int, int]:
    """(env seed, statistics-rollout seed) of the unseen bodies: the fine-tuning envs' seed and the
    seed of the rollout that gathers their per-body statistics (transfer and zero-shot share them)."""
    return derived_seed(seed, 2) % (2 ** 31), derived_seed(seed, 3) % (2 ** 31)


def setup_threads(threads: int | None, profile: Profile) -> int:
    """Set torch's and (through env HMLIB_THREADS) Taichi's threads of this process; returns the count."""
    from hmlib.ppo import set_threads

    n = int(threads) if threads else threads_from_env(profile.threads)
    os.environ["HMLIB_THREADS"] = str(n)
    set_threads(n)
    return n


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    import torch

    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def robot_bodies(task: str, split: str, n: int, robots: str | None = None) -> list[np.ndarray]:
    """The first ``n`` bodies [5, 5] of the task's robot set ``robots`` ("paper" | "hmlib" | None =
    the task's default), ``split`` = "train" or "unseen"."""
    from hmlib.robots import load_robot_set

    robots = resolve_robots(task, robots)
    rs = load_robot_set(task, robots=robots)
    bodies = list(rs.train if split == "train" else rs.unseen)
    if n > len(bodies):
        raise ValueError(f"profile wants {n} {split} bodies but the {task} {robots} robot set has {len(bodies)}")
    return [np.asarray(b, dtype=np.int64) for b in bodies[:n]]


def make_vecenv(task: str, bodies: Sequence[np.ndarray], copies: int, seed: int, threads: int,
                arch: str = "cpu") -> Any:
    """The batched simulator (``hmlib.sim.VecEnv``) over ``bodies`` x ``copies``."""
    from hmlib.sim import VecEnv

    return VecEnv(task, bodies, copies=copies, seed=seed, arch=arch, threads=threads)


def close_envs(*envs: Any) -> None:
    """Free the simulators' Taichi memory (VecEnv.close) where they support it."""
    for e in envs:
        close = getattr(e, "close", None)
        if callable(close):
            close()


def build_model(method: str, global_dim: int, overrides: dict[str, Any]) -> Any:
    """The actor-critic of ``method`` (``hmlib.models.build``)."""
    from hmlib.models import build

    return build(method, global_dim, **overrides)


def model_with(weights: dict[str, Any], obs_norm_state: dict[str, Any], method: str, global_dim: int,
               profile: Profile, device: str = "cpu") -> tuple[Any, Any]:
    """(actor-critic with ``weights``, observation normaliser with ``obs_norm_state``) on ``device``;
    the precision is the caller's to set."""
    from hmlib.ppo import ObsNormalizer

    model = build_model(method, global_dim, profile.model_overrides).to(device)
    model.load_state_dict(weights)
    obs_norm = ObsNormalizer(global_dim)
    obs_norm.load_state_dict(obs_norm_state)
    return model, obs_norm


def eval_episodes(task: str, profile: Profile) -> int:
    """Evaluation episodes per body: Catcher's ``catcher_eval_episodes`` (its package offsets), else 1."""
    return profile.catcher_eval_episodes if task == "Catcher-v0" else 1


def run_evaluator(task: str, bodies: Sequence[np.ndarray], profile: Profile, threads: int,
                  device: str = "cpu") -> Any:
    """The run's evaluation: :func:`hmlib.policies.make_evaluator` (fixed seed; Catcher offsets fixed
    per episode index) with the profile's episodes and step cap; ``device``: "cpu" | "cuda" (its
    simulator's arch, :func:`hmlib.device.sim_arch`)."""
    from hmlib.policies import make_evaluator

    return make_evaluator(task, bodies, eval_episodes(task, profile), max_steps=profile.eval_max_steps,
                          threads=threads, device=device)


def zero_shot_evaluator(task: str, profile: Profile, seed: int, robots: str, threads: int,
                        device: str = "cpu") -> Any:
    """The run's zero-shot evaluation on its unseen bodies (:class:`hmlib.zeroshot.ZeroShot`), with
    the fine-tuning's envs per body and the transfer's seeds, so that the zero-shot of the final
    policy is the transfer's iteration 0."""
    from hmlib.zeroshot import ZeroShot

    env_seed, stats_seed = unseen_seeds(seed)
    return ZeroShot(task, robot_bodies(task, "unseen", profile.n_unseen_bodies, robots),
                    copies=profile.finetune_n_envs or profile.ppo.n_envs, n_steps=profile.ppo.n_steps,
                    env_seed=env_seed, stats_seed=stats_seed, episodes=eval_episodes(task, profile),
                    max_steps=profile.eval_max_steps, threads=threads, device=device)


def train_identity(task: str, method: str, seed: int, prof: Profile, robots: str, device: str = "cpu") -> RunIdentity:
    """The identity of the training run of (task, method, seed, profile, robots): what its
    checkpoints and policy file must carry."""
    return RunIdentity.of("train", task, method, seed, prof, robot_bodies(task, "train", prof.n_train_bodies, robots),
                          robots, device)


def run_command(stage: str, task: str, method: str, seed: int, profile: str, robots: str) -> str:
    """The command line that runs ``stage`` ("train" | "transfer") of a run (for messages)."""
    return (f"python -m hmlib {stage} --task {task} --method {method} --seed {seed} --profile '{profile}' "
            f"--robots {robots}")


@dataclass
class TrainedRun:
    """A trained run opened for analysis: its profile, robot set, checkpoint folder and identity."""

    task: str
    method: str
    seed: int
    prof: Profile
    robots: str
    ck_dir: Path           # checkpoint_path(...): latest.pt, best.pt, train.json
    identity: RunIdentity  # the training run's (checkpoints and policy files are checked against it)
    threads: int

    def train_command(self) -> str:
        """The command that trains this run (for messages)."""
        return run_command("train", self.task, self.method, self.seed, self.prof.name, self.robots)

    def checkpoint(self, source: str, what: str) -> tuple[dict[str, Any], Path]:
        """(payload, path) of the training checkpoint ``<source>.pt``, checked against the run's
        identity; ValueError saying what to run when it is missing (``what``: the asking runner)."""
        path = self.ck_dir / f"{check_source(source)}.pt"
        if not path.exists():
            raise ValueError(f"{what} needs a training checkpoint: {path} does not exist (run `{self.train_command()}`)")
        payload = load_checkpoint(path)
        # an analysis computes in its own precision: only who the run is matters here
        dataclasses.replace(self.identity, precision=str(payload.get("precision", "fp32"))).check(payload, path)
        return payload, path

    def trained_iteration(self, fallback: int) -> int:
        """How far the run had trained: its status file's iteration, else ``fallback``."""
        status = read_status(self.ck_dir / "train.json")
        return int(status["iteration"]) if status else int(fallback)


def open_trained(task: str, method: str, seed: int, profile: str, *, checkpoint_dir: str | Path,
                 overrides: Any = None, iterations: int | None = None, robots: str | None = None,
                 threads: int | None = None, device: str = "cpu") -> TrainedRun:
    """The prologue of every runner that reads a trained run (zero-shot, attention): checks the
    names, profile, device and threads, and resolves the robot set and the checkpoint folder."""
    prof = run_profile(task, method, seed, profile, overrides, iterations)
    robots = resolve_robots(task, robots)
    check_device(device)
    n_threads = setup_threads(threads, prof)
    return TrainedRun(task, method, int(seed), prof, robots,
                      checkpoint_path(checkpoint_dir, prof.name, task, method, seed, robots),
                      train_identity(task, method, seed, prof, robots, device), n_threads)
