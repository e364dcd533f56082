"""Give runs the profile name that means their configuration, after a profile's settings change.

``python -m hmlib relabel --from cpu --to cpu+node_stats=kind [--methods metamorph amorpheus] [--dry-run]``

When a base profile's setting changes in :mod:`hmlib.config` (say ``cpu``'s observation statistics
go from ``kind`` to ``body``), the rows and checkpoints made under the old name describe another
configuration than the name now means. ``relabel`` renames such a profile everywhere a run wrote it:

- the ``profile`` column of ``<results>/{train,transfer,zeroshot,attention}/**/seed<S>.csv`` and of the
  diagnostics ``<results>/stats/**/seed<S>.csv`` (rows of other profiles untouched);
- the attention NPZ's ``profile`` entry;
- ``<checkpoints>/<from>/`` -> ``<checkpoints>/<to>/``: the profile and the config's name inside every
  ``.pt`` checkpoint and ``.json`` status;
- ``<results>/policies/<from>/`` -> ``<results>/policies/<to>/`` and the names inside each policy file.

``--methods`` limits all of it to those methods' runs (a change of one method's model options,
:attr:`hmlib.config.Profile.method_model_defaults`); the other methods keep the name.

It first checks, and changes nothing when a check fails: ``to`` is a profile's canonical name
under the current code; each checkpoint's recorded configuration (name and iteration count aside)
equals the configuration ``to`` means now for its method, so the new name is true; nothing of ``to``
exists yet for those methods.
Without checkpoints (a fresh clone holds only rows) the configuration cannot be checked: the command
then refuses unless ``--trust-rows`` is given. The last line printed is a JSON summary.
"""
from __future__ import annotations

import argparse
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: config entries that may differ between a run and its profile (the run's --iterations) or are the name
_FREE_KEYS = ("name", "iterations")


@dataclass
class Plan:
    """What a relabel would change (paths), and why it may not."""
    csv_files: list[Path] = field(default_factory=list)
    npz_files: list[Path] = field(default_factory=list)
    checkpoint_files: list[Path] = field(default_factory=list)
    status_files: list[Path] = field(default_factory=list)
    policy_files: list[Path] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def _csv_files(results_dir: Path, methods: Sequence[str] | None) -> list[Path]:
    """Every ``<kind>/<task>/<method>/seed<S>.csv`` of ``methods`` (None: all)."""
    roots = [results_dir / k for k in ("train", "transfer", "zeroshot", "attention")]
    roots += [results_dir / "stats" / k for k in ("train", "transfer")]
    return sorted(p for r in roots if r.is_dir() for p in r.glob("*/*/seed*.csv")
                  if methods is None or p.parent.name in methods)


#: where the method is in a file's path under its tree: checkpoints and policies are
#: ``<robots>/<task>/<method>/...``, attention results ``<task>/<method>/seed<S>.npz``
_RUN_METHOD_PART, _ATTENTION_METHOD_PART = 2, 1


def _method_of(path: Path, root: Path, part: int = _RUN_METHOD_PART) -> str | None:
    """The method of the run a file under ``root`` belongs to (None where the path is too short)."""
    parts = path.relative_to(root).parts
    return parts[part] if len(parts) > part + 1 else None


def _run_files(root: Path, pattern: str, methods: Sequence[str] | None, part: int = _RUN_METHOD_PART) -> list[Path]:
    """The files matching ``pattern`` under ``root`` of ``methods``' runs (None: all)."""
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob(pattern) if p.is_file()
                  and (methods is None or _method_of(p, root, part) in methods))


def _of(methods: Sequence[str] | None) -> str:
    return "" if methods is None else f"{', '.join(methods)} "


def check_methods(methods: Sequence[str] | None) -> list[str] | None:
    """``methods`` as a list (None: every method); ValueError naming the known ones."""
    from hmlib import ALL_METHODS

    if methods is None:
        return None
    bad = [m for m in methods if m not in ALL_METHODS]
    if bad or not methods:
        raise ValueError(f"unknown method(s) {bad or methods!r} for --methods; known: {', '.join(ALL_METHODS)}")
    return list(methods)


