"""VecEnv and make(): API, validation, auto-reset, Catcher offsets (engine-free, with a fake engine).

The last tests check parity with the Evogym recordings through the real Taichi engine.
"""
from __future__ import annotations

import numpy as np
import pytest

import hmlib
from conftest import ALL_CASES, golden_initial, task_of
from hmlib.sim.env import Obs, VecEnv, make


class FakeEngine:
    """Stand-in with the Engine contract: robot points drift in x by 0.01 * (mean action - 1)."""

    unstable_envs: set[int] = set()

    def __init__(self, scenes, arch="cpu", threads=None):
        self.scenes = scenes
        self.E = len(scenes)
        self.N = max(s.n_points for s in scenes)
        self.pos0 = np.zeros((self.E, self.N, 2))
        for e, s in enumerate(scenes):
            self.pos0[e, :s.n_points] = s.pos0
        self.pos = self.pos0.copy()
        self.vel = np.zeros_like(self.pos)
        self.last_actions = None

    def reset(self, env_ids, pos0=None):
        env_ids = np.asarray(env_ids)
        if pos0 is not None:
            self.pos0[env_ids] = pos0[:, :self.N]
        self.pos[env_ids] = self.pos0[env_ids]
        self.vel[env_ids] = 0.0

    def get_state(self):
        return {"pos": self.pos.copy(), "vel": self.vel.copy(), "pos0": self.pos0.copy()}

    def set_state(self, state):
        if state["pos"].shape != self.pos.shape:
            raise ValueError("engine state comes from other scenes")
        self.pos[...], self.vel[...], self.pos0[...] = state["pos"], state["vel"], state["pos0"]

    def step(self, actions):
        self.last_actions = actions.copy()
        unstable = np.zeros(self.E, bool)
        for e, s in enumerate(self.scenes):
            if e in self.unstable_envs:
                unstable[e] = True
                continue
            n = s.n_robot_points
            dx = 0.01 * (actions[e, :s.n_actuators].mean() - 1.0)
            self.pos[e, :n, 0] += dx
            self.vel[e, :n, 0] = dx / 0.003
        return unstable


@pytest.fixture(autouse=True)
def _no_unstable():
    FakeEngine.unstable_envs = set()
    yield
    FakeEngine.unstable_envs = set()


BODY_A = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 3, 3, 3]])
BODY_B = np.array([[0, 0, 0, 0, 0], [0, 1, 4, 0, 0], [0, 2, 3, 2, 0], [0, 1, 0, 1, 0], [0, 1, 0, 1, 0]])


def test_vecenv_shapes_and_mapping():
    env = VecEnv("Pusher-v0", [BODY_A, BODY_B], copies=3, engine_factory=FakeEngine)
    assert env.num_envs == 6 and list(env.body_index) == [0, 0, 0, 1, 1, 1]
    assert env.global_dim == 6 and env.max_episode_steps == 500
    obs = env.reset()
    assert isinstance(obs, Obs)
    assert obs.nodes.shape == (6, 25, 8) and obs.globals.shape == (6, 6)
    assert (obs.nodes[3, 0] == 0).all() and (obs.nodes[3, 6] != 0).any()
    flat = env.flat_obs()
    assert [f.shape[0] for f in flat] == [6 + 72] * 3 + [6 + 2 * env.scenes[3].n_robot_points] * 3
    a = np.zeros((6, 25))
    a[:, 7] = 0.3
    env.step(a)
    eng = env._core.engine.last_actions
    assert eng.shape == (6, 25)
    # BODY_B actuators: cells 7 (V) and 12 (H) -> actions [1.3, 1.0]; padding 1.0
    np.testing.assert_allclose(eng[3, :2], [1.3, 1.0])
    np.testing.assert_allclose(eng[3, 2:], 1.0)
    env.step(np.full((6, 25), 5.0))
    assert (env._core.engine.last_actions[:3] == 1.6).all()
    env.step(np.full((6, 25), 0.2), raw=True)
    assert (env._core.engine.last_actions[:3] == 0.6).all()


