"""The grid of runs: plan what is left from the committed results, then run it here or on Slurm.

A *chain* is one (task, method, seed): train -> transfer -> attention (attention only for
Pusher-v0 and the HM methods). ``python -m hmlib sweep`` (and :func:`sweep`):

1. **plans** every chain from what the results already hold (:func:`plan_chain`): a stage is
   complete when its checkpoint says so, or, on a fresh clone without ``checkpoints/``, when the
   committed results hold it (train / transfer: this profile's rows at the final iteration for
   every body, plus the exported policy, :func:`policy_exported`; attention: its CSV rows of this
   profile and its NPZ). Incomplete stages resume from their checkpoint if it is there, else start
   over; ``rerun`` forces every selected stage to start over. The plan (chain, stages to run,
   stages skipped, estimated hours from :data:`hmlib.config.MEASURED_COST`) is printed first;
   ``dry_run`` stops there.
2. **runs** each chain as a :class:`ChainJob`, which runs the stages as ``python -m hmlib <stage>``
   subprocesses with the same arguments whatever the executor:

   - ``local`` (default): up to ``workers`` chains at once in this process's pool, each with
     ``threads // workers`` threads; stage logs ``<checkpoints>/<profile>/<task>/<method>/seed<S>/<stage>.log``.
   - ``slurm``: one submitit job per chain, all chains in one Slurm job array; resources from
     :class:`SlurmOptions`; threads = the job's CPUs (``SLURM_CPUS_PER_TASK``). A job that times out
     or is preempted gets submitit's signal, :meth:`ChainJob.checkpoint` stops the running stage
     (its last hmlib checkpoint is on disk) and submitit requeues the chain, which resumes there.
     Logs and job records under ``<log_dir>/<profile>/`` (default ``logs/submitit``, git-ignored).
   - ``submitit-local``: the very same jobs through submitit's LocalExecutor (subprocess jobs on
     this machine, same checkpoint/requeue protocol): the slurm path, testable without Slurm.
3. ``status`` (``sweep --status``) tells per chain done / running / failed / not started, from the
   results and submitit's job records, with the log of each failed job.

Rows do not depend on the executor: the same commands run with the same arguments (at equal
thread counts, since torch's reductions depend on them).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import hmlib
from hmlib.config import MEASURED_COST, PROFILES, STAGE_STARTUP_S, Profile, get_profile, threads_from_env
from hmlib.device import check_device
from hmlib.experiments import (HM_METHODS, KNOWN_METHODS, checkpoint_path, read_rows, read_status, result_path,
                               validate)

try:  # submitit is pinned in environment.txt; the local executor works without it
    from submitit.helpers import Checkpointable as _Checkpointable
except ImportError:  # pragma: no cover
    _Checkpointable = object  # type: ignore[assignment,misc]

STAGES: tuple[str, ...] = ("train", "transfer", "attention")
EXECUTORS: tuple[str, ...] = ("local", "slurm", "submitit-local")
DEFAULT_LOG_DIR = "logs/submitit"
MAX_REQUEUES = 20
"""Timeouts after which submitit stops requeueing a chain (preemptions do not count)."""


# ----------------------------------------------------------------------------- what is complete


def policy_path(results_dir: str | Path, profile: str, task: str, method: str, seed: int,
                finetune: bool = False) -> Path:
    """``<results>/policies/<profile>/<task>/<method>/seed<S>[-finetune].pt`` (the exported policy)."""
    return Path(results_dir) / "policies" / profile / task / method / f"seed{seed}{'-finetune' if finetune else ''}.pt"


def policy_exported(results_dir: str | Path, profile: str, task: str, method: str, seed: int,
                    finetune: bool = False) -> bool:
    """Whether the run's exported policy file exists (:func:`policy_path`)."""
    return policy_path(results_dir, profile, task, method, seed, finetune).is_file()


def rows_complete(results_dir: str | Path, kind: str, task: str, method: str, seed: int, prof: Profile) -> bool:
    """Whether ``<results>/<kind>/...`` (kind "train" or "transfer") holds this profile's rows at
    the final iteration for every body of the stage."""
    if kind not in ("train", "transfer"):
        raise ValueError(f"kind must be 'train' or 'transfer', got {kind!r}")
    final = prof.iterations if kind == "train" else prof.finetune_iterations
    n = prof.n_train_bodies if kind == "train" else prof.n_unseen_bodies
    phase = "train" if kind == "train" else "finetune"
    bodies = set()
    for r in read_rows(result_path(results_dir, kind, task, method, seed)):
        if r.get("profile") == prof.name and r.get("phase") == phase and r.get("iteration") == str(final):
            bodies.add(r.get("body"))
    return bodies >= {str(b) for b in range(n)}


def attention_complete(results_dir: str | Path, task: str, method: str, seed: int, prof: Profile) -> bool:
    """Whether the attention CSV holds rows of this profile and its NPZ exists."""
    npz = result_path(results_dir, "attention", task, method, seed, "npz")
    rows = read_rows(result_path(results_dir, "attention", task, method, seed))
    return npz.is_file() and any(r.get("profile") == prof.name for r in rows)


