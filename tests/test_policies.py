"""Exported policies (hmlib.policies), `export` / `evaluate` / `gallery` commands, the gallery GIFs.

One smoke run (train + transfer, Walker-v0 / hm-d) per module exports the policies the tests use;
the per-method and per-task checks use untrained models (tests/_policy_files.py), no training.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from _policy_files import fake_checkpoint, fake_policy
from hmlib import storage
from hmlib import experiments as ex
from hmlib import gallery as G
from hmlib import policies as P
from hmlib.cli import main
from hmlib.config import get_profile
from hmlib.models import METHODS, build
from hmlib.ppo import ObsNormalizer

SMOKE = get_profile("smoke")
ROBOTS = Path(P.__file__).parent / "data" / "robots"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished smoke train + transfer run: its results dir (with policies/) and checkpoint dir."""
    tmp = tmp_path_factory.mktemp("policy_run")
    kw = dict(profile="smoke", results_dir=tmp / "results", checkpoint_dir=tmp / "ck", threads=1, progress=False)
    ex.train("Walker-v0", "hm-d", 0, **kw)
    ex.transfer("Walker-v0", "hm-d", 0, **kw)
    return tmp


def _paths(tmp: Path) -> tuple[Path, Path]:
    return (storage.policy_path(tmp / "results", "smoke", "Walker-v0", "hm-d", 0),
            storage.policy_path(tmp / "results", "smoke", "Walker-v0", "hm-d", 0, finetune=True))


def _rounded_model(ck: dict, method: str, global_dim: int):
    """The run's model with its actor weights rounded to bf16 exactly as the export stores them."""
    model = build(method, global_dim, **ck["config"]["model_overrides"])
    model.load_state_dict(ck["trainer"]["model"])
    with torch.no_grad():
        for p in model.actor.parameters():
            p.copy_(p.to(torch.bfloat16).float())
    model.eval()
    norm = ObsNormalizer(global_dim)
    norm.load_state_dict(ck["trainer"]["obs_norm"])
    return model, norm


def _random_obs(bodies, global_dim, seed=0):
    rng = np.random.default_rng(seed)
    nodes = rng.normal(0.0, 0.2, (len(bodies), 25, 8)) * (np.stack(bodies).reshape(-1, 25, 1) != 0)
    return nodes, rng.normal(0.0, 1.0, (len(bodies), global_dim))


# ----------------------------------------------------------------------------- export


def test_every_finished_run_exports_its_policy(run):
    train_pol, ft_pol = _paths(run)
    assert train_pol == run / "results" / "policies" / "smoke" / "paper" / "Walker-v0" / "hm-d" / "seed0.pt"
    for path, phase, iters, own in ((train_pol, "train", SMOKE.iterations, "train_bodies"),
                                    (ft_pol, "finetune", SMOKE.finetune_iterations, "unseen_bodies")):
        assert 1e5 < path.stat().st_size < 8e6
        d = torch.load(path, weights_only=True)
        assert d["kind"] == "hmlib-policy" and d["format"] == P.FORMAT and d["phase"] == phase
        assert (d["task"], d["method"], d["seed"], d["profile"]) == ("Walker-v0", "hm-d", 0, "smoke")
        assert d["robots"] == "paper" and d["identity"]["robots"] == "paper"   # Walker-v0's default set
        assert d["iteration"] == iters and d["global_dim"] == 2 and d["env_steps"] > 0
        assert d["identity"]["config"] == SMOKE.to_dict() and "bodies" not in d["identity"]
        assert all(v.dtype == torch.bfloat16 for v in d["actor"].values() if v.is_floating_point())
        assert not any(k.startswith("critic") for k in d["actor"]) and "trainer" not in d
        assert d["critic"] and all(v.dtype == torch.bfloat16 for v in d["critic"].values() if v.is_floating_point())
        assert set(d["model_rest"]) == {"log_std"}
        assert d["obs_norm"]["nodes"]["mean"].dtype == torch.float64
        assert d["train_bodies"].shape == (SMOKE.n_train_bodies, 5, 5)
        assert d["unseen_bodies"].shape == (SMOKE.n_unseen_bodies, 5, 5)
        want = ex.robot_bodies("Walker-v0", own.split("_")[0], len(d[own]))
        assert np.array_equal(d[own].numpy(), np.stack(want))
    assert torch.load(ft_pol, weights_only=True)["identity"]["source"] == "latest"


def test_round_trip_gives_the_runs_mean_actions(run):
    """Loaded actor == the run's actor with its weights rounded to bf16 (exactly: the same float32
    weights, the same computation); against the unrounded actor within bf16's rounding."""
    ck = storage.load_checkpoint(storage.checkpoint_path(run / "ck", "smoke", "Walker-v0", "hm-d", 0) / "latest.pt")
    pol = P.load(_paths(run)[0], precision="fp32")
    rounded, norm = _rounded_model(ck, "hm-d", 2)
    bodies = pol.bodies("train")
    nodes, glob = _random_obs(bodies, 2)
    from hmlib.ppo import cell_masks

    n, g = norm.normalize(nodes, glob, cell_masks(bodies))
    want = rounded.mean_action(n, g, rounded.graphs(bodies)).detach().numpy()
    got = pol.act(nodes, glob, bodies)
    assert np.array_equal(got, want.astype(np.float64))
    exact = build("hm-d", 2)
    exact.load_state_dict(ck["trainer"]["model"])
    full = exact.mean_action(n, g, exact.graphs(bodies)).detach().numpy()
    assert np.abs(got - full).max() < 0.02 * max(1.0, np.abs(full).max())
    assert not np.array_equal(got, full)  # the weights really are stored in bf16


