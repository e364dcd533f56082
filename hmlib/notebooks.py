"""``python -m hmlib notebooks``: execute the notebooks with papermill, render them to HTML.

    python -m hmlib notebooks --profile cpu            # plot from results/ only (make figures)
    python -m hmlib notebooks --profile cpu --run      # also run missing experiments (make reproduce)
    python -m hmlib notebooks --profile smoke --only 01 --param paper_x=iteration

Each ``notebooks/NN_name.ipynb`` runs with its ``parameters`` cell overridden (profile, tasks,
methods, seeds, results_dir, figures_dir, run, plus ``--param KEY=VALUE``) and is written to
``notebooks/executed/NN_name.ipynb`` and ``.html``. Kernels run in the project root, so relative
paths mean the same as on this command line. Exit status 1 when any notebook failed.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from hmlib.params import PROJECT_ROOT, shown_path

NOTEBOOK_DIR = PROJECT_ROOT / "notebooks"
EXECUTED_DIR = NOTEBOOK_DIR / "executed"
KERNEL = "python3"


def available(notebook_dir: str | Path = NOTEBOOK_DIR) -> list[Path]:
    """The notebooks ``NN_*.ipynb`` of ``notebook_dir``, in order."""
    return sorted(p for p in Path(notebook_dir).glob("[0-9][0-9]_*.ipynb"))


def select(names: Sequence[str] | None, notebook_dir: str | Path = NOTEBOOK_DIR) -> list[Path]:
    """Notebooks matching ``names`` ("01", "01_training_curves", "training_curves", a file name);
    all of them for None/empty. Unknown names raise ValueError listing the known ones."""
    nbs = available(notebook_dir)
    if not names:
        return nbs
    out: list[Path] = []
    for name in names:
        stem = Path(name).stem
        hits = [p for p in nbs if p.stem == stem or p.stem[:2] == stem or p.stem[3:] == stem]
        if not hits:
            raise ValueError(f"unknown notebook {name!r}; known: {', '.join(p.stem for p in nbs)}")
        out.extend(h for h in hits if h not in out)
    return out


COMMON_PARAMETERS = frozenset({"profile", "tasks", "methods", "seeds", "results_dir", "figures_dir", "run"})
#: passed by the command line to the notebooks that take them, silently left out for the others
OPTIONAL_PARAMETERS = frozenset({"checkpoint_dir", "robots", "metric"})


def notebook_parameters(notebook: str | Path) -> dict[str, Any]:
    """Names and defaults of the ``parameters`` cell of ``notebook`` (papermill's inspection)."""
    import papermill as pm

    return {name: info.get("default") for name, info in pm.inspect_notebook(str(notebook)).items()}


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        low = text.lower()
        if low in ("true", "false"):
            return low == "true"
        if low in ("none", "null"):
            return None
        return text


def parse_params(items: Sequence[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> dict; values parsed as JSON where possible (``n=3``, ``x=[1,2]``)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip().isidentifier():
            raise ValueError(f"--param expects KEY=VALUE with KEY a Python name, got {item!r}")
        out[key.strip()] = _parse_value(value)
    return out


def execute(notebook: str | Path, parameters: dict[str, Any], output_dir: str | Path = EXECUTED_DIR,
            html: bool = True, timeout: float | None = None, cwd: str | Path = PROJECT_ROOT) -> Path:
    """Run one notebook with papermill (kernel ``python3``) and, with ``html``, write its HTML beside.

    Returns the executed notebook's path. Raises papermill's PapermillExecutionError when a cell fails
    (the partly executed notebook is still written, and rendered to HTML, so the error can be read).
    """
    import papermill as pm

    notebook = Path(notebook)
    known = notebook_parameters(notebook)
    unknown = sorted(set(parameters) - set(known) - COMMON_PARAMETERS)
    shown = [k for k in unknown if k not in OPTIONAL_PARAMETERS]
    if shown:
        print(f"    {notebook.stem}: ignoring parameter(s) it does not take: {', '.join(shown)}", flush=True)
    parameters = {k: v for k, v in parameters.items() if k not in unknown}
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    out = output_dir / notebook.name
    try:
        pm.execute_notebook(str(notebook), str(out), parameters=parameters, kernel_name=KERNEL, cwd=str(cwd),
                            progress_bar=False, log_output=False, execution_timeout=timeout)
    finally:
        if out.is_file():
            _relative_papermill_paths(out)
        if html and out.is_file():
            to_html(out)
    return out


def _relative_papermill_paths(executed: Path) -> None:
    """Rewrite papermill's input_path/output_path metadata relative to the project root (when
    inside it), so an executed notebook does not carry the checkout's absolute path."""
    import nbformat

    nb = nbformat.read(executed, as_version=4)
    meta = nb.metadata.get("papermill", {})
    changed = False
    for key in ("input_path", "output_path"):
        if isinstance(meta.get(key), str):
            shown = shown_path(meta[key])
            changed |= shown != meta[key]
            meta[key] = shown
    if changed:
        nbformat.write(nb, executed)


def to_html(executed: str | Path) -> Path:
    """Render an executed notebook to ``<same name>.html`` with nbconvert."""
    import nbformat
    from nbconvert import HTMLExporter

    executed = Path(executed)
    nb = nbformat.read(executed, as_version=4)
    body, _ = HTMLExporter().from_notebook_node(nb)
    path = executed.with_suffix(".html")
    path.write_text(body, encoding="utf-8")
    return path


def _error_text(exc: BaseException) -> str:
    ename, evalue = getattr(exc, "ename", None), getattr(exc, "evalue", None)
    if ename:
        return f"{ename}: {evalue}"
    return f"{type(exc).__name__}: {exc}"


def add_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument("--profile", default="cpu", help="results profile to plot (and run with --run); default cpu")
    parser.add_argument("--run", action="store_true", help="run missing experiments before plotting (resumable)")
    parser.add_argument("--robots", default=None, choices=["default", "paper", "hmlib"],
                        help="robot set to plot (default: each task's default, paper where it has one)")
    parser.add_argument("--metric", default=None, choices=["stochastic", "deterministic"],
                        help="evaluation the curves show (default stochastic: the paper's protocol)")
    parser.add_argument("--only", action="append", metavar="NAME",
                        help="run only this notebook (00, 01_training_curves, training_curves; repeatable)")
    parser.add_argument("--tasks", nargs="+", metavar="TASK", help="tasks (default: all five)")
    parser.add_argument("--methods", nargs="+", metavar="METHOD", help="methods (default: the paper's four)")
    parser.add_argument("--seeds", nargs="+", type=int, metavar="S", help="seeds (default: every seed in results)")
    parser.add_argument("--results-dir", default="results", help="results folder (default results/)")
    parser.add_argument("--figures-dir", default="figures", help="where figures go (default figures/)")
    parser.add_argument("--checkpoint-dir", default="checkpoints",
                        help="checkpoints of the runs --run starts or resumes (default checkpoints/)")
    parser.add_argument("--output-dir", default=str(EXECUTED_DIR.relative_to(PROJECT_ROOT)),
                        help="where executed notebooks and their HTML go (default notebooks/executed/)")
    parser.add_argument("--notebook-dir", default=str(NOTEBOOK_DIR.relative_to(PROJECT_ROOT)), help=argparse.SUPPRESS)
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="extra notebook parameter (JSON value), e.g. --param gif_every=4; repeatable")
    parser.add_argument("--no-html", action="store_true", help="skip the HTML rendering")
    parser.add_argument("--timeout", type=float, default=None, help="seconds allowed per cell (default: no limit)")
    parser.add_argument("--stop-on-error", action="store_true", help="stop at the first failing notebook")
    parser.add_argument("--list", action="store_true", help="list the notebooks and exit")


def _abs(path: str) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else (Path.cwd() / p)


def notebook_path(path: str) -> str:
    """``path`` (relative to the current directory) as a notebook parameter: relative to the project root
    when it lies inside it (what the notebooks resolve relative paths against), so that the executed
    notebooks, which show their injected parameters, name no machine's absolute paths; else absolute."""
    return shown_path(_abs(path).resolve())


def run(args: argparse.Namespace) -> int:
    try:
        nbs = select(args.only, _abs(args.notebook_dir))
        extra = parse_params(args.param)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.list:
        for p in nbs:
            print(p.stem)
        return 0
    if not nbs:
        print(f"error: no notebooks in {args.notebook_dir}", file=sys.stderr)
        return 2
    params: dict[str, Any] = dict(profile=args.profile, run=bool(args.run),
                                  results_dir=notebook_path(args.results_dir),
                                  figures_dir=notebook_path(args.figures_dir),
                                  checkpoint_dir=notebook_path(args.checkpoint_dir))
    for key in ("tasks", "methods", "seeds", "robots", "metric"):
        if getattr(args, key, None) is not None:
            value = getattr(args, key)
            params[key] = value if isinstance(value, str) else list(value)
    params.update(extra)
    out_dir = _abs(args.output_dir)
    failed = []
    for i, nb in enumerate(nbs, 1):
        t0 = time.time()
        print(f"[{i}/{len(nbs)}] {nb.stem} (profile {args.profile}, run={bool(args.run)}) ...", flush=True)
        try:
            out = execute(nb, params, out_dir, html=not args.no_html, timeout=args.timeout)
        except Exception as exc:  # noqa: BLE001 - report and go on with the others
            failed.append(nb.stem)
            print(f"[{i}/{len(nbs)}] {nb.stem} FAILED after {time.time() - t0:.1f} s: {_error_text(exc)}\n"
                  f"    the partly executed notebook: {out_dir / nb.name}", flush=True)
            if args.stop_on_error:
                break
            continue
        html = "" if args.no_html else f" and {out.with_suffix('.html').name}"
        print(f"[{i}/{len(nbs)}] {nb.stem} ok in {time.time() - t0:.1f} s -> {out}{html}", flush=True)
    if failed:
        print(f"{len(failed)} notebook(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    print(f"all {len(nbs)} notebook(s) executed; figures in {params['figures_dir']}")
    return 0
