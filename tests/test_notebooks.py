"""The notebooks under papermill against the fixture results, and the ``notebooks`` command."""
from __future__ import annotations

import json
from pathlib import Path

import nbformat
import pytest

from hmlib import notebooks as N

ROOT = Path(__file__).resolve().parent.parent
FIX = Path(__file__).parent / "fixtures" / "results"
NAMES = ["00_tasks_and_robots", "01_training_curves", "02_transfer", "03_attention"]
SMOKE = dict(profile="smoke", tasks=["Walker-v0", "Pusher-v0"], results_dir=str(FIX), golden_cases=0)
EXPECTED = {  # figures each notebook must write from the fixture results
    "00_tasks_and_robots": ["fig2_tasks.png", "fig2_tasks.svg"],
    "01_training_curves": ["fig3_training_curves.png", "fig3_training_curves.svg", "table_train_final.csv",
                           "table_train_final.md"],
    "02_transfer": ["fig4_finetune_curves.png", "fig4_finetune_curves.svg", "fig4_zero_shot.png",
                    "fig4_zero_shot.svg", "table_transfer.csv", "fig4_zero_shot_curve.png"],
    "03_attention": ["fig5_attention_Pusher-v0_hm-d_seed0.png", "fig5_attention_Pusher-v0_hm-d_seed0.svg",
                     "fig5_stable_rank_Pusher-v0_hm-d_seed0.png", "fig5_rollout_Pusher-v0_hm-d_seed0.gif"],
}


def test_every_notebook_has_a_parameters_cell():
    assert [p.stem for p in N.available()] == NAMES
    for path in N.available():
        nb = nbformat.read(path, as_version=4)
        tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
        assert len(tagged) == 1, path.name
        params = N.notebook_parameters(path)
        assert N.COMMON_PARAMETERS <= set(params), path.name
        assert params["run"] == "False" and params["results_dir"] == '"results"'
        if path.stem != "00_tasks_and_robots":  # the notebooks that can run experiments
            assert params["checkpoint_dir"] == '"checkpoints"'
        # the cell after the parameters validates them through hmlib (hmlib.params.check_params)
        after = nb.cells[nb.cells.index(tagged[0]) + 1].source
        assert "check_params(" in after, path.name
        assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), f"{path.name} has outputs"


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """Run every notebook once through the command line, plot-only (what `make figures` does)."""
    tmp = tmp_path_factory.mktemp("nb")
    args = ["notebooks", "--profile", "smoke", "--results-dir", str(FIX), "--figures-dir", str(tmp / "fig"),
            "--output-dir", str(tmp / "exec"), "--tasks", "Walker-v0", "Pusher-v0", "--param", "golden_cases=0",
            "--param", "gif_every=6"]
    from hmlib.cli import main

    rc = main(args)
    return rc, tmp


def test_notebooks_execute_and_write_figures(executed):
    rc, tmp = executed
    assert rc == 0
    for name, files in EXPECTED.items():
        nb = nbformat.read(tmp / "exec" / f"{name}.ipynb", as_version=4)
        errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
        assert not errors, (name, errors)
        assert (tmp / "exec" / f"{name}.html").stat().st_size > 10_000
        for f in files:
            assert (tmp / "fig" / f).stat().st_size > 500, f
    try:  # the robot sets drawn once they exist (hmlib.robots + hmlib/data/robots)
        from hmlib.robots import load_robot_set
        load_robot_set("Walker-v0")
    except (ImportError, ValueError):
        pass
    else:
        assert (tmp / "fig" / "fig2_robots_Walker-v0.png").stat().st_size > 500
        assert (tmp / "fig" / "fig2_robots_Pusher-v0.svg").is_file()
    # the injected parameters reached the notebook
    nb = nbformat.read(tmp / "exec" / "01_training_curves.ipynb", as_version=4)
    injected = [c for c in nb.cells if "injected-parameters" in c.metadata.get("tags", [])]
    assert injected and 'profile = "smoke"' in injected[0].source
    # no absolute path of this checkout in what papermill and the parameters cell record
    assert nb.metadata.papermill.input_path == "notebooks/01_training_curves.ipynb"
    printed = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert f"results: {FIX.relative_to(ROOT)}" in printed and str(ROOT) + "/" not in printed


