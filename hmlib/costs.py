"""Measured costs of a PPO iteration, per CPU kind: the figures the sweep's plan estimates from.

The table is ``hmlib/data/measured_cost.csv``, one row per (CPU kind, profile, method): seconds per
PPO iteration and per deterministic evaluation of the 15 training bodies (Walker-v0, one thread),
with the precision, date and command of the measurement. Four kinds of CPU:

- ``amx``: a CPU with AMX bf16 matrix units (amx_bf16; measured on an Intel Xeon), where
  ``precision="auto"`` trains in bf16;
- ``avx512-bf16``: a CPU with AVX-512 bf16 instructions but no AMX (avx512_bf16; measured on an AMD
  EPYC, Zen 4), where it trains in bf16 too, at about 1.6x the ``amx`` kind's time;
- ``zen5``: the same instructions on full-width 512-bit units (measured on an AMD EPYC, Zen 5; told
  from Zen 4 by the ``avx_vnni`` flag that Zen 4 lacks), bf16, about twice as fast as Zen 4;
- ``avx2``: a CPU with neither (measured on an AMD EPYC, Zen 3, AVX2 only), where it trains in fp32.

:func:`machine_kind` says which this machine is (``HMLIB_CPU_BF16`` overrides the detection, see
:mod:`hmlib.precision`). :func:`cost` looks a (profile, method) up for a kind; what that kind lacks
is extrapolated and marked as such.
"""
from __future__ import annotations

import csv
import functools
from dataclasses import dataclass
from pathlib import Path

COST_FILE = Path(__file__).resolve().parent / "data" / "measured_cost.csv"
CPU_KINDS: dict[str, str] = {
    "amx": "a CPU with AMX bf16 matrix units (bf16; measured on an Intel Xeon)",
    "avx512-bf16": "a CPU with AVX-512 bf16 but no AMX (bf16; measured on an AMD EPYC, Zen 4)",
    "zen5": "a CPU with AVX-512 bf16 and AVX-VNNI but no AMX (bf16; measured on an AMD EPYC, Zen 5)",
    "avx2": "a CPU without bf16 units (fp32; measured on an AMD EPYC, Zen 3, AVX2)",
}
COLUMNS = ("cpu_kind", "profile", "method", "precision", "s_per_iteration", "eval_s", "measured", "how")
#: the profile whose rows give the methods' cost ratios (every method measured there)
REFERENCE_PROFILE = "quick"
#: seconds each stage's process spends starting (imports, Taichi start-up, kernel cache)
STAGE_STARTUP_S: float = 15.0


@dataclass(frozen=True)
class Cost:
    """Seconds per PPO iteration and per evaluation of 15 bodies; ``measured`` False where the figure
    is extrapolated (``note`` says from what)."""
    s_per_iteration: float
    eval_s: float
    measured: bool
    note: str = ""


def machine_kind() -> str:
    """This machine's CPU kind: "avx2" where it counts as having no bf16 units
    (:func:`hmlib.precision.cpu_has_bf16`); where it lists avx512_bf16 but not amx_bf16, "zen5" if
    it also lists avx_vnni, else "avx512-bf16"; else "amx"."""
    from hmlib import precision

    if not precision.cpu_has_bf16():
        return "avx2"
    flags = precision.cpu_bf16_flags()
    if flags and "amx_bf16" not in flags:
        return "zen5" if "avx_vnni" in precision.cpu_flags() else "avx512-bf16"
    return "amx"


def check_kind(kind: str) -> str:
    """``kind`` if it is one of :data:`CPU_KINDS` (ValueError listing them otherwise)."""
    if kind not in CPU_KINDS:
        raise ValueError(f"unknown CPU kind {kind!r}; known: {', '.join(CPU_KINDS)}")
    return kind


@functools.lru_cache(maxsize=4)
def read_table(path: str | Path = COST_FILE) -> dict[str, dict[tuple[str, str], tuple[float, float]]]:
    """``{kind: {(profile, method): (s per iteration, eval s)}}`` of the cost file; ValueError naming
    the file and line for a missing column, an unknown kind, a bad number or a repeated row."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the cost table ({exc})") from None
    table: dict[str, dict[tuple[str, str], tuple[float, float]]] = {k: {} for k in CPU_KINDS}
    for i, r in enumerate(rows, start=2):
        missing = [c for c in COLUMNS if not (r.get(c) or "").strip()]
        if missing:
            raise ValueError(f"{path}: row {i}: missing {', '.join(missing)}")
        try:
            kind = check_kind(r["cpu_kind"])
            spi, ev = float(r["s_per_iteration"]), float(r["eval_s"])
        except ValueError as exc:
            raise ValueError(f"{path}: row {i}: {exc}") from None
        if spi <= 0 or ev < 0:
            raise ValueError(f"{path}: row {i}: seconds must be positive")
        key = (r["profile"], r["method"])
        if key in table[kind]:
            raise ValueError(f"{path}: row {i}: {kind} {key[0]} {key[1]} appears twice")
        table[kind][key] = (spi, ev)
    return table


def cost(profile: str, method: str, kind: str,
         table: dict[str, dict[tuple[str, str], tuple[float, float]]] | None = None) -> Cost:
    """The cost of one iteration of (``profile``, ``method``) on a CPU of ``kind``.

    Measured where the kind has the row. Else, in this order (``measured`` False): the other kind's
    row scaled by the two kinds' ratio on a (profile, method) both measured (same profile first);
    the kind's row of another method of the profile scaled by the two methods' ratio at
    :data:`REFERENCE_PROFILE` (hm-nd counts as hm-n)."""
    table = read_table() if table is None else table
    mine = table.get(check_kind(kind), {})
    if (profile, method) in mine:
        return Cost(*mine[(profile, method)], True)
    for other, theirs in table.items():
        if other == kind or (profile, method) not in theirs:
            continue
        common = sorted((k for k in mine if k in theirs), key=lambda k: (k[0] != profile, k[1] != "hm-d", k))
        if common:
            ref = common[0]
            f_it, f_ev = mine[ref][0] / theirs[ref][0], mine[ref][1] / theirs[ref][1]
            spi, ev = theirs[(profile, method)]
            return Cost(spi * f_it, ev * f_ev, False, f"{other}'s row x {kind}/{other} at {ref[0]} {ref[1]}")
    like = {m: c for (p, m), c in mine.items() if p == REFERENCE_PROFILE}
    if not like:
        like = {m: c for k in table.values() for (p, m), c in k.items() if p == REFERENCE_PROFILE}
    same = {m: c for (p, m), c in mine.items() if p == profile}
    target = method if method in like else ("hm-n" if method == "hm-nd" and "hm-n" in like else "hm-d")
    ref_m = "hm-d" if "hm-d" in same else next(iter(same), None)
    if target not in like:
        raise ValueError(f"no measured cost to estimate {profile} {method} on the {kind} kind from")
    if ref_m is None or ref_m not in like:
        return Cost(*like[target], False, f"{REFERENCE_PROFILE} {target}")
    return Cost(same[ref_m][0] * like[target][0] / like[ref_m][0], same[ref_m][1] * like[target][1] / like[ref_m][1],
                False, f"{profile} {ref_m} x the methods' {REFERENCE_PROFILE} ratio")
