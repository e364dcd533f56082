"""The sweep: planning from committed results, estimates, Slurm options, and real jobs through the
local executor and submitit's LocalExecutor (requeue after a preemption signal, --status)."""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hmlib import cluster, costs, grid
from hmlib.config import get_profile
from hmlib.costs import STAGE_STARTUP_S
from hmlib.device import check_device
from hmlib.storage import RESULT_COLUMNS, checkpoint_path, result_path
from hmlib.storage import policy_path

ROOT = Path(__file__).resolve().parents[1]
SMOKE = get_profile("smoke")
QUICK = get_profile("quick")
CPU = get_profile("cpu")
ENV = dict(os.environ, HMLIB_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1",
           PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
CHAINS = ["--tasks", "Walker-v0", "--methods", "amorpheus", "--seeds", "0", "1", "--stages", "train", "transfer"]


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hmlib", *args], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def _dirs(tmp: Path) -> list[str]:
    return ["--results-dir", str(tmp / "results"), "--checkpoint-dir", str(tmp / "ck"),
            "--log-dir", str(tmp / "logs")]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def _write_rows(path: Path, prof, phase: str, iteration: int, n_bodies: int, robots: str = "paper") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(RESULT_COLUMNS))
        w.writeheader()
        for it in sorted({0, iteration}):
            for b in range(n_bodies):
                w.writerow(dict(task="Walker-v0", method="hm-d", seed=0, profile=prof.name, robots=robots, phase=phase,
                                iteration=it,
                                env_steps=0, body=b, split="train" if phase == "train" else "unseen",
                                eval_return="0.1", wall_s=1.0, version="x"))


# ----------------------------------------------------------------------------- planning (no simulation)


def test_plan_counts_committed_rows_and_policy_as_complete(tmp_path):
    res, ck = tmp_path / "results", tmp_path / "ck"
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, grid.STAGES, res, ck)
    assert plan.run == ["train", "transfer"] and plan.skipped == []          # attention: Pusher/HM only
    _write_rows(result_path(res, "train", "Walker-v0", "hm-d", 0), SMOKE, "train", SMOKE.iterations,
                SMOKE.n_train_bodies)
    assert grid.rows_complete(res, "train", "Walker-v0", "hm-d", 0, SMOKE)
    assert not grid.rows_complete(res, "train", "Walker-v0", "hm-d", 0, CPU)   # another profile's rows
    assert not grid.rows_complete(res, "train", "Walker-v0", "hm-d", 0, SMOKE, "hmlib")   # another robot set's
    # rows alone are not enough: the exported policy is part of a complete run
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train"], res, ck)
    assert plan.run == ["train"] and plan.forced == ["train"]    # made again: --overwrite, not --resume
    pol = policy_path(res, "smoke", "Walker-v0", "hm-d", 0)
    assert pol == res / "policies" / "smoke" / "paper" / "Walker-v0" / "hm-d" / "seed0.pt"   # the task's default set
    pol.parent.mkdir(parents=True)
    pol.write_bytes(b"policy")
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train"], res, ck)
    assert plan.run == [] and plan.skipped == ["train"] and plan.robots == "paper"
    assert grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train"], res, ck, robots="hmlib").run == ["train"]
    # transfer still to run and train's checkpoint is absent (fresh clone): train runs again
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train", "transfer"], res, ck)
    assert plan.run == ["train", "transfer"] and "needed by transfer" in plan.reason["train"]
    assert plan.forced == ["train"]
    job = grid.ChainJob("Walker-v0", "hm-d", 0, "smoke", plan.run, res, ck, 1, forced=plan.forced)
    assert "--overwrite" in job.command("train", 1) and "--resume" in job.command("transfer", 1)
    _write_rows(result_path(res, "transfer", "Walker-v0", "hm-d", 0), SMOKE, "finetune", SMOKE.finetune_iterations,
                SMOKE.n_unseen_bodies)
    policy_path(res, "smoke", "Walker-v0", "hm-d", 0, finetune=True).write_bytes(b"policy")
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train", "transfer"], res, ck)
    assert plan.run == [] and plan.skipped == ["train", "transfer"] and plan.seconds == 0
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train", "transfer"], res, ck, rerun=True)
    assert plan.run == ["train", "transfer"] and plan.forced == ["train", "transfer"]


