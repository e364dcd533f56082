"""The grid's plan and its jobs, below the sweep and the cluster: which stages of every (task,
method, seed) chain are complete (:func:`plan_chain`, from the committed results and the
checkpoints), the estimated seconds (:func:`stage_seconds`, from :mod:`hmlib.costs`), the plan
table, and :class:`ChainJob`, the one callable that runs a chain's stages as subprocesses (locally,
or inside a submitit job). :mod:`hmlib.sweep` (local runs, the command) and :mod:`hmlib.cluster`
(Slurm) build on it; it imports neither.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import hmlib
from hmlib.config import Profile, base_profile_name, get_profile, parse_overrides, profile_with_overrides
from hmlib.costs import CPU_KINDS, STAGE_STARTUP_S, cost, machine_kind
from hmlib.experiments import (HM_METHODS, continuation_point, policy_exported, policy_fine_tunable, rows_complete,
                               validate)
from hmlib.storage import checkpoint_path, read_rows, read_status, result_path
from hmlib.robots import resolve_robots

try:  # submitit is pinned in environment.txt; the local executor works without it
    from submitit.helpers import Checkpointable as _Checkpointable
except ImportError:  # pragma: no cover
    _Checkpointable = object  # type: ignore[assignment,misc]

STAGES: tuple[str, ...] = hmlib.STAGES
EXECUTORS: tuple[str, ...] = ("local", "slurm", "submitit-local")
DEFAULT_LOG_DIR = "logs/submitit"


# ----------------------------------------------------------------------------- what is complete


def attention_complete(results_dir: str | Path, task: str, method: str, seed: int, prof: Profile,
                       robots: str | None = None) -> bool:
    """Whether the attention CSV holds rows of this profile and robot set, made once the run had
    finished training (``train_iteration`` = the profile's last iteration; rows from before that
    column count), and its NPZ exists. An analysis of a part-trained run is not complete."""
    robots = resolve_robots(task, robots)
    npz = result_path(results_dir, "attention", task, method, seed, "npz")
    rows = read_rows(result_path(results_dir, "attention", task, method, seed))

    def of_the_finished_run(r: dict[str, str]) -> bool:
        it = r.get("train_iteration")
        return it in (None, "") or int(it) >= prof.iterations

    return npz.is_file() and any(r.get("profile") == prof.name and r.get("robots") == robots
                                 and of_the_finished_run(r) for r in rows)


def _checkpoint_state(checkpoint_dir: str | Path, prof: Profile, task: str, method: str, seed: int,
                      stage: str, robots: str | None = None) -> dict[str, Any] | None:
    """The stage's status sidecar (``train.json`` / ``finetune.json``) when its checkpoint is there."""
    ck = checkpoint_path(checkpoint_dir, prof.name, task, method, seed, robots)
    name, latest = ("train", "latest.pt") if stage == "train" else ("finetune", "finetune_latest.pt")
    st = read_status(ck / f"{name}.json")
    return st if st is not None and (ck / latest).exists() else None


def attention_applies(task: str, method: str) -> bool:
    """The attention analysis is run for :data:`hmlib.ATTENTION_TASKS` (Pusher-v0) and the HM methods
    only (the paper's Fig. 5)."""
    return task in hmlib.ATTENTION_TASKS and method in HM_METHODS


@dataclass
class ChainPlan:
    """What a chain will do: ``run`` (stages in order), ``skipped`` (complete), ``forced`` (start
    over with --overwrite: --rerun, or complete committed rows that must be made again because the
    policy file or the checkpoint is missing), ``from_policy`` (stages continued from the committed
    policy file, ``train|transfer --from-policy``), ``resume_at`` (stage -> iteration its checkpoint or policy
    file holds), ``reason`` (stage -> why it runs), ``seconds`` (estimate) and whether the estimate
    is measured or scaled."""
    task: str
    method: str
    seed: int
    robots: str = ""
    run: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    forced: list[str] = field(default_factory=list)
    from_policy: list[str] = field(default_factory=list)
    resume_at: dict[str, int] = field(default_factory=dict)
    reason: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    measured: bool = True

    @property
    def name(self) -> str:
        return f"{self.task} {self.method} seed{self.seed}"


