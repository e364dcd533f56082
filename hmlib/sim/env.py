"""Environments on the Taichi engine: a batched :class:`VecEnv` (what PPO uses) and a
gymnasium env for one body (:func:`make`, Evogym's interface).

Both follow Evogym 2.0.0 exactly (docs/simulator.md): same observations, rewards, terminations,
episode limits (Walker 500, UpStepper 600, Pusher 500, Carrier 500, Catcher 400 steps, as
truncation) and Catcher's random package/peg offsets.
"""
from __future__ import annotations

import random
from typing import Any, Callable, NamedTuple, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces

from hmlib.morphology import validate_body
from hmlib.sim.build import Scene, build_scene, check_task, scene_pos0
from hmlib.sim.tasks import Snapshot, TaskLogic, task_spec

ACTION_LOW, ACTION_HIGH = 0.6, 1.6
CATCHER_OX = (-6, 4)   # random.randint bounds, inclusive
CATCHER_OY = (0, 5)
EngineFactory = Callable[..., Any]


class Obs(NamedTuple):
    """Model inputs of E envs.

    nodes:   [E, 25, 8] float64, per cell of the 5x5 grid (row-major): x of the TL, TR, BL, BR corner
             points, then their y, minus the robot COM (sim units); zeros for empty cells.
    globals: [E, G] float64, Evogym's observation without the relative-position block, same order
             (Walker 2, UpStepper 14, Pusher 6, Carrier 6, Catcher 7).
    com:     [E, 2] float64, the robot's absolute COM (x, y in m: the mean of its point positions as
             ``object_positions("robot", e)`` reports them, what the rewards use); not a model input
             itself: ``hmlib.ppo.ObsNormalizer`` gives it to empty cells with empty_inputs="paper".
             None where the Obs was made without it.
    """
    nodes: np.ndarray
    globals: np.ndarray
    com: np.ndarray | None = None


def draw_catcher_offsets(rng: random.Random) -> tuple[int, int]:
    """One (ox, oy) draw as Evogym's Catcher does: ``randint(-6, 4)`` then ``randint(0, 5)``."""
    ox = rng.randint(*CATCHER_OX)
    oy = rng.randint(*CATCHER_OY)
    return ox, oy


def _default_engine(scenes: Sequence[Scene], arch: str, threads: int | None) -> Any:
    from hmlib.sim.engine import Engine

    return Engine(list(scenes), arch=arch, threads=threads)


def _pad_pos(scenes: Sequence[Scene], pos: Sequence[np.ndarray], n_max: int) -> np.ndarray:
    out = np.zeros((len(pos), n_max, 2))
    for k, p in enumerate(pos):
        out[k, :p.shape[0]] = p
    return out


class _Core:
    """Shared machinery: scenes -> engine + task logic, actions, Catcher offsets, snapshots."""

    def __init__(self, task: str, scenes: list[Scene], arch: str, threads: int | None,
                 engine_factory: EngineFactory | None):
        self.task = task
        self.spec = task_spec(task)
        self.scenes = scenes
        self.E = len(scenes)
        self.n_max = max(s.n_points for s in scenes)
        factory = engine_factory or _default_engine
        self.engine = factory(scenes, arch=arch, threads=threads)
        self.logic = TaskLogic(task, scenes)
        self.n_act = np.array([s.n_actuators for s in scenes], dtype=np.int64)
        self.a_max = int(self.n_act.max())
        self.offsets = np.zeros((self.E, 2), dtype=np.int64)
        self.snap: Snapshot | None = None

    def reset_envs(self, ids: np.ndarray, offsets: np.ndarray | None = None) -> None:
        """Restore envs ``ids`` to their initial state (Catcher: with new offsets [k, 2])."""
        ids = np.asarray(ids, dtype=np.int64)
        if ids.size == 0:
            return
        if self.task == "Catcher-v0" and offsets is not None:
            pos0 = []
            for e, off in zip(ids, offsets):
                p = scene_pos0(self.scenes[e], (int(off[0]), int(off[1])))
                self.offsets[e] = off
                self.logic.set_reference(int(e), p)
                pos0.append(p)
            self.engine.reset(ids, pos0=_pad_pos(self.scenes, pos0, self.n_max))
        else:
            self.engine.reset(ids)

    def read(self) -> Snapshot:
        pos = np.asarray(self.engine.pos)[:, :self.n_max]
        vel = np.asarray(self.engine.vel)[:, :self.n_max]
        self.snap = self.logic.snapshot(pos, vel)
        return self.snap

    def step(self, engine_actions: np.ndarray) -> tuple[Snapshot, np.ndarray, np.ndarray, np.ndarray]:
        """engine_actions [E, A_max] clipped Evogym actions -> (snapshot, reward, terminated, unstable)."""
        if self.snap is None:
            raise RuntimeError("call reset() before step()")
        before = self.snap
        unstable = np.asarray(self.engine.step(engine_actions), dtype=bool).reshape(self.E)
        after = self.read()
        reward, terminated = self.logic.reward(before, after, unstable)
        return after, reward, terminated, unstable

    def object_slice(self, env: int, name: str) -> slice:
        o = self.scenes[env].object(name)
        return slice(o.p0, o.p1)