def test_plan_resumes_from_a_checkpoint(tmp_path):
    res, ck = tmp_path / "results", tmp_path / "ck"
    d = checkpoint_path(ck, "cpu", "Pusher-v0", "hm-n", 0)
    d.mkdir(parents=True)
    (d / "latest.pt").write_bytes(b"")
    (d / "train.json").write_text(json.dumps({"iteration": 30, "complete": False}))
    plan = grid.plan_chain("Pusher-v0", "hm-n", 0, CPU, grid.STAGES, res, ck)
    assert plan.run == ["train", "transfer", "attention"] and plan.resume_at == {"train": 30}
    fresh = grid.plan_chain("Pusher-v0", "hm-n", 1, CPU, grid.STAGES, res, ck)
    assert plan.seconds < fresh.seconds
    (d / "train.json").write_text(json.dumps({"iteration": 70, "complete": True}))
    assert grid.plan_chain("Pusher-v0", "hm-n", 0, CPU, grid.STAGES, res, ck).skipped == ["train"]


def test_attention_of_a_part_trained_run_is_not_complete(tmp_path):
    res = tmp_path / "results"
    csv_path = result_path(res, "attention", "Pusher-v0", "hm-d", 0)
    csv_path.parent.mkdir(parents=True)
    csv_path.with_suffix(".npz").write_bytes(b"npz")

    def write(**extra):
        cols = ["task", "method", "seed", "profile", "robots", *extra, "step"]
        with open(csv_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            w.writerow(["Pusher-v0", "hm-d", 0, "cpu", "paper", *extra.values(), 0])

    write(train_iteration=50)                        # analysed at 50 of the profile's 100
    assert not grid.attention_complete(res, "Pusher-v0", "hm-d", 0, CPU)
    assert grid.plan_chain("Pusher-v0", "hm-d", 0, CPU, ["attention"], res, tmp_path / "ck").run == ["attention"]
    write(train_iteration=CPU.iterations)
    assert grid.attention_complete(res, "Pusher-v0", "hm-d", 0, CPU)
    write()                                          # a file from before the column: counts
    assert grid.attention_complete(res, "Pusher-v0", "hm-d", 0, CPU)
    assert not grid.attention_complete(res, "Pusher-v0", "hm-d", 0, CPU, "hmlib")


def test_estimates_come_from_the_measured_table():
    table = costs.read_table()
    spi, ev = table["amx"][("quick", "hm-d")]
    secs, measured = grid.stage_seconds(QUICK, "hm-d", "train", kind="amx")
    zs = 25 / 15  # each evaluation: 15 training bodies + the zero-shot curve's 10 unseen ones
    assert measured and secs == pytest.approx(STAGE_STARTUP_S + 70 * spi + 8 * ev * zs)
    rest, _ = grid.stage_seconds(QUICK, "hm-d", "train", done_iterations=60, kind="amx")
    assert rest == pytest.approx(STAGE_STARTUP_S + 10 * spi + 1 * ev * zs)
    ft, _ = grid.stage_seconds(QUICK, "hm-d", "transfer", kind="amx")
    assert ft == pytest.approx(STAGE_STARTUP_S + 35 * spi * 10 / 15 + 5 * ev * 10 / 15)   # evals 0,10,20,30,35
    assert grid.stage_seconds(CPU, "metamorph", "train", kind="amx")[1]                      # measured at cpu
    # a profile with PPO overrides is estimated from its base profile's rows
    assert grid.stage_seconds(get_profile("cpu+node_stats=kind"), "hm-d", "train", kind="amx") == \
        grid.stage_seconds(CPU, "hm-d", "train", kind="amx")
    assert grid._makespan([3, 2, 2, 1], 2) == 4 and grid._makespan([3, 2, 2, 1], 1) == 8


def test_costs_are_per_cpu_kind_and_the_plan_picks_this_machines(monkeypatch, capsys):
    from hmlib import precision

    table = costs.read_table()
    assert set(table) == set(costs.CPU_KINDS)
    for kind in costs.CPU_KINDS:             # every kind measured the paper's iteration of every method
        assert all(costs.cost("cpu", m, kind).measured for m in ("hm-d", "hm-n", "metamorph", "amorpheus"))
    hm_d = {k: table[k][("cpu", "hm-d")][0] for k in table}
    assert hm_d["avx2"] > hm_d["avx512-bf16"] > hm_d["amx"]    # fp32 without bf16 units is slowest
    assert hm_d["avx512-bf16"] > hm_d["zen5"]                   # Zen 5's full-width AVX-512 beats Zen 4's
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"avx2", "avx512_bf16", "avx_vnni"}))
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ("amx_bf16", "avx512_bf16"))
    assert costs.machine_kind() == "amx"
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ("avx512_bf16",))
    assert costs.machine_kind() == "zen5"
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"avx2", "avx512_bf16"}))
    assert costs.machine_kind() == "avx512-bf16"
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ())
    assert costs.machine_kind() == "avx2"
    monkeypatch.setenv("HMLIB_CPU_BF16", "0")
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ("amx_bf16",))
    assert costs.machine_kind() == "avx2"
    assert grid.stage_seconds(CPU, "hm-d", "train") == grid.stage_seconds(CPU, "hm-d", "train", kind="avx2")
    monkeypatch.setenv("HMLIB_CPU_BF16", "1")
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ())
    assert costs.machine_kind() == "amx"
    assert grid.stage_seconds(CPU, "hm-d", "train") == grid.stage_seconds(CPU, "hm-d", "train", kind="amx")
    grid.print_plan([], CPU, "local", 2, 1)
    assert "amx rows" in capsys.readouterr().out
    with pytest.raises(ValueError, match="unknown CPU kind"):
        costs.cost("cpu", "hm-d", "arm")