@pytest.mark.parametrize("method", METHODS)
def test_every_method_round_trips(tmp_path, method):
    ck, _ = fake_checkpoint("Pusher-v0", method)
    path = fake_policy(tmp_path, "Pusher-v0", method)
    pol = P.load(path, method=method, task="Pusher-v0", global_dim=6, precision="fp32")
    assert pol.method == method and pol.iteration == 3 and pol.env_steps == 123
    rounded, _ = _rounded_model(ck, method, 6)
    bodies = pol.bodies("unseen")
    nodes, glob = _random_obs(bodies, 6, seed=1)
    n, g = pol.obs_norm.normalize(nodes, glob, np.stack(bodies).reshape(-1, 25) != 0)
    want = rounded.mean_action(n, g, rounded.graphs(bodies)).detach().numpy()
    assert np.array_equal(pol.act(nodes, glob, bodies), want.astype(np.float64))
    assert path.stat().st_size < 8e6          # actor and critic in bf16


def test_loading_leaves_the_global_rng_alone(run):
    torch.manual_seed(5)
    a = torch.rand(3)
    torch.manual_seed(5)
    P.load(_paths(run)[0])
    assert torch.equal(torch.rand(3), a)


# ----------------------------------------------------------------------------- refusals


def test_mismatched_newer_and_corrupt_files_are_refused(run, tmp_path):
    path = _paths(run)[0]
    with pytest.raises(ValueError, match="method differs.*'hm-d', 'hm-n' was asked"):
        P.load(path, method="hm-n")
    with pytest.raises(ValueError, match="task differs.*'Walker-v0', 'Pusher-v0'"):
        P.load(path, task="Pusher-v0")
    with pytest.raises(ValueError, match="global_dim differs.*2, 6"):
        P.load(path, global_dim=6)
    d = torch.load(path, weights_only=True)
    newer = tmp_path / "newer.pt"
    torch.save(dict(d, format=P.FORMAT + 1, version="9.9"), newer)
    with pytest.raises(ValueError, match=rf"policy format {P.FORMAT + 1} by hmlib 9\.9, newer"):
        P.load(newer)
    missing = tmp_path / "missing.pt"
    torch.save({k: v for k, v in d.items() if k != "obs_norm"}, missing)
    with pytest.raises(ValueError, match="corrupt policy file: missing field.*obs_norm"):
        P.load(missing)
    wrong = tmp_path / "wrong_weights.pt"
    torch.save(dict(d, method="amorpheus"), wrong)
    with pytest.raises(ValueError, match="do not fit a amorpheus actor"):
        P.load(wrong)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(path.read_bytes()[: 5000])
    with pytest.raises(ValueError, match="cannot be read as a policy file"):
        P.load(cut)
    text = tmp_path / "text.pt"
    text.write_text("not a policy")
    with pytest.raises(ValueError, match="cannot be read as a policy file"):
        P.load(text)
    ckpt = storage.checkpoint_path(run / "ck", "smoke", "Walker-v0", "hm-d", 0) / "latest.pt"
    with pytest.raises(ValueError, match="not an hmlib policy file .a run checkpoint"):
        P.load(ckpt)
    with pytest.raises(ValueError, match="no such policy file"):
        P.load(tmp_path / "nope.pt")


def test_a_policy_file_carries_the_critic_and_gives_the_runs_values(run):
    """The loaded critic == the run's critic with its weights rounded to bf16 as the file stores them."""
    ck = storage.load_checkpoint(storage.checkpoint_path(run / "ck", "smoke", "Walker-v0", "hm-d", 0) / "latest.pt")
    pol = P.load(_paths(run)[0], precision="fp32")
    assert pol.has_critic
    model = build("hm-d", 2)
    model.load_state_dict(ck["trainer"]["model"])
    with torch.no_grad():
        for p in model.critic.parameters():
            p.copy_(p.to(torch.bfloat16).float())
    bodies = pol.bodies("train")
    nodes, glob = (torch.as_tensor(x, dtype=torch.float32) for x in _random_obs(bodies, 2))
    with torch.no_grad():
        want = model.value(nodes, glob, model.graphs(bodies))
        got = pol.model.value(nodes, glob, pol.model.graphs(bodies))
    assert torch.equal(got, want)


def test_a_format_1_file_loads_for_evaluation_but_cannot_start_fine_tuning(run, tmp_path):
    d = torch.load(_paths(run)[0], weights_only=True)
    old = {k: v for k, v in d.items() if k not in ("critic", "model_rest")}
    old["format"] = 1
    path = storage.policy_path(tmp_path / "results", "smoke", "Walker-v0", "hm-d", 0)
    storage.save_checkpoint(path, old)
    pol = P.load(path)
    assert not pol.has_critic and pol.act(*_random_obs(pol.bodies("train"), 2), pol.bodies("train")).shape == (3, 25)
    with pytest.raises(ValueError, match="holds the actor only"):
        ex.transfer("Walker-v0", "hm-d", 0, profile="smoke", results_dir=tmp_path / "results",
                    checkpoint_dir=tmp_path / "ck", threads=1, progress=False)
    assert not ex.policy_fine_tunable(tmp_path / "results", SMOKE, "Walker-v0", "hm-d", 0)
    torch.save({k: v for k, v in d.items() if k != "critic"}, path)       # format 2 without its critic: corrupt
    with pytest.raises(ValueError, match="missing field.*critic"):
        P.load(path)


