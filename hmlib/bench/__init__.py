"""Benchmarks, one module per ``python -m hmlib bench <what>`` (sim, model, train, learning,
untrained).

Each prints human-readable lines and, as its LAST line, one JSON object with the figures.
"""
from __future__ import annotations

import argparse

#: the error of ``--full-pass`` for a method none of whose networks skips empty cells
FULL_PASS_ERROR = ("--full-pass: {method} has no network that skips empty cells (MetaMorph's do; "
                   "Amorpheus's only with model.mask_empty=True)")


def add_full_pass_argument(parser: argparse.ArgumentParser) -> None:
    """``--full-pass`` of ``bench model`` and ``bench train``: time MetaMorph's reference pass over
    all 25 cells (``hmlib.models.use_full_pass``) instead of its blocks on the occupied cells."""
    parser.add_argument("--full-pass", action="store_true",
                        help="run MetaMorph's blocks on all 25 cells, the reference path (default: on the "
                             "occupied cells only; same outputs to rounding), for an A/B of the two")