def _checkpoint_state(checkpoint_dir: str | Path, prof: Profile, task: str, method: str, seed: int,
                      stage: str) -> dict[str, Any] | None:
    """The stage's status sidecar (``train.json`` / ``finetune.json``) when its checkpoint is there."""
    ck = checkpoint_path(checkpoint_dir, prof.name, task, method, seed)
    name, latest = ("train", "latest.pt") if stage == "train" else ("finetune", "finetune_latest.pt")
    st = read_status(ck / f"{name}.json")
    return st if st is not None and (ck / latest).exists() else None


def attention_applies(task: str, method: str) -> bool:
    """The attention analysis is run for Pusher-v0 and the HM methods only (the paper's Fig. 5)."""
    return task == "Pusher-v0" and method in HM_METHODS


@dataclass
class ChainPlan:
    """What a chain will do: ``run`` (stages in order), ``skipped`` (complete), ``forced`` (start
    over: --rerun), ``resume_at`` (stage -> iteration its checkpoint holds), ``reason`` (stage ->
    why it runs), ``seconds`` (estimate) and whether the estimate is measured or scaled."""
    task: str
    method: str
    seed: int
    run: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    forced: list[str] = field(default_factory=list)
    resume_at: dict[str, int] = field(default_factory=dict)
    reason: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    measured: bool = True

    @property
    def name(self) -> str:
        return f"{self.task} {self.method} seed{self.seed}"


def plan_chain(task: str, method: str, seed: int, prof: Profile, stages: Sequence[str],
               results_dir: str | Path, checkpoint_dir: str | Path, rerun: bool = False) -> ChainPlan:
    """Decide which of ``stages`` this chain runs (see the module docstring)."""
    plan = ChainPlan(task, method, seed)
    wanted = [s for s in STAGES if s in stages and (s != "attention" or attention_applies(task, method))]
    state = {s: _checkpoint_state(checkpoint_dir, prof, task, method, seed, s) for s in ("train", "transfer")}
    ck_done = {s: bool(state[s] and state[s].get("complete")) for s in state}
    done = {
        "train": ck_done["train"] or (rows_complete(results_dir, "train", task, method, seed, prof)
                                      and policy_exported(results_dir, prof.name, task, method, seed)),
        "transfer": ck_done["transfer"] or (rows_complete(results_dir, "transfer", task, method, seed, prof)
                                            and policy_exported(results_dir, prof.name, task, method, seed, True)),
        "attention": attention_complete(results_dir, task, method, seed, prof),
    }
    if rerun:
        plan.run = list(wanted)
        plan.forced = [s for s in wanted if s != "attention"]
        plan.reason = {s: "--rerun" for s in wanted}
    else:
        plan.run = [s for s in wanted if not done[s]]
        plan.skipped = [s for s in wanted if done[s]]
        for s in plan.run:
            st = state.get(s)
            if st and not st.get("complete"):
                plan.resume_at[s] = int(st.get("iteration", 0))
                plan.reason[s] = f"resume at iteration {plan.resume_at[s]}"
            else:
                plan.reason[s] = "not complete" if s == "attention" else "start (no checkpoint)"
        needs_trained = [s for s in plan.run if s in ("transfer", "attention")]
        if needs_trained and "train" in plan.skipped and not ck_done["train"]:
            # complete in the committed results, but transfer / attention need its checkpoint
            plan.skipped.remove("train")
            plan.run.insert(0, "train")
            plan.reason["train"] = f"its checkpoint is needed by {' and '.join(needs_trained)}"
    secs, measured = 0.0, True
    for s in plan.run:
        t, m = stage_seconds(prof, method, s, plan.resume_at.get(s, 0))
        secs, measured = secs + t, measured and m
    plan.seconds, plan.measured = secs, measured
    return plan


# ----------------------------------------------------------------------------- estimated time


def _cost(prof: Profile, method: str) -> tuple[float, float, bool]:
    """(s per iteration, s per evaluation of 15 bodies, measured?) from MEASURED_COST: the row of
    (profile, method) if measured, else another method's row of the profile scaled by the two
    methods' cpu-profile ratio (hm-nd: as hm-n)."""
    if (prof.name, method) in MEASURED_COST:
        return (*MEASURED_COST[(prof.name, method)], True)
    cpu = {m: c for (p, m), c in MEASURED_COST.items() if p == "cpu"}
    mine = {m: c for (p, m), c in MEASURED_COST.items() if p == prof.name}
    like = method if method in cpu else ("hm-n" if method == "hm-nd" and "hm-n" in cpu else "hm-d")
    ref = "hm-d" if "hm-d" in mine else next(iter(mine), None)
    if ref is None or ref not in cpu:
        return (*cpu[like], False)
    return (mine[ref][0] * cpu[like][0] / cpu[ref][0], mine[ref][1] * cpu[like][1] / cpu[ref][1], False)


