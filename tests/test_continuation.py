"""A training continued from its committed policy file where its checkpoints are gone (`train
--from-policy`): the rows it keeps, the rows it marks, repeatability, resume, and refusals."""
import csv
import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch

from hmlib import experiments as ex, policies as P, storage
from hmlib.results import read_results, read_stats

TASK, METHOD = "Walker-v0", "amorpheus"
KW = dict(profile="smoke", threads=1, progress=False, iterations=6)


def _dirs(root: Path) -> dict:
    return dict(results_dir=root / "results", checkpoint_dir=root / "ck")


def _ck(root: Path) -> Path:
    return root / "ck" / "smoke" / "paper" / TASK / METHOD / "seed0"


def _rows(root: Path, kind: str = "train") -> list[dict]:
    with open(storage.result_path(root / "results", kind, TASK, METHOD, 0), newline="") as f:
        return list(csv.DictReader(f))


def _stats(root: Path) -> list[dict]:
    with open(storage.stats_path(root / "results", "train", TASK, METHOD, 0), newline="") as f:
        return list(csv.DictReader(f))


def _without_seconds(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "rollout_s", "update_s")} for r in rows]


@pytest.fixture(scope="module")
def paused(tmp_path_factory) -> Path:
    """A smoke run paused at its evaluation 2 of 6 (policy exported there), checkpoints deleted:
    what a fresh clone of a part-trained run holds."""
    root = tmp_path_factory.mktemp("paused")
    ex.train(TASK, METHOD, 0, stop_at=2, **_dirs(root), **KW)
    shutil.rmtree(root / "ck")
    return root


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_continuing_keeps_the_rows_to_the_policy_file_and_marks_those_after(paused, tmp_path):
    root = _copy(paused, tmp_path / "a")
    before = _rows(root)
    ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(root), **KW)
    rows = _rows(root)
    assert _without_seconds(r for r in rows if int(r["iteration"]) <= 2) == _without_seconds(before)
    assert {r["continued_from"] for r in rows if int(r["iteration"]) <= 2} == {""}
    assert {int(r["iteration"]) for r in rows if r["continued_from"] == "2"} == {4, 6}
    assert {r["continued_from"] for r in _rows(root, "zeroshot") if int(r["iteration"]) > 2} == {"2"}
    stats = _stats(root)
    assert [int(r["iteration"]) for r in stats] == list(range(1, 7))
    assert [r["continued_from"] for r in stats] == ["", ""] + ["2"] * 4
    done = P.read(storage.policy_path(root / "results", "smoke", TASK, METHOD, 0), method=METHOD)
    assert done["iteration"] == 6 and done["continued_from"] == 2
    table = read_results(root / "results", "train", tasks=[TASK], methods=[METHOD])
    assert set(table.loc[table["iteration"] > 2, "continued_from"]) == {2.0}
    assert table.loc[table["iteration"] <= 2, "continued_from"].isna().all()
    assert set(read_stats(root / "results", "train", TASK, METHOD, 0)["continued_from"].dropna()) == {2}
    _tables_and_figures_say_so(root, table)


def _tables_and_figures_say_so(root: Path, table) -> None:
    from hmlib import figures as F, readme, tables as T

    at = T.at_iterations_table(table, (2, 4)).set_index("iteration")
    assert pd.isna(at.loc[2, "continued_from"]) and at.loc[4, "continued_from"] == 2
    progress = readme.progress_table(root / "results", "smoke").set_index("task")
    assert progress.loc[TASK, METHOD] == "s0 6 (continued from 2)"
    fig = F.plot_curves(T.aggregate(table), None, [TASK], [METHOD])
    assert "continued from its policy file" in [t.get_text() for t in fig.legends[0].get_texts()]
    plain = F.plot_curves(T.aggregate(table[table["iteration"] <= 2]), None, [TASK], [METHOD])
    assert "continued from its policy file" not in [t.get_text() for t in plain.legends[0].get_texts()]


def test_a_continuation_is_repeatable_and_resumes_exactly(paused, tmp_path):
    """The same continuation twice gives the same rows; one paused (--stop-at) and resumed with
    --resume gives them too, still marked."""
    a, b = _copy(paused, tmp_path / "a"), _copy(paused, tmp_path / "b")
    ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(a), **KW)
    ex.train(TASK, METHOD, 0, from_policy=True, stop_at=3, **_dirs(b), **KW)
    assert storage.load_checkpoint(_ck(b) / "partial.pt")["continued_from"] == 2
    ex.train(TASK, METHOD, 0, resume=True, stop_at=4, **_dirs(b), **KW)
    assert storage.load_checkpoint(_ck(b) / "latest.pt")["continued_from"] == 2
    ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(b), **KW)   # a checkpoint now: an exact resume
    for kind in ("train", "zeroshot"):
        assert _without_seconds(_rows(a, kind)) == _without_seconds(_rows(b, kind)), kind
    assert _without_seconds(_stats(a)) == _without_seconds(_stats(b))


