"""The grid of runs: plan what is left from the committed results, then run it here or on Slurm.

A *chain* is one (task, method, seed) with the sweep's robot set (``robots``: paper | hmlib, by
default each task's own, :func:`hmlib.robots.resolve_robots`) and profile (whose name carries any
PPO overrides, ``cpu+node_stats=body``): train -> transfer -> attention (attention only for
Pusher-v0 and the HM methods). ``python -m hmlib sweep`` (and :func:`sweep`):

1. **plans** every chain from what the results already hold (:func:`hmlib.grid.plan_chain`): a stage is
   complete when its checkpoint (``<checkpoints>/<profile>/<robots>/...``) says so, or, on a fresh
   clone without ``checkpoints/``, when the committed results hold it (train / transfer: rows of
   this profile name and robot set at the final iteration for every body, plus the exported policy
   ``<results>/policies/<profile>/<robots>/<task>/<method>/seed<S>[-finetune].pt``,
   :func:`policy_exported`; attention: its CSV rows of this profile and robot set, made once the
   run had finished training, and its NPZ). A training complete in the results is never run
   again to fine-tune it when its policy file holds the critic (format 2,
   :func:`hmlib.experiments.policy_fine_tunable`): transfer starts from that file; the attention
   analysis still needs the checkpoint.
   Incomplete stages resume from their checkpoint if it is there, else start over, except that
   with ``from_policy`` a part-done training or fine-tuning continues from its committed policy
   file (a fresh optimiser; its later rows say ``continued_from``); ``rerun`` forces every selected stage to
   start over. The plan (chain, stages to run, stages skipped,
   estimated hours from :mod:`hmlib.costs`, this CPU kind's rows) is printed first; ``dry_run`` stops there.
2. **runs** each chain as a :class:`ChainJob`, which runs the stages as ``python -m hmlib <stage>``
   subprocesses with the same arguments whatever the executor:

   - ``local`` (default): up to ``workers`` chains at once in this process's pool, each with
     ``threads // workers`` threads; stage logs ``<checkpoints>/<profile>/<robots>/<task>/<method>/seed<S>/<stage>.log``.
   - ``slurm``: one submitit job per chain, all chains in one Slurm job array; resources from
     :class:`SlurmOptions`; threads = the job's CPUs (``SLURM_CPUS_PER_TASK``). A job that times out
     or is preempted gets submitit's signal, :meth:`ChainJob.checkpoint` stops the running stage
     (its last hmlib checkpoint is on disk) and submitit requeues the chain, which resumes there.
     Logs and job records under ``<log_dir>/<profile>/`` (default ``logs/submitit``, git-ignored).
   - ``submitit-local``: the very same jobs through submitit's LocalExecutor (subprocess jobs on
     this machine, same checkpoint/requeue protocol): the slurm path, testable without Slurm.
3. ``sweep --status`` (:func:`hmlib.cluster.status`) tells per chain done / running / failed /
   not started, from the results and submitit's job records, with the log of each failed job.

Submission, Slurm resources, job records and status live in :mod:`hmlib.cluster`.

Rows do not depend on the executor: the same commands run with the same arguments (at equal
thread counts, since torch's reductions depend on them).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import hmlib
from hmlib.config import Profile, threads_from_env
from hmlib.device import check_device
from hmlib.experiments import KNOWN_METHODS
from hmlib.storage import checkpoint_path
from hmlib.grid import DEFAULT_LOG_DIR, EXECUTORS, STAGES, ChainPlan, chain_job, grid_chains, plan_chain, print_plan

if TYPE_CHECKING:
    from hmlib.cluster import SlurmOptions

# ----------------------------------------------------------------------------- the sweep


def sweep(profile: str = "cpu", tasks: Sequence[str] | None = None, methods: Sequence[str] | None = None,
          seeds: Sequence[int] | None = None, workers: int = 1, threads: int | None = None,
          stages: Sequence[str] = STAGES, results_dir: str | Path = "results",
          checkpoint_dir: str | Path = "checkpoints", progress: bool = True, dry_run: bool = False,
          executor: str = "local", device: str = "cpu", rerun: bool = False, detach: bool = False,
          slurm: SlurmOptions | None = None, log_dir: str | Path = DEFAULT_LOG_DIR,
          robots: str | None = None, overrides: Any = None, from_policy: bool = False) -> int:
    """Plan, print the plan, then run the grid; returns the number of failed chains (0 = all done;
    with ``detach``, 0 once submitted). Every argument is checked before anything runs or is
    submitted (ValueError).

    ``robots``: the robot set of every chain ("paper" | "hmlib" | None: each task's default);
    ``overrides``: PPO overrides of every run (``["node_stats=body"]``; the profile name carries
    them, ``cpu+node_stats=body``, and every stage gets that name as ``--profile``);
    ``from_policy``: part-done trainings and fine-tunings whose checkpoints are gone continue from
    their committed policy files (``train|transfer --from-policy``: a fresh optimiser, later rows
    marked ``continued_from``) instead of starting over."""
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    prof, chains = grid_chains(profile, tasks, methods, seeds, stages, robots, overrides)
    check_device(device, require_available=executor != "slurm")  # a login node may have no GPU
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if detach and executor == "local":
        raise ValueError("--detach needs a submitit executor (slurm or submitit-local)")
    total_threads = int(threads) if threads else threads_from_env(prof.threads)
    per_run = max(1, total_threads // int(workers)) if executor == "local" else None
    plans = [plan_chain(t, m, s, prof, stages, results_dir, checkpoint_dir, rerun, robots, from_policy, device)
             for t, m, s in chains]
    todo = sorted((p for p in plans if p.run), key=lambda p: -p.seconds)   # longest first
    params: dict[str, Any] = {}
    if executor != "local":
        longest = max((p.seconds for p in todo), default=0.0)
        default_minutes = int(min(24 * 60, math.ceil(longest * 1.3 / 60) + 10))
        from hmlib.cluster import SlurmOptions

        params = (slurm or SlurmOptions()).parameters(device, default_minutes, default_cpus=total_threads)
        per_run = int(params["cpus_per_task"])
        if executor == "slurm" and not dry_run and todo and not (shutil.which("sbatch") and shutil.which("srun")):
            raise ValueError("--executor slurm needs a Slurm submit host: sbatch/srun not found on PATH "
                             "(use --executor submitit-local to run the same jobs on this machine)")
    print_plan(plans, prof, executor, int(workers), int(per_run or 1))
    if dry_run or not todo:
        if dry_run:
            for p in todo:
                job = chain_job(p, prof, results_dir, checkpoint_dir, int(per_run or 1), device, None, False)
                for s in p.run:
                    print("  python -m hmlib " + " ".join(job.command(s, job.threads)))
        return 0
    if executor == "local":
        return _run_local(todo, prof, results_dir, checkpoint_dir, int(per_run), device, int(workers), progress)
    from hmlib.cluster import submit

    return submit(todo, prof, results_dir, checkpoint_dir, device, executor, params, Path(log_dir), detach)


def _run_local(todo: Sequence[ChainPlan], prof: Profile, results_dir: str | Path, checkpoint_dir: str | Path,
               per_run: int, device: str, workers: int, progress: bool) -> int:
    from concurrent.futures import ThreadPoolExecutor, as_completed

    from tqdm.auto import tqdm

    def one(p: ChainPlan) -> tuple[ChainPlan, str | None]:
        ck = checkpoint_path(checkpoint_dir, prof.name, p.task, p.method, p.seed, p.robots or None)
        try:
            chain_job(p, prof, results_dir, checkpoint_dir, per_run, device, ck, False)()
        except RuntimeError as exc:
            return p, str(exc)
        return p, None

    failures: list[str] = []
    with ThreadPoolExecutor(max_workers=workers) as pool, \
            tqdm(total=len(todo), desc=f"sweep {prof.name}", disable=not progress) as bar:
        for fut in as_completed([pool.submit(one, p) for p in todo]):
            p, err = fut.result()
            bar.update(1)
            if err:
                failures.append(err)
                tqdm.write(f"FAILED {err}")
            else:
                tqdm.write(f"done {p.name}")
    for f in failures:
        print("FAILED", f, file=sys.stderr)
    return len(failures)


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    """Options of ``sweep``."""
    from hmlib.device import add_device_argument
    from hmlib.experiments.commands import add_run_arguments, nonneg_int, pos_int

    add_run_arguments(parser, set_note="every run of the sweep gets it")
    parser.add_argument("--threads", type=pos_int, default=None,
                        help="local: threads in total, split over the workers (default HMLIB_THREADS or 2); "
                             "submitit: the default of --cpus")
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--tasks", nargs="+", default=None, choices=list(hmlib.TASKS), help="default: all 5")
    parser.add_argument("--methods", nargs="+", default=None, choices=list(KNOWN_METHODS),
                        help="default: " + " ".join(hmlib.METHODS))
    parser.add_argument("--seeds", nargs="+", type=nonneg_int, default=None, help="default: the profile's")
    parser.add_argument("--stages", nargs="+", default=list(STAGES), choices=list(STAGES))
    parser.add_argument("--workers", type=pos_int, default=1, help="local: parallel chains (threads are split)")
    parser.add_argument("--executor", default="local", choices=list(EXECUTORS),
                        help="local (process pool, default), slurm (submitit job array), submitit-local "
                             "(the slurm path's jobs as subprocesses here)")
    parser.add_argument("--rerun", action="store_true", help="start every selected stage over, complete or not")
    parser.add_argument("--from-policy", action="store_true",
                        help="continue part-done trainings and fine-tunings whose checkpoints are gone from their "
                             "committed policy files (train|transfer --from-policy: a fresh optimiser, later rows "
                             "say continued_from) instead of starting them over")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and the commands, run nothing")
    parser.add_argument("--status", action="store_true", help="per chain: done / running / failed / not started")
    parser.add_argument("--detach", action="store_true", help="submitit: return after submission (prints job ids)")
    parser.add_argument("--log-dir", default=DEFAULT_LOG_DIR, help=f"submitit logs and job records (default {DEFAULT_LOG_DIR})")
    g = parser.add_argument_group("Slurm resources (also from env HMLIB_SLURM_<NAME>)")
    g.add_argument("--partition", default=None)
    g.add_argument("--time", default=None, help="per job, Slurm format (default: the longest chain's estimate x 1.3 "
                                                 "+ 10 min, at most 24 h; a timed-out job is requeued and resumes)")
    g.add_argument("--cpus", type=int, default=None, help="CPUs per job = its threads (default --threads or 2)")
    g.add_argument("--gpus", type=int, default=None, help="GPUs per job (default 1 with --device cuda, else 0)")
    g.add_argument("--mem", default=None, help="memory per job with a unit, e.g. 16G")
    g.add_argument("--account", default=None)
    g.add_argument("--qos", default=None)
    g.add_argument("--slurm", action="append", default=[], metavar="KEY=VALUE",
                   help="any other submitit SlurmExecutor parameter (repeatable), e.g. constraint=a100")


def run(args: argparse.Namespace) -> int:
    """``python -m hmlib sweep``; ValueError -> message on stderr, exit 2."""
    from hmlib.cluster import SlurmOptions, print_status, status

    try:
        if args.status:
            rows = status(profile=args.profile, tasks=args.tasks, methods=args.methods, seeds=args.seeds,
                          stages=args.stages, results_dir=args.results_dir, checkpoint_dir=args.checkpoint_dir,
                          log_dir=args.log_dir, robots=args.robots, overrides=list(args.overrides or []))
            print_status(rows)
            return 0
        opts = SlurmOptions(partition=args.partition, time=args.time, cpus=args.cpus, gpus=args.gpus, mem=args.mem,
                            account=args.account, qos=args.qos, extra=tuple(args.slurm))
        failed = sweep(profile=args.profile, tasks=args.tasks, methods=args.methods, seeds=args.seeds,
                       workers=args.workers, threads=args.threads, stages=args.stages, results_dir=args.results_dir,
                       checkpoint_dir=args.checkpoint_dir, progress=not args.no_progress, dry_run=args.dry_run,
                       executor=args.executor, device=args.device, rerun=args.rerun, detach=args.detach,
                       slurm=opts, log_dir=args.log_dir, robots=args.robots,
                       overrides=list(args.overrides or []), from_policy=args.from_policy)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 1 if failed else 0