def _profiles_in(path: Path) -> set[str]:
    from hmlib.storage import read_rows

    return {r.get("profile", "") for r in read_rows(path)}


def _comparable(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in _FREE_KEYS}


def plan(source: str, target: str, results_dir: str | Path = "results",
         checkpoint_dir: str | Path = "checkpoints", trust_rows: bool = False,
         methods: Sequence[str] | None = None) -> Plan:
    """Find what carries ``source`` (in the runs of ``methods``; None: all) and check that
    relabelling it ``target`` is true and safe."""
    from hmlib.config import get_profile
    from hmlib.experiments.identity import config_differences
    from hmlib.storage import load_checkpoint

    results_dir, checkpoint_dir = Path(results_dir), Path(checkpoint_dir)
    out = Plan()
    try:
        methods = check_methods(methods)
        want = get_profile(target)
    except ValueError as exc:
        out.problems.append(str(exc))
        return out
    if want.name != target:
        out.problems.append(f"{target!r} is not a canonical profile name: under the current code it reads "
                            f"{want.name!r}; relabel to that")
    if source == target:
        out.problems.append("--from and --to are the same name")
    for p in _csv_files(results_dir, methods):
        names = _profiles_in(p)
        if source in names:
            out.csv_files.append(p)
        if target in names:
            out.problems.append(f"{p} already holds rows of {target!r}")
    for p in _run_files(results_dir / "attention", "seed*.npz", methods, _ATTENTION_METHOD_PART):
        with np.load(p, allow_pickle=False) as z:
            if "profile" in z.files and str(z["profile"]) == source:
                out.npz_files.append(p)
    src_ck, dst_ck = checkpoint_dir / source, checkpoint_dir / target
    if _run_files(dst_ck, "*", methods):
        out.problems.append(f"{dst_ck} already holds {_of(methods)}checkpoints")
    out.checkpoint_files = _run_files(src_ck, "*.pt", methods)
    out.status_files = _run_files(src_ck, "*.json", methods)
    src_pol, dst_pol = results_dir / "policies" / source, results_dir / "policies" / target
    if _run_files(dst_pol, "*", methods):
        out.problems.append(f"{dst_pol} already holds {_of(methods)}policies")
    out.policy_files = _run_files(src_pol, "*.pt", methods)
    for p in out.checkpoint_files:
        ck = load_checkpoint(p)
        if ck.get("profile") != source:
            out.problems.append(f"{p} names profile {ck.get('profile')!r}, not {source!r}")
            continue
        method = str(ck.get("method"))
        have = _comparable(ck.get("config") or {})
        diff = config_differences(have, _comparable(want.for_method(method).to_dict()), method)
        if diff:
            out.problems.append(f"{p}: its configuration is not what {target!r} means now for {method} "
                                f"(differs in {', '.join(diff)}); that name would be false")
    with_rows = {p.parent.name for p in out.csv_files + out.npz_files}
    unchecked = sorted(with_rows - {_method_of(p, src_ck) for p in out.checkpoint_files})
    if unchecked and not trust_rows:
        out.problems.append(f"no checkpoint of {source!r} for {', '.join(unchecked)} under {checkpoint_dir} to "
                            "check the configuration against; pass --trust-rows if you know the rows were made "
                            f"with what {target!r} means now")
    if not (out.csv_files or out.npz_files or out.checkpoint_files or out.policy_files):
        out.problems.append(f"nothing carries profile {source!r} under {results_dir} or {checkpoint_dir}")
    return out


def _rename_payload(d: dict[str, Any], source: str, target: str) -> dict[str, Any]:
    d = dict(d)
    if d.get("profile") == source:
        d["profile"] = target
    cfg = d.get("config")
    if isinstance(cfg, dict) and cfg.get("name") == source:
        d["config"] = {**cfg, "name": target}
    if isinstance(d.get("identity"), dict):
        d["identity"] = _rename_payload(d["identity"], source, target)
    return d