def test_missing_costs_are_extrapolated_and_marked():
    table = {"amx": {("quick", "hm-d"): (10.0, 2.0), ("quick", "amorpheus"): (5.0, 1.0), ("cpu", "hm-d"): (100.0, 2.0),
                     ("cpu", "metamorph"): (300.0, 6.0)},
             "avx2": {("quick", "hm-d"): (20.0, 3.0), ("cpu", "hm-d"): (300.0, 4.0)}}
    c = costs.cost("cpu", "metamorph", "avx2", table)          # the other kind's row x the kinds' cpu hm-d ratio
    assert not c.measured and c.s_per_iteration == pytest.approx(900.0) and c.eval_s == pytest.approx(12.0)
    c = costs.cost("cpu", "amorpheus", "amx", table)           # no kind has it: the methods' quick ratio
    assert not c.measured and c.s_per_iteration == pytest.approx(50.0) and c.eval_s == pytest.approx(1.0)
    assert costs.cost("cpu", "hm-d", "avx2", table) == costs.Cost(300.0, 4.0, True)


def test_a_bad_cost_file_is_refused_with_its_line(tmp_path):
    good = tmp_path / "c.csv"
    good.write_text("# comment\n" + ",".join(costs.COLUMNS) + "\namx,cpu,hm-d,bf16,141.2,4.5,2026-12-17,bench\n")
    assert costs.read_table(good)["amx"][("cpu", "hm-d")] == (141.2, 4.5)
    bad = tmp_path / "b.csv"
    bad.write_text(",".join(costs.COLUMNS) + "\nintel,cpu,hm-d,bf16,141.2,4.5,2026-12-17,bench\n")
    with pytest.raises(ValueError, match="row 2: unknown CPU kind 'intel'"):
        costs.read_table(bad)
    bad.write_text(",".join(costs.COLUMNS) + "\namx,cpu,hm-d,bf16,fast,4.5,2026-12-17,bench\n")
    with pytest.raises(ValueError, match="row 2"):
        costs.read_table(bad)
    with pytest.raises(ValueError, match="cannot read"):
        costs.read_table(tmp_path / "missing.csv")


