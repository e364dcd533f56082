"""The committed bundle is what results/ gives: every table `make figures` writes (figures/table_*)
equals what the notebooks' table functions make from the committed results, at the default
parameters (profile cpu, every task, method and seed, each task's default robot set)."""
from pathlib import Path

import pytest

from hmlib import results as R, tables as T
from hmlib.params import check_params

ROOT = Path(__file__).resolve().parents[1]


def _default_tables(tmp_path) -> dict:
    P = check_params("cpu", None, None, None, ROOT / "results", tmp_path / "fig")
    rows = {kind: R.read_results(P.results_dir, kind, P.tasks, P.methods, P.seeds, P.profile, P.robots)
            for kind in ("train", "transfer", "zeroshot")}
    return {**T.training_tables(rows["train"]),
            **T.transfer_tables(rows["transfer"], rows["zeroshot"], rows["train"], P.metric)}


def test_the_committed_tables_are_what_the_committed_results_give(tmp_path):
    tables = _default_tables(tmp_path)
    assert {"table_train_final", "table_train_at_iterations", "table_transfer"} <= set(tables)
    stale = []
    for name, table in tables.items():
        md, csv = ROOT / "figures" / f"{name}.md", ROOT / "figures" / f"{name}.csv"
        if not md.is_file() or md.read_text() != T.to_markdown(table) + "\n" \
                or not csv.is_file() or csv.read_text() != table.to_csv(index=False):
            stale.append(name)
    assert not stale, f"figures/{{{', '.join(stale)}}} differ from results/: run `make figures`"


@pytest.mark.parametrize("kind", ["train", "transfer"])
def test_the_tables_functions_take_empty_results(kind, tmp_path):
    P = check_params("cpu", None, None, None, tmp_path, tmp_path / "fig", run=True)
    empty = R.read_results(P.results_dir, kind, P.tasks, P.methods, None, P.profile, P.robots)
    out = T.training_tables(empty) if kind == "train" else T.transfer_tables(empty, empty, empty)
    assert all(t.empty for t in out.values())


def test_every_committed_policy_has_its_gallery_gif_stamped_with_it():
    """`make figures` on a fresh clone keeps the committed GIFs (none is rendered again) only when
    each records the sha256 of the committed policy file it shows."""
    from hmlib import TASKS, gallery as G
    from hmlib.robots import paper_tasks

    stale = []
    for robots in ("paper", "hmlib"):
        tasks = paper_tasks() if robots == "paper" else TASKS
        for task, method, seed, ft, src in G.find_policies(ROOT / "results", "cpu", tasks=tasks, robots=robots):
            gif = ROOT / "figures" / G.GALLERY_DIR / f"{G.gallery_name(task, method, seed, 'cpu', ft, robots)}.gif"
            if not gif.is_file() or G.gif_policy_digest(gif) != G.file_sha256(src):
                stale.append(gif.name)
    assert not stale, f"figures/gallery/{{{', '.join(stale)}}} are missing or not made from their policy: run `make figures`"