def stage_seconds(prof: Profile, method: str, stage: str, done_iterations: int = 0) -> tuple[float, bool]:
    """Estimated seconds of one stage from :data:`hmlib.config.MEASURED_COST` (1 thread, Walker-v0),
    counting only the iterations (and evaluations) after ``done_iterations``; (seconds, measured?)."""
    spi, ev, measured = _cost(prof, method)
    if stage == "attention":
        return STAGE_STARTUP_S + ev, measured
    if stage == "train":
        iters, frac = prof.iterations, 1.0
        ev_bodies = prof.n_train_bodies
    else:
        iters, frac = prof.finetune_iterations, prof.n_unseen_bodies / prof.n_train_bodies
        ev_bodies = prof.n_unseen_bodies
    left = max(0, iters - int(done_iterations))
    n_evals = sum(1 for it in range(int(done_iterations) + 1, iters + 1)
                  if it % prof.eval_interval == 0 or it == iters) + (1 if done_iterations == 0 else 0)
    return STAGE_STARTUP_S + left * spi * frac + n_evals * ev * ev_bodies / 15.0, measured


def _makespan(seconds: Sequence[float], workers: int) -> float:
    """Wall time of running jobs of ``seconds`` longest first on ``workers`` streams (greedy)."""
    streams = [0.0] * max(1, int(workers))
    for s in sorted(seconds, reverse=True):
        i = int(np.argmin(streams))
        streams[i] += s
    return max(streams) if streams else 0.0


def print_plan(plans: Sequence[ChainPlan], prof: Profile, executor: str, workers: int, per_run: int,
               file: Any = None) -> None:
    """The plan table: chain, stages to run (with why), stages skipped as complete, estimated hours."""
    file = file or sys.stdout
    todo = [p for p in plans if p.run]
    print(f"sweep plan: profile {prof.name}, executor {executor}, {len(plans)} chains, "
          f"{len(plans) - len(todo)} complete, {len(todo)} to run", file=file)
    w = max([len(p.name) for p in plans] + [5])
    print(f"  {'chain':<{w}}  {'to run':<44}  {'skipped (complete)':<26}  est. h", file=file)
    for p in plans:
        run = ", ".join(f"{s} ({p.reason[s]})" if p.reason.get(s) and not p.reason[s].startswith("start")
                        and p.reason[s] != "not complete" else s for s in p.run) or "-"
        hours = f"{'' if p.measured else '~'}{p.seconds / 3600:.2f}"
        print(f"  {p.name:<{w}}  {run:<44}  {', '.join(p.skipped) or '-':<26}  {hours:>6}", file=file)
    total = sum(p.seconds for p in todo)
    streams = workers if executor == "local" else len(todo)
    wall = _makespan([p.seconds for p in todo], streams)
    approx = "" if all(p.measured for p in todo) else " (~: scaled from another method's measurement)"
    print(f"  estimated: {total / 3600:.2f} h of runs at 1 thread; about {wall / 3600:.2f} h wall with "
          f"{streams} parallel stream(s) x {per_run} thread(s), longest first{approx}; from "
          "hmlib.config.MEASURED_COST (Walker-v0; other tasks simulate up to 1.4x slower)", file=file)


# ----------------------------------------------------------------------------- one chain


def _job_threads(default: int) -> int:
    """Threads of this job: its Slurm CPUs (SLURM_CPUS_PER_TASK) when set, else ``default``."""
    raw = os.environ.get("SLURM_CPUS_PER_TASK", "")
    return int(raw) if raw.isdigit() and int(raw) > 0 else int(default)


def _ignore_job_signals() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Stage processes ignore submitit's preemption signals: the job (their parent) handles them."""
    for name in ("SIGUSR1", "SIGUSR2"):
        signal.signal(getattr(signal, name), signal.SIG_IGN)


