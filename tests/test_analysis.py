"""hmlib.params (notebook parameters), hmlib.results (loading), hmlib.tables (tables), hmlib.launch (run=True),
hmlib.figures (plots) and hmlib.sim.render, against the fixture results."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pandas as pd
import pytest

from hmlib import METHODS, TASKS
from hmlib import attention_results as A, figures as F, results as R, storage, tables as T
from hmlib.launch import experiment_command, run_missing
from hmlib.params import PROJECT_ROOT, Params, check_params, resolve_path

FIX = Path(__file__).parent / "fixtures" / "results"
GOLDEN = Path(__file__).parent / "fixtures" / "golden"
FIX_TASKS = ("Walker-v0", "Pusher-v0")


@pytest.fixture()
def params(tmp_path):
    return check_params("smoke", list(FIX_TASKS), None, None, FIX, tmp_path / "fig")


def _rows(task="Walker-v0", method="hm-d", seed=0, iters=(0, 1), bodies=2, ret=lambda it, b: it + b,
          profile="smoke", kind="train", robots="paper"):
    """Rows of one run; ``robots=None``: a file from before the robots column (no stochastic either)."""
    phase, split = storage.KINDS[kind]
    df = pd.DataFrame([dict(task=task, method=method, seed=seed, profile=profile, phase=phase, iteration=it,
                            env_steps=10 * it, body=b, split=split, eval_return=float(ret(it, b)), wall_s=0.0,
                            version="test") for it in iters for b in range(bodies)])
    return df if robots is None else df.assign(robots=robots)


def _write(root: Path, df: pd.DataFrame, kind="train"):
    t, m, s = df["task"].iloc[0], df["method"].iloc[0], int(df["seed"].iloc[0])
    p = storage.result_path(root, kind, t, m, s)
    p.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(p, index=False)
    return p


# ----------------------------------------------------------------------------- parameters

def test_check_params_defaults_and_normalisation(tmp_path):
    p = check_params("smoke", "all", "all", "all", FIX, tmp_path / "f")
    assert p.tasks == TASKS and p.methods == METHODS and p.seeds is None
    assert (tmp_path / "f").is_dir() and p.results_dir == FIX
    p = check_params("cpu", "Walker-v0,Pusher-v0", ["hm-d", "hm-nd"], [1, 0, 1], FIX, tmp_path)
    assert p.tasks == ("Walker-v0", "Pusher-v0") and p.methods == ("hm-d", "hm-nd") and p.seeds == (1, 0)
    assert check_params("paper", seeds=3, results_dir=FIX, figures_dir=tmp_path).seeds == (3,)
    # what `papermill -p tasks '[...]'` passes: a string holding a list
    p = check_params("smoke", '["Walker-v0", "Pusher-v0"]', "hm-d", "[0, 2]", FIX, tmp_path)
    assert p.tasks == ("Walker-v0", "Pusher-v0") and p.methods == ("hm-d",) and p.seeds == (0, 2)


@pytest.mark.parametrize("kwargs, message", [
    (dict(profile="fast"), "unknown profile 'fast'; known profiles: smoke, quick, cpu, paper"),
    (dict(profile="cpu+nope=1"), "unknown PPOConfig field 'nope'"),
    (dict(metric="median"), "unknown metric 'median'; known: stochastic, deterministic"),
    (dict(robots="ours"), "unknown robots 'ours'"),
    (dict(robots="paper", tasks=["Walker-v0", "Catcher-v0"]),
     "Catcher-v0 has no paper robot set; the tasks that have one: Walker-v0, Pusher-v0, Carrier-v0"),
    (dict(tasks=["Walker-v0", "Jumper-v0"]), "unknown task 'Jumper-v0'; known tasks: Walker-v0"),
    (dict(methods=["hm-x"]), "unknown method 'hm-x'"),
    (dict(tasks=[]), "no task given"),
    (dict(seeds=[-1]), "seeds must be a list of non-negative integers"),
    (dict(seeds=["a"]), "seeds must be"),
    (dict(run="yes"), "run must be True or False"),
    (dict(results_dir="/nonexistent/results"), "results_dir '/nonexistent/results' does not exist"),
])
def test_check_params_rejects_bad_values(tmp_path, kwargs, message):
    args = dict(profile="smoke", results_dir=FIX, figures_dir=tmp_path)
    args.update(kwargs)
    with pytest.raises(ValueError) as exc:
        check_params(**args)
    assert message in str(exc.value)


def test_check_params_run_creates_results_dir(tmp_path):
    p = check_params("smoke", results_dir=tmp_path / "new", figures_dir=tmp_path / "f", run=True)
    assert p.run and (tmp_path / "new").is_dir()


def test_relative_paths_are_project_relative():
    assert resolve_path("results") == PROJECT_ROOT / "results"
    assert resolve_path("/abs/x") == Path("/abs/x")


# ----------------------------------------------------------------------------- loading

def test_read_fixture_results(params):
    df = R.load_results(params, "train")
    assert len(df) == 2 * 4 * 2 * 3 * 3  # tasks x methods x seeds x iterations x bodies
    assert list(df.columns[: len(storage.RESULT_COLUMNS)]) == list(storage.RESULT_COLUMNS)
    assert df["iteration"].dtype == np.int64 and set(df["profile"]) == {"smoke"}
    tr = R.load_results(params, "transfer")
    assert set(tr["split"]) == {"unseen"} and set(tr["iteration"]) == {0, 2}
    assert R.missing_runs(params, "train") == []


def test_missing_runs_and_profile_filter(tmp_path):
    root = tmp_path / "res"
    _write(root, _rows(seed=0))
    _write(root, _rows(seed=1, profile="cpu"))
    p = check_params("smoke", ["Walker-v0"], ["hm-d", "hm-n"], [0, 1], root, tmp_path / "f")
    assert R.missing_runs(p, "train") == [("Walker-v0", "hm-d", 1), ("Walker-v0", "hm-n", 0),
                                          ("Walker-v0", "hm-n", 1)]
    df = R.load_results(p, "train")
    assert set(df["seed"]) == {0}
    p2 = check_params("paper", ["Walker-v0"], ["hm-d"], None, root, tmp_path / "f")
    with pytest.raises(ValueError, match=r"no train results of profile 'paper'.*profile\(s\) \['cpu', 'smoke'\]"):
        R.load_results(p2, "train")
    assert R.load_results(p2, "train", require=False).empty


def test_old_files_without_robots_or_stochastic_read_as_hmlib_and_nan(tmp_path, capsys):
    root = tmp_path / "res"
    _write(root, _rows(robots=None))                        # old columns only
    assert "robots" not in _rows(robots=None).columns
    df = R.read_results(root, "train", ["Walker-v0"], ["hm-d"])
    assert set(df["robots"]) == {"hmlib"} and df["eval_return_stochastic"].isna().all()
    # Walker's default set is the paper's: the old rows are not mixed in; robots="hmlib" shows them
    p = check_params("smoke", ["Walker-v0"], ["hm-d"], None, root, tmp_path / "f")
    with pytest.raises(ValueError, match=r"robots \(Walker-v0: paper\).*robots \['hmlib'\]"):
        R.load_results(p, "train")
    p = check_params("smoke", ["Walker-v0"], ["hm-d"], None, root, tmp_path / "f", robots="hmlib")
    assert len(R.load_results(p, "train")) == 4
    assert "no eval_return_stochastic" in capsys.readouterr().out     # says so where it matters
    assert T.per_seed_curves(R.load_results(p, "train"), "stochastic").empty
    t = T.final_returns_table(R.load_results(p, "train")).iloc[0]
    assert np.isfinite(t["ours_final"]) and np.isnan(t["ours_stoch_final"])


def test_robot_sets_are_never_averaged_together(tmp_path):
    a = _rows(ret=lambda it, b: 1.0, robots="paper").assign(eval_return_stochastic=2.0)
    b = _rows(ret=lambda it, b: 5.0, robots="hmlib").assign(eval_return_stochastic=6.0)
    df = R.validate_results(pd.concat([a, b], ignore_index=True), "train")
    assert len(df) == 8                                      # same (profile, iteration, body): both kept
    s = T.aggregate(df)
    assert sorted(s.groupby("robots")["mean"].first().items()) == [("hmlib", 5.0), ("paper", 1.0)]
    assert sorted(T.aggregate(df, "stochastic").groupby("robots")["mean"].first().tolist()) == [2.0, 6.0]
    t = T.final_returns_table(df).set_index("robots")
    assert t.loc["paper", "ours_final"] == 1.0 and t.loc["hmlib", "ours_stoch_final"] == 6.0
    root = tmp_path / "res"
    _write(root, df)
    p = check_params("smoke", ["Walker-v0"], ["hm-d"], None, root, tmp_path / "f")  # default: paper
    assert set(R.load_results(p, "train")["robots"]) == {"paper"}
    fig = F.plot_curves(s, None, ["Walker-v0"], ["hm-d"])
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "HM-D (paper robots)" in labels and "HM-D (hmlib robots)" in labels
    with pytest.raises(ValueError, match="unknown robot set"):
        R.validate_results(a.assign(robots="mine"), "train")


def test_duplicate_evaluations_keep_the_last(tmp_path):
    df = pd.concat([_rows(), _rows(ret=lambda it, b: 100 + it)], ignore_index=True)
    out = R.validate_results(df, "train")
    assert len(out) == 4 and (out["eval_return"] >= 100).all()


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.drop(columns=["eval_return"]), "missing column(s) eval_return"),
    (lambda d: d.assign(phase="finetune"), "phase must be 'train'"),
    (lambda d: d.assign(split="unseen"), "split must be 'train'"),
    (lambda d: d.assign(eval_return=np.nan), "eval_return holds non-numbers"),
    (lambda d: d.assign(iteration=-1), "'iteration' must hold non-negative integers"),
    (lambda d: d.assign(method="hm-q"), "unknown method(s) ['hm-q']"),
])
def test_validate_rejects_malformed_tables(mutate, message):
    with pytest.raises(ValueError) as exc:
        R.validate_results(mutate(_rows()), "train", source="x.csv")
    assert message in str(exc.value) and "x.csv" in str(exc.value)


def test_file_must_match_its_path(tmp_path):
    p = _write(tmp_path, _rows(seed=0))
    shutil.copy(p, p.with_name("seed5.csv"))
    with pytest.raises(ValueError, match="another task/method/seed"):
        R.read_results(tmp_path, "train", ["Walker-v0"], ["hm-d"], [5])


def test_paper_curves():
    pc = R.load_paper_curves()
    assert set(pc["method"]) == set(METHODS) and set(pc["task"]) == set(TASKS)
    tr = R.load_paper_curves("train")
    assert tr["iteration"].max() == 1000 and R.load_paper_curves("finetune")["iteration"].max() == 500
    walker = tr[(tr.task == "Walker-v0") & (tr.method == "hm-d")]
    assert walker.set_index("iteration").loc[1000, "mean_return"] == pytest.approx(9.74)
    with pytest.raises(ValueError, match="unknown phase"):
        R.load_paper_curves("test")


# ----------------------------------------------------------------------------- aggregation

def test_aggregation_over_bodies_then_seeds():
    df = pd.concat([_rows(seed=0, ret=lambda it, b: it + b), _rows(seed=1, ret=lambda it, b: it + b + 2)])
    curves = T.per_seed_curves(df)
    # bodies 0, 1: seed 0 at iteration 1 -> (1 + 2) / 2 = 1.5; seed 1 -> 3.5
    got = curves.set_index(["seed", "iteration"])["mean_return"]
    assert got[(0, 1)] == pytest.approx(1.5) and got[(1, 1)] == pytest.approx(3.5)
    s = T.seed_summary(curves).set_index("iteration")
    assert s.loc[1, "mean"] == pytest.approx(2.5) and s.loc[1, "std"] == pytest.approx(np.std([1.5, 3.5], ddof=1))
    assert s.loc[1, "n_seeds"] == 2 and s.loc[1, "min"] == pytest.approx(1.5)
    one = T.seed_summary(T.per_seed_curves(_rows()))
    assert (one["std"] == 0).all()


def test_a_change_of_seed_set_breaks_the_curve():
    # seeds 0 and 1 to iteration 1, seed 0 alone at 2 and 3: the mean at 2 is not the same seed mean
    df = pd.concat([_rows(seed=0, iters=(0, 1, 2, 3)), _rows(seed=1, iters=(0, 1), ret=lambda it, b: it + b + 4)])
    s = T.aggregate(df).sort_values("iteration")
    assert s["seed_set"].tolist() == ["0,1", "0,1", "0", "0"]
    assert F._seed_set_segments(s) == [(0, 2), (2, 4)]
    assert F._seed_set_segments(s.drop(columns="seed_set")) == [(0, 4)]
    fig = F.plot_curves(s, None, ["Walker-v0"], ["hm-d"])
    ax = fig.axes[0]
    assert {"seeds 0,1", "seed 0"} <= {t.get_text() for t in ax.texts}   # every segment names its seeds
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels.count("HM-D") == 1 and "seed set changes" in labels
    one = F.plot_curves(T.aggregate(_rows(iters=(0, 1, 2))), None, ["Walker-v0"], ["hm-d"])
    assert "seed set changes" not in [t.get_text() for t in one.legends[0].get_texts()]


def test_curves_label_the_y_axis_once_per_figure_when_panels_wrap():
    import hmlib

    s = T.aggregate(_rows())
    tasks = list(hmlib.TASKS)                       # 5 panels: two rows
    fig = F.plot_curves(s, None, tasks, ["hm-d"], ylabel="the y label")
    assert fig.get_supylabel() == "the y label"
    assert [ax.get_ylabel() for ax in fig.axes if ax.get_ylabel()] == []   # no per-row labels to overlap
    one = F.plot_curves(s, None, ["Walker-v0"], ["hm-d"], ylabel="the y label")
    assert one.axes[0].get_ylabel() == "the y label" and one.get_supylabel() == ""


def test_final_returns_table_ours_vs_paper():
    # seed 1 stops at iteration 1: the final iteration every seed reached is 1
    df = pd.concat([_rows(seed=0, iters=(0, 1, 2)), _rows(seed=1, iters=(0, 1), ret=lambda it, b: it + b + 1)])
    t = T.final_returns_table(df)
    assert len(t) == 1
    row = t.iloc[0]
    assert row["iteration"] == 1 and row["seeds"] == 2
    assert row["ours_final"] == pytest.approx((1.5 + 2.5) / 2)
    assert row["ours_last20"] == pytest.approx(2.0)   # over iterations every seed has (not seed 0's 2 alone)
    assert row["paper_final"] == pytest.approx(9.74)
    assert row["paper_last20"] == pytest.approx(9.92, abs=0.01)  # the paper's curve: mean over 800-1000
    assert np.isnan(row["ours_stoch_final"])                      # no stochastic column in these rows
    # the paper's curve at our iteration (interpolated), for per-iteration comparisons
    pc = R.load_paper_curves("train")
    w = pc[(pc.task == "Walker-v0") & (pc.method == "hm-d")]
    assert row["paper_at_iteration"] == pytest.approx(np.interp(1, w.iteration, w.mean_return))
    both = T.final_returns_table(df.assign(eval_return_stochastic=df["eval_return"] + 10)).iloc[0]
    assert both["ours_stoch_final"] == pytest.approx(row["ours_final"] + 10)


def test_at_iterations_table_per_seed_reached_and_paper_interpolated():
    df = pd.concat([_rows(seed=0, iters=(0, 50, 100)), _rows(seed=1, iters=(0, 50), ret=lambda it, b: it + b + 1)])
    df = df.assign(eval_return_stochastic=df["eval_return"] / 2)
    t = T.at_iterations_table(df, (50, 70, 100)).set_index("iteration")
    assert list(t.index) == [50, 100]                      # 70: no evaluation there, no row
    assert t.loc[50, "seeds"] == 2 and t.loc[100, "seeds"] == 1
    assert t.loc[50, "ours"] == pytest.approx((50.5 + 51.5) / 2) and t.loc[100, "ours_std"] == 0.0
    assert t.loc[50, "ours_stoch"] == pytest.approx(51.0 / 2)
    assert t.loc[50, "paper"] == pytest.approx(6.01, abs=0.01)   # the paper's Walker-v0 HM-D curve at 50
    assert t.loc[50, "stoch_vs_paper"] == pytest.approx(t.loc[50, "ours_stoch"] / t.loc[50, "paper"])
    assert T.at_iterations_table(df, (500,)).empty


def test_at_iterations_table_gains_since_iteration_0_and_no_ratio_near_zero():
    df = pd.concat([_rows(seed=0, iters=(0, 50), ret=lambda it, b: it / 10 + b),
                    _rows(seed=1, iters=(0, 50), ret=lambda it, b: it / 5 + b),
                    _rows("Catcher-v0", "hm-d", 0, iters=(0, 20), ret=lambda it, b: -6.0 + it / 200, robots="hmlib")])
    df = df.assign(eval_return_stochastic=df["eval_return"])
    t = T.at_iterations_table(df, (20, 50)).set_index("task")
    assert t.loc["Walker-v0", "stoch_gain"] == pytest.approx((5.0 + 10.0) / 2)   # per seed from its own iteration 0
    pc = R.load_paper_curves("train")
    for task, it in (("Walker-v0", 50), ("Catcher-v0", 20)):
        p = pc[(pc.task == task) & (pc.method == "hm-d")]
        assert t.loc[task, "paper_gain"] == pytest.approx(T.paper_at(p, it) - T.paper_at(p, 0))
    catcher = t.loc["Catcher-v0"]
    assert catcher["paper"] < T.RATIO_MIN_PAPER and math.isnan(catcher["stoch_vs_paper"])   # no ratio of negatives
    assert catcher["stoch_gain"] == pytest.approx(0.1)
    (_, sentence) = T.pace_sentences(t.reset_index())
    assert "no ratio" in sentence and "ours gained +0.10" in sentence and "%" not in sentence
    assert "(ours flat, the paper's fell)" in sentence                   # the paper's Catcher HM-D falls first
    walker = T.pace_sentences(t.reset_index())[0]
    assert walker.endswith(f"Since iteration 0 ours gained +7.50, the paper's {t.loc['Walker-v0', 'paper_gain']:+.2f}.")


def test_zero_shot_table_beside_the_training_return_of_the_same_seeds():
    zs = pd.concat([_rows(kind="zeroshot", seed=0, iters=(0, 50, 100)),
                    _rows(kind="zeroshot", seed=1, iters=(0, 50), ret=lambda it, b: it + b + 2)])
    zs = zs.assign(eval_return_stochastic=zs["eval_return"] / 4)
    train = pd.concat([_rows(seed=0, iters=(0, 50, 100), ret=lambda it, b: 2 * it + b),
                       _rows(seed=1, iters=(0, 50)), _rows(seed=2, iters=(0, 50), ret=lambda it, b: 1000.0)])
    train = train.assign(eval_return_stochastic=train["eval_return"] / 2)
    t = T.zero_shot_table(zs, train, (50, 100)).set_index("iteration")
    assert list(t.index) == [50, 100] and t.loc[50, "seeds"] == 2 and t.loc[100, "seeds"] == 1
    assert t.loc[50, "zero_shot"] == pytest.approx((50.5 + 52.5) / 2)
    assert t.loc[50, "zero_shot_std"] == pytest.approx(np.std([50.5, 52.5], ddof=1))
    assert t.loc[50, "zero_shot_stoch"] == pytest.approx(51.5 / 4)
    assert t.loc[50, "train"] == pytest.approx((100.5 + 50.5) / 2)     # seeds 0 and 1 only: seed 2 has no zero-shot
    assert t.loc[100, "stoch_vs_train"] == pytest.approx((100.5 / 4) / (200.5 / 2))
    every = T.zero_shot_table(zs, None, None)
    assert sorted(set(every["iteration"])) == [0, 50, 100] and every["train"].isna().all()
    assert T.zero_shot_table(zs.iloc[:0], train).empty


def test_transfer_table_zero_shot_is_iteration_zero():
    df = pd.concat([_rows(kind="transfer", method="hm-n", seed=s, iters=(0, 2), ret=lambda it, b: it + b + s)
                    for s in (0, 1)])
    t = T.transfer_table(df).iloc[0]
    assert t["ours_zero_shot"] == pytest.approx(1.0)  # mean of 0.5 and 1.5
    assert t["ours_finetuned"] == pytest.approx(3.0) and t["iteration"] == 2
    assert t["paper_zero_shot"] == pytest.approx(4.40) and t["paper_finetuned"] == pytest.approx(10.00)
    s = T.transfer_table(df.assign(eval_return_stochastic=df["eval_return"] - 1)).iloc[0]
    assert s["ours_stoch_zero_shot"] == pytest.approx(0.0) and s["ours_stoch_finetuned"] == pytest.approx(2.0)
    empty = T.transfer_table(df.iloc[:0])  # no fine-tuning yet (notebook 02 then shows the zero-shot curve)
    assert empty.empty and tuple(empty.columns) == T.TRANSFER_TABLE_COLUMNS == tuple(T.transfer_table(df).columns)


def test_the_transfer_table_says_which_training_iteration_fine_tuning_started_from():
    from hmlib.config import SMOKE
    from hmlib.results import validate_results

    df = _rows(kind="transfer", iters=(0, 2))                           # no train_iteration: the profile's last
    assert T.transfer_table(df)["from_train_iteration"].tolist() == [SMOKE.iterations]
    legacy = validate_results(df, "transfer")                           # read from a file: the column, empty
    assert legacy["train_iteration"].isna().all()
    assert T.transfer_table(legacy)["from_train_iteration"].tolist() == [SMOKE.iterations]
    assert T.transfer_table(df.assign(train_iteration=2))["from_train_iteration"].tolist() == [2]
    assert "| 2 |" in T.to_markdown(T.transfer_table(df.assign(train_iteration=2)))
    with pytest.raises(ValueError, match="train_iteration must be empty or a non-negative integer"):
        validate_results(df.assign(train_iteration="fifty"), "transfer")


def test_fine_tuning_from_different_training_iterations_is_never_averaged():
    def run(method, seed, start, ret):
        return _rows(kind="transfer", method=method, seed=seed, iters=(0, 2), ret=ret).assign(train_iteration=start)

    df = pd.concat([run("hm-d", 0, 100, lambda it, b: 10.0 + it), run("hm-d", 1, 50, lambda it, b: 1.0 + it),
                    run("metamorph", 0, 50, lambda it, b: 3.0 + it)])
    t = T.transfer_table(df)
    assert t[["method", "from_train_iteration", "seeds"]].values.tolist() == [["hm-d", 100, 1], ["hm-d", 50, 1],
                                                                              ["metamorph", 50, 1]]
    assert t["ours_zero_shot"].tolist() == pytest.approx([10.0, 1.0, 3.0])
    assert T.common_starts(df) == {"Walker-v0": 50}             # the start two methods share
    common = T.select_start(df)
    assert sorted(set(zip(common["method"], common["seed"]))) == [("hm-d", 1), ("metamorph", 0)] and len(common) == 8
    only = T.select_start(df, 100)
    assert set(only["seed"]) == {0} and set(only["method"]) == {"hm-d"}
    assert T.select_start(df, 7).empty and T.select_start(df.iloc[:0]).empty
    assert T.common_starts(pd.concat([run("hm-d", 0, 100, lambda it, b: it), run("metamorph", 0, 50, lambda it, b: it)])) \
        == {"Walker-v0": 100}                                    # a tie: the latest
    for bad in ("latest", -1, 2.5, True, None):
        with pytest.raises(ValueError, match="from_iteration must be"):
            T.select_start(df, bad)


def test_the_transfer_sentences_say_who_leads_zero_shot_and_how_fast_each_fine_tunes():
    df = pd.concat([_rows(kind="transfer", method="hm-d", iters=(0, 2), ret=lambda it, b: 1.0 + it),
                    _rows(kind="transfer", method="metamorph", iters=(0, 2), ret=lambda it, b: 3.0 + it / 2)])
    df = df.assign(eval_return_stochastic=df["eval_return"], train_iteration=50)
    lines = T.transfer_sentences(T.transfer_table(df))
    assert len(lines) == 4
    table = T.transfer_table(df).set_index("method")
    paper = (table["paper_at_iteration"] - table["paper_zero_shot"]).sort_values(ascending=False)
    assert lines[3] == "Walker-v0 fine-tuning ranking over 2 iterations (gain since zero-shot): HM-D +2.00 > " \
        "MetaMorph +1.00; the paper's " + " > ".join(f"{T.METHOD_LABELS[m]} {g:+.2f}" for m, g in paper.items()) \
        + (", the same order" if paper.index[0] == "hm-d" else ", another order") \
        + " (one seed per method: close gains may change places with more seeds)."
    two_seeds = pd.concat([df, df[df["method"] == "hm-d"].assign(seed=1)])
    assert T.transfer_sentences(T.transfer_table(two_seeds))[3].endswith("order.")
    apart = df[(df["method"] == "hm-d") | (df["iteration"] < 2)]
    apart = pd.concat([apart, _rows(kind="transfer", method="metamorph", iters=(1,), ret=lambda it, b: 4.0)
                       .assign(eval_return_stochastic=4.0, train_iteration=50)])
    assert T.transfer_sentences(T.transfer_table(apart))[-1] == "Walker-v0 fine-tuning ranking: not yet, the " \
        "methods have reached different iterations (HM-D 2, MetaMorph 1)."
    assert lines[0].startswith("Walker-v0 zero-shot (stochastic, from training iteration 50): HM-D 1.00, MetaMorph 3.00;"
                               " best MetaMorph, as in the paper (HM-D 4.60, MetaMorph 5.72")
    assert "HM-D fine-tuning (1 seed, from training iteration 50): 1.00 -> 3.00 in 2 iterations (+2.00)" in lines[1]
    assert "MetaMorph fine-tuning" in lines[2] and "(+1.00)" in lines[2] and "over the same iterations" in lines[2]
    flipped = T.transfer_sentences(T.transfer_table(df.assign(eval_return=-df["eval_return"])), "deterministic")
    assert "best HM-D, the paper's best among these is MetaMorph" in flipped[0]
    alone = T.transfer_sentences(T.transfer_table(df[df["method"] == "hm-d"]))
    assert alone[0].endswith("HM-D 1.00 (the paper's HM-D 4.60, after 1000 training iterations); no other method has "
                             "fine-tuning rows from this start yet.") and len(alone) == 2
    begun = T.transfer_sentences(T.transfer_table(df[df["iteration"] == 0]))
    assert len(begun) == 3                                           # no ranking before an evaluation
    assert begun[1].endswith("HM-D fine-tuning (1 seed, from training iteration 50): zero-shot only so far (1.00), "
                             "no fine-tuning evaluation yet.")
    assert T.transfer_sentences(T.transfer_table(df.iloc[:0])) == []
    with pytest.raises(ValueError, match="unknown metric"):
        T.transfer_sentences(T.transfer_table(df), "mean")


def test_tables_are_saved(tmp_path, params):
    t = T.final_returns_table(R.load_results(params, "train"))
    assert list(t["task"].unique()) == ["Walker-v0", "Pusher-v0"]  # paper order
    paths = T.save_table(t, tmp_path, "tab")
    assert pd.read_csv(paths[0]).shape == t.shape
    md = paths[1].read_text().splitlines()
    assert md[0].startswith("| task | method |") and len(md) == len(t) + 2


# ----------------------------------------------------------------------------- stable rank

def test_stable_rank_known_values():
    assert A.stable_rank(np.eye(25)) == pytest.approx(25.0)
    assert A.stable_rank(np.ones((25, 25)) / 25) == pytest.approx(1.0)
    assert A.stable_rank(np.diag([2.0, 1.0])) == pytest.approx(1.25)
    assert A.stable_rank(np.zeros((3, 3))) == 0.0
    rng = np.random.default_rng(0)
    a = rng.random((4, 25, 25))
    s = np.linalg.svd(a, compute_uv=False)
    np.testing.assert_allclose(A.stable_rank(a), (s ** 2).sum(-1) / s[:, 0] ** 2)
    np.testing.assert_allclose(A.stable_rank(a), np.linalg.norm(a, "fro", axis=(1, 2)) ** 2
                               / np.linalg.norm(a, 2, axis=(1, 2)) ** 2)
    with pytest.raises(ValueError):
        A.stable_rank(np.ones(3))


def test_load_attention_fixture():
    r = A.load_attention(FIX, "Pusher-v0", "hm-d", 0)
    assert r.attention.shape == (60, 25, 25) and r.body.shape == (5, 5) and r.robot_pos.shape[:2] == (60, 2)
    sr = A.stable_rank(r.attention)
    assert sr[r.peak_step] == pytest.approx(sr.max(), rel=1e-4) and sr[r.valley_step] == pytest.approx(sr.min(), rel=1e-4)
    layer2 = r.table[r.table.layer == 2].sort_values("step")["stable_rank"].to_numpy()
    np.testing.assert_allclose(layer2, sr, rtol=1e-4)  # npz stores float32
    assert r.train_iteration is None and r.label("Pusher-v0", "hm-d", 0) == "Pusher-v0, HM-D, seed 0"  # older files
    with pytest.raises(ValueError, match="no attention results"):
        A.load_attention(FIX, "Pusher-v0", "hm-n", 0)


# ----------------------------------------------------------------------------- figures

def test_figures_written_as_png_and_svg(tmp_path, params):
    summary = T.aggregate(R.load_results(params, "train"))
    fig = F.plot_curves(summary, R.load_paper_curves("train"), params.tasks, params.methods)
    paths = F.save_figure(fig, tmp_path, "curves")
    assert [p.suffix for p in paths] == [".png", ".svg"] and all(p.stat().st_size > 1000 for p in paths)
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in visible] == list(params.tasks)
    # our line + the paper's per method and task
    assert len(visible[0].get_lines()) == 2 * len(params.methods)
    with pytest.raises(ValueError, match="paper_x"):
        F.plot_curves(summary, None, params.tasks, params.methods, paper_x="log")
    again = F.save_figure(fig, tmp_path / "again", "curves")
    assert again[1].read_bytes() == paths[1].read_bytes()  # SVG bytes depend on the results only


def test_paper_curves_rescaled_to_our_run(params):
    summary = T.aggregate(R.load_results(params, "train"))
    fig = F.plot_curves(summary, R.load_paper_curves("train"), ["Walker-v0"], ["hm-d"], paper_x="scaled")
    xs = [line.get_xdata() for line in fig.axes[0].get_lines()]
    assert max(xs[1]) == pytest.approx(4.0)  # paper 0..1000 stretched over our 0..4
    for kwargs in ({"paper_x": "iteration"}, {}):  # the default draws the paper on its own iterations,
        fig = F.plot_curves(summary, R.load_paper_curves("train"), ["Walker-v0"], ["hm-d"], **kwargs)
        assert list(fig.axes[0].get_lines()[1].get_xdata()) == [0, 50]  # up to its first point past ours (4)


def test_attention_figures(tmp_path):
    r = A.load_attention(FIX, "Pusher-v0", "hm-d", 0)
    for name, fig in (("a", F.plot_attention_figure(r)), ("b", F.plot_stable_rank(r)), ("c", F.plot_attention_pair(r))):
        assert all(p.is_file() for p in F.save_figure(fig, tmp_path, name))
    paths = F.attention_gif(r, tmp_path / "roll.gif", every=10, mp4=False)
    import imageio.v2 as imageio
    frames = imageio.mimread(paths[0])
    assert len(frames) == 6


def test_zero_shot_and_bodies_plots(tmp_path, params):
    t = T.transfer_table(R.load_results(params, "transfer"))
    F.save_figure(F.plot_zero_shot(t, params.tasks, params.methods), tmp_path, "zs")
    body = np.array([[1, 2, 3, 4, 0]] * 5)
    fig = F.plot_bodies([body] * 7, ncols=5, titles=[str(i) for i in range(7)])
    assert sum(1 for ax in fig.axes if ax.patches) == 7


def test_task_frames_draw_every_task(tmp_path):
    fig = F.plot_task_frames(TASKS)
    assert [ax.get_title() for ax in fig.axes] == list(TASKS)
    assert all(len(ax.collections) == 2 for ax in fig.axes)  # terrain + moving objects


def test_experiment_command_and_run_false(params, capsys):
    cmd = experiment_command("transfer", params)
    assert cmd[1:5] == ["-m", "hmlib", "sweep", "--profile"]
    i = cmd.index("--stages")
    assert cmd[i + 1: i + 4] == ["train", "transfer", "--tasks"] and cmd[i + 4] == "Walker-v0"
    assert "--seeds" not in cmd and cmd[cmd.index("--results-dir") + 1] == str(FIX)
    att = experiment_command("attention", params)
    assert att[att.index("--tasks") + 1: att.index("--methods")] == ["Pusher-v0"]
    assert att[att.index("--methods") + 1: att.index("--results-dir")] == ["hm-d", "hm-n"]
    walker = Params("smoke", ("Walker-v0",), ("hm-d",), None, FIX, params.figures_dir, True)
    assert experiment_command("attention", walker) is None
    p = Params("smoke", ("Walker-v0",), ("hm-d",), (0, 7), params.results_dir, params.figures_dir, False)
    assert run_missing(p, "train") == [("Walker-v0", "hm-d", 7)]  # reported, nothing run
    assert "1 train run(s) missing" in capsys.readouterr().out
    zs = experiment_command("zeroshot", params)  # the zero-shot curve is written by training
    assert zs[zs.index("--stages") + 1: zs.index("--tasks")] == ["train"]
    with pytest.raises(ValueError):
        experiment_command("eval", params)


def test_experiment_command_parses_with_the_sweep(params):
    """The command line the notebooks build is accepted by the sweep's own parser (dry run)."""
    import subprocess

    cmd = experiment_command("transfer", Params("smoke", ("Walker-v0",), ("hm-d",), (0,), params.results_dir,
                                                params.figures_dir, True))
    out = subprocess.run(cmd + ["--dry-run", "--checkpoint-dir", str(params.figures_dir / "ck")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "hmlib train --task Walker-v0 --method hm-d --seed 0 --robots paper --profile smoke" in out.stdout
    assert "hmlib transfer --task Walker-v0" in out.stdout
    cmd = experiment_command("train", Params("smoke", ("Walker-v0",), ("hm-d",), (0,), params.results_dir,
                                             params.figures_dir, True, robots="hmlib"))
    assert cmd[cmd.index("--robots") + 1] == "hmlib"
    out = subprocess.run(cmd + ["--dry-run", "--checkpoint-dir", str(params.figures_dir / "ck")],
                         capture_output=True, text=True)
    assert "--seed 0 --robots hmlib --profile smoke" in out.stdout, out.stderr


# ----------------------------------------------------------------------------- render

def test_draw_body_and_bad_types():
    import matplotlib.pyplot as plt
    from hmlib.sim.render import draw_body

    fig, ax = plt.subplots()
    draw_body(ax, np.array([[1, 0], [3, 4]]))
    assert len(ax.patches) == 4  # 3 voxels + the empty cell's outline
    with pytest.raises(ValueError, match="unknown voxel type 9"):
        draw_body(ax, np.array([[9]]))
    plt.close(fig)


def test_render_golden_rollout(tmp_path):
    from hmlib.sim.build import build_scene
    from hmlib.sim import render

    rec = np.load(GOLDEN / "Pusher-v0__walker_legs__gait.npz")
    scene = build_scene("Pusher-v0", rec["body"])
    pos = render.scene_positions(scene, rec["robot_pos"][:20], rec["package_pos"][:20])
    assert pos.shape == (20, len(scene.pos0), 2)
    np.testing.assert_allclose(pos[0], scene.pos0, atol=1e-12)  # recorded reset state == our scene
    frames = render.render_frames(scene, pos, every=5, size=(4, 2), dpi=50)
    assert len(frames) == 4 and frames[0].shape == (100, 200, 3) and frames[0].dtype == np.uint8
    assert not np.array_equal(frames[0], frames[-1])
    path = render.save_gif(frames, tmp_path / "x.gif")
    import imageio.v2 as imageio
    assert len(imageio.mimread(path)) == 4
    assert render.save_mp4(frames, tmp_path / "x.mp4") is None or (tmp_path / "x.mp4").is_file()
    with pytest.raises(ValueError, match="robot positions have 3 points"):
        render.scene_positions(scene, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="positions must be"):
        render.render_frames(scene, np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="no frames"):
        render.save_gif([], tmp_path / "y.gif")


def test_fit_aspect():
    from hmlib.sim.render import fit_aspect

    x0, x1, y0, y1 = fit_aspect((0, 1, 0, 1), 2.0)
    assert (x1 - x0) / (y1 - y0) == pytest.approx(2.0) and (x0 + x1) / 2 == pytest.approx(0.5)
    x0, x1, y0, y1 = fit_aspect((0, 4, 0, 1), 2.0)
    assert (x0, x1, y0, y1) == (0, 4, 0, 2.0)


@pytest.mark.slow
def test_replay_golden_agrees_with_evogym():
    pytest.importorskip("hmlib.sim.env")
    case = GOLDEN / "Walker-v0__sample0__random.npz"
    r = F.replay_golden(case, steps=10)
    assert r["ours"].shape == r["evogym"].shape and r["error"].max() < 1e-6
    assert F.plot_golden([r]).axes


def test_attention_without_package_positions_hides_the_package(tmp_path):
    src = FIX / "attention" / "Pusher-v0" / "hm-d"
    dst = tmp_path / "attention" / "Pusher-v0" / "hm-d"
    dst.mkdir(parents=True)
    shutil.copy(src / "seed0.csv", dst / "seed0.csv")
    with np.load(src / "seed0.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "package_pos"}
    np.savez(dst / "seed0.npz", **arrays)
    r = A.load_attention(tmp_path, "Pusher-v0", "hm-d", 0)
    scene, pos, hide = F.attention_positions(r)
    assert hide == ("package",) and pos.shape == (60, len(scene.pos0), 2)
    fig = F.plot_attention_figure(r)
    robot_ax = fig.axes[1]
    moving = robot_ax.collections[1]
    assert len(moving.get_paths()) == int((r.body > 0).sum())  # the robot's voxels only
    # corner positions (the fallback layout of the runner) cannot be drawn as a scene: clear message
    arrays["robot_pos"] = np.zeros((60, 2, 100))
    np.savez(dst / "seed0.npz", **arrays)
    with pytest.raises(ValueError, match="holds 100 points, the body has"):
        F.attention_positions(A.load_attention(tmp_path, "Pusher-v0", "hm-d", 0))
    assert F.plot_attention_figure(A.load_attention(tmp_path, "Pusher-v0", "hm-d", 0)).axes


def test_run_true_dry_run_prints_the_sweep(params, capsys):
    p = Params("smoke", ("Pusher-v0",), ("hm-d",), (0,), params.results_dir, params.figures_dir, True,
               {"checkpoint_dir": str(params.figures_dir / "ck")})
    run_missing(p, "attention", dry_run=True)
    out = capsys.readouterr().out
    assert "running: python -m hmlib sweep --profile smoke --stages train attention --tasks Pusher-v0" in out
    assert f"--checkpoint-dir {params.figures_dir / 'ck'}" in out


@pytest.mark.slow
def test_run_true_makes_the_results_the_notebooks_plot(tmp_path):
    """run=True: the real (smoke) sweep fills an empty results_dir; the plots then read it."""
    pytest.importorskip("hmlib.robots")
    p = check_params("smoke", ["Pusher-v0"], ["hm-d"], [0], tmp_path / "res", tmp_path / "fig", True,
                     checkpoint_dir=str(tmp_path / "ck"))
    assert run_missing(p, "transfer") == [("Pusher-v0", "hm-d", 0)]
    assert run_missing(p, "attention") == [("Pusher-v0", "hm-d", 0)]
    assert R.missing_runs(p, "train") == [] and R.missing_runs(p, "transfer") == []
    t = T.final_returns_table(R.load_results(p, "train"))
    assert len(t) == 1 and np.isfinite(t["ours_final"]).all()
    z = T.transfer_table(R.load_results(p, "transfer"))
    assert np.isfinite(z["ours_zero_shot"]).all()
    r = A.load_attention(p.results_dir, "Pusher-v0", "hm-d", 0)
    F.save_figure(F.plot_attention_figure(r), p.figures_dir, "fig5")
    assert run_missing(p, "train") == []  # second call: nothing missing, the sweep skips it


def test_paper_through_stops_at_the_first_point_past_our_last_iteration():
    p = pd.DataFrame({"iteration": [0, 50, 100, 150], "mean_return": [0.0, 1.0, 2.0, 3.0]})
    assert list(T.paper_through(p, 70)["iteration"]) == [0, 50, 100]
    assert list(T.paper_through(p, 50)["iteration"]) == [0, 50]
    assert list(T.paper_through(p, 400)["iteration"]) == [0, 50, 100, 150]   # none that far: all


def test_zero_shot_per_body_takes_each_runs_last_iteration_and_the_bodies_sizes(tmp_path):
    from hmlib.robots import load_robot_set

    a = _rows("Walker-v0", "hm-d", 0, iters=(0, 10), bodies=3, ret=lambda it, b: it + b)
    b = _rows("Walker-v0", "hm-d", 1, iters=(0, 10, 20), bodies=3, ret=lambda it, b: -it - b)
    zs = pd.concat([a, b], ignore_index=True).assign(phase="zeroshot", split="unseen", robots="paper")
    out = T.zero_shot_per_body(zs, "deterministic")
    assert list(out.groupby("seed")["iteration"].unique().map(list)) == [[10], [20]]
    assert len(out) == 6 and out[out["seed"] == 1]["return"].tolist() == [-20.0, -21.0, -22.0]
    bodies = load_robot_set("Walker-v0", robots="paper").unseen
    first = np.asarray(bodies[0])
    row = out.iloc[0]
    assert row["voxels"] == int((first != 0).sum()) and row["actuators"] == int(np.isin(first, (3, 4)).sum())
    assert row["grid"].split()[0] == "".join(str(int(v)) for v in first[0])
    assert T.zero_shot_per_body(zs.iloc[0:0], "stochastic").empty
    with pytest.raises(ValueError, match="unknown metric"):
        T.zero_shot_per_body(zs, "median")
    fig = F.plot_zero_shot_per_body(out, ["Walker-v0", "Pusher-v0"], ["hm-d"])     # a task without rows says so
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert "Pusher-v0: no zero-shot rows" in texts


def test_pace_sentences_compare_the_last_iteration_with_the_paper():
    t = pd.DataFrame([dict(task="Walker-v0", method="hm-d", robots="paper", iteration=10, seeds=2, ours_stoch=0.5,
                           paper=2.0),
                      dict(task="Walker-v0", method="hm-d", robots="paper", iteration=50, seeds=1, ours_stoch=5.4,
                           paper=6.0),
                      dict(task="Carrier-v0", method="hm-d", robots="paper", iteration=10, seeds=1, ours_stoch=-0.4,
                           paper=-0.2),
                      dict(task="Pusher-v0", method="metamorph", robots="paper", iteration=50, seeds=1,
                           ours_stoch=0.4, paper=1.6)])
    walker, carrier, pusher = T.pace_sentences(t)
    assert walker.startswith("Walker-v0 HM-D (paper robots, 1 seed) at iteration 50: 5.40 against the paper's 6.00")
    assert "(90%): like the paper or faster." in walker
    assert "no ratio" in carrier and "%" not in carrier
    assert "(25%): far slower than the paper" in pusher


def test_a_pace_sentence_names_a_lower_start_when_the_gains_say_ours_learns_as_fast():
    t = pd.DataFrame([dict(task="UpStepper-v0", method="hm-d", robots="hmlib", iteration=10, seeds=1,
                           ours_stoch=-0.18, paper=0.92, stoch_gain=0.90, paper_gain=-0.03),
                      dict(task="Walker-v0", method="metamorph", robots="paper", iteration=50, seeds=1,
                           ours_stoch=1.98, paper=4.07, stoch_gain=2.12, paper_gain=4.24),
                      dict(task="UpStepper-v0", method="amorpheus", robots="hmlib", iteration=50, seeds=1,
                           ours_stoch=-0.40, paper=1.12, stoch_gain=0.58, paper_gain=0.85)])
    upstepper, walker, slower = T.pace_sentences(t)
    assert "(-36%): below the paper's curve, which starts 1.25 higher" in slower   # 0.27 against -0.98
    assert "ours gained +0.58, the paper's +0.85 (68% of its gain): slower than the paper, by the gains." in slower
    assert "far slower" not in slower
    assert "(-20%): below the paper's curve, which starts 2.03 higher" in upstepper
    assert "ours gained +0.90, the paper's -0.03: as much as the paper's or more." in upstepper
    assert "far slower" not in upstepper
    assert "(49%): far slower than the paper" in walker              # it gained less: the pace stands


def test_a_method_gets_one_legend_entry_across_panels_and_robot_sets():
    walker = _rows("Walker-v0", "hm-d", 0, iters=(0, 1, 2))                       # a line (paper robots)
    upstep = _rows("UpStepper-v0", "hm-d", 0, iters=(0,), robots="hmlib")        # one point (generated robots)
    fig = F.plot_curves(T.aggregate(pd.concat([walker, upstep], ignore_index=True)), None,
                        ["Walker-v0", "UpStepper-v0"], ["hm-d"])
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels.count("HM-D") == 1
    (handle,) = [h for h, t in zip(fig.legends[0].legend_handles, labels) if t == "HM-D"]
    assert handle.get_marker() in (None, "None", "")                             # the line, not the lone point


def test_markdown_tables_write_iteration_columns_as_whole_numbers():
    """``continued_from`` is float only because most rows have none: 90, not 90.00; empty stays empty."""
    t = pd.DataFrame({"iteration": [90, 100], "mean_return": [2.125, 2.6], "continued_from": [np.nan, 90.0]})
    assert T.to_markdown(t).splitlines()[2:] == ["| 90 | 2.12 |  |", "| 100 | 2.60 | 90 |"]
