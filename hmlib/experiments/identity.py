"""A run's identity: what its checkpoints and policy files carry, and the check that refuses a
checkpoint of another run."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hmlib.config import PPOConfig, Profile
from hmlib.precision import resolve as resolve_precision


@dataclass
class RunIdentity:
    """Who a run is. ``to_dict()`` is the identity part of its checkpoints (and of the policy files
    exported from them); :meth:`check` refuses a checkpoint of another run."""

    kind: str             # "train" | "finetune"
    task: str
    method: str
    seed: int
    profile: str          # the profile's name (it carries any overrides: cpu+node_stats=body)
    robots: str           # "paper" | "hmlib"
    precision: str        # what this machine computes the run in ("fp32" | "bf16"), recorded per row
    config: dict[str, Any]  # Profile.to_dict()
    bodies: Any           # torch int64 [n, 5, 5]: the stage's bodies
    source: str | None = None  # fine-tuning: the training weights it started from ("latest" | "best")
    train_iteration: int | None = None  # fine-tuning: the training iteration it started from

    @classmethod
    def of(cls, kind: str, task: str, method: str, seed: int, profile: Profile, bodies: Sequence[np.ndarray],
           robots: str, device: str = "cpu", source: str | None = None,
           train_iteration: int | None = None) -> "RunIdentity":
        """The identity of a stage of this run on ``device`` (its precision resolved there; the
        profile as ``method`` uses it, :meth:`hmlib.config.Profile.for_method`)."""
        import torch

        return cls(kind, task, method, int(seed), profile.name, robots,
                   resolve_precision(profile.ppo.precision, device), profile.for_method(method).to_dict(),
                   torch.as_tensor(np.stack(bodies).astype(np.int64)), source,
                   None if train_iteration is None else int(train_iteration))

    def to_dict(self) -> dict[str, Any]:
        """The checkpoint's identity fields (``source`` and ``train_iteration`` only for a fine-tuning)."""
        out = dict(kind=self.kind, task=self.task, method=self.method, seed=self.seed, profile=self.profile,
                   robots=self.robots, precision=self.precision, config=self.config, bodies=self.bodies)
        if self.source is not None:
            out["source"] = self.source
        if self.train_iteration is not None:
            out["train_iteration"] = self.train_iteration
        return out

    def check(self, ck: dict[str, Any], path: Path) -> None:
        """Refuse a checkpoint (or a policy file's identity with ``bodies``) of another
        task/method/seed/profile/config/body set, with a message naming the difference.

        The compute precision is the machine's, not the run's: a checkpoint trained in another
        precision (a work tree moved to a CPU of the other kind) belongs to the run, and the run goes
        on in this machine's (``self.precision``), said in the log; each row records its own."""
        problems = []
        if ck.get("precision", "fp32") != self.precision:
            print(f"{path}: trained in {ck.get('precision', 'fp32')}; this machine computes in {self.precision} "
                  f"(precision {(self.config or {}).get('ppo', {}).get('precision', 'auto')}): going on in "
                  f"{self.precision}, each row records its precision")
        for key in ("kind", "task", "method", "seed", "profile", "robots"):
            if ck.get(key) != getattr(self, key):
                problems.append(f"{key}: checkpoint has {ck.get(key)!r}, this run wants {getattr(self, key)!r}")
        if self.train_iteration is not None:  # a fine-tuning from before the field started from the end
            started = ck.get("train_iteration", (ck.get("config") or {}).get("iterations"))
            if started != self.train_iteration:
                problems.append(f"train_iteration: the checkpoint's fine-tuning started from training iteration "
                                f"{started!r}, this run from {self.train_iteration!r}")
        if ck.get("config") != self.config:
            a, b = _flatten(ck.get("config") or {}), _flatten(self.config)
            diff = config_differences(ck.get("config") or {}, self.config, self.method)
            if diff:
                problems.append("config differs in " + ", ".join(
                    f"{k} (checkpoint {a.get(k)!r} vs {b.get(k)!r})" for k in diff[:8]))
        have, want = ck.get("bodies"), self.bodies
        if have is None or tuple(have.shape) != tuple(want.shape) or not bool((have == want).all()):
            problems.append("the body set differs from the checkpoint's (robot set file changed?)")
        if problems:
            raise ValueError(f"checkpoint {path} does not belong to this run: " + "; ".join(problems)
                             + ". Use another --checkpoint-dir or --overwrite to start over.")


def config_differences(checkpoint: dict[str, Any], expected: dict[str, Any], method: str | None = None) -> list[str]:
    """The flattened keys (``ppo.lr``) in which a checkpoint's config differs from ``expected``,
    leaving out fields the checkpoint predates that ``expected`` leaves at their default and, given
    the run's ``method``, a model option one side sets to the value the other's network takes by
    default (``model_overrides.pos_std``: 0.02 named or not)."""
    a, b = _flatten(checkpoint), _flatten(expected)
    model_defaults = _model_defaults(method)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and not _added_at_default(k, a, b)
                  and not _model_default(k, a, b, model_defaults))


_MODEL_KEY = "model_overrides."


def _model_defaults(method: str | None) -> dict[str, Any]:
    """:func:`hmlib.models.default_options` of ``method`` ({} for None or an unknown method)."""
    from hmlib.models import METHODS, default_options

    return {_MODEL_KEY + k: v for k, v in default_options(method).items()} if method in METHODS else {}


def _model_default(key: str, a: dict[str, Any], b: dict[str, Any], defaults: dict[str, Any]) -> bool:
    """``key`` is a model option set on one side only, to the network's default."""
    if not key.startswith(_MODEL_KEY) or key not in defaults or (key in a) == (key in b):
        return False
    value = a[key] if key in a else b[key]
    return _same(value, defaults[key])


def _same(x: Any, y: Any) -> bool:
    """Equal, tuples and lists alike (a checkpoint may hold either)."""
    if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
        return list(x) == list(y)
    return x == y


def _added_at_default(key: str, checkpoint: dict[str, Any], expected: dict[str, Any]) -> bool:
    """A config field the checkpoint predates (absent there) that this run leaves at its dataclass
    default: new fields are added with the default that keeps the old behaviour, so such a
    checkpoint still belongs to the run (a run started before the field existed can resume)."""
    if key in checkpoint or key not in expected:
        return False
    owner, name = (PPOConfig, key[len("ppo."):]) if key.startswith("ppo.") else (Profile, key)
    fields = {f.name: f for f in dataclasses.fields(owner)}
    f = fields.get(name)
    if f is None or f.default is dataclasses.MISSING:
        return False
    return expected[key] == f.default


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
