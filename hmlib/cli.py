"""``python -m hmlib <command>``: one entry point; each command lives in the module that owns it.

A command module exposes ``add_arguments(parser, command)`` and ``run(args) -> int`` (``args.command``
or, for benchmarks, ``args.bench`` names the command). Modules are imported
only when their command runs, so ``--help`` stays fast and a broken area cannot break the others.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("hmlib.experiments.commands", "train one (task, method, seed) run"),
    "transfer": ("hmlib.experiments.commands", "zero-shot + fine-tuning of a trained run on the unseen bodies"),
    "zeroshot": ("hmlib.experiments.commands", "zero-shot evaluation of a training checkpoint on the unseen bodies"),
    "attention": ("hmlib.experiments.commands", "attention matrices and stable rank over a Pusher rollout"),
    "sweep": ("hmlib.sweep", "the grid of runs: plan, then run here (process pool) or on Slurm (submitit)"),
    "export": ("hmlib.experiments.commands", "write a run's policy file (results/policies/...) from its checkpoint"),
    "evaluate": ("hmlib.policies", "evaluate an exported policy on its own or any bodies (table, CSV, GIFs)"),
    "gallery": ("hmlib.gallery", "GIFs of every exported policy (figures/gallery/)"),
    "fidelity": ("hmlib.fidelity", "our curves (and ablations) against the paper's, per iteration; the fidelity gate"),
    "relabel": ("hmlib.relabel", "rename a profile in results and checkpoints after its settings changed (checked)"),
    "robots": ("hmlib.robots", "sample, screen and select the robot sets"),
    "params": ("hmlib.bench.model", "parameter counts of every method"),
    "notebooks": ("hmlib.notebooks", "execute the notebooks with papermill"),
    "readme": ("hmlib.readme", "rewrite README.md's results block from results/ (--check: only compare)"),
}
BENCHES: dict[str, tuple[str, str]] = {
    "sim": ("hmlib.bench.sim", "simulator env-steps/s"),
    "model": ("hmlib.bench.model", "model train/inference samples/s"),
    "train": ("hmlib.bench.train", "PPO rollout + update throughput"),
    "learning": ("hmlib.bench.learning", "bf16 vs fp32 learning curves (three short Walker-v0 runs)"),
    "fit": ("hmlib.bench.fit", "supervised screen: how fast model variants fit a trained policy's actions and returns"),
    "untrained": ("hmlib.bench.untrained", "return of an untrained policy's action noise on a body set (where a curve starts)"),
}


def _add(sub: argparse._SubParsersAction, name: str, module: str, help_: str) -> None:
    parser = sub.add_parser(name, help=help_, description=help_)
    parser.set_defaults(_module=module, _command=name)
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:  # the area is not built yet
        parser.set_defaults(_missing=f"{module}: {exc}")
        return
    mod.add_arguments(parser, name)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser; only the module of the command named in ``argv`` is imported."""
    parser = argparse.ArgumentParser(prog="python -m hmlib", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="command")
    wanted = argv[0] if argv else None
    for name, (module, help_) in COMMANDS.items():
        if name == wanted:
            _add(sub, name, module, help_)
        else:
            sub.add_parser(name, help=help_)
    bench = sub.add_parser("bench", help="benchmarks that print one JSON line")
    bsub = bench.add_subparsers(dest="bench", metavar="what")
    for name, (module, help_) in BENCHES.items():
        if wanted == "bench" and len(argv) > 1 and argv[1] == name:
            _add(bsub, name, module, help_)
        else:
            bsub.add_parser(name, help=help_)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if getattr(args, "_missing", None):
        parser.error(f"command not available: {args._missing}")
    if not hasattr(args, "_module"):
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    return int(module.run(args) or 0)