def test_the_continuation_starts_from_the_files_weights_statistics_and_reward_scaler(paused, tmp_path,
                                                                                       monkeypatch):
    from hmlib.experiments import continuation
    from hmlib.policies import start_weights

    root = _copy(paused, tmp_path / "a")
    data = P.read(storage.policy_path(root / "results", "smoke", TASK, METHOD, 0), method=METHOD)
    assert len(data["reward_scaler"]["rms"]) == 3
    seen = {}
    original = continuation.continuation_state

    def spy(trainer, *args, **kwargs):
        state = original(trainer, *args, **kwargs)
        seen["model"] = {k: v.clone() for k, v in trainer.model.state_dict().items()}
        seen["reward"] = [float(r.var) for r in trainer.reward_scaler.rms]
        seen["obs"] = trainer.obs_norm.state_dict()
        seen["optimizer"] = trainer.optimizer.state_dict()["state"]
        seen["at"] = (trainer.iteration, trainer.env_steps)
        return state

    monkeypatch.setattr("hmlib.experiments.training.continuation_state", spy)
    ex.train(TASK, METHOD, 0, from_policy=True, stop_at=3, **_dirs(root), **KW)
    want = start_weights(data)
    assert all(torch.equal(seen["model"][k].float(), v.float()) for k, v in want.items())
    assert seen["reward"] == [float(s["var"]) for s in data["reward_scaler"]["rms"]]
    assert torch.equal(seen["obs"]["nodes"]["mean"], data["obs_norm"]["nodes"]["mean"])
    assert seen["optimizer"] == {} and seen["at"] == (2, data["env_steps"])


def test_with_a_checkpoint_from_policy_is_an_exact_resume(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    ex.train(TASK, METHOD, 0, stop_at=2, **_dirs(a), **KW)
    ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(a), **KW)
    ex.train(TASK, METHOD, 0, **_dirs(b), **KW)
    assert _without_seconds(_rows(a)) == _without_seconds(_rows(b))
    assert {r["continued_from"] for r in _rows(a)} == {""}


def test_refusals_name_what_is_wrong_and_change_nothing(paused, tmp_path):
    root = _copy(paused, tmp_path / "a")
    policy = storage.policy_path(root / "results", "smoke", TASK, METHOD, 0)
    rows = _rows(root)
    with pytest.raises(ValueError, match="not past the policy file's iteration 2"):
        ex.train(TASK, METHOD, 0, from_policy=True, stop_at=2, **_dirs(root), **KW)
    data = torch.load(policy, weights_only=True)
    other = dict(data, identity=dict(data["identity"], config=dict(data["identity"]["config"], ppo=dict(
        data["identity"]["config"]["ppo"], lr=0.5))))
    storage.save_checkpoint(policy, other)                      # a file of another config under this run's name
    with pytest.raises(ValueError, match=r"config differs in ppo\.lr"):
        ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(root), **KW)
    storage.save_checkpoint(policy, {k: v for k, v in data.items() if k not in ("critic", "model_rest")} | {"format": 1})
    with pytest.raises(ValueError, match="holds the actor only"):
        ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(root), **KW)
    policy.unlink()
    with pytest.raises(ValueError, match="no checkpoint and no policy file"):
        ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(root), **KW)
    assert _rows(root) == rows and not (root / "ck").exists()


def test_the_rows_at_the_policy_files_iteration_must_be_there(paused, tmp_path):
    root = _copy(paused, tmp_path / "a")
    path = storage.result_path(root / "results", "train", TASK, METHOD, 0)
    storage.drop_rows_after(path, "smoke", "paper", 0)
    with pytest.raises(ValueError, match="lacks this run's rows at iteration 2"):
        ex.train(TASK, METHOD, 0, from_policy=True, **_dirs(root), **KW)


# ----------------------------------------------------------------------------- a fine-tuning (transfer --from-policy)

FT = dict(profile="smoke", threads=1, progress=False, overrides=["finetune_iterations=4", "node_stats=body"])
FT_PROFILE = "smoke+finetune_iterations=4+node_stats=body"


def _ft_ck(root: Path) -> Path:
    return root / "ck" / FT_PROFILE / "paper" / TASK / METHOD / "seed0"


def _ft_rows(root: Path, kind: str = "transfer") -> list[dict]:
    path = (storage.result_path if kind == "transfer" else storage.stats_path)(root / "results", "transfer", TASK,
                                                                               METHOD, 0)
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def ft_paused(tmp_path_factory) -> Path:
    """A finished smoke training and its fine-tuning (4 iterations, per-body statistics) paused at
    its evaluation 2, every checkpoint deleted: a fresh clone of a part-done fine-tuning."""
    root = tmp_path_factory.mktemp("ft_paused")
    ex.train(TASK, METHOD, 0, **_dirs(root), **FT)
    ex.transfer(TASK, METHOD, 0, stop_at=2, **_dirs(root), **FT)
    shutil.rmtree(root / "ck")
    return root


