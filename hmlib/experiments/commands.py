"""The command line of the runners: ``train``, ``transfer``, ``zeroshot``, ``attention``, ``export``
(``python -m hmlib <command> --help``); :mod:`hmlib.cli` dispatches here, nothing else imports it
but ``sweep`` (for the options that name a run)."""
from __future__ import annotations

import argparse
import sys

import hmlib
from hmlib.device import add_device_argument
from hmlib.experiments.attention_analysis import ATTENTION_SOURCES, START_UP_STEPS, attention
from hmlib.experiments.common import CHECKPOINT_SOURCES, KNOWN_METHODS, run_profile
from hmlib.experiments.export import export_policy
from hmlib.experiments.training import train
from hmlib.experiments.finetuning import transfer
from hmlib.experiments.zeroshot import zero_shot
from hmlib.precision import add_precision_argument
from hmlib.robots import ROBOT_SETS


def nonneg_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def pos_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    v = nonneg_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def add_run_arguments(parser: argparse.ArgumentParser, set_note: str = "transfer/attention need the training "
                      "run's --set") -> None:
    """``--profile``, ``--robots``, ``--set``, ``--results-dir``, ``--checkpoint-dir``: what names a
    run's rows and checkpoints (the run commands here and ``sweep``, :mod:`hmlib.sweep`)."""
    parser.add_argument("--profile", default="cpu",
                        help="protocol profile: smoke, quick, cpu (default), paper; may carry PPO overrides "
                             "(cpu+node_stats=body, as --set writes it)")
    parser.add_argument("--robots", default=None, choices=["default", *ROBOT_SETS],
                        help="robot set: paper (the paper's robots: Walker-v0, Pusher-v0, Carrier-v0) or hmlib "
                             "(generated, every task); default: paper where the task has it, else hmlib")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a PPOConfig field, n_train_bodies / n_unseen_bodies / finetune_iterations, "
                             "or a network option model.<option> (repeatable, e.g. --set node_stats=kind --set lr=3e-4 --set "
                             "n_train_bodies=12 --set model.pos_std=1.0); "
                             "the profile name then carries it (cpu+lr=0.0003+node_stats=kind) in rows and "
                             f"checkpoint paths; {set_note}")
    parser.add_argument("--results-dir", default="results", help="results root (default results/)")
    parser.add_argument("--checkpoint-dir", default="checkpoints", help="checkpoint root (default checkpoints/)")


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    """Options of ``train`` / ``transfer`` / ``zeroshot`` / ``attention`` / ``export`` (``sweep``: :mod:`hmlib.sweep`)."""
    add_run_arguments(parser)
    if command == "export":
        parser.add_argument("--task", required=True, choices=list(hmlib.TASKS))
        parser.add_argument("--method", required=True, choices=list(KNOWN_METHODS))
        parser.add_argument("--seed", type=nonneg_int, default=0, help="run seed (>= 0)")
        parser.add_argument("--finetune", action="store_true", help="export the fine-tuned policy (transfer run)")
        parser.add_argument("--source", default="latest", choices=list(CHECKPOINT_SOURCES),
                            help="checkpoint to export (default latest = final)")
        return
    parser.add_argument("--threads", type=pos_int, default=None,
                        help="torch/Taichi threads per run (default env HMLIB_THREADS or 2)")
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--task", required=command != "attention", default="Pusher-v0" if command == "attention"
                        else None, choices=list(hmlib.TASKS))
    parser.add_argument("--method", required=command != "attention", default="hm-d" if command == "attention"
                        else None, choices=list(KNOWN_METHODS))
    parser.add_argument("--seed", type=nonneg_int, default=0, help="run seed (>= 0)")
    parser.add_argument("--iterations", type=pos_int, default=None,
                        help="override the profile's training iterations (part of the run's config)")
    if command == "train":
        parser.add_argument("--no-zero-shot", action="store_true",
                            help="skip the zero-shot evaluation on the unseen bodies at each evaluation")
    if command in ("train", "transfer"):
        parser.add_argument("--resume", action="store_true",
                            help="continue from the latest checkpoint if there is one (a complete run is skipped)")
        parser.add_argument("--overwrite", action="store_true", help="discard this profile's checkpoint and rows")
        parser.add_argument("--from-policy", action="store_true",
                            help="where the run has no checkpoint, continue it from its committed policy "
                                 f"file ({'seed<S>.pt' if command == 'train' else 'seed<S>-finetune.pt'}, a fresh "
                                 "optimiser; its rows from there say continued_from) instead of starting over; "
                                 "with a checkpoint, the same as --resume")
        parser.add_argument("--stop-at", type=pos_int, default=None, metavar="N",
                            help="pause after iteration N and its checkpoint, and export the policy of the last "
                                 "evaluation; --resume continues")
    if command in ("transfer", "zeroshot"):
        parser.add_argument("--source", default="latest", choices=list(CHECKPOINT_SOURCES),
                            help="trained weights to evaluate (default latest = final)")
    if command == "transfer":
        parser.add_argument("--from-iteration", type=pos_int, default=None, metavar="N",
                            help="fine-tune from training iteration N, an evaluated one before the end (the "
                                 "training checkpoint or policy file of a run paused there with --stop-at N); "
                                 "default: the finished training")
    if command in ("zeroshot", "attention"):
        add_precision_argument(parser)
    if command == "attention":
        parser.add_argument("--body", type=nonneg_int, default=0, help="body index in the split (default 0)")
        parser.add_argument("--split", default="train", choices=["train", "unseen"])
        parser.add_argument("--layer", type=int, default=-1,
                            help="the layer whose matrices the NPZ keeps (default -1 = last; every layer's "
                                 "stable rank is recorded)")
        parser.add_argument("--net", default="actor", choices=["actor", "critic"])
        parser.add_argument("--source", default="policy", choices=list(ATTENTION_SOURCES),
                            help="the weights analysed: policy (default: the committed policy file of the "
                                 "finished training) or a training checkpoint (latest, best)")
        parser.add_argument("--start-up", type=nonneg_int, default=START_UP_STEPS,
                            help=f"first steps left out when picking the peak and valley (default {START_UP_STEPS})")
        parser.add_argument("--max-steps", type=pos_int, default=None)