def test_chain_job_commands_overwrite_only_before_a_forced_stage_starts(tmp_path):
    job = grid.ChainJob("Pusher-v0", "hm-d", 2, "smoke", ["train", "transfer", "attention"], tmp_path / "r",
                      tmp_path / "c", threads=3, forced=["train"])
    train = job.command("train", 3)
    assert train[:7] == ["train", "--task", "Pusher-v0", "--method", "hm-d", "--seed", "2"]
    assert train[-1] == "--overwrite" and "--device" not in train and train[train.index("--threads") + 1] == "3"
    assert train[train.index("--robots") + 1] == "paper"              # Pusher-v0's default set, resolved
    assert job.command("transfer", 3)[-1] == "--resume" and job.command("attention", 3)[-1] == "--no-progress"
    job.started.add("train")                       # a requeued chain resumes what it had started
    assert job.command("train", 3)[-1] == "--resume"
    import pickle

    back = pickle.loads(pickle.dumps(job))         # what submitit resubmits on requeue
    assert back.started == {"train"} and back.forced == {"train"} and back._proc is None
    gen = grid.ChainJob("Catcher-v0", "hm-n", 0, "cpu+node_stats=kind", ["train"], "r", "c", threads=1, robots="hmlib")
    cmd = gen.command("train", 1)
    assert cmd[cmd.index("--robots") + 1] == "hmlib" and cmd[cmd.index("--profile") + 1] == "cpu+node_stats=kind"
    cuda = grid.ChainJob("Walker-v0", "hm-n", 0, "paper", ["train"], "r", "c", threads=8, device="cuda")
    assert cuda.command("train", 8)[-3:-1] == ["--device", "cuda"]


def test_from_policy_continues_a_part_trained_run_without_checkpoint_only_when_asked(tmp_path):
    """A fresh clone of a run paused at evaluation 2 of 4 (rows and its policy file, no checkpoint):
    the plan starts it over unless asked to continue it from the file; asked, the sweep does so."""
    from hmlib import experiments as ex
    from hmlib.sweep import sweep

    res, ck = tmp_path / "results", tmp_path / "ck"
    ex.train("Walker-v0", "amorpheus", 0, profile="smoke", results_dir=res, checkpoint_dir=ck, threads=1,
             progress=False, stop_at=2)
    shutil.rmtree(ck)
    over = grid.plan_chain("Walker-v0", "amorpheus", 0, SMOKE, ["train", "transfer"], res, ck)
    assert over.run == ["train", "transfer"] and over.from_policy == [] and over.resume_at == {}
    plan = grid.plan_chain("Walker-v0", "amorpheus", 0, SMOKE, ["train", "transfer"], res, ck, from_policy=True)
    assert plan.run == ["train", "transfer"] and plan.from_policy == ["train"] and plan.resume_at == {"train": 2}
    assert "policy file at iteration 2" in plan.reason["train"] and plan.seconds < over.seconds
    pol = policy_path(res, "smoke", "Walker-v0", "amorpheus", 0)
    hidden = pol.rename(pol.with_suffix(".away"))  # nothing to continue from: the plan starts over
    assert grid.plan_chain("Walker-v0", "amorpheus", 0, SMOKE, ["train"], res, ck, from_policy=True).from_policy == []
    hidden.rename(pol)
    job = grid.chain_job(plan, SMOKE, res, ck, 1, "cpu", None, False)
    assert job.command("train", 1)[-1] == "--from-policy" and job.command("transfer", 1)[-1] == "--resume"
    job.started.add("train")                       # a requeued attempt too: with a checkpoint, an exact resume
    assert job.command("train", 1)[-1] == "--from-policy"
    import pickle

    assert pickle.loads(pickle.dumps(job)).from_policy == {"train"}
    kept = _rows(result_path(res, "train", "Walker-v0", "amorpheus", 0))
    assert sweep(profile="smoke", tasks=["Walker-v0"], methods=["amorpheus"], seeds=[0], stages=["train"],
                 results_dir=res, checkpoint_dir=ck, threads=1, progress=False, from_policy=True) == 0
    rows = _rows(result_path(res, "train", "Walker-v0", "amorpheus", 0))
    assert [r for r in rows if int(r["iteration"]) <= 2] == kept
    assert {r["continued_from"] for r in rows if int(r["iteration"]) > 2} == {"2"}
    assert {int(r["iteration"]) for r in rows} == {0, 2, 4}


# ----------------------------------------------------------------------------- options and errors