def test_vecenv_globals_are_flat_obs_without_rel_block():
    for task in hmlib.TASKS:
        env = VecEnv(task, [BODY_A, BODY_B], engine_factory=FakeEngine)
        obs = env.reset()
        obs, *_ = env.step(np.full((2, 25), 0.4))
        flat = env.flat_obs()
        for e in range(2):
            n = env.scenes[e].n_robot_points
            f = flat[e]
            if task == "UpStepper-v0":
                g = np.r_[f[:3], f[3 + 2 * n:]]
                rel = f[3:3 + 2 * n]
            else:
                g = f[:env.global_dim]
                rel = f[env.global_dim:]
            np.testing.assert_array_equal(obs.globals[e], g)
            # every node feature is one of the relative-position values
            vals = set(np.round(rel, 15))
            nz = obs.nodes[e][np.abs(obs.nodes[e]).sum(1) > 0]
            assert set(np.round(nz.ravel(), 15)) <= vals


def test_truncation_and_auto_reset():
    env = VecEnv("Walker-v0", [BODY_A], copies=2, engine_factory=FakeEngine)
    env.max_episode_steps = 3
    obs0 = env.reset()
    total = np.zeros(2)
    for k in range(3):
        obs, r, term, trunc, info = env.step(np.full((2, 25), 0.5))
        total += r
        assert not term.any()
    assert trunc.all() and info["done"].all()
    np.testing.assert_allclose(info["episode_return"], total)
    assert list(info["episode_length"]) == [3, 3]
    np.testing.assert_array_equal(obs.nodes, obs0.nodes)            # auto-reset obs
    assert not np.array_equal(info["final_obs"].globals, obs.globals)
    assert (env.episode_step == 0).all()


def test_unstable_env_ends_alone():
    env = VecEnv("Walker-v0", [BODY_A, BODY_B], engine_factory=FakeEngine)
    env.reset()
    prev, *_ = env.step(np.full((2, 25), 0.5))
    FakeEngine.unstable_envs = {1}
    obs, r, term, trunc, info = env.step(np.full((2, 25), 0.5))
    assert r[1] == -3.0 and term[1] and info["unstable"][1] and info["done"][1]
    assert not term[0] and r[0] != -3.0
    # the ended step's observation repeats the previous one (Evogym rule)
    np.testing.assert_array_equal(info["final_obs"].nodes[1], prev.nodes[1])
    np.testing.assert_array_equal(info["final_obs"].globals[1], prev.globals[1])
    assert info["episode_length"][1] == 2 and info["episode_length"][0] == 0
    assert np.isnan(info["episode_return"][0])
    assert abs(info["episode_return"][1] - (-3.0 + 0.01 * 0.5)) < 1e-12
    assert env.episode_step.tolist() == [2, 0]


def test_catcher_offsets_per_env_and_seeding():
    env = VecEnv("Catcher-v0", [BODY_A], copies=4, seed=3, engine_factory=FakeEngine)
    env.reset()
    off1 = env.catcher_offsets
    assert ((off1[:, 0] >= -6) & (off1[:, 0] <= 4) & (off1[:, 1] >= 0) & (off1[:, 1] <= 5)).all()
    env2 = VecEnv("Catcher-v0", [BODY_A], copies=4, seed=3, engine_factory=FakeEngine)
    env2.reset()
    np.testing.assert_array_equal(off1, env2.catcher_offsets)
    env.reset()
    off2 = env.catcher_offsets
    env.reset(seed=3)
    np.testing.assert_array_equal(env.catcher_offsets, off1)
    assert not np.array_equal(off1, off2)
    # package positions follow the offsets
    e = 0
    o = env.scenes[e].object("package")
    pkg = env._core.engine.pos[e, o.p0:o.p1]
    ox, oy = env.catcher_offsets[e]
    np.testing.assert_allclose(pkg[0] / 0.1, (21 + ox, 43 + oy), atol=1e-9)


