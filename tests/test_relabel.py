"""hmlib.relabel: a profile renamed in rows, diagnostics, checkpoints and policies, only when true."""
from __future__ import annotations

import csv
import dataclasses

import pytest

from hmlib import storage
from hmlib import config as C, experiments as ex
from hmlib import relabel as RL
from hmlib.cli import main


def _profiles(path):
    with open(path, newline="") as f:
        return [r["profile"] for r in csv.DictReader(f)]


@pytest.fixture()
def smoke_train(tmp_path):
    kw = dict(profile="smoke", results_dir=tmp_path / "results", checkpoint_dir=tmp_path / "ck", threads=1,
              progress=False)
    csv_path = ex.train("Walker-v0", "hm-d", 0, **kw)
    return tmp_path, kw, csv_path


def test_relabel_after_a_default_changes(smoke_train, monkeypatch, capsys):
    tmp, kw, csv_path = smoke_train
    stats = storage.stats_path(tmp / "results", "train", "Walker-v0", "hm-d", 0)
    n_rows = len(_profiles(csv_path))
    # the code changes smoke's observation statistics: the run's rows now mean smoke+node_stats=kind
    changed = dataclasses.replace(C.SMOKE, ppo=dataclasses.replace(C.SMOKE.ppo, node_stats="body"))
    monkeypatch.setitem(C.PROFILES, "smoke", changed)
    args = ["relabel", "--from", "smoke", "--to", "smoke+node_stats=kind", "--results-dir", str(tmp / "results"),
            "--checkpoint-dir", str(tmp / "ck")]
    assert main([*args, "--dry-run"]) == 0 and set(_profiles(csv_path)) == {"smoke"}   # dry run: nothing moves
    assert main(args) == 0
    assert set(_profiles(csv_path)) == {"smoke+node_stats=kind"} and len(_profiles(csv_path)) == n_rows
    assert set(_profiles(stats)) == {"smoke+node_stats=kind"}
    assert not (tmp / "ck" / "smoke").exists()
    new_ck = storage.checkpoint_path(tmp / "ck", "smoke+node_stats=kind", "Walker-v0", "hm-d", 0)
    state = storage.load_checkpoint(new_ck / "latest.pt")
    assert state["profile"] == state["config"]["name"] == "smoke+node_stats=kind"
    pol = tmp / "results" / "policies" / "smoke+node_stats=kind" / "paper" / "Walker-v0" / "hm-d" / "seed0.pt"
    assert pol.is_file() and not (tmp / "results" / "policies" / "smoke").exists()
    from hmlib.policies import load

    assert load(pol).profile == "smoke+node_stats=kind"
    # the relabelled run is the run of its new name: resuming it finds it complete
    kw = {**kw, "profile": "smoke+node_stats=kind"}
    capsys.readouterr()
    ex.train("Walker-v0", "hm-d", 0, resume=True, **kw)
    assert "is complete: nothing to do" in capsys.readouterr().out


def test_relabel_refuses_a_false_or_clashing_name(smoke_train, capsys):
    tmp, kw, csv_path = smoke_train
    dirs = ["--results-dir", str(tmp / "results"), "--checkpoint-dir", str(tmp / "ck")]
    assert main(["relabel", "--from", "smoke", "--to", "smoke+lr=0.001", *dirs]) == 2   # another lr: false
    assert "would be false" in capsys.readouterr().out and set(_profiles(csv_path)) == {"smoke"}
    assert main(["relabel", "--from", "smoke", "--to", "smoke+lr=1e-3", *dirs]) == 2
    assert "not a canonical profile name" in capsys.readouterr().out
    ex.train("Walker-v0", "hm-d", 0, **{**kw, "profile": "smoke+lr=0.001"})
    assert main(["relabel", "--from", "smoke", "--to", "smoke+lr=0.001", *dirs]) == 2
    assert "already holds rows" in capsys.readouterr().out


def test_rows_without_checkpoints_need_trust(tmp_path, smoke_train, monkeypatch, capsys):
    tmp, _, csv_path = smoke_train
    dirs = ["--results-dir", str(tmp / "results"), "--checkpoint-dir", str(tmp / "none")]
    changed = dataclasses.replace(C.SMOKE, ppo=dataclasses.replace(C.SMOKE.ppo, node_stats="body"))
    monkeypatch.setitem(C.PROFILES, "smoke", changed)
    assert main(["relabel", "--from", "smoke", "--to", "smoke+node_stats=kind", *dirs]) == 2
    assert "--trust-rows" in capsys.readouterr().out
    assert main(["relabel", "--from", "smoke", "--to", "smoke+node_stats=kind", "--trust-rows", *dirs]) == 0
    assert set(_profiles(csv_path)) == {"smoke+node_stats=kind"}
    assert RL.plan("nope", "smoke", tmp / "results", tmp / "none").problems  # nothing carries it


