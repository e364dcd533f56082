"""The Taichi engine against Evogym 2.0.0 recordings (tests/fixtures/golden) and its batch rules.

Parity targets: robot and package point positions within 1e-9 of Evogym after 10
env steps and within 1e-6 after 100, for every recorded case, alone and batched with other bodies.
"""
from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from conftest import GOLDEN_CASES, golden_case, task_of
from hmlib.sim.build import build_scene, scene_pos0
from hmlib.sim.engine import Engine

TOL_10 = 1e-9
TOL_100 = 1e-6


def _scene(case: str, rec: dict):
    return build_scene(task_of(case), rec["body"].astype(np.int64),
                       catcher_offsets=tuple(int(x) for x in rec["offsets"]))


def _actions(recs: list[dict], t: int, width: int) -> np.ndarray:
    """[E, width] Evogym actions of step t (clipped like env.step); 1.0 once a recording has ended."""
    a = np.ones((len(recs), width))
    for i, r in enumerate(recs):
        if t < r["actions"].shape[0]:
            a[i, : r["actions"].shape[1]] = np.clip(r["actions"][t], 0.6, 1.6)
    return a


def _errors(engine: Engine, scenes, recs, t: int) -> np.ndarray:
    """Max |engine - Evogym| over robot (and package) points after step t, per env (NaN once the
    recording has ended)."""
    out = np.full(len(recs), np.nan)
    for i, (sc, r) in enumerate(zip(scenes, recs)):
        if t + 1 >= r["robot_pos"].shape[0]:
            continue
        ro = sc.object("robot")
        err = np.abs(engine.pos[i, ro.p0:ro.p1].T - r["robot_pos"][t + 1]).max()
        if "package_pos" in r:
            po = sc.object("package")
            err = max(err, np.abs(engine.pos[i, po.p0:po.p1].T - r["package_pos"][t + 1]).max())
        out[i] = err
    return out


def _run_parity(cases: list[str], copies: int = 1) -> np.ndarray:
    """Steps one Engine holding ``cases`` (each ``copies`` times); returns errors [T, E]."""
    recs = [golden_case(c) for c in cases for _ in range(copies)]
    names = [c for c in cases for _ in range(copies)]
    scenes = [_scene(c, r) for c, r in zip(names, recs)]
    eng = Engine(scenes)
    T = max(r["actions"].shape[0] for r in recs)
    errs = np.full((T, len(recs)), np.nan)
    for t in range(T):
        unstable = eng.step(_actions(recs, t, eng.max_actuators))
        for i, r in enumerate(recs):   # the recordings never hit Evogym's instability abort
            if t < r["actions"].shape[0]:
                assert not unstable[i], f"{names[i]}: unstable at step {t}"
        errs[t] = _errors(eng, scenes, recs, t)
    return errs


def _check(errs: np.ndarray, label: str) -> None:
    e10 = np.nanmax(errs[:10])
    e100 = np.nanmax(errs[:100])
    assert e10 < TOL_10, f"{label}: max error over the first 10 steps {e10:.3e}"
    assert e100 < TOL_100, f"{label}: max error over 100 steps {e100:.3e}"


@pytest.mark.parametrize("case", GOLDEN_CASES)
def test_single_env_parity(case):
    _check(_run_parity([case]), case)


def _by_task() -> dict[str, list[str]]:
    groups: dict[str, list[str]] = defaultdict(list)
    for c in GOLDEN_CASES:
        groups[task_of(c)].append(c)
    return dict(groups)


@pytest.mark.parametrize("task", sorted(_by_task()))
def test_batched_parity_mixed_bodies(task):
    # every recorded body of the task, 3 copies each, in one Engine (padding + masks + env chunking)
    cases = _by_task()[task]
    errs = _run_parity(cases, copies=3)
    for j in range(errs.shape[1]):
        _check(errs[:, j: j + 1], f"{task} env {j} ({cases[j // 3]})")
    # copies of the same case must agree bit for bit
    for k in range(len(cases)):
        np.testing.assert_array_equal(errs[:, 3 * k], errs[:, 3 * k + 1])
        np.testing.assert_array_equal(errs[:, 3 * k], errs[:, 3 * k + 2])


def _two_task_engine(task: str, n: int = 3):
    cases = _by_task()[task]
    recs = [golden_case(cases[i % len(cases)]) for i in range(n)]
    scenes = [_scene(cases[i % len(cases)], r) for i, r in enumerate(recs)]
    return Engine(scenes), scenes, recs


def test_reset_restores_snapshot_zero_and_replays():
    eng, scenes, recs = _two_task_engine("Walker-v0", 3)
    pos0 = eng.pos.copy()
    assert np.all(eng.vel == 0)
    traj = []
    for t in range(5):
        eng.step(_actions(recs, t, eng.max_actuators))
        traj.append(eng.pos.copy())
    assert not np.allclose(eng.pos[1], pos0[1])
    eng.reset([1])
    np.testing.assert_array_equal(eng.pos[1], pos0[1])
    assert np.all(eng.vel[1] == 0)
    np.testing.assert_array_equal(eng.pos[0], traj[-1][0])      # others untouched
    eng.reset()
    for t in range(5):
        eng.step(_actions(recs, t, eng.max_actuators))
        np.testing.assert_array_equal(eng.pos, traj[t])          # deterministic replay


