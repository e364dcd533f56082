"""Exported policies: a run's policy file written from its checkpoint, and what the grid asks of
the committed files."""
from __future__ import annotations

from pathlib import Path

from hmlib.config import Profile
from hmlib.experiments.common import check_source, robot_bodies, run_command, validate
from hmlib.robots import resolve_robots
from hmlib.storage import checkpoint_path, load_checkpoint, policy_path, save_checkpoint


def export_policy(task: str, method: str, seed: int = 0, profile: str = "cpu", finetune: bool = False,
                  source: str = "latest", results_dir: str | Path = "results",
                  checkpoint_dir: str | Path = "checkpoints", robots: str | None = None) -> Path:
    """Write the policy file of a run's checkpoint; returns its path
    (:func:`hmlib.storage.policy_path`; format: :mod:`hmlib.policies`).

    ``finetune``: the fine-tuning checkpoint (``finetune_<source>.pt``) instead of training's
    (``<source>.pt``); ``source``: "latest" (the final weights) or "best". The other split's bodies
    come from the run's robot set ``robots`` (None: the task's default, as the runs resolve it);
    ``profile`` is the run's profile name, overrides included (``cpu+node_stats=body``). Runs at the
    end of every finished train / transfer run."""
    from hmlib.policies import from_checkpoint

    prof = validate(task, method, seed, profile)
    robots = resolve_robots(task, robots)
    check_source(source)
    name = f"{'finetune_' if finetune else ''}{source}"
    src = checkpoint_path(checkpoint_dir, prof.name, task, method, seed, robots) / f"{name}.pt"
    if not src.exists():
        stage = "transfer" if finetune else "train"
        command = run_command(stage, task, method, seed, prof.name, robots)
        raise ValueError(f"no checkpoint {src} to export: run `{command}` first (or pass --checkpoint-dir)")
    ck = load_checkpoint(src)
    want = dict(kind="finetune" if finetune else "train", task=task, method=method, seed=int(seed), profile=prof.name,
                robots=robots)
    diff = [f"{k}: checkpoint has {ck.get(k)!r}, asked for {v!r}" for k, v in want.items() if ck.get(k) != v]
    if diff:
        raise ValueError(f"checkpoint {src} is not the asked run: " + "; ".join(diff))
    cfg = ck.get("config") or {}
    n_train = int(cfg.get("n_train_bodies", prof.n_train_bodies))
    n_unseen = int(cfg.get("n_unseen_bodies", prof.n_unseen_bodies))
    own = [b for b in ck["bodies"].numpy()]
    train_b = robot_bodies(task, "train", n_train, robots) if finetune else own
    unseen_b = own if finetune else robot_bodies(task, "unseen", n_unseen, robots)
    out = policy_path(results_dir, prof.name, task, method, seed, finetune, robots=robots)
    save_checkpoint(out, from_checkpoint(ck, train_b, unseen_b, exported_from=name))
    print(f"exported {src.name} ({want['kind']} iteration {int(ck['iteration'])}) -> {out} "
          f"({out.stat().st_size / 1e6:.2f} MB)")
    return out


def export_if_missing(results_dir: str | Path, checkpoint_dir: str | Path, prof: Profile, task: str, method: str,
                      seed: int, finetune: bool, robots: str) -> None:
    """A complete run found again (``--resume``): export its policy if the file is not there yet."""
    if not policy_path(results_dir, prof.name, task, method, seed, finetune, robots=robots).exists():
        export_policy(task, method, seed, prof.name, finetune=finetune, results_dir=results_dir,
                      checkpoint_dir=checkpoint_dir, robots=robots)


def policy_exported(results_dir: str | Path, profile: str, task: str, method: str, seed: int,
                    finetune: bool = False, robots: str | None = None) -> bool:
    """Whether the run's exported policy file exists (:func:`hmlib.storage.policy_path`:
    ``<results>/policies/<profile>/<robots>/<task>/<method>/seed<S>[-finetune].pt``)."""
    return policy_path(results_dir, profile, task, method, seed, finetune, robots).is_file()


def policy_fine_tunable(results_dir: str | Path, prof: Profile, task: str, method: str, seed: int,
                        robots: str | None = None) -> bool:
    """Whether the run's committed policy file can start its fine-tuning without a checkpoint: it
    holds the critic (format 2) and the finished training (the profile's last iteration)."""
    from hmlib.policies import read

    path = policy_path(results_dir, prof.name, task, method, seed, False, robots)
    try:
        data = read(path, method=method, task=task)
    except ValueError:
        return False
    return "critic" in data and data["phase"] == "train" and int(data["iteration"]) == prof.iterations