def _rewrite_csv(path: Path, source: str, target: str) -> None:
    """The file's rows with ``profile`` source -> target, its own columns kept (under the results lock)."""
    from hmlib.storage import csv_header, read_rows, results_lock, rewrite_rows

    with results_lock(path):
        columns, rows = csv_header(path) or [], read_rows(path)
        for r in rows:
            if r.get("profile") == source:
                r["profile"] = target
        rewrite_rows(path, rows, columns)


def _move_tree(files: list[Path], src_root: Path, dst_root: Path, write) -> None:
    """``write(src, dst)`` for every file (its path under ``dst_root`` as under ``src_root``), then
    remove those files and the folders under ``src_root`` (itself included) they leave empty."""
    for p in files:
        write(p, dst_root / p.relative_to(src_root))
    for p in files:
        p.unlink()
    for d in sorted({q for p in files for q in p.parents if q == src_root or src_root in q.parents},
                    key=lambda q: len(q.parts), reverse=True):
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()


def apply(p: Plan, source: str, target: str, results_dir: str | Path = "results",
          checkpoint_dir: str | Path = "checkpoints") -> None:
    """Carry out a checked :func:`plan` (ValueError if it has problems)."""
    from hmlib.storage import atomic_write_bytes, load_checkpoint, read_status, save_checkpoint, write_status

    if p.problems:
        raise ValueError("relabel refused: " + "; ".join(p.problems))
    results_dir, checkpoint_dir = Path(results_dir), Path(checkpoint_dir)
    for f in p.csv_files:
        _rewrite_csv(f, source, target)
    for f in p.npz_files:
        with np.load(f, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["profile"] = np.asarray(target)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(f, buf.getvalue())

    def pt(src: Path, dst: Path) -> None:
        save_checkpoint(dst, _rename_payload(load_checkpoint(src), source, target))

    def status(src: Path, dst: Path) -> None:
        d = read_status(src)
        if d is None:  # unreadable: moved as it is
            atomic_write_bytes(dst, src.read_bytes())
        else:
            write_status(dst, _rename_payload(d, source, target))

    if p.checkpoint_files or p.status_files:
        src = checkpoint_dir / source
        _move_tree(p.checkpoint_files + p.status_files, src, checkpoint_dir / target,
                   lambda f, dst: (pt if f.suffix == ".pt" else status)(f, dst))
    if p.policy_files:
        src = results_dir / "policies" / source
        _move_tree(p.policy_files, src, results_dir / "policies" / target, pt)


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--from", dest="source", required=True, help="the profile name the runs carry now")
    parser.add_argument("--to", dest="target", required=True, help="the name that means their configuration now")
    parser.add_argument("--results-dir", default="results")
    parser.add_argument("--checkpoint-dir", default="checkpoints")
    parser.add_argument("--trust-rows", action="store_true",
                        help="relabel rows even without a checkpoint to check their configuration against")
    parser.add_argument("--methods", nargs="+", metavar="METHOD", default=None,
                        help="relabel only these methods' runs (default: every method's)")
    parser.add_argument("--dry-run", action="store_true", help="print what would change, change nothing")


def run(args: argparse.Namespace) -> int:
    p = plan(args.source, args.target, args.results_dir, args.checkpoint_dir, args.trust_rows, args.methods)
    summary = {"from": args.source, "to": args.target, "methods": args.methods, "csv_files": [str(f) for f in p.csv_files],
               "npz_files": [str(f) for f in p.npz_files], "checkpoints": [str(f) for f in p.checkpoint_files],
               "policies": [str(f) for f in p.policy_files], "problems": p.problems, "applied": False}
    if p.problems:
        for msg in p.problems:
            print(f"relabel: {msg}")
        print(json.dumps(summary))
        return 2
    if not args.dry_run:
        apply(p, args.source, args.target, args.results_dir, args.checkpoint_dir)
        summary["applied"] = True
    print(json.dumps(summary))
    return 0