def _fresh_clone(run: Path, dest: Path) -> Path:
    """A results tree with the run's committed files only (rows and policies, no checkpoints)."""
    import shutil

    shutil.copytree(run / "results", dest / "results")
    shutil.rmtree(dest / "results" / "transfer")
    (storage.policy_path(dest / "results", "smoke", "Walker-v0", "hm-d", 0, finetune=True)).unlink()
    return dest / "results"


def test_fine_tuning_from_the_policy_file_equals_fine_tuning_from_the_checkpoint(run, tmp_path, capsys):
    res = _fresh_clone(run, tmp_path)
    with pytest.raises(ValueError, match="best weights"):          # the file holds the final weights only
        ex.transfer("Walker-v0", "hm-d", 0, profile="smoke", results_dir=res, checkpoint_dir=tmp_path / "ck",
                    threads=1, progress=False, source="best")
    capsys.readouterr()
    out = ex.transfer("Walker-v0", "hm-d", 0, profile="smoke", results_dir=res, checkpoint_dir=tmp_path / "ck",
                      threads=1, progress=False)
    assert "starting from the policy file" in capsys.readouterr().out
    ref = storage.result_path(run / "results", "transfer", "Walker-v0", "hm-d", 0)
    strip = [[{k: v for k, v in r.items() if k not in ("wall_s",)} for r in storage.read_rows(p)] for p in (out, ref)]
    assert strip[0] and strip[0] == strip[1]


def _finetune_rows(path: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in storage.read_rows(path)]


def test_fine_tuning_from_an_earlier_training_iteration(tmp_path, capsys):
    """A training paused at an evaluation (--stop-at) fine-tunes from there, from its checkpoint or
    its policy file alike; the rows, the table and a resumed fine-tuning keep that start."""
    from hmlib import tables as T
    from hmlib.results import read_results

    kw = dict(profile="smoke", threads=1, progress=False)
    res, ck = tmp_path / "results", tmp_path / "ck"
    ex.train("Walker-v0", "hm-d", 0, results_dir=res, checkpoint_dir=ck, stop_at=2, **kw)
    with pytest.raises(ValueError, match="complete training"):                  # the default start: the end
        ex.transfer("Walker-v0", "hm-d", 0, results_dir=res, checkpoint_dir=ck, **kw)
    out = ex.transfer("Walker-v0", "hm-d", 0, results_dir=res, checkpoint_dir=ck, from_iteration=2, **kw)
    rows = _finetune_rows(out)
    assert rows and {r["train_iteration"] for r in rows} == {"2"}
    assert tuple(storage.read_rows(out)[0]) == storage.TRANSFER_COLUMNS
    table = T.transfer_table(read_results(res, "transfer", ["Walker-v0"], ["hm-d"], profile="smoke"))
    assert table["from_train_iteration"].tolist() == [2.0]

    clone = tmp_path / "clone"                                                  # rows and policy files only
    import shutil
    shutil.copytree(res, clone)
    shutil.rmtree(clone / "transfer")
    storage.policy_path(clone, "smoke", "Walker-v0", "hm-d", 0, finetune=True).unlink()
    capsys.readouterr()
    again = ex.transfer("Walker-v0", "hm-d", 0, results_dir=clone, checkpoint_dir=tmp_path / "none",
                        from_iteration=2, **kw)
    assert "starting from the policy file" in capsys.readouterr().out
    assert _finetune_rows(again) == rows

    ex.train("Walker-v0", "hm-d", 0, results_dir=res, checkpoint_dir=ck, resume=True, **kw)  # on to the end
    with pytest.raises(ValueError, match="holds training iteration 4.*not iteration 2"):  # both past 2 now
        ex.transfer("Walker-v0", "hm-d", 0, results_dir=res, checkpoint_dir=ck, from_iteration=2, **kw)
    with pytest.raises(ValueError, match="fine-tuning from training iteration 2, not 4"):
        ex.transfer("Walker-v0", "hm-d", 0, results_dir=res, checkpoint_dir=ck, resume=True, from_iteration=4, **kw)
    capsys.readouterr()                                     # --resume alone goes on with the fine-tuning's start
    ex.transfer("Walker-v0", "hm-d", 0, results_dir=res, checkpoint_dir=ck, resume=True, **kw)
    assert "is complete: nothing to do" in capsys.readouterr().out


def test_a_fine_tuning_from_an_earlier_iteration_resumes_after_its_training_went_on(tmp_path):
    """Paused at fine-tuning iteration 1, its training then finished: --resume needs no start policy
    at iteration 2 any more and ends with the rows of an uninterrupted fine-tuning."""
    kw = dict(profile="smoke", threads=1, progress=False)
    whole, split = tmp_path / "whole", tmp_path / "split"
    for root in (whole, split):
        ex.train("Walker-v0", "hm-d", 0, results_dir=root / "r", checkpoint_dir=root / "c", stop_at=2, **kw)
    ex.transfer("Walker-v0", "hm-d", 0, results_dir=whole / "r", checkpoint_dir=whole / "c", from_iteration=2, **kw)
    ex.transfer("Walker-v0", "hm-d", 0, results_dir=split / "r", checkpoint_dir=split / "c", from_iteration=2,
                stop_at=1, **kw)
    ex.train("Walker-v0", "hm-d", 0, results_dir=split / "r", checkpoint_dir=split / "c", resume=True, **kw)
    out = ex.transfer("Walker-v0", "hm-d", 0, results_dir=split / "r", checkpoint_dir=split / "c", resume=True, **kw)
    ref = storage.result_path(whole / "r", "transfer", "Walker-v0", "hm-d", 0)
    assert _finetune_rows(out) == _finetune_rows(ref) and {r["train_iteration"] for r in _finetune_rows(out)} == {"2"}