class VecEnv:
    """Batched Evogym task on the Taichi engine: many bodies x copies, one engine call per step.

    Construction::

        env = VecEnv(task, bodies, copies=1, seed=0, arch="cpu", threads=None)

    * ``task``: one of ``hmlib.TASKS``; ``bodies``: sequence of 5x5 int voxel grids (row 0 = top;
      0 empty, 1 rigid, 2 soft, 3 H-actuator, 4 V-actuator), each connected with an actuator
      (ValueError otherwise). Env e runs ``bodies[e // copies]``; E = ``num_envs`` =
      len(bodies) * copies.
    * ``seed`` seeds the per-env Catcher offset generators (ignored by the other tasks: they are
      deterministic). ``arch`` "cpu" | "cuda"; ``threads``: CPU threads (default HMLIB_THREADS or 2).

    Attributes: ``task``, ``num_envs`` (E), ``body_index`` [E] int, ``global_dim`` (G: Walker 2,
    UpStepper 14, Pusher 6, Carrier 6, Catcher 7), ``max_episode_steps``, ``n_actuators`` [E],
    ``catcher_offsets`` [E, 2] (current offsets), ``episode_step`` [E] (steps in the current
    episode), ``scenes`` (one :class:`~hmlib.sim.build.Scene` per env).

    Methods:

    * ``reset(seed=None) -> Obs``: reset every env (new Catcher offsets drawn per env; ``seed``
      re-seeds the generators) and return the first observation.
    * ``step(actions, raw=False) -> (obs, reward, terminated, truncated, info)``:
      ``actions [E, 25]`` per-cell values (row-major; non-actuator cells ignored). Default:
      policy outputs a, applied as ``clip(1 + a, 0.6, 1.6)`` (the HeteroMorpheus/Evogym-v1
      convention); ``raw=True``: Evogym 2.0 actions, applied as ``clip(a, 0.6, 1.6)``.
      ``reward [E]`` f64, ``terminated [E]`` bool (goal, failure, or unstable simulation: reward
      -3, that env alone ends), ``truncated [E]`` bool (episode limit reached). Ended envs are
      reset at once: ``obs`` holds their new first observation; ``info["final_obs"]`` (Obs of the
      step that ended, for bootstrapping), ``info["done"] [E]`` bool, ``info["episode_return"]
      [E]`` f64 (NaN where not ended), ``info["episode_length"] [E]`` int (0 where not ended),
      ``info["unstable"] [E]`` bool.
    * ``flat_obs() -> list[np.ndarray]``: Evogym's flat observation per env (dims differ by body).
    * ``object_positions(name, env)`` / ``object_velocities(name, env)``: [2, n] of "robot",
      "package", ... in env ``env`` (Evogym's units and rounding).
    * ``reset(seed=None, catcher_offsets=None)``: ``catcher_offsets`` [E, 2] fixes this reset's
      Catcher offsets (e.g. to replay a recording).
    * ``observe() -> Obs``: the current observation again.

    Obs = ``Obs(nodes [E, 25, 8], globals [E, G], com [E, 2])`` (see :class:`Obs`).
    """

    def __init__(self, task: str, bodies: Sequence[np.ndarray], copies: int = 1, seed: int = 0,
                 arch: str = "cpu", threads: int | None = None, engine_factory: EngineFactory | None = None):
        check_task(task)
        if isinstance(bodies, np.ndarray) and bodies.ndim == 2:
            bodies = [bodies]
        if len(bodies) == 0:
            raise ValueError("need at least one body")
        if not isinstance(copies, (int, np.integer)) or copies < 1:
            raise ValueError(f"copies must be a positive integer, got {copies!r}")
        self.bodies = [validate_body(b, shape=(5, 5)) for b in bodies]
        self.task = task
        self.copies = int(copies)
        self.num_envs = len(self.bodies) * self.copies
        self.body_index = np.arange(self.num_envs) // self.copies
        body_scenes = [build_scene(task, b) for b in self.bodies]
        self.scenes = [body_scenes[i] for i in self.body_index]
        self._core = _Core(task, self.scenes, arch, threads, engine_factory)
        spec = self._core.spec
        self.global_dim = spec.global_dim
        self.max_episode_steps = spec.max_episode_steps
        self.n_actuators = self._core.n_act.copy()
        # actuator cells per env, padded with -1: [E, A_max]
        E, A = self.num_envs, self._core.a_max
        self._act_cells = -np.ones((E, A), dtype=np.int64)
        for e, s in enumerate(self.scenes):
            self._act_cells[e, :s.n_actuators] = s.actuator_cells
        self._act_valid = self._act_cells >= 0
        self._act_gather = np.maximum(self._act_cells, 0)
        self.episode_step = np.zeros(E, dtype=np.int64)
        self._episode_return = np.zeros(E)
        self._seed(seed)

    # -- seeding / offsets ------------------------------------------------------------------
    def _seed(self, seed: int | None) -> None:
        ss = np.random.SeedSequence(seed)
        states = ss.generate_state(self.num_envs, dtype=np.uint64)
        self._rngs = [random.Random(int(s)) for s in states]

    def _draw_offsets(self, ids: np.ndarray) -> np.ndarray | None:
        if self.task != "Catcher-v0":
            return None
        return np.array([draw_catcher_offsets(self._rngs[e]) for e in ids], dtype=np.int64).reshape(-1, 2)

    @property
    def catcher_offsets(self) -> np.ndarray:
        return self._core.offsets.copy()

    # -- API --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, catcher_offsets: Any = None) -> Obs:
        """Reset all envs; returns Obs(nodes [E, 25, 8], globals [E, G], com [E, 2]).

        ``seed`` re-seeds the per-env Catcher generators; ``catcher_offsets`` [E, 2] ints sets the
        Catcher offsets of this reset explicitly (later auto-resets draw from the generators)."""
        if seed is not None:
            self._seed(seed)
        ids = np.arange(self.num_envs)
        offsets = self._draw_offsets(ids)
        if catcher_offsets is not None and self.task == "Catcher-v0":
            off = np.asarray(catcher_offsets, dtype=np.int64)
            if off.shape != (self.num_envs, 2):
                raise ValueError(f"catcher_offsets must have shape ({self.num_envs}, 2), got {off.shape}")
            offsets = off
        self._core.reset_envs(ids, offsets)
        self.episode_step[:] = 0
        self._episode_return[:] = 0.0
        return self._obs(self._core.read())

    #: the arrays of :meth:`get_state` that are this VecEnv's own (see :meth:`_state_arrays`)
    STATE_ARRAYS = ("episode_step", "episode_return", "offsets", "robot_ref", "package_ref")
    #: the entries of :meth:`get_state`
    STATE_KEYS = frozenset(STATE_ARRAYS) | {"task", "num_envs", "engine", "rng_version", "rng_words", "rng_gauss"}

    def _state_arrays(self) -> dict[str, np.ndarray]:
        """:data:`STATE_ARRAYS` -> the live arrays they name (episode counters and returns, Catcher
        offsets and orientation references)."""
        core = self._core
        return {"episode_step": self.episode_step, "episode_return": self._episode_return,
                "offsets": core.offsets, "robot_ref": core.logic.robot_ref, "package_ref": core.logic.package_ref}

    def get_state(self) -> dict[str, Any]:
        """Everything the next :meth:`step` depends on, as numpy arrays and plain types: the
        engine's arrays, the episode counters and returns, the Catcher offsets and references, and
        the per-env generators (``rng_words`` [E, 625]). :meth:`set_state` restores it."""
        if self._core.snap is None:
            raise RuntimeError("call reset() first")
        rng = [r.getstate() for r in self._rngs]                      # (version, 625 ints, gauss_next)
        return {
            "task": self.task, "num_envs": self.num_envs,
            "engine": self._core.engine.get_state(),
            **{name: a.copy() for name, a in self._state_arrays().items()},
            "rng_version": int(rng[0][0]),
            "rng_words": np.array([st[1] for st in rng], dtype=np.int64),
            "rng_gauss": [st[2] for st in rng],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`get_state` of a VecEnv over the same task and bodies (and copies).
        ValueError, this env unchanged, for a state of another task, env count or scenes."""
        if state.get("task") != self.task or state.get("num_envs") != self.num_envs:
            raise ValueError(f"the env state is of {state.get('task')!r} with {state.get('num_envs')} envs, "
                             f"this VecEnv {self.task!r} with {self.num_envs}")
        missing = sorted(self.STATE_KEYS - set(state))
        if missing:
            raise ValueError(f"the env state lacks {missing}")
        arrays = self._state_arrays()
        for name, ref in arrays.items():
            if tuple(state[name].shape) != ref.shape:
                raise ValueError(f"env state {name!r} has shape {tuple(state[name].shape)}, this VecEnv's "
                                 f"{ref.shape}")
        words = state["rng_words"]
        if tuple(words.shape) != (self.num_envs, 625):
            raise ValueError(f"env state 'rng_words' has shape {tuple(words.shape)}")
        self._core.engine.set_state(state["engine"])
        for name, ref in arrays.items():
            ref[...] = np.asarray(state[name])
        version = int(state["rng_version"])
        for r, w, g in zip(self._rngs, np.asarray(words).tolist(), state["rng_gauss"]):
            r.setstate((version, tuple(w), g))
        self._core.read()

    def observe(self) -> Obs:
        """The current observation (after the last reset/step)."""
        if self._core.snap is None:
            raise RuntimeError("call reset() first")
        return self._obs(self._core.snap)

    def flat_obs(self) -> list[np.ndarray]:
        """Evogym's flat observation of every env (list of E arrays [dim_e])."""
        if self._core.snap is None:
            raise RuntimeError("call reset() first")
        return self._core.logic.flat_obs(self._core.snap)

    def object_positions(self, name: str, env: int) -> np.ndarray:
        """[2, n] positions of object ``name`` in env ``env`` (m, as Evogym reports them)."""
        pos = np.asarray(self._core.engine.pos)[env, self._core.object_slice(env, name)]
        return ((pos / 0.1) * 0.1).T.copy()

    def object_velocities(self, name: str, env: int) -> np.ndarray:
        """[2, n] RK4 velocities of object ``name`` in env ``env`` (m/s)."""
        vel = np.asarray(self._core.engine.vel)[env, self._core.object_slice(env, name)]
        return ((vel / 0.1) * 0.1).T.copy()

    def _obs(self, snap: Snapshot) -> Obs:
        logic = self._core.logic
        return Obs(logic.nodes(snap), logic.globals(snap), snap.robot_com.copy())

    def engine_actions(self, actions: Any, raw: bool = False) -> np.ndarray:
        """Per-cell actions [E, 25] -> clipped Evogym actions at the actuators [E, A_max]."""
        a = np.asarray(actions)
        if a.shape != (self.num_envs, 25):
            raise ValueError(f"actions must have shape ({self.num_envs}, 25), got {a.shape}")
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"actions must be numbers, got dtype {a.dtype}")
        a = a.astype(np.float64)
        if np.isnan(a).any():
            raise ValueError("actions contain NaN")
        vals = np.take_along_axis(a, self._act_gather, axis=1)
        if not raw:
            vals = 1.0 + vals
        vals = np.clip(vals, ACTION_LOW, ACTION_HIGH)
        return np.where(self._act_valid, vals, 1.0)

    def step(self, actions: Any, raw: bool = False) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every env one step; see the class docstring for shapes and auto-reset."""
        eng = self.engine_actions(actions, raw=raw)
        snap, reward, terminated, unstable = self._core.step(eng)
        self.episode_step += 1
        self._episode_return += reward
        truncated = (self.episode_step >= self.max_episode_steps) & ~terminated
        done = terminated | truncated
        obs = self._obs(snap)
        ep_ret = np.full(self.num_envs, np.nan)
        ep_len = np.zeros(self.num_envs, dtype=np.int64)
        info: dict[str, Any] = {"done": done, "unstable": unstable, "final_obs": obs}
        if done.any():
            ids = np.flatnonzero(done)
            ep_ret[ids] = self._episode_return[ids]
            ep_len[ids] = self.episode_step[ids]
            self._core.reset_envs(ids, self._draw_offsets(ids))
            self.episode_step[ids] = 0
            self._episode_return[ids] = 0.0
            new = self._core.read()
            fresh = self._obs(new)
            nodes = obs.nodes.copy()
            glob = obs.globals.copy()
            com = obs.com.copy()
            nodes[ids] = fresh.nodes[ids]
            glob[ids] = fresh.globals[ids]
            com[ids] = fresh.com[ids]
            obs = Obs(nodes, glob, com)
        info["episode_return"] = ep_ret
        info["episode_length"] = ep_len
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        """Free the engine's Taichi memory (field storage); the VecEnv is unusable afterwards."""
        close = getattr(self._core.engine, "close", None)
        if close is not None:
            close()