class ChainJob(_Checkpointable):
    """The stages of one chain, run as ``python -m hmlib <stage> ...`` subprocesses; a callable job.

    ``stages``: what :func:`plan_chain` decided to run, in order; ``forced``: stages started over
    (``--overwrite``) the first time they run (later attempts ``--resume``). ``log_dir``: where
    each stage's log goes (``<stage>.log``); None: the job's own stdout (submitit's log).
    ``in_job``: runs inside a submitit job (stage processes then ignore the preemption signals).

    Calling it runs the stages not finished yet and raises RuntimeError naming the failed stage and
    its log. As a submitit ``Checkpointable``: on timeout / preemption :meth:`checkpoint` stops the
    running stage and returns the resubmission of this chain in its current state (finished stages
    are not rerun, the interrupted one resumes from its hmlib checkpoint).
    """

    def __init__(self, task: str, method: str, seed: int, profile: str, stages: Sequence[str],
                 results_dir: str | Path, checkpoint_dir: str | Path, threads: int, device: str = "cpu",
                 forced: Sequence[str] = (), log_dir: str | Path | None = None, cwd: str | Path | None = None,
                 in_job: bool = False) -> None:
        self.task, self.method, self.seed, self.profile = task, method, int(seed), profile
        self.stages = list(stages)
        self.results_dir, self.checkpoint_dir = str(results_dir), str(checkpoint_dir)
        self.threads, self.device = int(threads), device
        self.forced = set(forced)
        self.log_dir = None if log_dir is None else str(log_dir)
        self.cwd = str(cwd) if cwd is not None else os.getcwd()
        self.in_job = bool(in_job)
        self.started: set[str] = set()
        self.finished: set[str] = set()
        self.attempts = 0
        self._proc: subprocess.Popen | None = None

    @property
    def name(self) -> str:
        return f"{self.task} {self.method} seed{self.seed}"

    def command(self, stage: str, threads: int) -> list[str]:
        """The ``python -m hmlib`` arguments of ``stage`` (the same for every executor)."""
        args = [stage, "--task", self.task, "--method", self.method, "--seed", str(self.seed), "--profile",
                self.profile, "--results-dir", self.results_dir, "--checkpoint-dir", self.checkpoint_dir,
                "--threads", str(threads), "--no-progress"]
        if self.device != "cpu":
            args += ["--device", self.device]
        if stage in ("train", "transfer"):
            args.append("--overwrite" if stage in self.forced and stage not in self.started else "--resume")
        return args

    def __call__(self) -> dict[str, Any]:
        self.attempts += 1
        threads = _job_threads(self.threads) if self.in_job else self.threads
        env = dict(os.environ, HMLIB_THREADS=str(threads), OMP_NUM_THREADS=str(threads),
                   MKL_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads), PYTHONUNBUFFERED="1")
        if self.in_job:
            print(f"[hmlib] chain {self.name} ({self.profile}), attempt {self.attempts}, {threads} thread(s); "
                  f"finished before: {', '.join(sorted(self.finished)) or 'none'}", flush=True)
        for stage in self.stages:
            if stage in self.finished:
                continue
            cmd = self.command(stage, threads)
            self.started.add(stage)
            log_path, rc = self._run(stage, cmd, env)
            if rc != 0:
                raise RuntimeError(f"{self.name}: {stage} failed (exit {rc}); see {log_path}")
            self.finished.add(stage)
        return {"chain": self.name, "profile": self.profile, "stages": [s for s in self.stages if s in self.finished],
                "attempts": self.attempts}

    def _run(self, stage: str, cmd: list[str], env: dict[str, str]) -> tuple[str, int]:
        line = f"$ python -m hmlib {' '.join(cmd)}"
        full = [sys.executable, "-m", "hmlib", *cmd]
        preexec = _ignore_job_signals if self.in_job else None
        if self.log_dir is None:
            print(line, flush=True)
            self._proc = subprocess.Popen(full, env=env, cwd=self.cwd, preexec_fn=preexec)
            rc = self._proc.wait()
            self._proc = None
            return "this job's log", rc
        log_path = Path(self.log_dir) / f"{stage}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "a") as log:
            log.write(f"\n{line}\n")
            log.flush()
            self._proc = subprocess.Popen(full, env=env, cwd=self.cwd, stdout=log, stderr=subprocess.STDOUT,
                                          preexec_fn=preexec)
            rc = self._proc.wait()
            self._proc = None
        return str(log_path), rc

    def _stop_stage(self, grace_s: float = 20.0) -> None:
        """Stop the running stage process (SIGTERM, then SIGKILL after ``grace_s``).

        Runs inside submitit's signal handler, which interrupts ``Popen.wait`` in the same thread
        while it holds the Popen's wait lock: so the child is signalled and reaped with
        ``os.kill`` / ``os.waitpid`` directly, never through the Popen object."""
        proc = self._proc
        if proc is None or proc.returncode is not None:
            return

        def reaped(flags: int) -> bool:
            try:
                pid, _ = os.waitpid(proc.pid, flags)
            except ChildProcessError:
                return True
            return pid != 0

        try:
            os.kill(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline:
            if reaped(os.WNOHANG):
                return
            time.sleep(0.1)
        try:
            os.kill(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            return
        reaped(0)

    def checkpoint(self, *args: Any, **kwargs: Any) -> Any:
        """submitit's hook on timeout / preemption: stop the running stage, resubmit this chain."""
        from submitit.helpers import DelayedSubmission

        running = [s for s in self.stages if s in self.started and s not in self.finished]
        self._stop_stage()
        print(f"[hmlib] chain {self.name}: interrupted during {', '.join(running) or 'no stage'}; requeued "
              "(the stage resumes from its last checkpoint)", flush=True)
        return DelayedSubmission(self, *args, **kwargs)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_proc"] = None
        return state


# ----------------------------------------------------------------------------- Slurm options


_TIME_RE = re.compile(r"^(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?$")
_MEM_RE = re.compile(r"^(\d+(?:\.\d+)?)\s*([KMGT])B?$", re.IGNORECASE)
_OWN_KEYS = {"partition": "--partition", "time": "--time", "cpus_per_task": "--cpus", "gpus_per_node": "--gpus",
             "mem": "--mem", "account": "--account", "qos": "--qos"}


def parse_time(text: str) -> int:
    """Slurm time ("MM", "MM:SS", "HH:MM:SS", "D-HH", "D-HH:MM", "D-HH:MM:SS") -> whole minutes >= 1."""
    m = _TIME_RE.match(str(text).strip())
    if not m:
        raise ValueError(f"--time {text!r} is not a Slurm time (minutes, HH:MM:SS or D-HH:MM:SS)")
    days, a, b, c = (int(g) if g is not None else None for g in m.groups())
    if days is not None:   # D-HH[:MM[:SS]]
        seconds = days * 86400 + a * 3600 + (b or 0) * 60 + (c or 0)
    elif b is None:        # MM
        seconds = a * 60
    elif c is None:        # MM:SS
        seconds = a * 60 + b
    else:                  # HH:MM:SS
        seconds = a * 3600 + b * 60 + c
    if seconds < 60:
        raise ValueError(f"--time {text!r} is under one minute")
    return int(math.ceil(seconds / 60))


def parse_mem(text: str) -> float:
    """Memory with a unit ("16G", "500M", "1T") -> GB."""
    m = _MEM_RE.match(str(text).strip())
    if not m:
        raise ValueError(f"--mem {text!r}: give a number with a unit, e.g. 16G or 500M")
    scale = {"K": 1 / 1024 ** 2, "M": 1 / 1024, "G": 1.0, "T": 1024.0}[m.group(2).upper()]
    gb = float(m.group(1)) * scale
    if gb <= 0:
        raise ValueError(f"--mem {text!r} must be > 0")
    return gb


def _slurm_keys() -> set[str]:
    import submitit

    return set(submitit.SlurmExecutor._valid_parameters())


@dataclass(frozen=True)
class SlurmOptions:
    """Resources of the sweep's jobs; a field left None is read from env ``HMLIB_SLURM_<FIELD>``
    (e.g. HMLIB_SLURM_PARTITION), else left to Slurm's defaults (sbatch's own SBATCH_* variables
    apply too). ``extra``: "KEY=VALUE" items for any other parameter of submitit's SlurmExecutor
    (constraint, exclude, gres, array_parallelism, additional_parameters='{"key": "value"}', ...;
    VALUE is read as JSON when it parses, else as a string)."""
    partition: str | None = None
    time: str | None = None
    cpus: int | None = None
    gpus: int | None = None
    mem: str | None = None
    account: str | None = None
    qos: str | None = None
    extra: tuple[str, ...] = ()

    def resolved(self) -> "SlurmOptions":
        """These options with unset fields filled from ``HMLIB_SLURM_*``."""
        vals: dict[str, Any] = {}
        for name in ("partition", "time", "cpus", "gpus", "mem", "account", "qos"):
            v = getattr(self, name)
            if v is None:
                v = os.environ.get(f"HMLIB_SLURM_{name.upper()}") or None
                if v is not None and name in ("cpus", "gpus"):
                    try:
                        v = int(v)
                    except ValueError:
                        raise ValueError(f"HMLIB_SLURM_{name.upper()} must be an integer, got {v!r}") from None
            vals[name] = v
        return SlurmOptions(extra=tuple(self.extra), **vals)

    def parameters(self, device: str, default_minutes: int, default_cpus: int) -> dict[str, Any]:
        """submitit AutoExecutor parameters (generic + ``slurm_*``); ValueError on bad options."""
        o = self.resolved()
        cpus = default_cpus if o.cpus is None else int(o.cpus)
        if cpus < 1:
            raise ValueError(f"--cpus must be >= 1, got {cpus}")
        gpus = (1 if device == "cuda" else 0) if o.gpus is None else int(o.gpus)
        if gpus < 0:
            raise ValueError(f"--gpus must be >= 0, got {gpus}")
        if device == "cuda" and gpus == 0:
            raise ValueError("--device cuda needs --gpus >= 1")
        params: dict[str, Any] = dict(timeout_min=parse_time(o.time) if o.time else int(default_minutes),
                                      cpus_per_task=cpus, nodes=1, tasks_per_node=1, name="hmlib")
        if gpus:
            params["gpus_per_node"] = gpus
        if o.mem is not None:
            params["mem_gb"] = parse_mem(o.mem)
        for key, value in (("partition", o.partition), ("account", o.account), ("qos", o.qos)):
            if value is not None:
                if not str(value).strip() or any(ch.isspace() for ch in str(value)):
                    raise ValueError(f"--{key} {value!r} is not a Slurm {key} name")
                params[f"slurm_{key}"] = str(value)
        known = _slurm_keys()
        for item in o.extra:
            key, sep, raw = str(item).partition("=")
            key = key.strip()
            if not sep or not key:
                raise ValueError(f"--slurm {item!r}: expected KEY=VALUE")
            if key in _OWN_KEYS:
                raise ValueError(f"--slurm {key}=...: use {_OWN_KEYS[key]} instead")
            if key not in known:
                raise ValueError(f"--slurm {key}: unknown Slurm parameter; known: {', '.join(sorted(known))}")
            try:
                value = json.loads(raw)
            except ValueError:
                value = raw
            if key == "additional_parameters" and not isinstance(value, dict):
                raise ValueError("--slurm additional_parameters must be a JSON object, e.g. "
                                 "additional_parameters='{\"reservation\": \"mine\"}'")
            params[f"slurm_{key}"] = value
        return params


# ----------------------------------------------------------------------------- job records


def _records_path(log_dir: str | Path, profile: str) -> Path:
    return Path(log_dir) / profile / "jobs.jsonl"


def _write_records(log_dir: str | Path, profile: str, entries: Sequence[dict[str, Any]]) -> None:
    path = _records_path(log_dir, profile)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        for e in entries:
            f.write(json.dumps(e) + "\n")


def read_records(log_dir: str | Path, profile: str) -> dict[tuple[str, str, int], dict[str, Any]]:
    """Latest submission record per chain (task, method, seed) of ``profile``."""
    path = _records_path(log_dir, profile)
    out: dict[tuple[str, str, int], dict[str, Any]] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        out[(e["task"], e["method"], int(e["seed"]))] = e
    return out


def _job_paths(record: dict[str, Any]) -> Any:
    from submitit.core.utils import JobPaths

    return JobPaths(record["folder"], job_id=str(record["job_id"]), task_id=0)


_SLURM_RUNNING = {"RUNNING", "PENDING", "REQUEUED", "CONFIGURING", "COMPLETING", "SUSPENDED", "RESIZING",
                  "REQUEUE_HOLD", "REQUEUE_FED", "SIGNALING", "STAGE_OUT"}


def _job_state(record: dict[str, Any]) -> tuple[str, str]:
    """(running | failed | finished, detail) of a submitted job, from its submitit files and, for
    Slurm, sacct; a local job without a result runs while its controller process lives."""
    from submitit.core.utils import pickle_load

    paths = _job_paths(record)
    if paths.result_pickle.exists():
        try:
            outcome, value = pickle_load(paths.result_pickle)
        except Exception as exc:  # noqa: BLE001 - a corrupt result is a failure to report
            return "failed", f"unreadable result ({exc})"
        if outcome == "success":
            return "finished", "job finished"
        last = [ln for ln in str(value).strip().splitlines() if ln.strip()]
        return "failed", last[-1] if last else "job raised"
    if record["executor"] == "slurm":
        try:
            import submitit

            state = submitit.SlurmJob(folder=record["folder"], job_id=str(record["job_id"])).state
        except Exception as exc:  # noqa: BLE001 - sacct unreachable
            return "running", f"state unknown ({exc})"
        state = str(state).split()[0].upper()
        return ("running" if state in _SLURM_RUNNING else "failed"), f"Slurm state {state}"
    pid = int(str(record["job_id"]).split("_")[0])
    try:
        os.kill(pid, 0)
        alive = Path(f"/proc/{pid}").exists() and "Z" not in _proc_state(pid)
    except (ProcessLookupError, PermissionError):
        alive = False
    return ("running", f"local job process {pid}") if alive else ("failed", "job process ended without a result")


def _proc_state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""


@dataclass
class ChainStatus:
    """One chain's line of ``sweep --status``."""
    task: str
    method: str
    seed: int
    state: str          # done | running | failed | not started
    detail: str = ""
    job_id: str = ""
    log: str = ""


def status(profile: str = "cpu", tasks: Sequence[str] | None = None, methods: Sequence[str] | None = None,
           seeds: Sequence[int] | None = None, stages: Sequence[str] = STAGES, results_dir: str | Path = "results",
           checkpoint_dir: str | Path = "checkpoints", log_dir: str | Path = DEFAULT_LOG_DIR) -> list[ChainStatus]:
    """Per chain: done (the results hold every selected stage), running, failed (with the job's
    log) or not started, from the results, the checkpoints and submitit's job records."""
    prof, chains = _grid(profile, tasks, methods, seeds, stages)
    records = read_records(log_dir, prof.name)
    out = []
    for t, m, s in chains:
        plan = plan_chain(t, m, s, prof, stages, results_dir, checkpoint_dir)
        rec = records.get((t, m, s))
        if not plan.run:
            st = ChainStatus(t, m, s, "done", "complete: " + ", ".join(plan.skipped))
        elif rec is None:
            partial = "; ".join(f"{k} checkpoint at iteration {v}" for k, v in plan.resume_at.items())
            st = ChainStatus(t, m, s, "not started", f"to run: {', '.join(plan.run)}" + (f" ({partial})" if partial else ""))
        else:
            state, detail = _job_state(rec)
            if state == "finished":
                state, detail = "failed", f"job finished but {', '.join(plan.run)} not complete in {results_dir}"
            paths = _job_paths(rec)
            st = ChainStatus(t, m, s, state, detail, str(rec["job_id"]))
            if state == "failed":
                st.log = str(paths.stdout)
        if rec is not None:
            st.job_id = str(rec["job_id"])
        out.append(st)
    return out


def print_status(rows: Sequence[ChainStatus], file: Any = None) -> None:
    file = file or sys.stdout
    w = max([len(f"{r.task} {r.method} seed{r.seed}") for r in rows] + [5])
    counts = {k: sum(r.state == k for r in rows) for k in ("done", "running", "failed", "not started")}
    print("sweep status: " + ", ".join(f"{v} {k}" for k, v in counts.items()), file=file)
    for r in rows:
        name = f"{r.task} {r.method} seed{r.seed}"
        job = f"  job {r.job_id}" if r.job_id else ""
        print(f"  {name:<{w}}  {r.state:<11}  {r.detail}{job}", file=file)
        if r.log:
            print(f"  {'':<{w}}  log: {r.log}", file=file)


# ----------------------------------------------------------------------------- the sweep


def _grid(profile: str, tasks: Sequence[str] | None, methods: Sequence[str] | None, seeds: Sequence[int] | None,
          stages: Sequence[str]) -> tuple[Profile, list[tuple[str, str, int]]]:
    prof = get_profile(profile)
    tasks = list(tasks or hmlib.TASKS)
    methods = list(methods or hmlib.METHODS)
    seeds = list(prof.seeds if seeds is None else seeds)
    for t in tasks:
        for m in methods:
            for s in seeds:
                validate(t, m, s, profile)
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ValueError(f"unknown stage(s) {bad}; known: {', '.join(STAGES)}")
    return prof, [(t, m, s) for t in tasks for m in methods for s in seeds]


def sweep(profile: str = "cpu", tasks: Sequence[str] | None = None, methods: Sequence[str] | None = None,
          seeds: Sequence[int] | None = None, workers: int = 1, threads: int | None = None,
          stages: Sequence[str] = STAGES, results_dir: str | Path = "results",
          checkpoint_dir: str | Path = "checkpoints", progress: bool = True, dry_run: bool = False,
          executor: str = "local", device: str = "cpu", rerun: bool = False, detach: bool = False,
          slurm: SlurmOptions | None = None, log_dir: str | Path = DEFAULT_LOG_DIR) -> int:
    """Plan, print the plan, then run the grid; returns the number of failed chains (0 = all done;
    with ``detach``, 0 once submitted). Every argument is checked before anything runs or is
    submitted (ValueError)."""
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    prof, chains = _grid(profile, tasks, methods, seeds, stages)
    check_device(device, require_available=executor != "slurm")  # a login node may have no GPU
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if detach and executor == "local":
        raise ValueError("--detach needs a submitit executor (slurm or submitit-local)")
    total_threads = int(threads) if threads else threads_from_env(prof.threads)
    per_run = max(1, total_threads // int(workers)) if executor == "local" else None
    plans = [plan_chain(t, m, s, prof, stages, results_dir, checkpoint_dir, rerun) for t, m, s in chains]
    todo = sorted((p for p in plans if p.run), key=lambda p: -p.seconds)   # longest first
    params: dict[str, Any] = {}
    if executor != "local":
        longest = max((p.seconds for p in todo), default=0.0)
        default_minutes = int(min(24 * 60, math.ceil(longest * 1.3 / 60) + 10))
        params = (slurm or SlurmOptions()).parameters(device, default_minutes, default_cpus=total_threads)
        per_run = int(params["cpus_per_task"])
        if executor == "slurm" and not dry_run and todo and not (shutil.which("sbatch") and shutil.which("srun")):
            raise ValueError("--executor slurm needs a Slurm submit host: sbatch/srun not found on PATH "
                             "(use --executor submitit-local to run the same jobs on this machine)")
    print_plan(plans, prof, executor, int(workers), int(per_run or 1))
    if dry_run or not todo:
        if dry_run:
            for p in todo:
                job = _chain_job(p, prof, results_dir, checkpoint_dir, int(per_run or 1), device, None, False)
                for s in p.run:
                    print("  python -m hmlib " + " ".join(job.command(s, job.threads)))
        return 0
    if executor == "local":
        return _run_local(todo, prof, results_dir, checkpoint_dir, int(per_run), device, int(workers), progress)
    return _run_submitit(todo, prof, results_dir, checkpoint_dir, device, executor, params, Path(log_dir), detach)


def _chain_job(p: ChainPlan, prof: Profile, results_dir: str | Path, checkpoint_dir: str | Path, threads: int,
               device: str, log_dir: str | Path | None, in_job: bool, absolute: bool = False) -> ChainJob:
    res, ck = (Path(results_dir).resolve(), Path(checkpoint_dir).resolve()) if absolute else (results_dir, checkpoint_dir)
    return ChainJob(p.task, p.method, p.seed, prof.name, p.run, res, ck, threads, device, forced=p.forced,
                    log_dir=log_dir, in_job=in_job)


def _run_local(todo: Sequence[ChainPlan], prof: Profile, results_dir: str | Path, checkpoint_dir: str | Path,
               per_run: int, device: str, workers: int, progress: bool) -> int:
    from concurrent.futures import ThreadPoolExecutor, as_completed

    from tqdm.auto import tqdm

    def one(p: ChainPlan) -> tuple[ChainPlan, str | None]:
        ck = checkpoint_path(checkpoint_dir, prof.name, p.task, p.method, p.seed)
        try:
            _chain_job(p, prof, results_dir, checkpoint_dir, per_run, device, ck, False)()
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


def _run_submitit(todo: Sequence[ChainPlan], prof: Profile, results_dir: str | Path, checkpoint_dir: str | Path,
                  device: str, executor: str, params: dict[str, Any], log_dir: Path, detach: bool) -> int:
    import submitit

    cluster = "slurm" if executor == "slurm" else "local"
    folder = log_dir / prof.name / "%j"
    ex = submitit.AutoExecutor(folder=folder, cluster=cluster, **{f"{cluster}_max_num_timeout": MAX_REQUEUES})
    if cluster == "local":
        params = {k: v for k, v in params.items() if not k.startswith("slurm_")}
    ex.update_parameters(stderr_to_stdout=True, **params)   # one log per job: the stages' output and submitit's
    jobs_fns = [_chain_job(p, prof, results_dir, checkpoint_dir, int(params["cpus_per_task"]), device, None, True,
                           absolute=True) for p in todo]
    jobs = ex.submit_array(jobs_fns)
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    _write_records(log_dir, prof.name, [dict(task=p.task, method=p.method, seed=p.seed, job_id=str(j.job_id),
                                             executor=executor, folder=str(folder.resolve()), stages=p.run,
                                             submitted=now) for p, j in zip(todo, jobs)])
    print(f"submitted {len(jobs)} job(s) ({executor}; logs and records under {log_dir / prof.name}):")
    for p, j in zip(todo, jobs):
        print(f"  {j.job_id}  {p.name}: {', '.join(p.run)}")
    if detach:
        print(f"detached; follow with: python -m hmlib sweep --status --profile {prof.name} --log-dir {log_dir} ...")
        return 0
    failures = []
    for p, j in zip(todo, jobs):
        try:
            j.result()
            print(f"done {p.name} (job {j.job_id})")
        except Exception as exc:  # noqa: BLE001 - submitit wraps the job's exception
            last = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
            failures.append(f"{p.name} (job {j.job_id}): {last[-1] if last else exc}; log {j.paths.stdout}")
            print(f"FAILED {failures[-1]}", file=sys.stderr)
    return len(failures)


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    """Options of ``sweep``."""
    from hmlib.device import add_device_argument
    from hmlib.experiments import _nonneg_int, _pos_int

    parser.add_argument("--profile", default="cpu", choices=list(PROFILES), help="protocol profile (default cpu)")
    parser.add_argument("--results-dir", default="results", help="results root (default results/)")
    parser.add_argument("--checkpoint-dir", default="checkpoints", help="checkpoint root (default checkpoints/)")
    parser.add_argument("--threads", type=_pos_int, default=None,
                        help="local: threads in total, split over the workers (default HMLIB_THREADS or 2); "
                             "submitit: the default of --cpus")
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--tasks", nargs="+", default=None, choices=list(hmlib.TASKS), help="default: all 5")
    parser.add_argument("--methods", nargs="+", default=None, choices=list(KNOWN_METHODS),
                        help="default: " + " ".join(hmlib.METHODS))
    parser.add_argument("--seeds", nargs="+", type=_nonneg_int, default=None, help="default: the profile's")
    parser.add_argument("--stages", nargs="+", default=list(STAGES), choices=list(STAGES))
    parser.add_argument("--workers", type=_pos_int, default=1, help="local: parallel chains (threads are split)")
    parser.add_argument("--executor", default="local", choices=list(EXECUTORS),
                        help="local (process pool, default), slurm (submitit job array), submitit-local "
                             "(the slurm path's jobs as subprocesses here)")
    parser.add_argument("--rerun", action="store_true", help="start every selected stage over, complete or not")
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
    try:
        if args.status:
            rows = status(profile=args.profile, tasks=args.tasks, methods=args.methods, seeds=args.seeds,
                          stages=args.stages, results_dir=args.results_dir, checkpoint_dir=args.checkpoint_dir,
                          log_dir=args.log_dir)
            print_status(rows)
            return 0
        opts = SlurmOptions(partition=args.partition, time=args.time, cpus=args.cpus, gpus=args.gpus, mem=args.mem,
                            account=args.account, qos=args.qos, extra=tuple(args.slurm))
        failed = sweep(profile=args.profile, tasks=args.tasks, methods=args.methods, seeds=args.seeds,
                       workers=args.workers, threads=args.threads, stages=args.stages, results_dir=args.results_dir,
                       checkpoint_dir=args.checkpoint_dir, progress=not args.no_progress, dry_run=args.dry_run,
                       executor=args.executor, device=args.device, rerun=args.rerun, detach=args.detach,
                       slurm=opts, log_dir=args.log_dir)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 1 if failed else 0