@pytest.mark.parametrize("n, source, problem", [(3, "latest", "not an evaluation iteration"),
                                                (5, "latest", "in 1..4"), (0, "latest", "in 1..4"),
                                                (2, "best", "finished training only")])
def test_a_bad_fine_tuning_start_is_refused_before_anything_runs(tmp_path, n, source, problem):
    with pytest.raises(ValueError, match=problem):
        ex.transfer("Walker-v0", "hm-d", 0, profile="smoke", results_dir=tmp_path / "r", checkpoint_dir=tmp_path / "c",
                    threads=1, progress=False, from_iteration=n, source=source)
    assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()


def test_the_sweep_of_a_fresh_clone_never_retrains_a_finished_run_to_fine_tune_it(run, tmp_path):
    from hmlib import grid

    res = _fresh_clone(run, tmp_path)
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train", "transfer"], res, tmp_path / "no_ck")
    assert plan.run == ["transfer"] and plan.skipped == ["train"]
    d = torch.load(storage.policy_path(res, "smoke", "Walker-v0", "hm-d", 0), weights_only=True)
    old = {k: v for k, v in d.items() if k not in ("critic", "model_rest")}
    storage.save_checkpoint(storage.policy_path(res, "smoke", "Walker-v0", "hm-d", 0), dict(old, format=1))
    plan = grid.plan_chain("Walker-v0", "hm-d", 0, SMOKE, ["train", "transfer"], res, tmp_path / "no_ck")
    assert plan.run == ["train", "transfer"] and "checkpoint is needed" in plan.reason["train"]


def test_evaluate_refuses_another_task(run):
    with pytest.raises(ValueError, match="trained on Walker-v0, not UpStepper-v0"):
        P.evaluate(P.load(_paths(run)[0]), "UpStepper-v0", "train")


# ----------------------------------------------------------------------------- evaluate


def test_evaluate_is_the_runs_evaluation(run):
    """Deterministic: the project's Evaluator on the bf16-rounded run model, number for number."""
    ck = storage.load_checkpoint(storage.checkpoint_path(run / "ck", "smoke", "Walker-v0", "hm-d", 0) / "latest.pt")
    pol = P.load(_paths(run)[0], precision="fp32")
    df = P.evaluate(pol, "Walker-v0", "train", max_steps=SMOKE.eval_max_steps)
    assert list(df.columns[:6]) == ["body", "grid", "return", "return_std", "episode_length", "episodes"]
    rounded, norm = _rounded_model(ck, "hm-d", 2)
    ev = ex.run_evaluator("Walker-v0", pol.bodies("train"), SMOKE, 1, "cpu")
    want = ev.evaluate(rounded, norm).mean(axis=1)
    ev.env.close()
    assert np.array_equal(df["return"].to_numpy(), want)
    assert (df["episode_length"] == SMOKE.eval_max_steps).all()
    assert df["grid"][0] == " ".join("".join(map(str, r)) for r in pol.bodies("train")[0])
    # the CSV of the run holds the unrounded model's numbers: close, not equal
    rows = pd.read_csv(run / "results" / "train" / "Walker-v0" / "hm-d" / "seed0.csv")
    last = rows[rows.iteration == SMOKE.iterations].sort_values("body")["eval_return"].to_numpy()
    assert np.allclose(df["return"].to_numpy(), last, atol=2e-3)


def test_stochastic_evaluation_is_seeded(run):
    pol = P.load(_paths(run)[0])
    kw = dict(bodies="train", episodes=2, max_steps=15)
    a = P.evaluate(pol, stochastic=True, seed=3, **kw)
    b = P.evaluate(pol, stochastic=True, seed=3, **kw)
    c = P.evaluate(pol, stochastic=True, seed=4, **kw)
    d = P.evaluate(pol, stochastic=False, **kw)
    assert np.array_equal(a["return"], b["return"])
    assert not np.array_equal(a["return"], c["return"]) and not np.array_equal(a["return"], d["return"])
    # sampled episodes differ; mean-action copies of a body agree up to float noise of the batched
    # forward pass (6e-12 seen on the paper robots, Walker-v0's default set)
    assert (a["return_std"] > 1e-6).all() and (d["return_std"] < 1e-9).all()


def test_bodies_as_int_lists_strings_and_robot_set(run, tmp_path):
    pol = P.load(_paths(run)[1])
    bodies = pol.bodies("unseen")
    as_ints = tmp_path / "ints.json"
    as_ints.write_text(json.dumps([b.tolist() for b in bodies]))
    as_str = tmp_path / "strings.json"
    as_str.write_text(json.dumps([["".join(map(str, r)) for r in b] for b in bodies]))
    a, b = P.read_bodies(as_ints), P.read_bodies(as_str)
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and len(a) == SMOKE.n_unseen_bodies
    ra = P.evaluate(pol, "Walker-v0", a, max_steps=10)
    assert np.array_equal(ra["return"], P.evaluate(pol, "Walker-v0", "unseen", max_steps=10)["return"])
    rs = P.read_bodies(ROBOTS / "paper" / "Walker-v0.json", "unseen")  # the run used Walker-v0's default set
    assert len(rs) == 10 and np.array_equal(rs[0], bodies[0])
    assert len(P.read_bodies(ROBOTS / "Walker-v0.json")) == 25


