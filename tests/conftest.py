"""Shared test fixtures: the golden Evogym recordings copied into tests/fixtures/golden.

``golden_case(name)`` loads one full recording (dict of numpy arrays); ``GOLDEN_CASES`` lists the
full recordings kept here; ``golden_initial()`` gives the initial state of all 90 recorded cases.
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HMLIB_THREADS", "2")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: long end-to-end test (still run by make test / CI)")

GOLDEN_DIR = Path(__file__).parent / "fixtures" / "golden"
_INDEX = json.loads((GOLDEN_DIR / "index.json").read_text())
GOLDEN_CASES: list[str] = [c["case"] for c in _INDEX["cases"]]
ALL_CASES: list[str] = list(_INDEX["all_cases"])


@lru_cache(maxsize=None)
def _load_case(name: str) -> dict[str, np.ndarray]:
    with np.load(GOLDEN_DIR / f"{name}.npz") as d:
        return {k: d[k] for k in d.files}


def golden_case(name: str) -> dict[str, np.ndarray]:
    """One full recording: body, actions, seed, offsets, obs, reward, terminated, truncated,
    robot_pos/vel [T+1, 2, n], package_pos/vel [T+1, 2, 12] (tasks with a package)."""
    return _load_case(name)


@lru_cache(maxsize=None)
def _initial() -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    with np.load(GOLDEN_DIR / "initial.npz") as d:
        for key in d.files:
            case, arr = key.split("/")
            out.setdefault(case, {})[arr] = d[key]
    return out


def golden_initial() -> dict[str, dict[str, np.ndarray]]:
    """{case: {body, offsets, seed, robot_pos0 [2, n], obs0 [dim], package_pos0 [2, 12]?}} for all cases."""
    return _initial()


def task_of(case: str) -> str:
    return case.split("__")[0]


@pytest.fixture(params=GOLDEN_CASES)
def golden(request) -> tuple[str, dict[str, np.ndarray]]:
    """(case name, recording) for every full recording in the fixtures."""
    return request.param, golden_case(request.param)