@pytest.mark.parametrize("case", [c for c in ALL_CASES if task_of(c) == "Catcher-v0"])
def test_make_catcher_seed_reproduces_evogym_offsets(case):
    g = golden_initial()[case]
    env = make("Catcher-v0", g["body"], engine_factory=FakeEngine)
    obs, info = env.reset(seed=int(g["seed"]))
    assert env.unwrapped.catcher_offsets == tuple(int(v) for v in g["offsets"])
    np.testing.assert_array_equal(obs, g["obs0"])
    obs, _ = env.reset(options={"catcher_offsets": (0, 0)})
    assert env.unwrapped.catcher_offsets == (0, 0)


@pytest.mark.parametrize("case", [c for c in ALL_CASES if "sample0__random" in c])
def test_make_spaces_and_initial_obs(case):
    g = golden_initial()[case]
    t = task_of(case)
    env = make(t, g["body"], engine_factory=FakeEngine)
    obs, _ = env.reset(seed=int(g["seed"]))
    np.testing.assert_array_equal(obs, g["obs0"])
    assert env.observation_space.shape == obs.shape
    n_act = int(np.isin(g["body"], (3, 4)).sum())
    assert env.action_space.shape == (n_act,)
    assert env.action_space.low[0] == 0.6 and env.action_space.high[0] == 1.6
    np.testing.assert_array_equal(env.unwrapped.object_positions("robot"), g["robot_pos0"])
    assert env.unwrapped.object_velocities("robot").shape == g["robot_pos0"].shape
    if "package_pos0" in g:
        np.testing.assert_array_equal(env.unwrapped.object_positions("package"), g["package_pos0"])
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert obs.shape == env.observation_space.shape and isinstance(r, float)


def test_make_time_limit():
    env = make("Catcher-v0", BODY_A, engine_factory=FakeEngine)
    env.reset(seed=0)
    for k in range(400):
        _, _, term, trunc, _ = env.step(np.ones(25))
        assert not term
    assert trunc


def test_hmlib_make_forwards():
    env = hmlib.make("Walker-v0", BODY_B, engine_factory=FakeEngine)
    obs, _ = env.reset()
    assert obs.shape == (2 + 2 * env.unwrapped.scene.n_robot_points,)


@pytest.mark.parametrize("bad, msg", [
    (np.zeros((5, 5)), "empty"),
    (np.full((4, 5), 3), "shape"),
    (np.array([[3, 0, 0, 0, 3]] + [[0] * 5] * 4), "disconnected"),
    (np.full((5, 5), 1), "actuator"),
    (np.full((5, 5), 7), "unknown voxel"),
    (np.full((5, 5), 3.5), "integer"),
])
def test_vecenv_rejects_bad_bodies(bad, msg):
    with pytest.raises(ValueError, match=msg):
        VecEnv("Walker-v0", [bad], engine_factory=FakeEngine)


def test_unknown_task_lists_known():
    with pytest.raises(ValueError, match="UpStepper-v0"):
        VecEnv("Swimmer-v0", [BODY_A], engine_factory=FakeEngine)
    with pytest.raises(ValueError, match="Catcher-v0"):
        make("Swimmer-v0", BODY_A, engine_factory=FakeEngine)


