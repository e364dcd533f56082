"""Task logic (observations, rewards, terminations) against Evogym recordings, without the engine.

The golden arrays are Evogym's Python-layer positions; feeding them back as engine snapshots
reproduces every observation and reward to ~1e-14. Two quantities are ill-conditioned in Evogym
itself and get special handling:
* the orientation near zero rotation (acos near 1: 1-ulp input changes move it by up to 4.5e-3);
  it is checked bit-exact at t = 0 from the built scene's raw positions, and to 1e-9 where the
  object has really rotated;
* UpStepper's floor heights when the robot COM sits exactly on a half-voxel (terrain points then
  lie on open bin boundaries); such steps are skipped.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import ALL_CASES, GOLDEN_CASES, golden_case, golden_initial, task_of
from hmlib.sim.build import build_scene
from hmlib.sim.tasks import TASK_SPECS, TaskLogic, orientation, task_spec


def _snapshots(case):
    d = golden_case(case)
    t = task_of(case)
    s = build_scene(t, d["body"], catcher_offsets=tuple(d["offsets"]))
    L = TaskLogic(t, [s])
    rp = d["robot_pos"].transpose(0, 2, 1)
    rv = d["robot_vel"].transpose(0, 2, 1)
    has_pkg = "package_pos" in d
    pp = d["package_pos"].transpose(0, 2, 1) if has_pkg else None
    pv = d["package_vel"].transpose(0, 2, 1) if has_pkg else None
    snaps = [L.snapshot(s.pos0[None], np.zeros_like(s.pos0)[None])]   # t = 0 from the raw scene
    for k in range(1, d["reward"].shape[0] + 1):
        snaps.append(L.snapshot_from(rp[k][None], rv[k][None], None if pp is None else pp[k][None],
                                     None if pv is None else pv[k][None]))
    return d, t, s, L, snaps


@pytest.mark.parametrize("case", GOLDEN_CASES)
def test_obs_rewards_flags_match_recording(case):
    d, t, s, L, snaps = _snapshots(case)
    obs = np.array([L.flat_obs(x)[0] for x in snaps])
    assert obs.shape == d["obs"].shape
    np.testing.assert_array_equal(obs[0], d["obs"][0])          # t = 0 bit-exact
    want = d["obs"].copy()
    got = obs.copy()
    ort_col = {"UpStepper-v0": 2, "Catcher-v0": 6}.get(t)
    if ort_col is not None:
        go = want[:, ort_col]
        tiny = np.minimum(go, 2 * math.pi - go) < 0.01
        np.testing.assert_allclose(got[tiny, ort_col], go[tiny], rtol=0, atol=5e-3)
        np.testing.assert_allclose(got[~tiny, ort_col], go[~tiny], rtol=0, atol=1e-9)
        got[:, ort_col] = want[:, ort_col] = 0
    if t == "UpStepper-v0":
        cx = np.array([x.robot_com[0, 0] for x in snaps]) / 0.1
        on_edge = np.abs(cx - np.floor(cx) - 0.5) < 1e-9
        got[on_edge, -11:] = want[on_edge, -11:] = 0
        assert on_edge.sum() <= 3
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    for k in range(d["reward"].shape[0]):
        r, done = L.reward(snaps[k], snaps[k + 1], np.zeros(1, bool))
        assert abs(r[0] - d["reward"][k]) < 1e-12, k
        assert done[0] == d["terminated"][k], k


@pytest.mark.parametrize("case", [c for c in ALL_CASES if task_of(c) in ("UpStepper-v0", "Catcher-v0")])
def test_orientation_bit_exact_at_time_zero(case):
    g = golden_initial()[case]
    t = task_of(case)
    s = build_scene(t, g["body"], catcher_offsets=tuple(g["offsets"]))
    if t == "UpStepper-v0":
        p, want = s.pos0[: s.n_robot_points], g["obs0"][2]
    else:
        o = s.object("package")
        p, want = s.pos0[o.p0:o.p1], g["obs0"][6]
    assert orientation(p[None], p[None])[0] == want


@pytest.mark.parametrize("case", ALL_CASES)
def test_initial_obs_all_cases(case):
    g = golden_initial()[case]
    t = task_of(case)
    s = build_scene(t, g["body"], catcher_offsets=tuple(g["offsets"]))
    L = TaskLogic(t, [s])
    snap = L.snapshot(s.pos0[None], np.zeros_like(s.pos0)[None])
    np.testing.assert_array_equal(L.flat_obs(snap)[0], g["obs0"])


def test_orientation_rotation_direction():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(1, 20, 2))
    for ang in (0.3, 1.0, 2.5, 4.0):
        R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        q = p @ R.T + 5.0
        assert abs(orientation(q, p)[0] - ang) < 1e-6


def test_unstable_rule_and_goal():
    body = np.full((5, 5), 3)
    for t in TASK_SPECS:
        s = build_scene(t, body)
        L = TaskLogic(t, [s, s])
        snap = L.snapshot(np.stack([s.pos0, s.pos0]), np.zeros((2,) + s.pos0.shape))
        r, done = L.reward(snap, snap, np.array([True, False]))
        assert r[0] == -3.0 and done[0]
        assert r[1] == 0.0 and not done[1]
    # Walker goal: com_x > 9.9 -> +1 and done
    s = build_scene("Walker-v0", body)
    L = TaskLogic("Walker-v0", [s])
    a = L.snapshot(s.pos0[None], np.zeros((1,) + s.pos0.shape))
    moved = s.pos0.copy()
    moved[:36, 0] += 9.9
    b = L.snapshot(moved[None], np.zeros((1,) + s.pos0.shape))
    r, done = L.reward(a, b, np.zeros(1, bool))
    assert done[0] and abs(r[0] - (9.9 + 1.0)) < 1e-12


def test_upstepper_flip_terminates():
    body = np.full((5, 5), 3)
    s = build_scene("UpStepper-v0", body)
    L = TaskLogic("UpStepper-v0", [s])
    p = s.pos0.copy()
    c = p[:36].mean(0)
    p[:36] = (p[:36] - c) @ np.array([[0.0, -1.0], [1.0, 0.0]]).T + c     # 90 deg CCW
    a = L.snapshot(s.pos0[None], np.zeros((1,) + p.shape))
    b = L.snapshot(p[None], np.zeros((1,) + p.shape))
    assert abs(b.ort[0] - math.pi / 2) < 1e-6
    r, done = L.reward(a, b, np.zeros(1, bool))
    assert done[0] and abs(r[0] + 3.0) < 1e-9


def test_carrier_falling_term():
    s = build_scene("Carrier-v0", np.full((5, 5), 3))
    L = TaskLogic("Carrier-v0", [s])
    o = s.object("package")
    p = s.pos0.copy()
    p[o.p0:o.p1, 1] -= 0.45          # package com y: 0.7 -> 0.25 < 0.3
    a = L.snapshot(s.pos0[None], np.zeros((1,) + p.shape))
    b = L.snapshot(p[None], np.zeros((1,) + p.shape))
    r, _ = L.reward(a, b, np.zeros(1, bool))
    assert abs(r[0] - 10 * (-0.45)) < 1e-12


def test_nodes_layout():
    body = np.array([[0, 3, 3, 0, 0], [1, 2, 4, 0, 0], [0, 0, 3, 0, 0], [0, 0, 3, 3, 1], [0, 0, 0, 0, 2]])
    s = build_scene("Walker-v0", body)
    L = TaskLogic("Walker-v0", [s])
    snap = L.snapshot(s.pos0[None], np.zeros((1,) + s.pos0.shape))
    nodes = L.nodes(snap)
    assert nodes.shape == (1, 25, 8)
    com = s.pos0[: s.n_robot_points].mean(0)
    for cell in range(25):
        r, c = divmod(cell, 5)
        if body[r, c] == 0:
            assert (nodes[0, cell] == 0).all()
            continue
        # TL, TR, BL, BR corners of a cell at (col c, row r) with the robot at (1, 1), 5 rows tall
        x0, ytop = 0.1 * (1 + c), 0.1 * (1 + 5 - r)
        want_x = np.array([x0, x0 + 0.1, x0, x0 + 0.1]) - com[0]
        want_y = np.array([ytop, ytop, ytop - 0.1, ytop - 0.1]) - com[1]
        np.testing.assert_allclose(nodes[0, cell], np.r_[want_x, want_y], atol=1e-12)


def test_global_dims_and_obs_dims():
    body = np.full((5, 5), 4)
    want_obs = {"Walker-v0": 74, "UpStepper-v0": 86, "Pusher-v0": 78, "Carrier-v0": 78, "Catcher-v0": 79}
    want_g = {"Walker-v0": 2, "UpStepper-v0": 14, "Pusher-v0": 6, "Carrier-v0": 6, "Catcher-v0": 7}
    for t in TASK_SPECS:
        s = build_scene(t, body)
        L = TaskLogic(t, [s])
        snap = L.snapshot(s.pos0[None], np.zeros((1,) + s.pos0.shape))
        assert L.globals(snap).shape == (1, want_g[t])
        assert L.flat_obs(snap)[0].shape == (want_obs[t],) == (task_spec(t).obs_dim(36),)
    assert [task_spec(t).max_episode_steps for t in TASK_SPECS] == [500, 600, 500, 500, 400]


def test_batch_of_mixed_bodies_equals_single():
    d1 = golden_case("UpStepper-v0__sample3__gait")
    d2 = golden_case("Carrier-v0__sample2__random")  # another body (robot also at (1, 1))
    t = "UpStepper-v0"
    s1, s2 = build_scene(t, d1["body"]), build_scene(t, d2["body"])
    Lb = TaskLogic(t, [s1, s2, s1])
    N = max(s1.n_points, s2.n_points)
    pos = np.zeros((3, N, 2))
    pos[0, :s1.n_points] = s1.pos0
    pos[1, :s2.n_points] = s2.pos0
    pos[2, :s1.n_points] = s1.pos0
    k = 7
    for e, (s, d) in enumerate(((s1, d1), (s2, d2), (s1, d1))):
        pos[e, :s.n_robot_points] = d["robot_pos"][k].T
    snap = Lb.snapshot(pos, np.zeros_like(pos))
    flat = Lb.flat_obs(snap)
    for e, (s, d) in enumerate(((s1, d1), (s2, d2), (s1, d1))):
        L1 = TaskLogic(t, [s])
        one = L1.snapshot(pos[e:e + 1, :s.n_points], np.zeros((1, s.n_points, 2)))
        np.testing.assert_array_equal(flat[e], L1.flat_obs(one)[0])


def test_unknown_task():
    with pytest.raises(ValueError, match="Walker-v0"):
        task_spec("Flyer-v0")


def test_windowed_floor_equals_brute_force():
    import random

    from hmlib.morphology import sample_body

    rng = random.Random(1)
    scenes = [build_scene("UpStepper-v0", sample_body(rng)) for _ in range(12)]
    L = TaskLogic("UpStepper-v0", scenes)
    g = np.random.default_rng(0)
    for trial in range(40):
        c = np.c_[g.uniform(-3, 75, 12), g.uniform(-1, 12, 12)]
        if trial % 2:
            c[:, 0] = np.round(c[:, 0] * 2) / 2          # COM on half voxels: boundary cases
        got = L._floor(c)
        for e, s in enumerate(scenes):
            o = s.object("ground")
            tp = (s.pos0[o.p0:o.p1] / 0.1).T               # Evogym's get_floor_obs, literally
            tp = tp[:, tp[0] > c[e, 0] - 5.5]
            tp = tp[:, tp[0] < c[e, 0] + 5.5]
            tp = tp[:, tp[1] < c[e, 1]]
            el = np.zeros(11) - 5 + c[e, 1]
            for i in range(-5, 6):
                m = (tp[0] > c[e, 0] + (i - 0.5)) & (tp[0] < c[e, 0] + (i + 0.5))
                if m.any():
                    el[i + 5] = tp[1, m].max()
            np.testing.assert_array_equal(got[e], np.clip(c[e, 1] - el, 0, 5) * 0.1)
