"""hmlib.fidelity: runs and ablations against the paper's curve, the gate, the command."""
from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pandas as pd
import pytest

from hmlib import fidelity as FD, storage
from hmlib.cli import main
from hmlib.results import validate_results


def _run_rows(profile: str, seed: int, values: dict[int, tuple[float, float]], bodies: int = 3) -> pd.DataFrame:
    """Training rows: per iteration (deterministic, stochastic) means, body b offset by b - 1 (mean kept)."""
    return pd.DataFrame([dict(task="Walker-v0", method="hm-d", seed=seed, profile=profile, robots="paper",
                              phase="train", iteration=it, env_steps=2048 * it, body=b, split="train",
                              eval_return=det + (b - 1), eval_return_stochastic=sto - (b - 1), precision="bf16",
                              wall_s=0.0, version="test")
                         for it, (det, sto) in values.items() for b in range(bodies)])


def _write(root: Path, df: pd.DataFrame) -> None:
    p = storage.result_path(root, "train", "Walker-v0", "hm-d", int(df["seed"].iloc[0]))
    p.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(p, index=False)


def test_variant_curves_average_bodies_per_profile():
    df = pd.concat([_run_rows("cpu", 0, {0: (0.0, 0.1), 10: (0.5, 1.0)}),
                    _run_rows("cpu+node_stats=kind", 0, {0: (0.0, 0.1), 10: (0.7, 2.0)}),
                    _run_rows("quick", 0, {0: (9.0, 9.0)})])
    cv = FD.variant_curves(df, ["cpu", "cpu+node_stats=kind"])
    assert set(cv["profile"]) == {"cpu", "cpu+node_stats=kind"}          # other profiles left out
    r = cv[(cv["profile"] == "cpu+node_stats=kind") & (cv["iteration"] == 10)].iloc[0]
    assert (r["deterministic"], r["stochastic"], r["n_bodies"]) == pytest.approx((0.7, 2.0, 3))


def test_variant_curves_name_each_evaluations_precision():
    """A run continued on another CPU kind changes precision: each evaluation says what its rows say."""
    rows = _run_rows("cpu", 0, {0: (0.0, 0.1), 10: (0.5, 1.0), 20: (0.9, 1.5)})
    rows.loc[rows["iteration"] == 0, "precision"] = "fp32"
    rows.loc[(rows["iteration"] == 20) & (rows["body"] == 0), "precision"] = "fp32"
    cv = FD.variant_curves(rows, ["cpu"]).set_index("iteration")
    assert cv.loc[0, "precision"] == "fp32" and cv.loc[10, "precision"] == "bf16"
    assert cv.loc[20, "precision"] == "bf16/fp32"
    # rows from before the column, as the loader reads them (hmlib.results.validate_results)
    old = FD.variant_curves(validate_results(rows.drop(columns=["precision"]), "train"), ["cpu"])
    assert list(old["precision"]) == ["fp32", "fp32", "fp32"]
    unsaid = rows.assign(precision=float("nan"))                      # empty cells: nothing to name
    assert list(FD.variant_curves(unsaid, ["cpu"])["precision"]) == ["", "", ""]


def test_table_interpolates_the_paper_between_its_points():
    paper = FD.paper_curve("Walker-v0", "hm-d")
    cv = FD.variant_curves(_run_rows("cpu", 0, {10: (0.2, 1.0)}), ["cpu"])
    t = FD.fidelity_table(cv, paper)
    p0, p50 = (float(paper.loc[paper["iteration"] == i, "mean_return"].iloc[0]) for i in (0, 50))
    assert t["paper"].iloc[0] == pytest.approx(p0 + (p50 - p0) * 10 / 50)
    assert t["stochastic / paper"].iloc[0] == pytest.approx(1.0 / t["paper"].iloc[0])


@pytest.mark.parametrize("values, status", [
    ({0: (0.0, 0.0), 30: (1.0, 2.0)}, "not reached"),
    ({0: (0.0, 0.0), 50: (1.0, 2.0)}, "failed"),
    ({0: (0.0, 0.0), 50: (1.0, 3.1)}, "passed"),
])
def test_gate(values, status):
    paper = FD.paper_curve("Walker-v0", "hm-d")
    g = FD.gate(FD.variant_curves(_run_rows("cpu", 0, values), ["cpu"]), paper, "cpu", 0)
    assert g["status"] == status and g["bar"] == pytest.approx(0.5 * 6.01, abs=1e-3)
    assert g["last_iteration"] == max(values)