def test_slurm_options_are_validated():
    ok = cluster.SlurmOptions(partition="gpu", time="1-02:03:00", cpus=4, mem="16G", account="lab", qos="high",
                         extra=("constraint=a100", 'additional_parameters={"reservation": "r1"}'))
    p = ok.parameters("cuda", 60, 2)
    assert p["timeout_min"] == 26 * 60 + 3 and p["cpus_per_task"] == 4 and p["gpus_per_node"] == 1
    assert p["mem_gb"] == 16 and p["slurm_partition"] == "gpu" and p["slurm_constraint"] == "a100"
    assert p["slurm_additional_parameters"] == {"reservation": "r1"}
    assert cluster.parse_time("90") == 90 and cluster.parse_time("1:30:00") == 90 and cluster.parse_mem("512M") == 0.5
    for opts, needle in [(cluster.SlurmOptions(time="soon"), "not a Slurm time"),
                         (cluster.SlurmOptions(mem="16"), "with a unit"),
                         (cluster.SlurmOptions(cpus=0), "--cpus must be >= 1"),
                         (cluster.SlurmOptions(gpus=0), "needs --gpus >= 1"),
                         (cluster.SlurmOptions(partition="a b"), "not a Slurm partition"),
                         (cluster.SlurmOptions(extra=("nonsense=1",)), "unknown Slurm parameter"),
                         (cluster.SlurmOptions(extra=("time=10",)), "use --time"),
                         (cluster.SlurmOptions(extra=("constraint",)), "KEY=VALUE")]:
        with pytest.raises(ValueError, match=needle):
            opts.parameters("cuda", 60, 2)


def test_check_device():
    assert check_device("cpu") == "cpu"
    with pytest.raises(ValueError, match="unknown device"):
        check_device("tpu")
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            check_device("cuda")