def run(args: argparse.Namespace) -> int:
    """Dispatch a parsed command; ValueError -> message on stderr, exit 2."""
    cmd = getattr(args, "_command", None) or args.command
    if cmd == "export":
        try:
            name = run_profile(args.task, args.method, args.seed, args.profile, list(args.overrides or [])).name
            export_policy(args.task, args.method, args.seed, name, finetune=args.finetune, source=args.source,
                          results_dir=args.results_dir, checkpoint_dir=args.checkpoint_dir, robots=args.robots)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    common = dict(profile=args.profile, results_dir=args.results_dir, checkpoint_dir=args.checkpoint_dir,
                  threads=args.threads, device=args.device, iterations=getattr(args, "iterations", None),
                  robots=args.robots, overrides=list(args.overrides or []))
    try:
        if cmd == "train":
            train(args.task, args.method, args.seed, resume=args.resume, overwrite=args.overwrite,
                  progress=not args.no_progress, zero_shot=not args.no_zero_shot, stop_at=args.stop_at,
                  from_policy=args.from_policy, **common)
        elif cmd == "zeroshot":
            zero_shot(args.task, args.method, args.seed, source=args.source, precision=args.precision, **common)
        elif cmd == "transfer":
            transfer(args.task, args.method, args.seed, resume=args.resume, overwrite=args.overwrite,
                     source=args.source, progress=not args.no_progress, stop_at=args.stop_at,
                     from_iteration=args.from_iteration, from_policy=args.from_policy, **common)
        elif cmd == "attention":
            attention(args.task, args.method, args.seed, body=args.body, split=args.split, layer=args.layer,
                      net=args.net, source=args.source, max_steps=args.max_steps, precision=args.precision,
                      start_up=args.start_up, **common)
        else:
            raise ValueError(f"unknown command {cmd!r}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