def test_catcher_reset_with_new_offsets_matches_fresh_scene():
    case = next(c for c in GOLDEN_CASES if task_of(c) == "Catcher-v0")
    rec = golden_case(case)
    sc = _scene(case, rec)
    new_off = (-6, 5) if tuple(rec["offsets"]) != (-6, 5) else (4, 0)
    fresh = build_scene("Catcher-v0", rec["body"].astype(np.int64), catcher_offsets=new_off)
    moved = Engine([sc, sc])
    moved.reset([1], pos0=[scene_pos0(sc, new_off)])
    ref = Engine([fresh])
    np.testing.assert_array_equal(moved.pos[1, : fresh.n_points], fresh.pos0)
    for t in range(60):
        a = _actions([rec], t, moved.max_actuators)
        moved.step(np.repeat(a, 2, axis=0))
        ref.step(a)
    np.testing.assert_array_equal(moved.pos[1], ref.pos[0])
    assert not np.array_equal(moved.pos[0], moved.pos[1])


def test_instability_keeps_snapshot_and_spares_other_envs():
    body = np.array([[1, 1, 1, 1, 1], [1, 3, 3, 3, 1], [1, 3, 3, 3, 1], [1, 3, 3, 3, 1], [1, 1, 1, 1, 1]])
    sc = build_scene("Walker-v0", body)
    eng = Engine([sc, sc])
    ref = Engine([sc])
    # crush env 1's robot to a tenth of its size: every AABB overlaps every other one
    p = sc.pos0.copy()
    n = sc.n_robot_points
    com = p[:n].mean(axis=0)
    p[:n] = com + 0.1 * (p[:n] - com)
    eng.reset([1], pos0=[p])
    before = eng.pos.copy()
    a = np.full((2, eng.max_actuators), 1.2)
    unstable = eng.step(a)
    assert unstable.tolist() == [False, True]
    np.testing.assert_array_equal(eng.pos[1], before[1])        # snapshot not updated
    assert ref.step(a[:1]).tolist() == [False]
    np.testing.assert_array_equal(eng.pos[0], ref.pos[0])       # env 0 unaffected


def test_bad_inputs_raise():
    sc = build_scene("Walker-v0", np.array([[3, 3], [3, 3]]))
    eng = Engine([sc])
    with pytest.raises(ValueError):
        Engine([])
    with pytest.raises(ValueError):
        eng.step(np.ones((2, eng.max_actuators)))
    with pytest.raises(ValueError):
        eng.step(np.full((1, eng.max_actuators), np.nan))
    with pytest.raises(ValueError):
        eng.reset([3])
    with pytest.raises(ValueError):
        eng.reset([0], pos0=[np.zeros((2, 2))])
    far = sc.pos0.copy()
    far[sc.fixed] += np.array([0.0, 5.0])        # terrain moved 50 cells up: off the terrain grid
    with pytest.raises(ValueError, match="terrain"):
        eng.reset([0], pos0=[far])
    with pytest.raises(ValueError):
        Engine([sc], storage="gpu-memory")


def test_field_and_ndarray_storage_agree_bit_for_bit():
    eng_a, scenes, recs = _two_task_engine("Pusher-v0", 2)
    eng_b = Engine(scenes, storage="field")
    assert eng_a.storage == "ndarray" and eng_b.storage == "field"
    for t in range(20):
        a = _actions(recs, t, eng_a.max_actuators)
        np.testing.assert_array_equal(eng_a.step(a), eng_b.step(a))
    np.testing.assert_array_equal(eng_a.pos, eng_b.pos)
    np.testing.assert_array_equal(eng_a.vel, eng_b.vel)
    eng_b.close()


def test_backend_init_is_idempotent_and_checks_input(monkeypatch):
    from hmlib.sim import backend

    assert backend.init("cpu") == "cpu"
    assert backend.init("cpu") == "cpu"
    arch, threads = backend.current()
    assert arch == "cpu" and threads >= 1
    with pytest.raises(ValueError):
        backend.init("tpu")
    with pytest.raises(ValueError):
        backend.init("cpu", threads=0)
    monkeypatch.setenv("HMLIB_THREADS", "two")
    with pytest.raises(ValueError):
        backend.default_threads()
    monkeypatch.setenv("HMLIB_THREADS", "3")
    assert backend.default_threads() == 3


@pytest.mark.parametrize("task, storage", [("Pusher-v0", "ndarray"), ("UpStepper-v0", "field")])
def test_state_handed_to_another_engine_continues_bit_for_bit(task, storage):
    """get_state after 8 steps, set_state on an engine over the same scenes that went elsewhere:
    the next steps equal the original's (so no array the steps write is left out)."""
    eng, scenes, recs = _two_task_engine(task, 2)
    other = Engine(scenes, storage=storage)
    for t in range(8):
        eng.step(_actions(recs, t, eng.max_actuators))
    state = eng.get_state()
    for t in range(8, 20):
        other.step(_actions(recs, t + 7, other.max_actuators))     # somewhere else
    ref = []
    for t in range(8, 20):
        eng.step(_actions(recs, t, eng.max_actuators))
        ref.append((eng.pos.copy(), eng.vel.copy()))
    other.set_state(state)
    for t, (pos, vel) in zip(range(8, 20), ref):
        other.step(_actions(recs, t, other.max_actuators))
        np.testing.assert_array_equal(other.pos, pos)
        np.testing.assert_array_equal(other.vel, vel)
    other.close()


def test_state_of_other_scenes_is_refused_and_changes_nothing():
    eng, scenes, recs = _two_task_engine("Walker-v0", 2)
    small = Engine([build_scene("Walker-v0", np.array([[3, 3], [3, 3]]))])
    before = small.get_state()
    with pytest.raises(ValueError, match="other scenes"):
        small.set_state(eng.get_state())
    state = eng.get_state()
    del state["_pt"]
    with pytest.raises(ValueError, match="lacks '_pt'"):
        eng.set_state(state)
    for k, v in small.get_state().items():
        np.testing.assert_array_equal(v, before[k])
