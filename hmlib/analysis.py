"""Transition alias: :mod:`hmlib.results` (results I/O, checks, aggregation, tables) and
:mod:`hmlib.figures` (every plot) under their old common name. New code imports those two."""
from __future__ import annotations

from hmlib.figures import *  # noqa: F401,F403
from hmlib.figures import _plt  # noqa: F401
from hmlib.results import *  # noqa: F401,F403
from hmlib.results import _as_names, _as_seeds, _split_list  # noqa: F401