@pytest.mark.parametrize("args, needle", [
    (["--executor", "dask"], "invalid choice"),
    (["--executor", "slurm", "--time", "tomorrow"], "not a Slurm time"),
    (["--executor", "slurm", "--mem", "lots"], "with a unit"),
    (["--executor", "slurm", "--slurm", "colour=blue"], "unknown Slurm parameter"),
    (["--executor", "submitit-local", "--cpus", "0"], "--cpus must be >= 1"),
    (["--executor", "slurm"], "sbatch/srun not found"),
    (["--detach"], "needs a submitit executor"),
] + ([] if __import__("torch").cuda.is_available() else [(["--device", "cuda"], "no CUDA device")]))
def test_bad_sweep_options_fail_before_anything_is_submitted(tmp_path, args, needle):
    if needle == "sbatch/srun not found" and shutil.which("sbatch"):
        pytest.skip("a Slurm submit host")
    out = _cli("sweep", "--profile", "smoke", *CHAINS, *_dirs(tmp_path), *args, timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    assert needle in out.stderr
    assert not any((tmp_path / d).exists() for d in ("results", "ck", "logs"))


def test_train_refuses_cuda_without_a_gpu(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    out = subprocess.run([sys.executable, "-m", "hmlib", "train", "--task", "Walker-v0", "--method", "hm-d",
                          "--profile", "smoke", "--device", "cuda", "--results-dir", str(tmp_path / "r"),
                          "--checkpoint-dir", str(tmp_path / "c")], cwd=ROOT, env=ENV, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and "no CUDA device" in out.stderr
    assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()


# ----------------------------------------------------------------------------- real jobs


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The 2-chain smoke sweep (Walker-v0 x amorpheus x seeds 0, 1; train + transfer) with the local executor."""
    tmp = tmp_path_factory.mktemp("local")
    out = _cli("sweep", "--profile", "smoke", *CHAINS, *_dirs(tmp), "--threads", "1", "--no-progress", timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 to run" in out.stdout and "est. h" in out.stdout
    return tmp


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@pytest.fixture(scope="module")
def submitit_sweep(tmp_path_factory):
    """The same 2 chains as submitit LocalExecutor jobs; the seed-1 job gets submitit's preemption
    signal (SIGUSR2) while its training runs, is requeued by submitit and resumes."""
    tmp = tmp_path_factory.mktemp("submitit")
    proc = subprocess.Popen([sys.executable, "-m", "hmlib", "sweep", "--profile", "smoke", *CHAINS, *_dirs(tmp),
                             "--executor", "submitit-local", "--cpus", "1", "--no-progress"], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    records = tmp / "logs" / "smoke" / "jobs.jsonl"
    csv1 = result_path(tmp / "results", "train", "Walker-v0", "amorpheus", 1)
    status1 = checkpoint_path(tmp / "ck", "smoke", "Walker-v0", "amorpheus", 1) / "train.json"
    deadline, signalled, rows_at_signal = time.time() + 600, None, None
    while time.time() < deadline and proc.poll() is None and signalled is None:
        if records.exists() and status1.exists():          # its iteration-0 checkpoint is written
            rec = cluster.read_records(tmp / "logs", "smoke")[("Walker-v0", "amorpheus", 1, "paper")]
            tasks = _children(int(rec["job_id"]))      # the controller's child: the job's python process
            if tasks:
                rows_at_signal = _rows(csv1)
                os.kill(tasks[0], signal.SIGUSR2)
                signalled = rec
                break
        time.sleep(0.05)
    out, _ = proc.communicate(timeout=900)
    assert signalled is not None, "the job ended before it could be interrupted\n" + out
    assert proc.returncode == 0, out
    return tmp, signalled, rows_at_signal, out


def test_submitit_jobs_match_the_local_executor(local_sweep, submitit_sweep):
    tmp, _, _, out = submitit_sweep
    assert "submitted 2 job(s)" in out
    for seed in (0, 1):
        for kind in ("train", "transfer"):
            ref = _rows(result_path(local_sweep / "results", kind, "Walker-v0", "amorpheus", seed))
            got = _rows(result_path(tmp / "results", kind, "Walker-v0", "amorpheus", seed))
            n = SMOKE.n_train_bodies if kind == "train" else SMOKE.n_unseen_bodies
            assert len(ref) == (3 if kind == "train" else 2) * n
            assert got == ref, (kind, seed)


def test_interrupted_job_is_requeued_and_ends_with_the_uninterrupted_rows(local_sweep, submitit_sweep):
    tmp, rec, rows_at_signal, _ = submitit_sweep
    assert max(int(r["iteration"]) for r in rows_at_signal) < SMOKE.iterations       # interrupted mid-run
    log = cluster._job_paths(rec)
    text = log.stdout.read_text()
    assert "interrupted during train" in text and "attempt 2" in text, text[-3000:]
    assert "Requeued job" in text
    second = text.split("attempt 2", 1)[1]
    assert "[train Walker-v0 amorpheus seed1 smoke] iteration 0:" not in second   # resumed from its checkpoint
    assert f"iteration {SMOKE.iterations}:" in second
    ref = _rows(result_path(local_sweep / "results", "train", "Walker-v0", "amorpheus", 1))
    assert _rows(result_path(tmp / "results", "train", "Walker-v0", "amorpheus", 1)) == ref


def test_status_reports_done_failed_and_not_started(submitit_sweep):
    tmp, _, _, _ = submitit_sweep
    # a chain that fails for real: hm-d seed 0 finds amorpheus' checkpoint where its own would be
    src = checkpoint_path(tmp / "ck", "smoke", "Walker-v0", "amorpheus", 0)
    dst = checkpoint_path(tmp / "ck", "smoke", "Walker-v0", "hm-d", 0)
    shutil.copytree(src, dst)
    (dst / "train.json").unlink()
    (dst / "finetune.json").unlink()
    out = _cli("sweep", "--profile", "smoke", "--tasks", "Walker-v0", "--methods", "hm-d", "--seeds", "0",
               "--stages", "train", "transfer", *_dirs(tmp), "--executor", "submitit-local", "--cpus", "1",
               "--no-progress", timeout=600)
    assert out.returncode == 1, out.stdout + out.stderr
    st = _cli("sweep", "--status", "--profile", "smoke", "--tasks", "Walker-v0", "--methods", "amorpheus", "hm-d",
              "hm-n", "--seeds", "0", "--stages", "train", "transfer", *_dirs(tmp), timeout=120)
    assert st.returncode == 0, st.stderr
    lines = {ln.split()[1]: ln for ln in st.stdout.splitlines() if ln.startswith("  Walker-v0")}
    assert " done " in lines["amorpheus"]
    assert " failed " in lines["hm-d"] and " not started " in lines["hm-n"], st.stdout
    rows = {r.method: r for r in cluster.status("smoke", ["Walker-v0"], ["amorpheus", "hm-d", "hm-n"], [0],
                                           ["train", "transfer"], tmp / "results", tmp / "ck", tmp / "logs")}
    assert [rows[m].state for m in ("amorpheus", "hm-d", "hm-n")] == ["done", "failed", "not started"]
    log = Path(rows["hm-d"].log)
    assert log.exists() and "does not belong to this run" in log.read_text()
    assert str(log) in st.stdout