def test_relabel_one_methods_runs_after_its_model_default_changes(smoke_train, monkeypatch, capsys):
    tmp, kw, hm_csv = smoke_train
    mm_csv = ex.train("Walker-v0", "metamorph", 0, **kw)
    # the code gives smoke's MetaMorph another position-embedding init; HM-D's runs keep their meaning
    changed = dataclasses.replace(C.SMOKE, method_model_defaults={"metamorph": {"pos_std": 1.0}})
    monkeypatch.setitem(C.PROFILES, "smoke", changed)
    with pytest.raises(ValueError, match=r"does not belong to this run.*model_overrides.pos_std"):
        ex.train("Walker-v0", "metamorph", 0, resume=True, **kw)
    capsys.readouterr()
    ex.train("Walker-v0", "hm-d", 0, resume=True, **kw)
    assert "is complete: nothing to do" in capsys.readouterr().out
    dirs = ["--results-dir", str(tmp / "results"), "--checkpoint-dir", str(tmp / "ck")]
    old = "smoke+model.pos_std=0.02"
    assert main(["relabel", "--from", "smoke", "--to", "smoke+model.pos_std=1.0", "--methods", "metamorph",
                 *dirs]) == 2
    assert "would be false" in capsys.readouterr().out
    assert main(["relabel", "--from", "smoke", "--to", old, "--methods", "hm-x", *dirs]) == 2
    assert "unknown method(s) ['hm-x']" in capsys.readouterr().out
    assert main(["relabel", "--from", "smoke", "--to", old, "--methods", "metamorph", *dirs]) == 0
    assert set(_profiles(mm_csv)) == {old} and set(_profiles(hm_csv)) == {"smoke"}
    ck = tmp / "ck"
    assert (storage.checkpoint_path(ck, old, "Walker-v0", "metamorph", 0) / "latest.pt").is_file()
    assert (storage.checkpoint_path(ck, "smoke", "Walker-v0", "hm-d", 0) / "latest.pt").is_file()
    assert not storage.checkpoint_path(ck, "smoke", "Walker-v0", "metamorph", 0).exists()
    pols = tmp / "results" / "policies"
    assert (pols / old / "paper" / "Walker-v0" / "metamorph" / "seed0.pt").is_file()
    assert (pols / "smoke" / "paper" / "Walker-v0" / "hm-d" / "seed0.pt").is_file()
    assert not (pols / "smoke" / "paper" / "Walker-v0" / "metamorph").exists()
    capsys.readouterr()
    ex.train("Walker-v0", "metamorph", 0, resume=True, **{**kw, "profile": old})
    assert "is complete: nothing to do" in capsys.readouterr().out
    # the same relabel again: nothing of metamorph carries smoke any more
    assert main(["relabel", "--from", "smoke", "--to", old, "--methods", "metamorph", *dirs]) == 2


def test_every_method_with_rows_needs_its_own_checkpoint_or_trust(smoke_train, monkeypatch, capsys):
    tmp, kw, _ = smoke_train
    other = ex.train("Walker-v0", "amorpheus", 0, **{**kw, "checkpoint_dir": tmp / "elsewhere"})
    changed = dataclasses.replace(C.SMOKE, ppo=dataclasses.replace(C.SMOKE.ppo, node_stats="body"))
    monkeypatch.setitem(C.PROFILES, "smoke", changed)
    args = ["relabel", "--from", "smoke", "--to", "smoke+node_stats=kind", "--results-dir", str(tmp / "results"),
            "--checkpoint-dir", str(tmp / "ck")]
    assert main(args) == 2   # hm-d's checkpoint cannot vouch for amorpheus's rows
    assert "no checkpoint of 'smoke' for amorpheus under" in capsys.readouterr().out
    assert set(_profiles(other)) == {"smoke"}
    assert main([*args, "--methods", "hm-d"]) == 0 and set(_profiles(other)) == {"smoke"}