@pytest.mark.parametrize("entry, problem", [
    ([[3, 3, 0, 0, 0]] * 4, "must be 5x5"),
    (["33000", "00000", "00000", "00000", "00033"], "disconnected"),
    (["33000", "3300", "00000", "00000", "00000"], "5 rows of 5 digits"),
    ([[1, 1, 0, 0, 0]] + [[0] * 5] * 4, "no actuator"),
    ([[7, 3, 0, 0, 0]] + [[0] * 5] * 4, "unknown voxel type"),
    ("33333", "5 lists of 5 ints or 5 strings"),
])
def test_bad_body_is_named_before_any_simulation(run, tmp_path, monkeypatch, capsys, entry, problem):
    good = ["33333", "33333", "33033", "33033", "33033"]
    f = tmp_path / "bodies.json"
    f.write_text(json.dumps([good, entry]))
    monkeypatch.setattr(P, "make_evaluator", lambda *a, **k: pytest.fail("simulated before checking"))
    with pytest.raises(ValueError, match=f"body 1: .*{problem}"):
        P.read_bodies(f)
    rc = main(["evaluate", "--policy", str(_paths(run)[0]), "--bodies", str(f), "--csv", str(tmp_path / "o.csv")])
    assert rc == 2 and "body 1:" in capsys.readouterr().err and not (tmp_path / "o.csv").exists()
    bad = np.zeros((5, 5), dtype=int)
    bad[0, 0] = 3
    bad[4, 4] = 3
    with pytest.raises(ValueError, match="body 1: body is disconnected"):
        P.evaluate(P.load(_paths(run)[0]), None, [P.parse_bodies([good])[0], bad])


def test_catcher_evaluation_uses_the_fixed_offsets_per_episode(tmp_path):
    path = fake_policy(tmp_path, "Catcher-v0", "hm-d")
    pol = P.load(path, precision="fp32")
    ck, _ = fake_checkpoint("Catcher-v0", "hm-d")
    df = P.evaluate(pol, "Catcher-v0", "train", episodes=2, max_steps=8)
    prof = dataclasses.replace(SMOKE, catcher_eval_episodes=2, eval_max_steps=8)
    ev = ex.run_evaluator("Catcher-v0", pol.bodies("train"), prof, 1, "cpu")
    off = ev.reset_options["catcher_offsets"]
    rounded, norm = _rounded_model(ck, "hm-d", 7)
    want = ev.evaluate(rounded, norm)
    ev.env.close()
    assert np.array_equal(df["return"].to_numpy(), want.mean(axis=1))
    assert not np.array_equal(off[0], off[1])  # episode 0 and 1 of a body: different packages


def test_a_policy_trained_with_the_papers_empty_inputs_is_evaluated_with_them(tmp_path):
    """empty_inputs="paper": the file's statistics say so, act() needs the COM, and evaluate()
    gives empty cells minus the COM as the run's evaluation does (MetaMorph unmasked: they matter)."""
    from hmlib.ppo import cell_masks

    profile = "smoke+empty_inputs=paper+model.mask_empty=False"
    ck, _ = fake_checkpoint("Walker-v0", "metamorph", profile=profile)
    prof = get_profile(profile)
    train = ex.robot_bodies("Walker-v0", "train", prof.n_train_bodies)
    unseen = ex.robot_bodies("Walker-v0", "unseen", prof.n_unseen_bodies)
    rng = np.random.default_rng(0)
    norm = ObsNormalizer(2, empty_inputs="paper")
    mask = cell_masks(train)[rng.integers(0, len(train), 40)]
    norm.update(rng.normal(0.0, 0.1, (40, 25, 8)) * mask[..., None], rng.normal(size=(40, 2)), mask,
                com=rng.uniform(0.5, 3.0, (40, 2)))
    ck["trainer"]["obs_norm"] = norm.state_dict()
    path = storage.policy_path(tmp_path, profile, "Walker-v0", "metamorph", 0)
    storage.save_checkpoint(path, P.from_checkpoint(ck, train, unseen))
    pol = P.load(path, precision="fp32")
    assert pol.obs_norm.empty_inputs == "paper" and pol.identity["config"]["ppo"]["empty_inputs"] == "paper"
    assert not cell_masks(train).all()                                   # the bodies have empty cells
    nodes, glob = _random_obs(train, 2)
    com = rng.uniform(0.5, 3.0, (len(train), 2))
    with pytest.raises(ValueError, match="needs the robots' COM"):
        pol.act(nodes, glob, train)
    rounded, paper = _rounded_model(ck, "metamorph", 2)
    assert paper.empty_inputs == "paper"
    n, g = paper.normalize(nodes, glob, cell_masks(train), com=com)
    want = rounded.mean_action(n, g, rounded.graphs(train)).detach().numpy()
    assert np.array_equal(pol.act(nodes, glob, train, com=com), want.astype(np.float64))
    df = P.evaluate(pol, "Walker-v0", "train", max_steps=5)
    ev = ex.run_evaluator("Walker-v0", train, dataclasses.replace(prof, eval_max_steps=5), 1, "cpu")
    zero = ObsNormalizer(2)
    zero.load_state_dict({**norm.state_dict(), "empty_inputs": "zero"})  # the same statistics, empty cells 0
    try:
        assert np.array_equal(df["return"].to_numpy(), ev.evaluate(rounded, paper).mean(axis=1))
        assert not np.array_equal(df["return"].to_numpy(), ev.evaluate(rounded, zero).mean(axis=1))
    finally:
        ev.env.close()


