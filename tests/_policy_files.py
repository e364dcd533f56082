"""Test helper: policy files of untrained models (no training, no simulation), for the policy and
notebook tests. ``fake_checkpoint`` mimics what hmlib.experiments saves; ``fake_policy`` writes
the exported file where ``hmlib.storage.policy_path`` puts it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hmlib import storage
from hmlib import experiments as ex
from hmlib import policies
from hmlib.config import get_profile
from hmlib.models import build
from hmlib.ppo import ObsNormalizer
from hmlib.robots import resolve_robots
from hmlib.sim.tasks import task_spec

def fake_checkpoint(task: str, method: str, seed: int = 0, profile: str = "smoke", kind: str = "train",
                    torch_seed: int = 0, robots: str | None = None) -> tuple[dict, object]:
    """(checkpoint dict, model) of an untrained ``method`` model with non-trivial obs statistics."""
    prof = get_profile(profile)
    g = int(task_spec(task).global_dim)
    torch.manual_seed(torch_seed)
    model = build(method, g, **prof.model_overrides)
    norm = ObsNormalizer(g)
    rng = np.random.default_rng(torch_seed)
    norm.update(rng.normal(0.1, 0.3, (40, 25, 8)), rng.normal(0.0, 2.0, (40, g)), rng.random((40, 25)) > 0.4)
    split = "train" if kind == "train" else "unseen"
    n = prof.n_train_bodies if kind == "train" else prof.n_unseen_bodies
    robots = resolve_robots(task, robots)
    bodies = ex.robot_bodies(task, split, n, robots)
    ck = dict(kind=kind, task=task, method=method, seed=seed, profile=prof.name, robots=robots, config=prof.to_dict(),
              bodies=torch.as_tensor(np.stack(bodies)), format=1, iteration=3, complete=True, best_mean=0.0,
              eval_mean=0.0, wall_s=1.0, version="test",
              trainer=dict(model=model.state_dict(), obs_norm=norm.state_dict(), env_steps=123))
    return ck, model


def fake_policy(results_dir: Path, task: str, method: str, seed: int = 0, profile: str = "smoke",
                finetune: bool = False, robots: str | None = None) -> Path:
    """Write an untrained policy file at ``policy_path(results_dir, ...)``; returns the path."""
    ck, _ = fake_checkpoint(task, method, seed, profile, "finetune" if finetune else "train", robots=robots)
    prof = get_profile(profile)
    train = ex.robot_bodies(task, "train", prof.n_train_bodies, robots)
    unseen = ex.robot_bodies(task, "unseen", prof.n_unseen_bodies, robots)
    path = storage.policy_path(results_dir, profile, task, method, seed, finetune, robots=robots)
    storage.save_checkpoint(path, policies.from_checkpoint(ck, train, unseen))
    return path