def test_command_writes_figure_and_table(tmp_path, capsys):
    _write(tmp_path / "res", pd.concat([_run_rows("cpu", 0, {0: (0.0, 0.1), 10: (0.4, 0.9)}),
                                        _run_rows("cpu+node_stats=kind", 0, {0: (0.0, 0.1), 10: (0.6, 1.5)})]))
    stats = storage.stats_path(tmp_path / "res", "train", "Walker-v0", "hm-d", 0)
    stats.parent.mkdir(parents=True)
    pd.DataFrame([dict(task="Walker-v0", method="hm-d", seed=0, profile="cpu", robots="paper", phase="train",
                       iteration=it, env_steps=0, pg_loss=0.0, v_loss=1.0, approx_kl=0.002, clipfrac=0.1,
                       explained_variance=0.5, grad_norm=1.0, mean_raw_reward=0.01, episodes_done=0, rollout_s=1.0,
                       update_s=2.0, precision="bf16", version="t") for it in range(1, 11)]).to_csv(stats, index=False)
    assert main(["fidelity", "--results-dir", str(tmp_path / "res"), "--figures-dir", str(tmp_path / "fig")]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["runs"][0]["diagnostics"]["approx_kl"] == [0.002] and out["runs"][1]["diagnostics"]["iteration"] == []
    assert [r["profile"] for r in out["runs"]] == ["cpu", "cpu+node_stats=kind"]
    assert out["runs"][1]["stochastic"] == [0.1, 1.5] and out["runs"][0]["gate"]["status"] == "not reached"
    assert out["runs"][1]["precision"] == ["bf16", "bf16"]
    for ext in ("png", "svg", "md"):
        assert (tmp_path / "fig" / f"fidelity_Walker-v0_hm-d.{ext}").is_file()


def test_diagnostics_are_averaged_per_evaluation_block(tmp_path):
    rows = [dict(task="Walker-v0", method="hm-d", seed=0, profile="cpu", robots="paper", phase="train",
                 iteration=it, env_steps=2048 * it, pg_loss=0.0, v_loss=1.0, approx_kl=0.001 * it, clipfrac=0.1,
                 explained_variance=0.5, grad_norm=1.0, mean_raw_reward=0.01, episodes_done=0, rollout_s=1.0,
                 update_s=2.0, precision="bf16", version="t") for it in range(1, 21)]
    d = FD.diagnostics_by_block(pd.DataFrame(rows), ["cpu"], "paper", eval_interval=10)
    assert list(d["iteration"]) == [10, 20] and list(d["n_iterations"]) == [10, 10]
    assert d["approx_kl"].tolist() == pytest.approx([0.0055, 0.0155])
    assert FD.diagnostics_by_block(pd.DataFrame(rows), ["cpu"], "hmlib").empty      # another robot set


@pytest.mark.parametrize("argv, message", [
    (["--profiles", "quick"], "reduced profile"),
    (["--profiles", "nope"], "unknown profile"),
])
def test_command_refuses_reduced_or_unknown_profiles(tmp_path, argv, message):
    with pytest.raises((SystemExit, ValueError), match=message):
        main(["fidelity", "--results-dir", str(tmp_path), "--figures-dir", str(tmp_path / "fig"), *argv])


def test_command_without_rows_says_so(tmp_path):
    with pytest.raises(SystemExit, match="no training rows"):
        main(["fidelity", "--results-dir", str(tmp_path), "--figures-dir", str(tmp_path / "fig")])


def test_the_listed_comparisons_name_profiles_as_their_rows_do():
    for task, method, robots, profiles in FD.COMPARISONS:
        assert FD.canonical_profiles(profiles) == list(profiles), (task, method)


def test_all_makes_every_comparison_with_rows_and_skips_the_rest(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(FD, "COMPARISONS", (("Walker-v0", "hm-d", "paper", ("cpu", "cpu+model.pos_std=1.0")),
                                            ("Walker-v0", "metamorph", "paper", ("cpu",))))
    _write(tmp_path / "res", _run_rows("cpu", 0, {0: (0.0, 0.1), 10: (0.4, 0.9)}))
    assert main(["fidelity", "--all", "--results-dir", str(tmp_path / "res"), "--figures-dir", str(tmp_path / "fig")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    out = json.loads(lines[-1])
    assert [(c["task"], c["method"]) for c in out["comparisons"]] == [("Walker-v0", "hm-d")]
    assert [r["profile"] for r in out["comparisons"][0]["runs"]] == ["cpu"]       # a profile without rows left out
    assert out["skipped"] == ["Walker-v0 metamorph"] and any("metamorph: skipped" in ln for ln in lines)
    assert (tmp_path / "fig" / "fidelity_Walker-v0_hm-d.png").is_file()
    assert not (tmp_path / "fig" / "fidelity_Walker-v0_metamorph.png").exists()