def plan_chain(task: str, method: str, seed: int, prof: Profile, stages: Sequence[str],
               results_dir: str | Path, checkpoint_dir: str | Path, rerun: bool = False,
               robots: str | None = None, from_policy: bool = False, device: str = "cpu") -> ChainPlan:
    """Decide which of ``stages`` this chain runs (see the module docstring). ``robots``: the
    chain's robot set ("paper" | "hmlib" | None: the task's default, :func:`hmlib.robots.resolve_robots`).
    ``from_policy``: a part-done training or fine-tuning whose checkpoint is gone continues from its
    committed policy file (:func:`hmlib.experiments.continuation.continuation_point`; a fresh
    optimiser, its later rows marked ``continued_from``) instead of starting over; ``device``: where
    it will run."""
    robots = resolve_robots(task, robots)
    plan = ChainPlan(task, method, seed, robots)
    wanted = [s for s in STAGES if s in stages and (s != "attention" or attention_applies(task, method))]
    state = {s: _checkpoint_state(checkpoint_dir, prof, task, method, seed, s, robots) for s in ("train", "transfer")}
    ck_done = {s: bool(state[s] and state[s].get("complete")) for s in state}
    done = {
        "train": ck_done["train"] or (rows_complete(results_dir, "train", task, method, seed, prof, robots)
                                      and policy_exported(results_dir, prof.name, task, method, seed, False, robots)),
        "transfer": ck_done["transfer"] or (rows_complete(results_dir, "transfer", task, method, seed, prof, robots)
                                            and policy_exported(results_dir, prof.name, task, method, seed, True,
                                                                robots)),
        "attention": attention_complete(results_dir, task, method, seed, prof, robots),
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
            policy_at = continuation_point(results_dir, prof, task, method, seed, robots, device, stage=s) \
                if s in ("train", "transfer") and from_policy and not st else None
            if st and not st.get("complete"):
                plan.resume_at[s] = int(st.get("iteration", 0))
                plan.reason[s] = f"resume at iteration {plan.resume_at[s]}"
            elif policy_at is not None:
                plan.resume_at[s] = policy_at
                plan.reason[s] = f"continue from its policy file at iteration {policy_at}"
                plan.from_policy.append(s)
            elif s != "attention" and rows_complete(results_dir, s, task, method, seed, prof, robots):
                plan.reason[s] = "no policy file"
                plan.forced.append(s)  # train/transfer leave complete rows alone unless told to start over
            else:
                plan.reason[s] = "not complete" if s == "attention" else "start (no checkpoint)"
        exported = policy_exported(results_dir, prof.name, task, method, seed, False, robots)
        # attention reads the policy file; one with its critic starts fine-tuning (a fine-tuning continued
        # from its own file needs neither)
        needs_trained = [s for s in plan.run if (s == "attention" and not exported)
                         or (s == "transfer" and s not in plan.from_policy
                             and not policy_fine_tunable(results_dir, prof, task, method, seed, robots))]
        if needs_trained and "train" in plan.skipped and not ck_done["train"]:
            # complete in the committed results, but transfer / attention need its checkpoint or policy
            plan.skipped.remove("train")
            plan.run.insert(0, "train")
            plan.reason["train"] = f"its checkpoint is needed by {' and '.join(needs_trained)}"
            plan.forced.insert(0, "train")
    secs, measured = 0.0, True
    for s in plan.run:
        t, m = stage_seconds(prof, method, s, plan.resume_at.get(s, 0))
        secs, measured = secs + t, measured and m
    plan.seconds, plan.measured = secs, measured
    return plan


# ----------------------------------------------------------------------------- estimated time


def _cost(prof: Profile, method: str, kind: str | None = None) -> tuple[float, float, bool]:
    """(s per iteration, s per evaluation of 15 bodies, measured?) on a CPU of ``kind`` (None: this
    machine's, :func:`hmlib.costs.machine_kind`) from :func:`hmlib.costs.cost`. A profile with PPO
    overrides (``cpu+node_stats=body``) uses its base profile's rows."""
    c = cost(base_profile_name(prof.name), method, kind or machine_kind())
    return c.s_per_iteration, c.eval_s, c.measured


def stage_seconds(prof: Profile, method: str, stage: str, done_iterations: int = 0,
                  kind: str | None = None) -> tuple[float, bool]:
    """Estimated seconds of one stage from the measured costs of CPU ``kind`` (None: this machine's;
    :mod:`hmlib.costs`, 1 thread, Walker-v0), counting only the iterations (and evaluations) after
    ``done_iterations``; (seconds, measured?). A training evaluation counts its zero-shot evaluation
    of the unseen bodies too (its statistics rollout, where per-body statistics need one, is not
    counted: a few percent of an iteration)."""
    spi, ev, measured = _cost(prof, method, kind)
    if stage == "attention":
        return STAGE_STARTUP_S + ev, measured
    if stage == "train":  # each evaluation: the training bodies and the zero-shot curve's unseen ones
        iters, frac = prof.iterations, 1.0
        ev_bodies = prof.n_train_bodies + prof.n_unseen_bodies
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
    robot_sets = "/".join(sorted({p.robots for p in plans})) or "-"
    print(f"sweep plan: profile {prof.name}, robots {robot_sets}, executor {executor}, {len(plans)} chains, "
          f"{len(plans) - len(todo)} complete, {len(todo)} to run", file=file)

    def to_run(p: ChainPlan) -> str:
        return ", ".join(f"{s} ({p.reason[s]})" if p.reason.get(s) and not p.reason[s].startswith("start")
                         and p.reason[s] != "not complete" else s for s in p.run) or "-"

    w = max([len(p.name) for p in plans] + [5])
    wr = max([len(to_run(p)) for p in plans] + [6])
    print(f"  {'chain':<{w}}  {'to run':<{wr}}  {'skipped (complete)':<26}  est. h", file=file)
    for p in plans:
        hours = f"{'' if p.measured else '~'}{p.seconds / 3600:.2f}"
        print(f"  {p.name:<{w}}  {to_run(p):<{wr}}  {', '.join(p.skipped) or '-':<26}  {hours:>6}", file=file)
    total = sum(p.seconds for p in todo)
    streams = workers if executor == "local" else len(todo)
    wall = _makespan([p.seconds for p in todo], streams)
    approx = "" if all(p.measured for p in todo) else " (~: extrapolated from other measurements)"
    kind = machine_kind()
    print(f"  estimated: {total / 3600:.2f} h of runs at 1 thread; about {wall / 3600:.2f} h wall with "
          f"{streams} parallel stream(s) x {per_run} thread(s), longest first{approx}; from the {kind} rows of "
          f"hmlib/data/measured_cost.csv, this machine's kind: {CPU_KINDS[kind]} (Walker-v0; other tasks "
          "simulate up to 1.4x slower)", file=file)


# ----------------------------------------------------------------------------- one chain


def _job_threads(default: int) -> int:
    """Threads of this job: its Slurm CPUs (SLURM_CPUS_PER_TASK) when set, else ``default``."""
    raw = os.environ.get("SLURM_CPUS_PER_TASK", "")
    return int(raw) if raw.isdigit() and int(raw) > 0 else int(default)


def _job_log() -> str:
    """This submitit job's log file (where its stages write), or a description outside a job."""
    try:
        import submitit

        return str(submitit.JobEnvironment().paths.stdout)
    except Exception:  # noqa: BLE001 - not inside a submitit job
        return "this job's log"


def _ignore_job_signals() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Stage processes ignore submitit's preemption signals: the job (their parent) handles them."""
    for name in ("SIGUSR1", "SIGUSR2"):
        signal.signal(getattr(signal, name), signal.SIG_IGN)


class ChainJob(_Checkpointable):
    """The stages of one chain, run as ``python -m hmlib <stage> ...`` subprocesses; a callable job.

    ``stages``: what :func:`plan_chain` decided to run, in order; ``forced``: stages started over
    (``--overwrite``) the first time they run (later attempts ``--resume``). ``log_dir``: where
    each stage's log goes (``<stage>.log``); None: the job's own stdout (submitit's log).
    ``from_policy``: stages run with ``--from-policy`` (a training or fine-tuning continued from its
    committed policy file where its checkpoint is gone; with a checkpoint, the same as ``--resume``).
    ``profile``: the profile name, carrying any PPO overrides (``cpu+node_stats=body``: every stage
    reads them from it); ``robots``: the chain's robot set (None: the task's default), passed to
    every stage as ``--robots``.
    ``in_job``: runs inside a submitit job (stage processes then ignore the preemption signals).

    Calling it runs the stages not finished yet and raises RuntimeError naming the failed stage and
    its log. As a submitit ``Checkpointable``: on timeout / preemption :meth:`checkpoint` stops the
    running stage and returns the resubmission of this chain in its current state (finished stages
    are not rerun, the interrupted one resumes from its hmlib checkpoint).
    """

    def __init__(self, task: str, method: str, seed: int, profile: str, stages: Sequence[str],
                 results_dir: str | Path, checkpoint_dir: str | Path, threads: int, device: str = "cpu",
                 forced: Sequence[str] = (), log_dir: str | Path | None = None, cwd: str | Path | None = None,
                 in_job: bool = False, robots: str | None = None, from_policy: Sequence[str] = ()) -> None:
        self.task, self.method, self.seed, self.profile = task, method, int(seed), profile
        self.robots = resolve_robots(task, robots)
        self.stages = list(stages)
        self.results_dir, self.checkpoint_dir = str(results_dir), str(checkpoint_dir)
        self.threads, self.device = int(threads), device
        self.forced = set(forced)
        self.from_policy = set(from_policy)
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
        args = [stage, "--task", self.task, "--method", self.method, "--seed", str(self.seed), "--robots",
                self.robots, "--profile", self.profile, "--results-dir", self.results_dir, "--checkpoint-dir",
                self.checkpoint_dir, "--threads", str(threads), "--no-progress"]
        if self.device != "cpu":
            args += ["--device", self.device]
        if stage in ("train", "transfer"):
            if stage in self.forced and stage not in self.started:
                args.append("--overwrite")
            else:
                args.append("--from-policy" if stage in self.from_policy else "--resume")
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
        return {"chain": self.name, "profile": self.profile, "robots": self.robots, "stages": [s for s in self.stages if s in self.finished],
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
            return _job_log(), rc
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

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.setdefault("robots", resolve_robots(state["task"], None))   # pickled before robot sets
        state.setdefault("from_policy", set())
        self.__dict__.update(state)


# ----------------------------------------------------------------------------- the chains


def grid_chains(profile: str, tasks: Sequence[str] | None, methods: Sequence[str] | None, seeds: Sequence[int] | None,
                stages: Sequence[str], robots: str | None = None,
                overrides: Any = None) -> tuple[Profile, list[tuple[str, str, int]]]:
    """The profile (with ``overrides``: PPO fields, the name then carries them) and the chains
    (task, method, seed);
    every name, the robot set of every task and the stages are checked (ValueError)."""
    prof = get_profile(profile)
    if overrides:
        prof = profile_with_overrides(prof, parse_overrides(overrides) if not isinstance(overrides, dict)
                                      else overrides)
    tasks = list(tasks or hmlib.TASKS)
    methods = list(methods or hmlib.METHODS)
    seeds = list(prof.seeds if seeds is None else seeds)
    for t in tasks:
        resolve_robots(t, robots)
        for m in methods:
            for s in seeds:
                validate(t, m, s, prof.name)
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ValueError(f"unknown stage(s) {bad}; known: {', '.join(STAGES)}")
    return prof, [(t, m, s) for t in tasks for m in methods for s in seeds]


def chain_job(p: ChainPlan, prof: Profile, results_dir: str | Path, checkpoint_dir: str | Path, threads: int,
              device: str, log_dir: str | Path | None, in_job: bool, absolute: bool = False) -> ChainJob:
    """The :class:`ChainJob` that runs plan ``p``'s stages (``absolute``: with absolute folders, for a
    job that starts elsewhere)."""
    res, ck = (Path(results_dir).resolve(), Path(checkpoint_dir).resolve()) if absolute else (results_dir, checkpoint_dir)
    return ChainJob(p.task, p.method, p.seed, prof.name, p.run, res, ck, threads, device, forced=p.forced,
                    log_dir=log_dir, in_job=in_job, robots=p.robots or None, from_policy=p.from_policy)