@pytest.mark.parametrize("task", ["UpStepper-v0", "Pusher-v0", "Carrier-v0"])
def test_evaluate_runs_on_every_task(tmp_path, task):
    pol = P.load(fake_policy(tmp_path, task, "amorpheus"))
    df = P.evaluate(pol, task, "unseen", max_steps=3)
    assert len(df) == SMOKE.n_unseen_bodies and np.isfinite(df["return"]).all()
    assert (df["episode_length"] <= 3).all()


def test_cli_export_and_evaluate(run, tmp_path, capsys):
    res = tmp_path / "results"
    rc = main(["export", "--task", "Walker-v0", "--method", "hm-d", "--profile", "smoke", "--source", "best",
               "--results-dir", str(res), "--checkpoint-dir", str(run / "ck")])
    assert rc == 0
    path = storage.policy_path(res, "smoke", "Walker-v0", "hm-d", 0)
    assert torch.load(path, weights_only=True)["exported_from"] == "best"
    rc = main(["export", "--task", "Walker-v0", "--method", "hm-n", "--profile", "smoke",
               "--results-dir", str(res), "--checkpoint-dir", str(run / "ck")])
    assert rc == 2 and "no checkpoint" in capsys.readouterr().err
    out_csv = tmp_path / "eval.csv"
    rc = main(["evaluate", "--task", "Walker-v0", "--method", "hm-d", "--profile", "smoke", "--results-dir",
               str(res), "--split", "unseen", "--max-steps", "10", "--csv", str(out_csv), "--stochastic",
               "--episodes", "2", "--gif", str(tmp_path / "gifs")])
    out = capsys.readouterr().out
    assert rc == 0 and "mean return" in out and "sampled actions" in out
    df = pd.read_csv(out_csv, dtype={"grid": str})
    assert len(df) == SMOKE.n_unseen_bodies and set(df["episodes"]) == {2} and df["stochastic"].all()
    assert sorted(p.name for p in (tmp_path / "gifs").iterdir()) == ["body0.gif", "body1.gif"]
    rc = main(["evaluate", "--task", "Walker-v0", "--method", "hm-d", "--profile", "smoke",
               "--results-dir", str(tmp_path / "none")])
    assert rc == 2 and "no such policy file" in capsys.readouterr().err


# ----------------------------------------------------------------------------- gallery


def test_gallery_gif_from_the_smoke_policies(run, tmp_path, monkeypatch, capsys):
    from PIL import Image

    import hmlib.params

    monkeypatch.setattr(hmlib.params, "PROJECT_ROOT", tmp_path.resolve())   # tmp_path as the checkout
    gifs = G.make_gallery(run / "results", tmp_path / "fig", "smoke", max_steps=40)
    printed = capsys.readouterr().out
    assert "gallery: fig/gallery/Walker-v0_hm-d_seed0_smoke_paper.gif" in printed   # no machine path in a notebook
    names = [g.name for g in gifs]
    assert names == ["Walker-v0_hm-d_seed0-finetune_smoke_paper.gif", "Walker-v0_hm-d_seed0_smoke_paper.gif"]
    for g in gifs:
        assert g.parent == tmp_path / "fig" / "gallery"
        assert 1000 < g.stat().st_size < G.MAX_GIF_BYTES
        with Image.open(g) as im:
            assert im.n_frames == 9  # steps 0..40, every 5th
            assert im.size[0] > 3 * im.size[1]  # four panels side by side
    mtime = gifs[0].stat().st_mtime_ns
    assert G.make_gallery(run / "results", tmp_path / "fig", "smoke", finetune=True) == gifs[:1]
    assert gifs[0].stat().st_mtime_ns == mtime  # newer than its policy: kept
    page = G.html(gifs[:1])
    assert page.count("data:image/gif;base64,") == 1
    page = G.html(gifs, budget=gifs[0].stat().st_size)       # the second GIF passes the budget: named only
    assert page.count("data:image/gif;base64,") == 1 and f"<code>{gifs[1].stem}</code>: not embedded" in page


def test_gallery_frames_name_the_run_in_11px_text_at_one_zoom(run, tmp_path):
    from PIL import Image

    from hmlib.sim import render

    pol = P.load(_paths(run)[0])
    (gif,) = G.gallery_gif(pol, tmp_path / "g.gif", max_steps=20, mp4=False)
    panel_h = int(round(G.PANEL_SIZE[1] * G.PANEL_DPI))
    with Image.open(gif) as im:
        assert im.size[1] == 24 + panel_h                                   # header strip above the panels
        first = np.asarray(im.convert("RGB"))[:24]
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB"))[:24]
    assert not np.array_equal(first, last)                                  # the header counts the steps
    assert G.TEXT_PT * G.PANEL_DPI / 72 >= 11                              # text at least 11 px high
    strips = render.text_strip(["a", "b", "a"], 100, height=24)
    assert strips[0].shape == (24, 100, 3) and np.array_equal(strips[0], strips[2])
    assert not np.array_equal(strips[0], strips[1])
    r = P.rollout(pol, None, pol.bodies("train")[:1], max_steps=10, record=True)
    w, h = render.rollout_extent("Walker-v0", pol.bodies("train")[0], r.robot_pos[0], r.package_pos[0])
    assert 0 < w and 0 < h