def test_a_fine_tuning_continues_from_its_own_policy_file(ft_paused, tmp_path, monkeypatch):
    from hmlib.experiments import continuation

    root = _copy(ft_paused, tmp_path / "a")
    before = _ft_rows(root)
    file = storage.policy_path(root / "results", FT_PROFILE, TASK, METHOD, 0, True)
    data = P.read(file, method=METHOD)
    assert (data["phase"], data["iteration"]) == ("finetune", 2)
    seen = {}
    original = continuation.continuation_state

    def spy(trainer, *args, **kwargs):
        state = original(trainer, *args, **kwargs)
        seen["obs"] = trainer.obs_norm.state_dict()
        seen["optimizer"] = trainer.optimizer.state_dict()["state"]
        seen["at"] = trainer.iteration
        return state

    monkeypatch.setattr("hmlib.experiments.finetuning.continuation_state", spy)
    monkeypatch.setattr("hmlib.experiments.finetuning.finetune_start",   # the trained policy is not needed
                        lambda *a, **k: pytest.fail("a continued fine-tuning read the trained policy"))
    ex.transfer(TASK, METHOD, 0, from_policy=True, **_dirs(root), **FT)
    assert torch.equal(seen["obs"]["nodes"]["mean"], data["obs_norm"]["nodes"]["mean"])  # the unseen bodies'
    assert seen["optimizer"] == {} and seen["at"] == 2
    rows = _ft_rows(root)
    assert _without_seconds(r for r in rows if int(r["iteration"]) <= 2) == _without_seconds(before)
    assert {int(r["iteration"]) for r in rows if r["continued_from"] == "2"} == {4}
    assert {r["train_iteration"] for r in rows} == {"4"}
    assert [r["continued_from"] for r in _ft_rows(root, "stats")] == ["", "", "2", "2"]
    done = P.read(file, method=METHOD)
    assert (done["iteration"], done["continued_from"]) == (4, 2)


def test_a_fine_tuning_continuation_is_repeatable_and_resumes_exactly(ft_paused, tmp_path):
    a, b = _copy(ft_paused, tmp_path / "a"), _copy(ft_paused, tmp_path / "b")
    ex.transfer(TASK, METHOD, 0, from_policy=True, **_dirs(a), **FT)
    ex.transfer(TASK, METHOD, 0, from_policy=True, stop_at=3, **_dirs(b), **FT)
    assert storage.load_checkpoint(_ft_ck(b) / "finetune_partial.pt")["continued_from"] == 2
    ex.transfer(TASK, METHOD, 0, resume=True, **_dirs(b), **FT)
    assert _without_seconds(_ft_rows(a)) == _without_seconds(_ft_rows(b))
    assert _without_seconds(_ft_rows(a, "stats")) == _without_seconds(_ft_rows(b, "stats"))


def test_a_fine_tuning_continuation_refuses_what_it_cannot_continue(ft_paused, tmp_path):
    root = _copy(ft_paused, tmp_path / "a")
    rows = _ft_rows(root)
    with pytest.raises(ValueError, match="not past the policy file's iteration 2"):
        ex.transfer(TASK, METHOD, 0, from_policy=True, stop_at=2, **_dirs(root), **FT)
    with pytest.raises(ValueError, match="train_iteration"):   # the file's fine-tuning started from 4, not 2
        ex.transfer(TASK, METHOD, 0, from_policy=True, from_iteration=2, **_dirs(root), **FT)
    assert _ft_rows(root) == rows
    storage.drop_rows_after(storage.result_path(root / "results", "transfer", TASK, METHOD, 0), FT_PROFILE,
                            "paper", 0, storage.result_columns("transfer"))
    with pytest.raises(ValueError, match="lacks this run's rows at iteration 2"):
        ex.transfer(TASK, METHOD, 0, from_policy=True, **_dirs(root), **FT)
    storage.policy_path(root / "results", FT_PROFILE, TASK, METHOD, 0, True).unlink()
    with pytest.raises(ValueError, match="no checkpoint and no policy file"):
        ex.transfer(TASK, METHOD, 0, from_policy=True, **_dirs(root), **FT)
    assert not (root / "ck").exists()


def test_the_sweep_plan_continues_a_fine_tuning_from_its_file_only_when_asked(ft_paused, tmp_path):
    from hmlib import grid
    from hmlib.config import get_profile

    root = _copy(ft_paused, tmp_path / "a")
    prof = get_profile(FT_PROFILE).for_method(METHOD)
    res, ck = root / "results", root / "ck"
    plain = grid.plan_chain(TASK, METHOD, 0, prof, ["train", "transfer"], res, ck)
    assert plain.run == ["transfer"] and plain.from_policy == [] and plain.resume_at == {}
    plan = grid.plan_chain(TASK, METHOD, 0, prof, ["train", "transfer"], res, ck, from_policy=True)
    assert plan.run == ["transfer"] and plan.skipped == ["train"] and plan.from_policy == ["transfer"]
    assert plan.resume_at == {"transfer": 2} and "policy file at iteration 2" in plan.reason["transfer"]
    assert grid.chain_job(plan, prof, res, ck, 1, "cpu", None, False).command("transfer", 1)[-1] == "--from-policy"