def test_bad_actions():
    env = VecEnv("Walker-v0", [BODY_A, BODY_B], engine_factory=FakeEngine)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 24)))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(25))
    a = np.zeros((2, 25))
    a[1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(a)
    e1 = make("Walker-v0", BODY_B, engine_factory=FakeEngine)
    e1.reset()
    with pytest.raises(ValueError, match="shape"):
        e1.step(np.ones(5))
    with pytest.raises(ValueError, match="NaN"):
        e1.step(np.array([np.nan, 1.0]))


def test_step_before_reset_fails():
    env = VecEnv("Walker-v0", [BODY_A], engine_factory=FakeEngine)
    with pytest.raises(RuntimeError):
        env.step(np.zeros((1, 25)))


# --- parity with Evogym through the Taichi engine -------------------------------------------
from conftest import GOLDEN_CASES, golden_case  # noqa: E402

TOL_10, TOL_100 = 1e-9, 1e-6


def _check_step(k, got, want):
    tol = TOL_10 if k < 10 else TOL_100
    assert np.abs(got - want).max() <= tol, (k, np.abs(got - want).max())


@pytest.mark.parametrize("case", GOLDEN_CASES)
def test_make_parity_with_evogym(case):
    d = golden_case(case)
    env = make(task_of(case), d["body"])
    obs, _ = env.reset(seed=int(d["seed"]))                 # Catcher: offsets from the seed
    np.testing.assert_array_equal(obs, d["obs"][0])
    u = env.unwrapped
    for k in range(d["actions"].shape[0]):
        obs, r, term, trunc, _ = env.step(d["actions"][k])
        _check_step(k, u.object_positions("robot"), d["robot_pos"][k + 1])
        _check_step(k, u.object_velocities("robot"), d["robot_vel"][k + 1])
        if "package_pos" in d:
            _check_step(k, u.object_positions("package"), d["package_pos"][k + 1])
        _check_step(k, obs, d["obs"][k + 1])
        _check_step(k, np.array([r]), d["reward"][k:k + 1])
        assert term == d["terminated"][k] and trunc == d["truncated"][k]


def _cell_actions(body, acts):
    """Evogym actions per actuator [T, n_act] -> per-cell [T, 25] (raw=True layout)."""
    flat = np.asarray(body).reshape(-1)
    cells = np.flatnonzero(np.isin(flat, (3, 4)))
    out = np.ones((acts.shape[0], flat.size))
    out[:, cells] = acts
    return out


@pytest.mark.parametrize("task", hmlib.TASKS)
def test_vecenv_parity_mixed_bodies(task):
    cases = [c for c in GOLDEN_CASES if task_of(c) == task]
    ds = [golden_case(c) for c in cases]
    env = VecEnv(task, [d["body"] for d in ds], copies=2)
    E = env.num_envs
    offsets = np.array([ds[i]["offsets"] for i in env.body_index])
    obs = env.reset(catcher_offsets=offsets)
    for e in range(E):
        np.testing.assert_array_equal(env.flat_obs()[e], ds[env.body_index[e]]["obs"][0])
    acts = [_cell_actions(d["body"], d["actions"]) for d in ds]
    T = min(d["actions"].shape[0] for d in ds)
    for k in range(T):
        a = np.stack([acts[i][k] for i in env.body_index])
        obs, r, term, trunc, info = env.step(a, raw=True)
        flat = env.flat_obs()
        for e in range(E):
            d = ds[env.body_index[e]]
            _check_step(k, env.object_positions("robot", e), d["robot_pos"][k + 1])
            if "package_pos" in d:
                _check_step(k, env.object_positions("package", e), d["package_pos"][k + 1])
            _check_step(k, flat[e], d["obs"][k + 1])
            _check_step(k, r[e:e + 1], d["reward"][k:k + 1])
            assert term[e] == d["terminated"][k]
        # copies of one body stay identical
        for e in range(0, E, 2):
            np.testing.assert_array_equal(obs.nodes[e], obs.nodes[e + 1])


def test_vecenv_auto_reset_with_engine():
    d = golden_case(GOLDEN_CASES[0])
    env = VecEnv(task_of(GOLDEN_CASES[0]), [d["body"], BODY_B])
    env.max_episode_steps = 4
    first = env.reset()
    a = np.random.default_rng(0).uniform(-0.4, 0.6, size=(2, 25))
    for k in range(4):
        obs, r, term, trunc, info = env.step(a)
    assert trunc.all() and list(info["episode_length"]) == [4, 4]
    np.testing.assert_array_equal(obs.nodes, first.nodes)
    np.testing.assert_array_equal(obs.globals, first.globals)
    assert not np.array_equal(info["final_obs"].nodes, first.nodes)


def test_obs_com_is_the_mean_of_the_robot_points():
    """Obs.com [E, 2] is the mean of the robot's point positions (``object_positions``), the COM the
    node features are relative to; an auto-reset env gets its fresh COM, final_obs keeps the last."""
    env = VecEnv("Walker-v0", [BODY_A, BODY_B], threads=1)
    env.max_episode_steps = 3
    first = env.reset()
    rng = np.random.default_rng(0)
    for k in range(3):
        obs, r, term, trunc, info = env.step(rng.uniform(-0.4, 0.6, size=(2, 25)))
        assert obs.com.shape == (2, 2) and info["final_obs"].com.shape == (2, 2)
        for e in range(2):
            pts = env.object_positions("robot", e)                         # [2, n]
            np.testing.assert_allclose(obs.com[e], pts.mean(axis=1), rtol=0, atol=1e-14)
            corners = env.scenes[e].robot_cell_corners                     # [25, 4], -1 for empty cells
            full = corners[:, 0] >= 0
            np.testing.assert_allclose(obs.nodes[e, full, :4] + obs.com[e, 0], pts[0][corners[full]], atol=1e-14)
            np.testing.assert_allclose(obs.nodes[e, full, 4:] + obs.com[e, 1], pts[1][corners[full]], atol=1e-14)
    assert trunc.all()
    np.testing.assert_array_equal(obs.com, first.com)
    assert not np.allclose(info["final_obs"].com, first.com)
    env.close()


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("task", hmlib.TASKS)
def test_gymnasium_env_checker(task):
    from gymnasium.utils.env_checker import check_env

    check_env(make(task, BODY_B).unwrapped, skip_render_check=True)


def test_make_accepts_other_body_shapes():
    env = make("Walker-v0", np.array([[3, 3, 3, 3, 3, 3, 3]]))
    obs, _ = env.reset()
    assert obs.shape == (2 + 2 * 16,) and env.action_space.shape == (7,)
    for _ in range(3):
        obs, r, term, trunc, _ = env.step(np.full(7, 1.3))
    assert np.isfinite(obs).all() and not term
    with pytest.raises(ValueError, match="shape"):
        VecEnv("Walker-v0", [np.array([[3, 3, 3, 3, 3, 3, 3]])])


def test_vecenv_state_continues_bit_for_bit_across_auto_resets():
    """Catcher (offsets drawn from per-env generators at every auto-reset): a VecEnv handed another's
    state mid-episode gives the same observations, rewards and ends from there on."""
    bodies = [BODY_A, BODY_B]
    a, b = VecEnv("Catcher-v0", bodies, copies=2, seed=4), VecEnv("Catcher-v0", bodies, copies=2, seed=9)
    for env in (a, b):
        env.max_episode_steps = 5
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.4, 0.6, size=(20, a.num_envs, 25))
    a.reset(seed=4)
    b.reset(seed=9)
    for t in range(7):
        a.step(acts[t])
        b.step(acts[-1 - t])
    state = a.get_state()
    ref = [a.step(acts[t]) for t in range(7, 20)]
    b.set_state(state)
    np.testing.assert_array_equal(b.catcher_offsets, state["offsets"])
    for t, (obs, r, term, trunc, info) in zip(range(7, 20), ref):
        got = b.step(acts[t])
        np.testing.assert_array_equal(got[0].nodes, obs.nodes)
        np.testing.assert_array_equal(got[0].globals, obs.globals)
        np.testing.assert_array_equal(got[1], r)
        np.testing.assert_array_equal(got[3], trunc)
        np.testing.assert_array_equal(got[4]["episode_return"], info["episode_return"])
    assert sum(int(x[3].sum()) for x in ref) >= a.num_envs       # auto-resets happened after the hand-over


def test_vecenv_refuses_a_state_of_another_task_or_size():
    a = VecEnv("Walker-v0", [BODY_A], copies=2, engine_factory=FakeEngine)
    b = VecEnv("Pusher-v0", [BODY_A], copies=2, engine_factory=FakeEngine)
    c = VecEnv("Walker-v0", [BODY_A], copies=3, engine_factory=FakeEngine)
    for env in (a, b, c):
        env.reset(seed=0)
    with pytest.raises(ValueError, match="'Pusher-v0' with 2 envs, this VecEnv 'Walker-v0'"):
        a.set_state(b.get_state())
    with pytest.raises(ValueError, match="with 3 envs"):
        a.set_state(c.get_state())
    state = a.get_state()
    del state["rng_words"]
    with pytest.raises(ValueError, match="lacks \\['rng_words'\\]"):
        a.set_state(state)
