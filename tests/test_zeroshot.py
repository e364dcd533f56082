"""The zero-shot curve: written at every training evaluation, the same numbers as the transfer's
iteration 0 and the ``zeroshot`` command, and no effect on the training itself."""
import csv

import numpy as np
import pytest

from hmlib import storage
from hmlib import experiments as ex
from hmlib.config import get_profile
from hmlib.results import read_results

SMOKE = get_profile("smoke")
TASK, METHOD, ITERS = "Walker-v0", "hm-d", 2


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.fixture(scope="module", params=["kind", "body"])
def runs(request, tmp_path_factory):
    """Smoke training with and without the zero-shot curve, then the transfer, per node_stats
    (smoke's own "kind": shared statistics, frozen; "body": gathered per unseen body)."""
    tmp = tmp_path_factory.mktemp(f"zs-{request.param}")
    over = [f"node_stats={request.param}"]
    kw = dict(profile="smoke", threads=1, progress=False, iterations=ITERS, overrides=over)
    on = dict(results_dir=tmp / "on" / "results", checkpoint_dir=tmp / "on" / "ck")
    off = dict(results_dir=tmp / "off" / "results", checkpoint_dir=tmp / "off" / "ck")
    ex.train(TASK, METHOD, 0, **kw, **on)
    ex.train(TASK, METHOD, 0, zero_shot=False, **kw, **off)
    ex.transfer(TASK, METHOD, 0, **kw, **on)
    return tmp, ex.run_profile(TASK, METHOD, 0, "smoke", over).name, kw, on, off


def test_zero_shot_rows_at_every_evaluation(runs):
    tmp, name, kw, on, _ = runs
    path = storage.result_path(on["results_dir"], "zeroshot", TASK, METHOD, 0)
    assert path == on["results_dir"] / "zeroshot" / TASK / METHOD / "seed0.csv"
    rows = _rows(path)
    assert tuple(rows[0].keys()) == storage.RESULT_COLUMNS
    assert {r["phase"] for r in rows} == {"zeroshot"} and {r["split"] for r in rows} == {"unseen"}
    assert {r["profile"] for r in rows} == {name}
    assert sorted({int(r["iteration"]) for r in rows}) == [0, ITERS]
    assert len(rows) == 2 * SMOKE.n_unseen_bodies
    train = {(r["iteration"]): r["env_steps"] for r in _rows(storage.result_path(on["results_dir"], "train", TASK,
                                                                            METHOD, 0))}
    assert all(r["env_steps"] == train[r["iteration"]] for r in rows)  # the training's iteration and steps
    det = np.array([float(r["eval_return"]) for r in rows])
    sto = np.array([float(r["eval_return_stochastic"]) for r in rows])
    assert np.isfinite(det).all() and np.isfinite(sto).all() and not np.allclose(det, sto)
    df = read_results(on["results_dir"], "zeroshot", tasks=[TASK], methods=[METHOD])
    assert len(df) == len(rows) and set(df["phase"]) == {"zeroshot"}


def test_zero_shot_leaves_the_training_unchanged(runs):
    _, _, _, on, off = runs
    a, b = (_rows(storage.result_path(d["results_dir"], "train", TASK, METHOD, 0)) for d in (on, off))
    assert _strip(a) == _strip(b)
    assert not storage.result_path(off["results_dir"], "zeroshot", TASK, METHOD, 0).exists()


def test_final_zero_shot_is_the_transfers_iteration_0(runs):
    _, _, _, on, _ = runs
    zs = [r for r in _rows(storage.result_path(on["results_dir"], "zeroshot", TASK, METHOD, 0))
          if r["iteration"] == str(ITERS)]
    tr = [r for r in _rows(storage.result_path(on["results_dir"], "transfer", TASK, METHOD, 0)) if r["iteration"] == "0"]
    key = ("body", "eval_return", "eval_return_stochastic")
    assert [tuple(r[k] for k in key) for r in zs] == [tuple(r[k] for k in key) for r in tr]


def test_zero_shot_command_on_a_checkpoint_gives_the_same_rows(runs):
    _, _, kw, on, off = runs
    before = _rows(storage.result_path(on["results_dir"], "zeroshot", TASK, METHOD, 0))
    kw = {k: v for k, v in kw.items() if k != "progress"}
    # the run's precision (fp32): "auto" would compute in bf16 on a CPU with bf16 units
    path = ex.zero_shot(TASK, METHOD, 0, **kw, **on, precision="fp32")  # replaces the rows of the checkpoint's iteration
    assert _strip(_rows(path)) == _strip(before)
    # a run trained without the curve gets its final point from its checkpoint
    out = ex.zero_shot(TASK, METHOD, 0, **kw, **off, precision="fp32")
    assert _strip(_rows(out)) == [r for r in _strip(before) if r["iteration"] == str(ITERS)]


def test_zero_shot_command_refuses_a_missing_or_foreign_checkpoint(runs, tmp_path):
    import shutil

    _, name, kw, on, _ = runs
    kw = {k: v for k, v in kw.items() if k != "progress"}
    with pytest.raises(ValueError, match="zero-shot needs a training checkpoint"):
        ex.zero_shot(TASK, METHOD, 0, results_dir=tmp_path, checkpoint_dir=tmp_path / "none", **kw)
    src = storage.checkpoint_path(on["checkpoint_dir"], name, TASK, METHOD, 0)
    shutil.copytree(src, tmp_path / "ck" / src.relative_to(on["checkpoint_dir"]).parent / "seed1")
    with pytest.raises(ValueError, match="does not belong to this run: seed"):  # seed 0's weights
        ex.zero_shot(TASK, METHOD, 1, results_dir=tmp_path / "r", checkpoint_dir=tmp_path / "ck", **kw)
    assert not (tmp_path / "r").exists()  # nothing written