def test_tables_from_fixtures_hold_ours_and_paper(executed):
    _, tmp = executed
    import pandas as pd

    t = pd.read_csv(tmp / "fig" / "table_train_final.csv")
    assert len(t) == 8 and {"ours_final", "ours_stoch_final", "paper_at_iteration", "paper_final"} <= set(t.columns)
    assert set(t["robots"]) == {"paper"} and t["ours_stoch_final"].notna().all()
    a = pd.read_csv(tmp / "fig" / "table_train_at_iterations.csv")   # the smoke fixtures stop before 50
    assert {"iteration", "seeds", "ours", "ours_stoch", "paper", "stoch_vs_paper"} <= set(a.columns)
    z = pd.read_csv(tmp / "fig" / "table_transfer.csv")
    assert {"ours_zero_shot", "ours_stoch_zero_shot", "paper_zero_shot", "ours_finetuned", "paper_finetuned"} \
        <= set(z.columns)
    c = pd.read_csv(tmp / "fig" / "table_zero_shot.csv")   # the fixtures' zero-shot curve stops before 50
    assert {"iteration", "zero_shot", "zero_shot_stoch", "train_stoch", "stoch_vs_train"} <= set(c.columns)


@pytest.mark.parametrize("name, override, message", [
    ("01_training_curves", dict(tasks=["Walker-v0", "Hopper-v0"]), "unknown task 'Hopper-v0'"),
    ("02_transfer", dict(methods=["hm-d", "gnn"]), "unknown method 'gnn'"),
    ("03_attention", dict(profile="turbo"), "unknown profile 'turbo'"),
    ("01_training_curves", dict(metric="median"), "unknown metric 'median'"),
    ("02_transfer", dict(robots="paper", tasks=["Catcher-v0"]), "Catcher-v0 has no paper robot set"),
    ("02_transfer", dict(from_iteration="latest"), "from_iteration must be"),
    ("00_tasks_and_robots", dict(results_dir="/nonexistent/results"), "does not exist"),
])
def test_bad_parameter_stops_in_the_first_cells(tmp_path, name, override, message):
    import papermill as pm

    params = dict(SMOKE, figures_dir=str(tmp_path / "fig"), **override)
    with pytest.raises(pm.PapermillExecutionError) as exc:
        N.execute(ROOT / "notebooks" / f"{name}.ipynb", params, tmp_path, html=False)
    assert exc.value.ename == "ValueError" and message in exc.value.evalue
    nb = nbformat.read(tmp_path / f"{name}.ipynb", as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    failed = [i for i, c in enumerate(code) if any(o.output_type == "error" for o in c.get("outputs", []))]
    assert failed == [2], failed  # parameters, injected parameters, then the check


def test_no_results_for_the_profile_is_a_clear_error(tmp_path):
    import papermill as pm

    params = dict(SMOKE, profile="paper", figures_dir=str(tmp_path / "fig"))
    with pytest.raises(pm.PapermillExecutionError) as exc:
        N.execute(ROOT / "notebooks" / "01_training_curves.ipynb", params, tmp_path, html=False)
    assert "no train results of profile 'paper'" in exc.value.evalue


def test_command_line_helpers(capsys):
    assert [p.stem for p in N.select(["01", "attention", "00_tasks_and_robots.ipynb"])] == \
        ["01_training_curves", "03_attention", "00_tasks_and_robots"]
    with pytest.raises(ValueError, match="unknown notebook 'nope'; known: 00_tasks_and_robots"):
        N.select(["nope"])
    assert N.parse_params(["a=3", "b=[1, 2]", "c=text", "d=true", "e=none"]) == \
        dict(a=3, b=[1, 2], c="text", d=True, e=None)
    with pytest.raises(ValueError, match="KEY=VALUE"):
        N.parse_params(["novalue"])
    from hmlib.cli import main

    assert main(["notebooks", "--list"]) == 0
    assert capsys.readouterr().out.split() == NAMES
    assert main(["notebooks", "--only", "nope"]) == 2
    assert "unknown notebook" in capsys.readouterr().err


def test_path_parameters_are_relative_to_the_project_root_inside_it(tmp_path, monkeypatch):
    from hmlib.params import PROJECT_ROOT, resolve_path

    monkeypatch.chdir(PROJECT_ROOT / "notebooks")
    assert N.notebook_path("../results") == "results"  # the executed notebooks name no absolute local path
    assert resolve_path(N.notebook_path("../figures")) == PROJECT_ROOT / "figures"
    monkeypatch.chdir(tmp_path)
    assert N.notebook_path("out") == str((tmp_path / "out").resolve())  # outside the project: absolute


def test_failing_notebook_gives_exit_status_1(tmp_path, capsys):
    from hmlib.cli import main

    rc = main(["notebooks", "--profile", "smoke", "--only", "01", "--results-dir", str(FIX), "--tasks", "Nope-v0",
               "--figures-dir", str(tmp_path / "f"), "--output-dir", str(tmp_path / "e"), "--no-html"])
    out = capsys.readouterr().out
    assert rc == 1 and "01_training_curves FAILED" in out and "unknown task 'Nope-v0'" in out
    assert (tmp_path / "e" / "01_training_curves.ipynb").is_file()  # partly executed, readable
    assert json.loads((tmp_path / "e" / "01_training_curves.ipynb").read_text())["cells"]


def test_gallery_cells_embed_the_exported_policies(tmp_path):
    """01 and 02 make the gallery GIFs from results/policies (no training) and embed them, so the
    executed notebook and its HTML show the robots moving; without policies they say so."""
    import shutil

    from _policy_files import fake_policy

    res = tmp_path / "results"
    shutil.copytree(FIX, res)
    fake_policy(res, "Walker-v0", "hm-d", finetune=False)
    fake_policy(res, "Walker-v0", "hm-d", finetune=True)
    params = dict(SMOKE, tasks=["Walker-v0"], results_dir=str(res), figures_dir=str(tmp_path / "fig"),
                  gallery_max_steps=10)
    for name, gif in (("01_training_curves", "Walker-v0_hm-d_seed0_smoke_paper.gif"),
                      ("02_transfer", "Walker-v0_hm-d_seed0-finetune_smoke_paper.gif")):
        out = N.execute(ROOT / "notebooks" / f"{name}.ipynb", params, tmp_path / "exec", html=True)
        assert (tmp_path / "fig" / "gallery" / gif).stat().st_size > 1000
        nb = nbformat.read(out, as_version=4)
        html_out = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                    if "text/html" in o.get("data", {})]
        embedded = [o for o in html_out if "data:image/gif;base64," in o["data"]["text/html"]]
        assert len(embedded) == 1 and gif[:-4] in embedded[0]["data"]["text/html"]
        assert out.with_suffix(".html").read_text().count("data:image/gif;base64,") == 1
    # without exported policies (the fixture results): a note, no image
    params = dict(params, results_dir=str(FIX))
    out = N.execute(ROOT / "notebooks" / "01_training_curves.ipynb", params, tmp_path / "exec2", html=False)
    text = "".join(o.get("text", "") for c in nbformat.read(out, as_version=4).cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    assert "no exported trained policies of profile smoke" in text


def _code_cells(nb) -> list[str]:
    return [c.source for c in nb.cells if c.cell_type == "code" and "injected-parameters" not in c.metadata.get("tags", [])]


@pytest.mark.parametrize("name", NAMES)
def test_the_committed_executed_notebooks_run_their_sources_and_name_no_machine_paths(name):
    """What is committed under notebooks/executed/ was made by this code: every code cell is its
    source notebook's (papermill adds only the injected-parameters cell), and neither the notebook
    nor its HTML holds an absolute path of the machine that ran it."""
    executed = ROOT / "notebooks" / "executed" / f"{name}.ipynb"
    if not executed.is_file():
        pytest.skip(f"{executed.name} has not been executed in this tree")
    src = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
    out = nbformat.read(executed, as_version=4)
    assert _code_cells(out) == _code_cells(src), f"{executed.name} was executed from other code: run make figures"
    for path in (executed, executed.with_suffix(".html")):
        if path.is_file():
            assert path.stat().st_size < 5_000_000, f"{path.name} is over 5 MB (its gallery embeds too much)"
            text = path.read_text(encoding="utf-8")
            for prefix in ("/work/", "/home/", "/root/", "/tmp/", "/Users/"):
                assert prefix not in text, f"{path.name} names a machine path ({prefix}...)"