def test_full_episode_gif_stays_small(run, tmp_path):
    """A whole 500-step Walker episode (the gallery's default) stays under the size limit."""
    pol = P.load(_paths(run)[0])
    (gif,) = G.gallery_gif(pol, tmp_path / "g.gif", mp4=False)
    assert gif.stat().st_size < G.MAX_GIF_BYTES


# ----------------------------------------------------------------------------- robot sets, profiles with overrides


def test_stochastic_evaluate_is_the_runs_stochastic_evaluation(run):
    """One stochastic evaluation: evaluate(stochastic, seed=the run's seed of that iteration) gives the
    numbers Evaluator.evaluate(stochastic=True, iteration=it) gives the runs' eval_return_stochastic."""
    ck = storage.load_checkpoint(storage.checkpoint_path(run / "ck", "smoke", "Walker-v0", "hm-d", 0) / "latest.pt")
    pol = P.load(_paths(run)[0], precision="fp32")
    rounded, norm = _rounded_model(ck, "hm-d", 2)
    ev = ex.run_evaluator("Walker-v0", pol.bodies("train"), SMOKE, 1, "cpu")
    want = ev.evaluate(rounded, norm, stochastic=True, iteration=SMOKE.iterations).mean(axis=1)
    ev.env.close()
    df = P.evaluate(pol, "Walker-v0", "train", stochastic=True, seed=ev.stochastic_seed(SMOKE.iterations),
                    max_steps=SMOKE.eval_max_steps)
    assert np.array_equal(df["return"].to_numpy(), want)
    rows = pd.read_csv(run / "results" / "train" / "Walker-v0" / "hm-d" / "seed0.csv")
    last = rows[rows.iteration == SMOKE.iterations].sort_values("body")["eval_return_stochastic"].to_numpy()
    assert np.allclose(df["return"].to_numpy(), last, atol=2e-3)


def test_policy_path_has_a_robots_level(tmp_path):
    assert storage.policy_path(tmp_path, "quick", "Walker-v0", "hm-d", 1, True, robots="hmlib") == \
        tmp_path / "policies" / "quick" / "hmlib" / "Walker-v0" / "hm-d" / "seed1-finetune.pt"
    # default: the task's default set, resolved like the runs (paper where the task has it)
    assert storage.policy_path(tmp_path, "cpu", "Walker-v0", "hm-d", 0).parent.parent.parent.name == "paper"
    assert storage.policy_path(tmp_path, "cpu", "Catcher-v0", "hm-d", 0).parent.parent.parent.name == "hmlib"
    with pytest.raises(ValueError, match="no paper robot set"):
        storage.policy_path(tmp_path, "cpu", "Catcher-v0", "hm-d", 0, robots="paper")


def test_gallery_and_notebook_gallery_keep_to_one_robot_set(tmp_path):
    from hmlib.params import check_params

    res = tmp_path / "results"
    fake_policy(res, "Walker-v0", "hm-d", robots="paper")
    hm = fake_policy(res, "Walker-v0", "hm-d", robots="hmlib")
    assert P.load(hm).robots == "hmlib" and P.load(hm).identity["robots"] == "hmlib"
    assert [f[-1] for f in G.find_policies(res, "smoke", robots="hmlib")] == [hm]
    assert len(G.find_policies(res, "smoke")) == 1                    # default: Walker-v0's paper set
    gifs = G.make_gallery(res, tmp_path / "fig", "smoke", robots="hmlib", max_steps=5, quiet=True)
    assert [g.name for g in gifs] == ["Walker-v0_hm-d_seed0_smoke_hmlib.gif"]
    params = check_params("smoke", ["Walker-v0"], ["hm-d"], None, res, tmp_path / "fig2", robots="hmlib")
    assert [g.name for g in G.for_notebook(params, finetune=False, max_steps=5)] == [gifs[0].name]


@pytest.fixture(scope="module")
def body_run(tmp_path_factory):
    """A smoke train + transfer run with per-body statistics on the generated robots."""
    tmp = tmp_path_factory.mktemp("body_run")
    kw = dict(profile="smoke", results_dir=tmp / "results", checkpoint_dir=tmp / "ck", threads=1, progress=False,
              robots="hmlib", overrides=["node_stats=body"])
    ex.train("Walker-v0", "hm-d", 0, **kw)
    ex.transfer("Walker-v0", "hm-d", 0, **kw)
    return tmp


