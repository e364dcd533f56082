"""The README: a short guide whose generated blocks agree with results/ and the cost table."""
import re
from pathlib import Path

import pytest

from hmlib import readme

ROOT = Path(__file__).resolve().parents[1]


def test_the_committed_readme_blocks_are_what_results_and_costs_give():
    assert readme.update(ROOT / "README.md", ROOT / "results", check=True), \
        "README.md's generated blocks differ from results/ (run `make figures` or `python -m hmlib readme`)"


def test_the_readme_is_a_short_guide_whose_pages_exist():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    pages = set(re.findall(r"docs/[a-z_-]+\.md", text))
    assert pages and all((ROOT / p).is_file() for p in pages), sorted(p for p in pages if not (ROOT / p).is_file())
    assert set(pages) == {f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md")}   # every page is linked


def test_a_stale_block_is_rewritten_and_a_readme_without_markers_refused(tmp_path, capsys):
    from hmlib.cli import main

    page = tmp_path / "README.md"
    page.write_text(f"intro\n{readme.BEGIN}\nold numbers\n{readme.END}\n{readme.COSTS_BEGIN}\n{readme.COSTS_END}\nend\n")
    assert main(["readme", "--readme", str(page), "--results-dir", str(ROOT / "results"), "--check"]) == 1
    assert "old numbers" in page.read_text()                         # --check leaves the file alone
    assert main(["readme", "--readme", str(page), "--results-dir", str(ROOT / "results")]) == 0
    text = page.read_text()
    assert "old numbers" not in text and text.startswith("intro\n") and text.endswith("end\n")
    assert "| Walker-v0 | hm-d | paper | 100 |" in text and "| avx2 | " in text
    assert readme.update(page, ROOT / "results", check=True)
    page.write_text("no markers\n")
    assert main(["readme", "--readme", str(page)]) == 2 and "lacks a generated block" in capsys.readouterr().err


def test_the_results_block_comes_from_the_rows(tmp_path):
    empty = readme.results_block(tmp_path)                           # no results: it says so
    assert "no run of this profile has reached iteration 50" in empty
    table = readme.headline_table(ROOT / "results")
    row = table[(table["task"] == "Walker-v0") & (table["method"] == "hm-d") & (table["iteration"] == 100)]
    assert len(row) == 1 and row["ratio"].iloc[0] == pytest.approx(row["stochastic"].iloc[0] / row["paper"].iloc[0])


def test_the_progress_table_names_each_seeds_last_iteration_of_the_profile(tmp_path):
    import pandas as pd

    for kind, seed, upto in (("train", 0, 20), ("train", 1, 10), ("transfer", 0, 10)):
        rows = pd.read_csv(ROOT / "results" / kind / "Walker-v0" / "hm-d" / f"seed{seed}.csv")
        rows = rows[rows["iteration"] <= upto]
        out = tmp_path / kind / "Walker-v0" / "hm-d" / f"seed{seed}.csv"
        out.parent.mkdir(parents=True, exist_ok=True)
        rows.to_csv(out, index=False)
    table = readme.progress_table(tmp_path).set_index("task")
    assert table.loc["Walker-v0", "hm-d"] == "s0 20, s1 10; fine-tuned s0 10"
    assert table.loc["Walker-v0", "robots"] == "paper"
    assert (table.drop(index="Walker-v0")[["hm-d", "hm-n", "metamorph", "amorpheus"]] == "-").all().all()
    assert table.loc["Walker-v0", "metamorph"] == "-"
    assert "| Walker-v0 | paper | s0 20, s1 10; fine-tuned s0 10 |" in readme.results_block(tmp_path)
    # the transfer file's quick rows are of our generated robots, not Walker-v0's default (the paper's)
    assert readme.progress_table(tmp_path, profile="quick").loc[0, "hm-d"] == "-"
    ft = tmp_path / "transfer" / "Walker-v0" / "hm-d" / "seed0.csv"   # a fine-tuning from training iteration 50
    pd.read_csv(ft).assign(train_iteration=50).to_csv(ft, index=False)
    assert readme.progress_table(tmp_path).set_index("task").loc["Walker-v0", "hm-d"] == \
        "s0 20, s1 10; fine-tuned s0 10 (from 50)"
    second = ft.with_name("seed1.csv")                               # seeds from two starts: each names its own
    pd.read_csv(ft).assign(seed=1, train_iteration=100).to_csv(second, index=False)
    assert readme.progress_table(tmp_path).set_index("task").loc["Walker-v0", "hm-d"] == \
        "s0 20, s1 10; fine-tuned s0 10 (from 50), s1 10 (from 100)"
    second.unlink()
    claims = readme.transfer_claims(tmp_path)                        # Fig. 4's claims in words, from these rows
    assert len(claims) == 2 and claims[0].startswith("Walker-v0 zero-shot (stochastic, from training iteration 50)")
    assert "HM-D fine-tuning (1 seed, from training iteration 50)" in claims[1] and "in 10 iterations" in claims[1]
    assert all(f"- {c}" in readme.results_block(tmp_path) for c in claims)
    assert readme.transfer_claims(tmp_path / "nothing") == []


def test_the_costs_block_names_the_widest_spread_between_cpu_kinds(monkeypatch):
    from hmlib import costs

    secs = {("hm-d", "amx"): 100.0, ("hm-d", "avx2"): 300.0, ("hm-d", "avx512-bf16"): 150.0}
    monkeypatch.setattr(costs, "cost", lambda profile, method, kind: costs.Cost(
        secs.get((method, kind), 200.0), 10.0, True))
    sentence = readme._spread_sentence()
    assert sentence == "The cost of one method differs by up to 3.0x between the kinds (hm-d: 100 s on `amx` " \
                       "against 300 s on `avx2`)."
    assert sentence in readme.costs_block()
