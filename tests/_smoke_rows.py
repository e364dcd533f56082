"""The rows of the smoke chain, recorded once and compared by the tests: a refactoring of the
runners must give byte-identical rows (wall-clock columns aside).

The chain: Pusher-v0, hm-d, seed 0, profile smoke (fp32), one thread: train, transfer, and the
attention analysis of the best training checkpoint (its last layer). Rows depend on the CPU's
kernels, so they are kept per CPU kind (:func:`hmlib.costs.machine_kind`) under
``tests/fixtures/smoke_rows/<kind>/``. Record them from a checkout of the code whose rows are the
reference (``PYTHONPATH`` puts that checkout's ``hmlib`` before any installed one)::

    PYTHONPATH=. python tests/_smoke_rows.py   # writes tests/fixtures/smoke_rows/<this machine's kind>/
"""
from __future__ import annotations

import csv
import sys
import tempfile
from pathlib import Path

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "smoke_rows"
#: columns that measure time, not numbers
VOLATILE = ("wall_s", "rollout_s", "update_s")
CHAIN = dict(task="Pusher-v0", method="hm-d", seed=0)
FILES = ("train", "zeroshot", "transfer", "stats/train", "stats/transfer", "attention")


def run_chain(results_dir: Path, checkpoint_dir: Path) -> None:
    """The smoke chain into ``results_dir`` / ``checkpoint_dir`` (train, transfer, attention of the best checkpoint)."""
    from hmlib import experiments as ex

    kw = dict(profile="smoke", results_dir=results_dir, checkpoint_dir=checkpoint_dir, threads=1)
    ex.train(CHAIN["task"], CHAIN["method"], CHAIN["seed"], progress=False, **kw)
    ex.transfer(CHAIN["task"], CHAIN["method"], CHAIN["seed"], progress=False, **kw)
    attention_of_best(results_dir, checkpoint_dir)


def attention_of_best(results_dir: Path, checkpoint_dir: Path) -> None:
    """The attention analysis of the chain's best training checkpoint."""
    from hmlib import experiments as ex

    ex.attention(CHAIN["task"], CHAIN["method"], CHAIN["seed"], profile="smoke", results_dir=results_dir,
                 checkpoint_dir=checkpoint_dir, threads=1, source="best")


def comparable_rows(results_dir: Path, name: str) -> list[dict[str, str]]:
    """The rows of one results file of the chain (``name`` in :data:`FILES`) without the volatile
    columns; attention: the last layer's rows (older code recorded only that layer)."""
    path = Path(results_dir) / name / CHAIN["task"] / CHAIN["method"] / f"seed{CHAIN['seed']}.csv"
    with open(path, newline="") as f:
        rows = [{k: v for k, v in r.items() if k not in VOLATILE} for r in csv.DictReader(f)]
    if name == "attention":
        last = max(int(r["layer"]) for r in rows)
        rows = [r for r in rows if int(r["layer"]) == last]
    return rows


def expected_dir() -> Path:
    """The fixture folder of this machine's CPU kind."""
    from hmlib.costs import machine_kind

    return FIXTURES / machine_kind()


def write(results_dir: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for name in FILES:
        rows = comparable_rows(results_dir, name)
        with open(out / f"{name.replace('/', '_')}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
            w.writeheader()
            w.writerows(rows)


def read_expected(name: str) -> list[dict[str, str]] | None:
    """The recorded rows of ``name`` for this CPU kind (None: not recorded on this kind); a column
    added to the results after they were recorded reads as its legacy default
    (:data:`hmlib.storage.LEGACY_DEFAULTS`), as the results loader reads old files, except a
    transfer row's ``train_iteration``: rows recorded before it fine-tuned from the end of the
    chain's training, so it reads as the smoke profile's iteration count (the rule
    :func:`hmlib.tables.row_starts` applies to such rows)."""
    from hmlib.config import get_profile
    from hmlib.storage import LEGACY_DEFAULTS, STATS_COLUMNS, result_columns

    path = expected_dir() / f"{name.replace('/', '_')}.csv"
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if name == "attention":
        return rows
    columns = STATS_COLUMNS if name.startswith("stats/") else result_columns(name)
    defaults = dict(LEGACY_DEFAULTS)
    if name == "transfer":
        defaults["train_iteration"] = str(get_profile("smoke").iterations)
    return [{c: r.get(c, defaults.get(c)) for c in columns if c in r or c in defaults} for r in rows]


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        run_chain(Path(tmp) / "results", Path(tmp) / "ck")
        write(Path(tmp) / "results", expected_dir())
    print(f"recorded {', '.join(FILES)} -> {expected_dir()}", file=sys.stderr)