def test_override_profile_and_robots_export_evaluate_and_gallery(body_run, tmp_path, capsys):
    name = "smoke+node_stats=body"
    train_p = storage.policy_path(body_run / "results", name, "Walker-v0", "hm-d", 0, robots="hmlib")
    ft_p = storage.policy_path(body_run / "results", name, "Walker-v0", "hm-d", 0, True, robots="hmlib")
    assert train_p == body_run / "results" / "policies" / name / "hmlib" / "Walker-v0" / "hm-d" / "seed0.pt"
    pol, ft = P.load(train_p, precision="fp32"), P.load(ft_p, precision="fp32")
    assert (pol.profile, pol.robots, ft.robots) == (name, "hmlib", "hmlib")
    assert pol.obs_norm.node_stats == "body" and pol.obs_norm.n_bodies == SMOKE.n_train_bodies
    assert ft.obs_norm.n_bodies == SMOKE.n_unseen_bodies
    # own bodies: the run's statistics, the run's numbers (bf16 weights: close)
    ck = storage.load_checkpoint(storage.checkpoint_path(body_run / "ck", name, "Walker-v0", "hm-d", 0, "hmlib") / "latest.pt")
    rounded, norm = _rounded_model(ck, "hm-d", 2)
    ev = ex.run_evaluator("Walker-v0", pol.bodies("train"), SMOKE, 1, "cpu")
    want = ev.evaluate(rounded, norm).mean(axis=1)
    ev.env.close()
    df = P.evaluate(pol, "Walker-v0", "train", max_steps=SMOKE.eval_max_steps)
    assert np.array_equal(df["return"].to_numpy(), want) and set(df["robots"]) == {"hmlib"}
    # other bodies: statistics gathered from the frozen policy, repeatable; act() refuses them
    a = P.evaluate(pol, "Walker-v0", "unseen", max_steps=10)
    assert np.array_equal(a["return"], P.evaluate(pol, "Walker-v0", "unseen", max_steps=10)["return"])
    assert np.isfinite(P.evaluate(ft, "Walker-v0", "train", max_steps=5)["return"]).all()
    nodes, glob = _random_obs(pol.bodies("unseen")[:1], 2)
    with pytest.raises(ValueError, match="node_stats=body"):
        pol.act(nodes, glob, pol.bodies("unseen")[:1])
    assert pol.act(*_random_obs(pol.bodies("train")[:2], 2), pol.bodies("train")[:2]).shape == (2, 25)
    # the commands with the override profile and the robot set
    res = tmp_path / "results"
    assert main(["export", "--task", "Walker-v0", "--method", "hm-d", "--profile", "smoke", "--set",
                 "node_stats=body", "--robots", "hmlib", "--results-dir", str(res), "--checkpoint-dir",
                 str(body_run / "ck")]) == 0
    assert storage.policy_path(res, name, "Walker-v0", "hm-d", 0, robots="hmlib").is_file()
    assert main(["evaluate", "--task", "Walker-v0", "--method", "hm-d", "--profile", name, "--robots", "hmlib",
                 "--results-dir", str(res), "--max-steps", "5"]) == 0
    assert "hmlib robots" in capsys.readouterr().out
    assert main(["evaluate", "--task", "Walker-v0", "--method", "hm-d", "--profile", name,
                 "--results-dir", str(res), "--max-steps", "5"]) == 2   # default set (paper): not exported
    assert "no such policy file" in capsys.readouterr().err
    assert main(["gallery", "--profile", name, "--robots", "hmlib", "--results-dir", str(res), "--figures-dir",
                 str(tmp_path / "fig"), "--max-steps", "5", "--finetune", "no"]) == 0
    assert [p.name for p in (tmp_path / "fig" / "gallery").glob("*.gif")] == \
        [f"Walker-v0_hm-d_seed0_{name}_hmlib.gif"]


def test_gallery_stamp_keeps_a_gif_of_the_same_policy_whatever_its_date(run, tmp_path, monkeypatch):
    """A fresh clone writes files in any order: a GIF older than its policy file is kept when its
    recorded sha256 is the file's, remade when the file's bytes changed, and stamping leaves the frames alone."""
    import os
    import shutil

    import numpy as np
    from PIL import Image

    res = tmp_path / "results"
    shutil.copytree(run / "results" / "policies", res / "policies")
    (gif,) = G.make_gallery(res, tmp_path / "fig", "smoke", finetune=False, max_steps=10, quiet=True)
    (src,) = [f[-1] for f in G.find_policies(res, "smoke", finetune=False)]
    assert G.gif_policy_digest(gif) == G.file_sha256(src)

    def frames_of(path):
        with Image.open(path) as im:
            out = []
            for k in range(im.n_frames):
                im.seek(k)
                out.append(np.asarray(im.convert("RGB")))
            return out

    frames = frames_of(gif)
    G.stamp_gif(gif, "0" * 64)                                  # a restamp replaces the record
    assert G.gif_policy_digest(gif) == "0" * 64 and gif.read_bytes().count(G.STAMP_PREFIX) == 1
    again = frames_of(gif)
    assert len(again) == len(frames) and all(np.array_equal(a, b) for a, b in zip(frames, again))
    G.stamp_gif(gif, G.file_sha256(src))

    def no_render(*a, **k):
        raise AssertionError("the GIF was rendered again")

    later = gif.stat().st_mtime + 100
    os.utime(src, (later, later))                               # the policy looks newer than its GIF
    monkeypatch.setattr(G, "gallery_gif", no_render)
    assert G.make_gallery(res, tmp_path / "fig", "smoke", finetune=False, quiet=True) == [gif]
    with open(src, "ab") as f:                                  # other bytes: another policy
        f.write(b"\0")
    assert not G.gif_is_current(gif, src)
    with pytest.raises(AssertionError, match="rendered again"):
        G.make_gallery(res, tmp_path / "fig", "smoke", finetune=False, quiet=True)


def test_gallery_without_stamp_falls_back_to_dates(tmp_path):
    """A GIF from before the stamp counts as current when newer than its policy; non-GIFs are refused."""
    import os

    from PIL import Image

    gif, src = tmp_path / "a.gif", tmp_path / "p.pt"
    Image.new("P", (4, 4)).save(gif)
    src.write_bytes(b"policy")
    assert G.gif_policy_digest(gif) is None
    os.utime(src, (1, 1))
    assert G.gif_is_current(gif, src)
    os.utime(src, (gif.stat().st_mtime + 10,) * 2)
    assert not G.gif_is_current(gif, src)
    with pytest.raises(ValueError, match="p.pt is not a GIF file"):
        G.gif_policy_digest(src)
    gif.write_bytes(b"")                                       # a damaged GIF is made again
    assert not G.gif_is_current(gif, src)
