"""Runners end to end on the real simulator and models: files, columns, resume, refusals, learning."""
import csv
import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from hmlib import attention_results as A, experiments as ex, policies as P, storage
from hmlib.experiments.common import close_envs
from hmlib.config import get_profile

ROOT = Path(__file__).resolve().parents[1]
SMOKE = get_profile("smoke")
ENV = dict(os.environ, HMLIB_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hmlib", *args], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def _dirs(tmp: Path) -> list[str]:
    return ["--results-dir", str(tmp / "results"), "--checkpoint-dir", str(tmp / "ck")]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- bad arguments


@pytest.mark.parametrize("args, needle", [
    (["train", "--task", "Jumper-v0", "--method", "hm-d"], "invalid choice"),
    (["train", "--task", "Walker-v0", "--method", "mlp"], "invalid choice"),
    (["train", "--task", "Walker-v0", "--method", "hm-d", "--profile", "huge"], "unknown profile 'huge'"),
    (["train", "--task", "Catcher-v0", "--method", "hm-d", "--robots", "paper"],
     "Catcher-v0 has no paper robot set; the tasks that have one: Walker-v0, Pusher-v0, Carrier-v0"),
    (["train", "--task", "Walker-v0", "--method", "hm-d", "--set", "lrate=1"],
     "unknown PPOConfig field 'lrate' in override 'lrate=1'; fields: n_envs"),
    (["train", "--task", "Walker-v0", "--method", "hm-d", "--set", "lr=fast"], "PPOConfig.lr takes a float"),
    (["sweep", "--tasks", "UpStepper-v0", "--robots", "paper"], "UpStepper-v0 has no paper robot set"),
    (["train", "--task", "Walker-v0", "--method", "hm-d", "--seed", "-1"], "must be >= 0"),
    (["sweep", "--tasks", "Walker-v0", "Nope-v0"], "invalid choice"),
    (["train", "--task", "Walker-v0", "--method", "hm-d", "--profile", "smoke", "--stop-at", "9"],
     "--stop-at must be an iteration in 1..4"),
    (["transfer", "--task", "Walker-v0", "--method", "hm-d", "--profile", "smoke", "--stop-at", "0"], "must be >= 1"),
])
def test_bad_arguments_fail_before_any_work(tmp_path, args, needle):
    out = _cli(*args, *_dirs(tmp_path), timeout=60)
    assert out.returncode == 2
    assert needle in out.stderr
    assert not (tmp_path / "results").exists() and not (tmp_path / "ck").exists()


def test_validate_api_errors():
    with pytest.raises(ValueError, match="unknown task"):
        ex.validate("Jumper-v0", "hm-d", 0, "smoke")
    with pytest.raises(ValueError, match="unknown method"):
        ex.validate("Walker-v0", "gnn", 0, "smoke")
    with pytest.raises(ValueError, match="seed"):
        ex.validate("Walker-v0", "hm-d", -3, "smoke")
    with pytest.raises(ValueError, match="unknown profile"):
        ex.validate("Walker-v0", "hm-d", 0, "giant")


def test_transfer_without_training_is_refused(tmp_path):
    out = _cli("transfer", "--task", "Walker-v0", "--method", "hm-d", "--profile", "smoke", *_dirs(tmp_path))
    assert out.returncode == 2 and "needs a complete training run" in out.stderr


def test_stable_rank():
    assert A.stable_rank(np.eye(4)) == pytest.approx(4.0)
    assert A.stable_rank(np.outer([1, 2, 3], [1, 0, 1])) == pytest.approx(1.0)
    assert A.stable_rank(np.zeros((3, 3))) == 0.0
    a = np.diag([2.0, 1.0])
    assert A.stable_rank(a) == pytest.approx((4 + 1) / 4)


def test_catcher_evaluation_offsets_fixed_per_episode_index():
    import dataclasses

    prof = dataclasses.replace(SMOKE, catcher_eval_episodes=3)
    bodies = ex.robot_bodies("Catcher-v0", "train", 2)
    ev = ex.run_evaluator("Catcher-v0", bodies, prof, 1, "cpu")
    off = ev.reset_options["catcher_offsets"]                 # [2 bodies * 3 episodes, 2]
    assert off.shape == (6, 2)
    assert np.array_equal(off[:3], off[3:])                   # same offsets for every body
    assert len({tuple(o) for o in off[:3]}) > 1               # different per episode index
    ev.env.reset(seed=ev.seed, **ev.reset_options)
    assert np.array_equal(ev.env.catcher_offsets, off)


# ----------------------------------------------------------------------------- smoke end to end


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """train -> transfer -> attention at the smoke profile, Pusher-v0 / hm-d, in-process."""
    tmp = tmp_path_factory.mktemp("smoke")
    kw = dict(profile="smoke", results_dir=tmp / "results", checkpoint_dir=tmp / "ck", threads=1, progress=False)
    train_csv = ex.train("Pusher-v0", "hm-d", 0, **kw)
    transfer_csv = ex.transfer("Pusher-v0", "hm-d", 0, **kw)
    kw.pop("progress")
    att_csv = ex.attention("Pusher-v0", "hm-d", 0, **kw)
    return tmp, train_csv, transfer_csv, att_csv


def test_smoke_train_rows(smoke_run):
    tmp, train_csv, _, _ = smoke_run
    assert train_csv == tmp / "results" / "train" / "Pusher-v0" / "hm-d" / "seed0.csv"
    rows = _rows(train_csv)
    assert tuple(rows[0].keys()) == storage.RESULT_COLUMNS
    evals = list(range(0, SMOKE.iterations + 1, SMOKE.eval_interval))
    assert len(rows) == len(evals) * SMOKE.n_train_bodies
    assert sorted({int(r["iteration"]) for r in rows}) == evals
    assert {r["phase"] for r in rows} == {"train"} and {r["split"] for r in rows} == {"train"}
    assert {r["profile"] for r in rows} == {"smoke"}
    assert sorted({int(r["body"]) for r in rows}) == list(range(SMOKE.n_train_bodies))
    batch = SMOKE.n_train_bodies * SMOKE.ppo.n_envs * SMOKE.ppo.n_steps
    for r in rows:
        assert int(r["env_steps"]) == int(r["iteration"]) * batch
        assert np.isfinite(float(r["eval_return"])) and float(r["wall_s"]) >= 0
    assert {r["robots"] for r in rows} == {"paper"}  # Pusher-v0's default: the paper's robots
    stoch = np.array([float(r["eval_return_stochastic"]) for r in rows])
    det = np.array([float(r["eval_return"]) for r in rows])
    assert np.isfinite(stoch).all() and not np.allclose(stoch, det)  # sampled actions: another return
    ck = tmp / "ck" / "smoke" / "paper" / "Pusher-v0" / "hm-d" / "seed0"
    assert ck == storage.checkpoint_path(tmp / "ck", "smoke", "Pusher-v0", "hm-d", 0)
    assert (ck / "latest.pt").exists() and (ck / "best.pt").exists()
    state = storage.load_checkpoint(ck / "latest.pt")  # weights_only=True
    assert state["complete"] and state["iteration"] == SMOKE.iterations
    assert state["task"] == "Pusher-v0" and state["method"] == "hm-d" and state["profile"] == "smoke"
    assert state["robots"] == "paper"


def test_smoke_runs_log_ppo_diagnostics_per_iteration(smoke_run):
    tmp, _, _, _ = smoke_run
    for kind, phase, n in (("train", "train", SMOKE.iterations), ("transfer", "finetune", SMOKE.finetune_iterations)):
        path = tmp / "results" / "stats" / kind / "Pusher-v0" / "hm-d" / "seed0.csv"
        assert path == storage.stats_path(tmp / "results", kind, "Pusher-v0", "hm-d", 0)
        rows = _rows(path)
        assert tuple(rows[0].keys()) == storage.STATS_COLUMNS
        assert [int(r["iteration"]) for r in rows] == list(range(1, n + 1)) and {r["phase"] for r in rows} == {phase}
        for r in rows:
            vals = [float(r[c]) for c in ("pg_loss", "v_loss", "approx_kl", "clipfrac", "grad_norm", "mean_raw_reward")]
            assert np.isfinite(vals).all() and 0 <= float(r["clipfrac"]) <= 1 and float(r["grad_norm"]) > 0
            assert float(r["rollout_s"]) > 0 and float(r["update_s"]) > 0
    from hmlib.results import read_stats

    df = read_stats(tmp / "results", "train", "Pusher-v0", "hm-d", 0)
    assert len(df) == SMOKE.iterations and df["approx_kl"].dtype.kind == "f"


def test_smoke_transfer_rows(smoke_run):
    _, _, transfer_csv, _ = smoke_run
    rows = _rows(transfer_csv)
    assert tuple(rows[0].keys()) == storage.TRANSFER_COLUMNS
    assert {r["train_iteration"] for r in rows} == {str(SMOKE.iterations)}  # from the finished training
    evals = list(range(0, SMOKE.finetune_iterations + 1, SMOKE.eval_interval))
    assert sorted({int(r["iteration"]) for r in rows}) == evals
    assert len(rows) == len(evals) * SMOKE.n_unseen_bodies
    assert {r["phase"] for r in rows} == {"finetune"} and {r["split"] for r in rows} == {"unseen"}
    zero = [r for r in rows if r["iteration"] == "0"]
    assert all(int(r["env_steps"]) == 0 for r in zero)  # zero-shot: before any update


def test_zero_shot_uses_frozen_training_statistics(smoke_run):
    tmp, _, _, _ = smoke_run
    ck = storage.checkpoint_path(tmp / "ck", "smoke", "Pusher-v0", "hm-d", 0)
    trained = storage.load_checkpoint(ck / "latest.pt")["trainer"]["obs_norm"]
    tuned = storage.load_checkpoint(ck / "finetune_latest.pt")["trainer"]["obs_norm"]
    assert np.array_equal(trained["nodes"]["mean"].numpy(), tuned["nodes"]["mean"].numpy())
    assert trained["globals"]["count"] == tuned["globals"]["count"]


def test_smoke_attention_outputs(smoke_run):
    """Every layer's stable rank per step (CSV and NPZ), the chosen layer's matrices, peak and valley
    after the start-up, from the committed policy file by default."""
    tmp, _, _, att_csv = smoke_run
    rows = _rows(att_csv)
    assert tuple(rows[0].keys()) == storage.ATTENTION_COLUMNS
    npz = np.load(att_csv.with_suffix(".npz"))
    L = int(npz["n_layers"])
    T = len(rows) // L
    assert L >= 2 and len(rows) == T * L
    assert sorted({int(r["layer"]) for r in rows}) == list(range(L))
    assert npz["attention"].shape == (T, 25, 25) and npz["stable_rank_layers"].shape == (T, L)
    assert npz["body"].shape == (5, 5)
    assert npz["robot_pos"].shape[:2] == (T, 2)
    assert npz["package_pos"].shape[:2] == (T, 2)  # Pusher has a package
    table = np.array([[float(r["stable_rank"]) for r in rows if int(r["layer"]) == k] for k in range(L)]).T
    assert np.allclose(table, npz["stable_rank_layers"])
    layer = int(npz["layer"])
    assert layer == L - 1 and np.allclose(npz["stable_rank"], table[:, layer])
    sr = table[:, layer]
    first = int(npz["start_up"]) if T > int(npz["start_up"]) else 0
    assert int(npz["peak_step"]) == first + int(sr[first:].argmax())
    assert int(npz["valley_step"]) == first + int(sr[first:].argmin())
    assert np.all(table >= 1.0 - 1e-9)
    a = npz["attention"][0].astype(np.float64)
    assert sr[0] == pytest.approx(A.stable_rank(a), rel=1e-4)
    # the committed policy of the finished training; how far the run had trained (every row, the npz)
    assert str(npz["source"]) == "policy"
    assert {int(r["train_iteration"]) for r in rows} == {int(npz["train_iteration"])} == {SMOKE.iterations}
    assert int(npz["checkpoint_iteration"]) == SMOKE.iterations
    run = A.load_attention(tmp / "results", "Pusher-v0", "hm-d", 0)
    assert run.label("Pusher-v0", "hm-d", 0).startswith(f"Pusher-v0, HM-D, seed 0, trained {SMOKE.iterations} iterations")


def test_smoke_chain_rows_are_those_recorded(smoke_run, tmp_path):
    """The runners give byte-identical rows (time columns aside) to those recorded for this CPU kind
    by tests/_smoke_rows.py: train, zero-shot, transfer, diagnostics, attention of the best checkpoint."""
    import _smoke_rows as SR

    tmp, _, _, _ = smoke_run
    if SR.read_expected("train") is None:
        pytest.skip(f"no rows recorded for this CPU kind in {SR.expected_dir()} (python tests/_smoke_rows.py)")
    SR.attention_of_best(tmp_path, tmp / "ck")
    for name in SR.FILES:
        got = SR.comparable_rows(tmp_path if name == "attention" else tmp / "results", name)
        want = SR.read_expected(name)
        assert len(got) == len(want), name
        for g, w in zip(got, want):
            assert g == w, f"{name}: {g} != {w}"


def test_attention_of_a_checkpoint_and_its_refusals(smoke_run, tmp_path):
    """--source best analyses the best checkpoint (its iteration named); the peak and valley search
    honours start_up; a missing policy file, a critic from an actor-only file, a bad layer are refused."""
    tmp, _, _, _ = smoke_run
    kw = dict(profile="smoke", results_dir=tmp_path / "results", checkpoint_dir=tmp / "ck", threads=1, max_steps=12)
    with pytest.raises(ValueError, match="no policy file"):
        ex.attention("Pusher-v0", "hm-d", 0, **kw)                   # this results dir has no policy
    csv_path = ex.attention("Pusher-v0", "hm-d", 0, source="best", start_up=5, layer=0, **kw)
    npz = np.load(csv_path.with_suffix(".npz"))
    analysed = torch.load(storage.checkpoint_path(tmp / "ck", "smoke", "Pusher-v0", "hm-d", 0) / "best.pt",
                          weights_only=True)
    assert int(npz["checkpoint_iteration"]) == int(analysed["iteration"]) and int(npz["layer"]) == 0
    assert 5 <= int(npz["peak_step"]) < 12 and 5 <= int(npz["valley_step"]) < 12
    with pytest.raises(ValueError, match="layer must be in"):
        ex.attention("Pusher-v0", "hm-d", 0, source="best", layer=7, **kw)
    with pytest.raises(ValueError, match="source must be one of"):
        ex.attention("Pusher-v0", "hm-d", 0, source="final", **kw)


def test_complete_run_is_skipped_and_mismatch_refused(smoke_run, tmp_path):
    tmp, train_csv, _, _ = smoke_run
    kw = dict(profile="smoke", results_dir=tmp / "results", checkpoint_dir=tmp / "ck", threads=1, progress=False)
    before = train_csv.read_text()
    ex.train("Pusher-v0", "hm-d", 0, resume=True, **kw)            # complete: nothing to do
    assert train_csv.read_text() == before
    with pytest.raises(ValueError, match="--resume"):
        ex.train("Pusher-v0", "hm-d", 0, **kw)                     # would clobber a started run
    with pytest.raises(ValueError, match="does not belong to this run.*iterations"):
        ex.train("Pusher-v0", "hm-d", 0, resume=True, iterations=SMOKE.iterations + 2, **kw)
    # a checkpoint of another method placed where hm-n's would be
    src = storage.checkpoint_path(tmp / "ck", "smoke", "Pusher-v0", "hm-d", 0)
    dst = storage.checkpoint_path(tmp_path / "ck", "smoke", "Pusher-v0", "hm-n", 0)
    shutil.copytree(src, dst)
    (dst / "train.json").unlink()
    with pytest.raises(ValueError, match="method: checkpoint has 'hm-d'"):
        ex.train("Pusher-v0", "hm-n", 0, resume=True, profile="smoke", results_dir=tmp_path / "results",
                 checkpoint_dir=tmp_path / "ck", threads=1, progress=False)


def test_complete_committed_rows_without_checkpoint_are_kept(smoke_run, tmp_path, capsys):
    """A fresh clone (committed results, no checkpoints/): train and transfer leave the complete
    rows alone, with or without --resume; --overwrite starts over."""
    tmp, train_csv, transfer_csv, _ = smoke_run
    results = tmp_path / "results"
    shutil.copytree(tmp / "results", results)
    kw = dict(profile="smoke", results_dir=results, checkpoint_dir=tmp_path / "empty-ck", threads=1, progress=False)
    train_before = (results / train_csv.relative_to(tmp / "results")).read_text()
    transfer_before = (results / transfer_csv.relative_to(tmp / "results")).read_text()
    for resume in (True, False):
        path = ex.train("Pusher-v0", "hm-d", 0, resume=resume, **kw)
        assert path.read_text() == train_before
        assert "is complete in" in capsys.readouterr().out
        path = ex.transfer("Pusher-v0", "hm-d", 0, resume=resume, **kw)
        assert path.read_text() == transfer_before
    assert not (tmp_path / "empty-ck").exists()
    # an incomplete run without its checkpoint starts over and says so
    rows = storage.read_rows(path := results / train_csv.relative_to(tmp / "results"))
    storage.rewrite_rows(path, [r for r in rows if int(r["iteration"]) < SMOKE.iterations], storage.RESULT_COLUMNS)
    ex.train("Pusher-v0", "hm-d", 0, resume=True, **kw)
    assert "starts over (no checkpoint" in capsys.readouterr().out
    def no_wall(rows):
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    assert no_wall(storage.read_rows(path)) == no_wall(rows)      # the same seed rewrites the same rows

def test_stochastic_evaluation_leaves_the_training_rows_and_others_rows_alone(smoke_run, tmp_path):
    """A run without the stochastic evaluation has the same deterministic rows (the evaluation never
    touches the training RNG), is written under its own profile name, and keeps the other rows."""
    tmp, train_csv, _, _ = smoke_run
    res = tmp_path / "results"
    mine = storage.result_path(res, "train", "Pusher-v0", "hm-d", 0)
    mine.parent.mkdir(parents=True)
    shutil.copy(train_csv, mine)
    kw = dict(profile="smoke", results_dir=res, checkpoint_dir=tmp_path / "ck", threads=1, progress=False)
    ex.train("Pusher-v0", "hm-d", 0, overrides=["eval_stochastic=false"], **kw)
    rows = _rows(mine)
    base = [r for r in rows if r["profile"] == "smoke"]
    off = [r for r in rows if r["profile"] == "smoke+eval_stochastic=False"]
    assert base == _rows(train_csv)                                 # the other run's rows kept as they were
    assert len(off) == len(base) and all(r["eval_return_stochastic"] == "" for r in off)
    assert [r["eval_return"] for r in off] == [r["eval_return"] for r in base]
    ck = storage.checkpoint_path(tmp_path / "ck", "smoke+eval_stochastic=False", "Pusher-v0", "hm-d", 0)
    assert (ck / "latest.pt").exists()
    # a resumed run refuses a checkpoint made with other overrides (copied where it would look)
    other = storage.checkpoint_path(tmp_path / "ck", "smoke+lr=0.001", "Pusher-v0", "hm-d", 0)
    shutil.copytree(ck, other)
    (other / "train.json").unlink()
    with pytest.raises(ValueError, match=r"profile: checkpoint has 'smoke\+eval_stochastic=False', this run wants "
                                         r"'smoke\+lr=0.001'.*config differs in .*lr"):
        ex.train("Pusher-v0", "hm-d", 0, resume=True, overrides=["lr=1e-3"], **kw)


def test_checkpoint_predating_a_config_field_resumes_only_at_its_default(tmp_path):
    """A field added to PPOConfig later (absent from an older checkpoint's config) matches when the
    run leaves it at its default, and is refused when the run sets it."""
    from hmlib.config import get_profile, profile_with_overrides

    bodies = ex.robot_bodies("Walker-v0", "train", 2)
    ident = ex.RunIdentity.of("train", "Walker-v0", "hm-d", 0, get_profile("smoke"), bodies, "paper")
    old = ident.to_dict()
    old["config"] = {**ident.config, "ppo": dict(ident.config["ppo"])}
    del old["config"]["ppo"]["target_kl"]                           # as if saved before target_kl existed
    ident.check(old, tmp_path / "latest.pt")                        # default (None): the same run
    set_kl = profile_with_overrides(get_profile("smoke"), {"target_kl": 0.02})
    want = dataclasses.replace(ex.RunIdentity.of("train", "Walker-v0", "hm-d", 0, set_kl, bodies, "paper"),
                               profile=ident.profile)
    with pytest.raises(ValueError, match=r"ppo.target_kl \(checkpoint None vs 0.02\)"):
        want.check(old, tmp_path / "latest.pt")


def test_stochastic_evaluation_is_repeatable_and_seeded_apart():
    import torch

    from hmlib.models import build

    bodies = ex.robot_bodies("Walker-v0", "train", 2)
    ev = ex.run_evaluator("Walker-v0", bodies, SMOKE, 1, "cpu")
    torch.manual_seed(0)
    model = build("hm-d", ev.env.global_dim)
    from hmlib.ppo import ObsNormalizer

    norm = ObsNormalizer(ev.env.global_dim)
    rng = torch.get_rng_state()
    a = ev.evaluate(model, norm, stochastic=True, iteration=4)
    assert torch.equal(torch.get_rng_state(), rng)                  # the training stream is not touched
    b = ev.evaluate(model, norm, stochastic=True, iteration=4)
    c = ev.evaluate(model, norm, stochastic=True, iteration=6)
    d = ev.evaluate(model, norm)
    assert a.shape == (2, 1) and np.array_equal(a, b)                # same seed + iteration: same returns
    assert not np.allclose(a, c) and not np.allclose(a, d)          # other noise; not the mean action
    assert np.array_equal(d, ev.evaluate(model, norm))
    # the sampled action is the policy's own sampling (act with the same generator)
    from hmlib.ppo import sampled_action

    obs = ev.env.reset(seed=1)
    n, g = norm.normalize(obs.nodes, obs.globals, ev.cell_mask)
    graph = model.graphs(bodies)[torch.as_tensor(ev.body_index)]
    x = sampled_action(model, n, g, graph, torch.Generator().manual_seed(3))
    y = model.act(n, g, graph, generator=torch.Generator().manual_seed(3))[0]
    assert torch.allclose(x, y)
    close_envs(ev.env)


def test_robot_sets_are_recorded_and_kept_apart(smoke_run, tmp_path):
    tmp, train_csv, _, _ = smoke_run
    res = tmp_path / "results"
    mine = storage.result_path(res, "train", "Pusher-v0", "hm-d", 0)
    mine.parent.mkdir(parents=True)
    shutil.copy(train_csv, mine)
    kw = dict(profile="smoke", results_dir=res, checkpoint_dir=tmp_path / "ck", threads=1, progress=False)
    ex.train("Pusher-v0", "hm-d", 0, robots="hmlib", iterations=2, **kw)
    rows = _rows(mine)
    assert [r for r in rows if r["robots"] == "paper"] == _rows(train_csv)
    ours = [r for r in rows if r["robots"] == "hmlib"]
    assert len(ours) == 2 * SMOKE.n_train_bodies and {r["profile"] for r in ours} == {"smoke"}
    ck = storage.checkpoint_path(tmp_path / "ck", "smoke", "Pusher-v0", "hm-d", 0, "hmlib")
    assert ck.parts[-4] == "hmlib" and storage.load_checkpoint(ck / "latest.pt")["robots"] == "hmlib"
    assert ex.robot_bodies("Pusher-v0", "train", 3, "hmlib")[0].tolist() != ex.robot_bodies("Pusher-v0", "train", 3)[0].tolist()
    # the paper-set checkpoint placed where the hmlib run looks: refused, naming the difference
    shutil.rmtree(ck)
    shutil.copytree(storage.checkpoint_path(tmp / "ck", "smoke", "Pusher-v0", "hm-d", 0), ck)
    (ck / "train.json").unlink()
    with pytest.raises(ValueError, match="robots: checkpoint has 'paper', this run wants 'hmlib'"):
        ex.train("Pusher-v0", "hm-d", 0, robots="hmlib", resume=True, **kw)
    with pytest.raises(ValueError, match="Catcher-v0 has no paper robot set"):
        ex.train("Catcher-v0", "hm-d", 0, robots="paper", **kw)


def test_results_writers_wait_for_the_file_lock(tmp_path):
    """An append waits while another writer (another run of the same seed's file) holds the lock."""
    import threading

    p = tmp_path / "seed0.csv"
    row = dict(task="Walker-v0", method="hm-d", seed=0, profile="cpu", robots="paper", phase="train", iteration=0,
               env_steps=0, body=0, split="train", eval_return="0.25", eval_return_stochastic="0.75",
               precision="bf16", wall_s=1, continued_from="", version="x")
    with storage.results_lock(p):
        writer = threading.Thread(target=storage.append_rows, args=(p, [row], storage.RESULT_COLUMNS))
        writer.start()
        writer.join(timeout=0.5)
        assert writer.is_alive() and not p.exists()       # blocked on the lock, nothing written
    writer.join(timeout=10)
    assert not writer.is_alive() and len(_rows(p)) == 1


def test_read_stats_absent_empty_and_corrupt(tmp_path):
    from hmlib.results import read_stats

    assert read_stats(tmp_path, "train", "Walker-v0", "hm-d", 0).empty
    p = storage.stats_path(tmp_path, "train", "Walker-v0", "hm-d", 0)
    p.parent.mkdir(parents=True)
    p.write_text("task,method\nWalker-v0,hm-d\n")
    with pytest.raises(ValueError, match="not a diagnostics file"):
        read_stats(tmp_path, "train", "Walker-v0", "hm-d", 0)
    with pytest.raises(ValueError, match="unknown results kind"):
        storage.stats_path(tmp_path, "attention", "Walker-v0", "hm-d", 0)
    with pytest.raises(ValueError, match="unknown results kind 'zeroshot' for diagnostics"):
        storage.stats_path(tmp_path, "zeroshot", "Walker-v0", "hm-d", 0)  # its rows come from training's


def test_old_results_file_is_upgraded_when_a_run_appends(tmp_path):
    p = tmp_path / "seed0.csv"
    p.write_text("task,method,seed,profile,phase,iteration,env_steps,body,split,eval_return,wall_s,version\n"
                 "Walker-v0,hm-d,0,quick,train,0,0,0,train,0.5,1.0,0.1.0\n")
    row = dict(task="Walker-v0", method="hm-d", seed=0, profile="cpu", robots="paper", phase="train", iteration=0,
               env_steps=0, body=0, split="train", eval_return="0.25", eval_return_stochastic="0.75",
               precision="bf16", wall_s=1, continued_from="", version="x")
    storage.append_rows(p, [row], storage.RESULT_COLUMNS)
    rows = _rows(p)
    assert tuple(rows[0]) == storage.RESULT_COLUMNS and len(rows) == 2
    assert (rows[0]["robots"], rows[0]["eval_return_stochastic"], rows[0]["eval_return"]) == ("hmlib", "", "0.5")
    assert (rows[0]["precision"], rows[1]["precision"]) == ("fp32", "bf16")
    storage.drop_rows_after(p, "cpu", "hmlib", -1)                  # another set's rows: untouched
    assert len(_rows(p)) == 2
    storage.drop_rows_after(p, "cpu", "paper", -1)
    assert [r["profile"] for r in _rows(p)] == ["quick"]


def test_body_statistics_for_unseen_bodies_come_from_the_frozen_policy(tmp_path):
    import torch

    from hmlib.models import build
    from hmlib.ppo import ObsNormalizer, gather_obs_stats

    kw = dict(profile="smoke", results_dir=tmp_path / "results", checkpoint_dir=tmp_path / "ck", threads=1,
              progress=False, overrides=["node_stats=body"])
    ex.train("Walker-v0", "hm-d", 0, iterations=2, **kw)
    out = ex.transfer("Walker-v0", "hm-d", 0, iterations=2, **kw)
    rows = _rows(out)
    assert {r["profile"] for r in rows} == {"smoke+node_stats=body"} and len(rows) == 2 * SMOKE.n_unseen_bodies
    ck = storage.checkpoint_path(tmp_path / "ck", "smoke+node_stats=body", "Walker-v0", "hm-d", 0)
    trained, tuned = (storage.load_checkpoint(ck / f)["trainer"] for f in ("latest.pt", "finetune_latest.pt"))
    assert len(trained["obs_norm"]["body_nodes"]) == SMOKE.n_train_bodies
    assert len(tuned["obs_norm"]["body_nodes"]) == SMOKE.n_unseen_bodies          # the unseen bodies' own
    # fine-tuning keeps updating the unseen bodies' own statistics (gathered: 1 rollout; + 2 iterations)
    steps = SMOKE.ppo.n_steps * SMOKE.ppo.n_envs
    assert tuned["obs_norm"]["body_nodes"][0]["count"] == pytest.approx(3 * steps, abs=1e-3)
    # gathering statistics changes neither the weights nor the global RNG, and fills every body's
    bodies = ex.robot_bodies("Walker-v0", "unseen", 2)
    env = ex.make_vecenv("Walker-v0", bodies, 2, 0, 1)
    model = build("hm-d", env.global_dim)
    model.load_state_dict(trained["model"])
    before = {k: v.clone() for k, v in model.state_dict().items()}
    norm = ObsNormalizer(env.global_dim)
    norm.load_state_dict(trained["obs_norm"])
    norm = norm.for_new_bodies(2)
    rng = torch.get_rng_state()
    n = gather_obs_stats(env, model, norm, bodies, 8, seed=5)
    assert n == 8 * 4 and torch.equal(torch.get_rng_state(), rng)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert all(r.count > 15 for r in norm.body_nodes)                              # 2 envs x 8 steps each
    again = norm.for_new_bodies(2)
    gather_obs_stats(env, model, again, bodies, 8, seed=5)
    assert np.array_equal(again.body_nodes[1].mean, norm.body_nodes[1].mean)       # repeatable
    close_envs(env)


# ----------------------------------------------------------------------------- resume after SIGKILL


def test_killed_run_resumes_to_identical_rows(tmp_path):
    iters = 8  # eval every 2 (smoke): kill after the iteration-2 rows, while iterations 3.. run
    args = ["train", "--task", "Walker-v0", "--method", "amorpheus", "--profile", "smoke", "--iterations",
            str(iters), "--no-progress"]
    a, b = tmp_path / "a", tmp_path / "b"
    csv_a = a / "results" / "train" / "Walker-v0" / "amorpheus" / "seed0.csv"
    proc = subprocess.Popen([sys.executable, "-m", "hmlib", *args, *_dirs(a)], cwd=ROOT, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if csv_a.exists() and any(r["iteration"] == "2" for r in _rows(csv_a)):
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_rows = _rows(csv_a)
    assert max(int(r["iteration"]) for r in killed_rows) < iters
    out = _cli(*args, "--resume", *_dirs(a))
    assert out.returncode == 0, out.stderr
    out = _cli(*args, *_dirs(b))
    assert out.returncode == 0, out.stderr
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in _rows(csv_a)]
    ref = [{k: v for k, v in r.items() if k != "wall_s"} for r in _rows(b / "results" / "train" / "Walker-v0" /
                                                                          "amorpheus" / "seed0.csv")]
    assert len(ref) == (iters // SMOKE.eval_interval + 1) * SMOKE.n_train_bodies
    assert strip == ref
    zs = [[{k: v for k, v in r.items() if k != "wall_s"} for r in _rows(storage.result_path(d / "results", "zeroshot",
                                                                                    "Walker-v0", "amorpheus", 0))]
          for d in (a, b)]
    assert len(zs[1]) == (iters // SMOKE.eval_interval + 1) * SMOKE.n_unseen_bodies and zs[0] == zs[1]
    timing = ("rollout_s", "update_s")                               # the diagnostics too, but for seconds
    stats = [storage.stats_path(d / "results", "train", "Walker-v0", "amorpheus", 0) for d in (a, b)]
    got, want = ([{k: v for k, v in r.items() if k not in timing} for r in _rows(p)] for p in stats)
    assert [int(r["iteration"]) for r in got] == list(range(1, iters + 1)) and got == want


def test_stop_at_pauses_at_a_checkpoint_and_resumes_to_identical_rows(tmp_path, capsys):
    """--stop-at N: rows to N, the policy of iteration N exported, the run incomplete; resuming it
    (with a later stop, then to the end) gives the rows of an uninterrupted run."""
    kw = dict(profile="smoke", threads=1, progress=False, iterations=6)
    a, b = tmp_path / "a", tmp_path / "b"
    dirs = {d: dict(results_dir=d / "results", checkpoint_dir=d / "ck") for d in (a, b)}
    csv_a = ex.train("Walker-v0", "amorpheus", 0, stop_at=2, **dirs[a], **kw)
    out = capsys.readouterr().out
    assert "train paused at iteration 2 of 6" in out and "--resume continues it" in out
    assert max(int(r["iteration"]) for r in _rows(csv_a)) == 2
    status = storage.read_status(a / "ck" / "smoke" / "paper" / "Walker-v0" / "amorpheus" / "seed0" / "train.json")
    assert status["iteration"] == 2 and not status["complete"]
    (policy_file,) = (a / "results" / "policies").rglob("seed0.pt")
    assert P.load(policy_file).iteration == 2
    ex.train("Walker-v0", "amorpheus", 0, stop_at=2, resume=True, **dirs[a], **kw)
    assert "at or past --stop-at 2: nothing to do" in capsys.readouterr().out
    ex.train("Walker-v0", "amorpheus", 0, stop_at=4, resume=True, **dirs[a], **kw)
    ex.train("Walker-v0", "amorpheus", 0, resume=True, **dirs[a], **kw)
    assert P.load(policy_file).iteration == 6
    ex.train("Walker-v0", "amorpheus", 0, **dirs[b], **kw)
    _same_rows(a, b)
    stats = storage.stats_path(a / "results", "train", "Walker-v0", "amorpheus", 0)
    assert [int(r["iteration"]) for r in _rows(stats)] == list(range(1, 7))


def _same_rows(a: Path, b: Path) -> None:
    """Results, zero-shot and diagnostics rows of the Walker-v0 amorpheus seed-0 run under a and b
    are equal but for the seconds."""
    for kind in ("train", "zeroshot"):
        got, want = ([{k: v for k, v in r.items() if k != "wall_s"}
                      for r in _rows(storage.result_path(d / "results", kind, "Walker-v0", "amorpheus", 0))]
                     for d in (a, b))
        assert len(want) > 0 and got == want, kind
    got, want = ([{k: v for k, v in r.items() if k not in ("rollout_s", "update_s")}
                  for r in _rows(storage.stats_path(d / "results", "train", "Walker-v0", "amorpheus", 0))]
                 for d in (a, b))
    assert len(want) > 0 and got == want


def test_a_run_paused_between_evaluations_goes_on_with_its_envs(tmp_path, capsys):
    """--stop-at 3 (evaluations every 2): partial.pt holds iteration 3 with the envs' state and the
    diagnostics row not yet written; resuming gives the rows of an uninterrupted run, and the
    evaluation of iteration 4 removes partial.pt. A torn partial.pt costs only its iterations."""
    kw = dict(profile="smoke", threads=1, progress=False, iterations=6)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    dirs = {d: dict(results_dir=d / "results", checkpoint_dir=d / "ck") for d in (a, b, c)}
    ck = a / "ck" / "smoke" / "paper" / "Walker-v0" / "amorpheus" / "seed0"
    ex.train("Walker-v0", "amorpheus", 0, stop_at=3, **dirs[a], **kw)
    assert f"paused at iteration 3 of 6 (its checkpoint: {ck / 'partial.pt'})" in capsys.readouterr().out
    part = storage.load_checkpoint(ck / "partial.pt")
    assert part["iteration"] == 3 and storage.load_checkpoint(ck / "latest.pt")["iteration"] == 2
    assert [r["iteration"] for r in part["pending"]] == [3] and "envs" in part
    assert storage.read_status(ck / "train.json")["iteration"] == 3
    stats = storage.stats_path(a / "results", "train", "Walker-v0", "amorpheus", 0)
    assert [int(r["iteration"]) for r in _rows(stats)] == [1, 2]
    ex.train("Walker-v0", "amorpheus", 0, stop_at=5, resume=True, **dirs[a], **kw)
    assert storage.load_checkpoint(ck / "partial.pt")["iteration"] == 5
    ex.train("Walker-v0", "amorpheus", 0, resume=True, **dirs[a], **kw)
    assert not (ck / "partial.pt").exists()
    ex.train("Walker-v0", "amorpheus", 0, **dirs[b], **kw)
    _same_rows(a, b)
    # a torn partial.pt: the run goes on from latest.pt, to the same rows
    ex.train("Walker-v0", "amorpheus", 0, stop_at=3, **dirs[c], **kw)
    torn = c / "ck" / "smoke" / "paper" / "Walker-v0" / "amorpheus" / "seed0" / "partial.pt"
    torn.write_bytes(torn.read_bytes()[:1000])
    capsys.readouterr()
    ex.train("Walker-v0", "amorpheus", 0, resume=True, **dirs[c], **kw)
    assert f"{torn} cannot be read" in capsys.readouterr().out
    _same_rows(c, b)


def test_killed_after_an_evaluation_wrote_rows_but_before_its_checkpoint(tmp_path):
    """The rows of iteration 2 written, latest.pt still at 0 and partial.pt at 1 (the kill came in
    between): resuming from partial.pt drops the rows past 0 and writes them again, once."""
    kw = dict(profile="smoke", threads=1, progress=False, iterations=4)
    a, b = tmp_path / "a", tmp_path / "b"
    dirs = {d: dict(results_dir=d / "results", checkpoint_dir=d / "ck") for d in (a, b)}
    ck = a / "ck" / "smoke" / "paper" / "Walker-v0" / "amorpheus" / "seed0"
    ex.train("Walker-v0", "amorpheus", 0, stop_at=1, **dirs[a], **kw)
    saved = {name: (ck / name).read_bytes() for name in ("latest.pt", "partial.pt", "train.json")}
    ex.train("Walker-v0", "amorpheus", 0, stop_at=2, resume=True, **dirs[a], **kw)
    for name, data in saved.items():
        (ck / name).write_bytes(data)
    ex.train("Walker-v0", "amorpheus", 0, resume=True, **dirs[a], **kw)
    ex.train("Walker-v0", "amorpheus", 0, **dirs[b], **kw)
    _same_rows(a, b)


def test_resuming_at_another_thread_count_says_so(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HMLIB_THREADS", "1")  # train sets it; restored after the test
    kw = dict(profile="smoke", progress=False, iterations=2, results_dir=tmp_path / "results",
              checkpoint_dir=tmp_path / "ck")
    ex.train("Walker-v0", "amorpheus", 0, stop_at=1, threads=1, **kw)
    ck = tmp_path / "ck" / "smoke" / "paper" / "Walker-v0" / "amorpheus" / "seed0" / "partial.pt"
    assert storage.load_checkpoint(ck)["torch_threads"] == 1
    capsys.readouterr()
    try:
        ex.train("Walker-v0", "amorpheus", 0, resume=True, threads=2, **kw)
    finally:
        torch.set_num_threads(1)
    assert "train resumes at 2 torch threads, its checkpoint ran at 1" in capsys.readouterr().out
    (policy_file,) = (tmp_path / "results" / "policies").rglob("seed0.pt")
    assert "torch_threads" not in torch.load(policy_file, weights_only=True)["identity"]  # run state, not identity


def test_a_stage_without_partial_checkpoints_stops_only_at_evaluations():
    from hmlib.experiments.loop import Stage, check_stop_at

    stage = Stage("train", "train", "train", Path("r.csv"), Path("l.pt"), Path("b.pt"), Path("s.json"),
                  iterations=8, seed_code=1, stats_path=Path("st.csv"))
    check_stop_at(4, stage, SMOKE)
    with pytest.raises(ValueError, match="--stop-at 3 is not an evaluation iteration: a run checkpoints only "
                                         "every 2 iterations"):
        check_stop_at(3, stage, SMOKE)
    check_stop_at(3, dataclasses.replace(stage, partial=Path("p.pt")), SMOKE)


# ----------------------------------------------------------------------------- sweep


@pytest.mark.slow
def test_sweep_runs_skips_and_resumes(tmp_path):
    base = ["sweep", "--profile", "smoke", "--tasks", "Pusher-v0", "--methods", "hm-n", "--no-progress",
            *_dirs(tmp_path)]
    out = _cli(*base, timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    res = tmp_path / "results"
    assert (res / "train" / "Pusher-v0" / "hm-n" / "seed0.csv").exists()
    assert (res / "transfer" / "Pusher-v0" / "hm-n" / "seed0.csv").exists()
    assert (res / "attention" / "Pusher-v0" / "hm-n" / "seed0.npz").exists()
    again = _cli(*base, timeout=120)
    assert again.returncode == 0 and "0 to run" in again.stdout


# ----------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_short_walker_run_learns():
    """A short PPO run (HM-D, 20 iterations, 41k env steps, ~4-6 min on 1 thread) on the first two
    Walker-v0 training bodies lifts the mean deterministic 200-step evaluation return clearly above
    the untrained policy's (measured: 0.042 -> 0.210; body 0 0.08 -> 0.41, about what an open-loop
    sinusoid gait reaches in 200 steps)."""
    import torch

    from hmlib.config import PPOConfig
    from hmlib.models import build
    from hmlib.ppo import Evaluator, PPOTrainer, set_threads
    from hmlib.sim import VecEnv

    iterations = 20
    set_threads(1)
    torch.manual_seed(0)
    bodies = ex.robot_bodies("Walker-v0", "train", 2, robots="hmlib")  # the set it was measured on
    cfg = PPOConfig(n_envs=16, n_steps=64, n_epochs=4, minibatch_size=128, lr=3e-4, clip_coef=0.2)
    env = VecEnv("Walker-v0", bodies, copies=cfg.n_envs, seed=0, threads=1)
    model = build("hm-d", env.global_dim)
    trainer = PPOTrainer(env, model, bodies, cfg, seed=0)
    ev = Evaluator(VecEnv("Walker-v0", bodies, copies=1, seed=1, threads=1), bodies, max_steps=200)
    before = ev.evaluate(model, trainer.obs_norm).mean()
    trainer.reset_envs(0)
    for _ in range(iterations):
        trainer.iterate()
    after = ev.evaluate(model, trainer.obs_norm).mean()
    assert after > before + 0.1, (before, after)