class EvogymEnv(gymnasium.Env):
    """One body on one task, with Evogym 2.0's interface (use :func:`make`).

    observation_space: Box(-100, 100, (dim,)) with Evogym's flat observation (dim = G + 2n);
    action_space: Box(0.6, 1.6, (n_actuators,)), one value per actuator in row-major order,
    clipped to the box. ``step`` returns (obs, reward, terminated, False, {}); ``make`` adds the
    episode limit as truncation. ``reset(seed, options)``: Catcher draws new package/peg offsets
    like Evogym (``random.Random(seed)``: the constructor's pair is skipped, the reset's pair is
    used, as ``random.seed(s); gym.make("Catcher-v0"); env.reset(seed=s)`` does);
    ``options={"catcher_offsets": (ox, oy)}`` sets them.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str, body: Any, connections: Any = None, arch: str = "cpu",
                 threads: int | None = None, engine_factory: EngineFactory | None = None):
        check_task(task)
        self.task = task
        self.body = validate_body(body)
        self.scene = build_scene(task, self.body, connections)
        self._core = _Core(task, [self.scene], arch, threads, engine_factory)
        n = self.scene.n_robot_points
        dim = self._core.spec.obs_dim(n)
        self.observation_space = spaces.Box(low=-100.0, high=100.0, shape=(dim,), dtype=np.float64)
        self.action_space = spaces.Box(low=ACTION_LOW, high=ACTION_HIGH, shape=(self.scene.n_actuators,),
                                       dtype=np.float64)
        self.max_episode_steps = self._core.spec.max_episode_steps
        self._py_random: random.Random | None = None

    @property
    def catcher_offsets(self) -> tuple[int, int]:
        o = self._core.offsets[0]
        return int(o[0]), int(o[1])

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        offsets = None
        if self.task == "Catcher-v0":
            if options and "catcher_offsets" in options:
                off = tuple(int(v) for v in options["catcher_offsets"])
                if len(off) != 2:
                    raise ValueError("catcher_offsets must be (ox, oy)")
                offsets = np.array([off])
            else:
                if seed is not None:
                    self._py_random = random.Random(seed)
                    draw_catcher_offsets(self._py_random)          # Evogym's constructor draw
                elif self._py_random is None:
                    self._py_random = random.Random(int(self.np_random.integers(2**63)))
                offsets = np.array([draw_catcher_offsets(self._py_random)])
        self._core.reset_envs(np.array([0]), offsets)
        snap = self._core.read()
        return self._core.logic.flat_obs(snap)[0], {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.asarray(action, dtype=np.float64).reshape(-1) if np.ndim(action) <= 1 else np.asarray(action)
        if a.shape != (self.scene.n_actuators,):
            raise ValueError(f"action must have shape ({self.scene.n_actuators},), got {np.shape(action)}")
        if np.isnan(a).any():
            raise ValueError("action contains NaN")
        a = np.clip(a, ACTION_LOW, ACTION_HIGH)
        a = np.where(np.abs(a) < 1e-8, 0.0, a)
        snap, reward, terminated, unstable = self._core.step(a[None, :])
        obs = self._core.logic.flat_obs(snap)[0]
        return obs, float(reward[0]), bool(terminated[0]), False, {"unstable": bool(unstable[0])}

    def object_positions(self, name: str) -> np.ndarray:
        """[2, n] positions of object ``name`` ("robot", "ground", "package", "peg1", "peg2") in m,
        as Evogym's ``object_pos_at_time`` reports them."""
        pos = np.asarray(self._core.engine.pos)[0, self._core.object_slice(0, name)]
        return ((pos / 0.1) * 0.1).T.copy()

    def object_velocities(self, name: str) -> np.ndarray:
        """[2, n] RK4 velocities of object ``name`` in m/s (Evogym's ``object_vel_at_time``)."""
        vel = np.asarray(self._core.engine.vel)[0, self._core.object_slice(0, name)]
        return ((vel / 0.1) * 0.1).T.copy()


def make(task_id: str, body: Any, connections: Any = None, *, arch: str = "cpu", threads: int | None = None,
         engine_factory: EngineFactory | None = None) -> gymnasium.Env:
    """Evogym-like env of ``task_id`` for one ``body`` ((H, W) voxel codes, row 0 = top), with the
    registered episode limit as truncation (gymnasium TimeLimit). ValueError for an unknown task
    (the message lists the known ones) or an invalid body."""
    env = EvogymEnv(task_id, body, connections, arch=arch, threads=threads, engine_factory=engine_factory)
    return gymnasium.wrappers.TimeLimit(env, max_episode_steps=env.max_episode_steps)
