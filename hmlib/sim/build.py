"""Scene construction: voxel grids -> points, springs and boxels, in Evogym's exact order.

This reproduces Evogym's ``ObjectCreator::read_object_from_array`` (simulator spec §1-2):

* objects are loaded robot first, then the others sorted by name (ground, package, peg1, peg2);
* within an object, non-empty cells are visited in row-major order of the top-down grid and
  corner points are shared with already-visited 4-connected neighbours (TL, TR, BL, BR);
* side springs (top, bot, left, right) are created during the same scan, the two diagonals
  (TR->BL, TL->BR) of every cell in a second scan, where soft/actuator cells also overwrite the
  stiffness of their four side springs;
* surface springs are re-oriented so that their normal ``(-(b-a).y, (b-a).x)`` points outward.

Everything is plain numpy; one :class:`Scene` describes one environment's world.
Units are sim units: one voxel = 0.1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from hmlib.morphology import full_connectivity, validate_body

# --- constants (ObjectCreator.h) ----------------------------------------------------------
CELL_SIZE = 0.1
EMPTY, RIGID, SOFT, H_ACT, V_ACT, FIXED = 0, 1, 2, 3, 4, 5
RIGID_MAIN_K = 3e8 / 3.5
RIGID_DIAG_K = RIGID_MAIN_K / 2.0
ACT_MAIN_K = 3e8 / 5.0
ACT_DIAG_K = ACT_MAIN_K / 2.0
SOFT_MAIN_K = 3e8 / 6.0
SOFT_DIAG_K = SOFT_MAIN_K / 4.0
MAIN_K = {RIGID: RIGID_MAIN_K, FIXED: RIGID_MAIN_K, SOFT: SOFT_MAIN_K, H_ACT: ACT_MAIN_K, V_ACT: ACT_MAIN_K}
DIAG_K = {RIGID: RIGID_DIAG_K, FIXED: RIGID_DIAG_K, SOFT: SOFT_DIAG_K, H_ACT: ACT_DIAG_K, V_ACT: ACT_DIAG_K}
SIDE_L0 = abs(CELL_SIZE)
DIAG_L0 = math.sqrt(CELL_SIZE * CELL_SIZE + CELL_SIZE * CELL_SIZE)

# side indices as used in box_edges / box_edge_surface
TOP, RIGHT, BOTTOM, LEFT = 0, 1, 2, 3

ROBOT_POS: dict[str, tuple[int, int]] = {
    "Walker-v0": (1, 1), "UpStepper-v0": (1, 1), "Pusher-v0": (1, 1), "Carrier-v0": (1, 1),
    "Catcher-v0": (22, 1),
}
TASK_IDS: tuple[str, ...] = tuple(ROBOT_POS)


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene.

    Points [p0, p1), springs [s0, s1) and boxels [b0, b1) are contiguous global ranges.
    ``origin`` is the voxel position (x, y) of the object's grid's bottom-left cell; ``H, W`` the
    grid size (top-down grid, row 0 = top).
    """
    name: str
    p0: int
    p1: int
    b0: int
    b1: int
    s0: int
    s1: int
    is_robot: bool
    all_fixed: bool
    W: int
    H: int
    origin: tuple[int, int]


@dataclass(frozen=True)
class Scene:
    """One environment's world (see the module docstring). Shapes:

    N points, S springs, Bx boxels (every non-empty cell of every object, load order, scan order).
    """
    task: str
    pos0: np.ndarray              # [N, 2] float64 initial positions
    fixed: np.ndarray             # [N] bool
    spring_ab: np.ndarray         # [S, 2] int32 point indices (surface springs re-oriented)
    spring_L0: np.ndarray         # [S] float64
    spring_k: np.ndarray          # [S] float64
    spring_act: np.ndarray        # [S, 2] int32 actuator indices touching the spring, -1 = none
    box_corners: np.ndarray       # [Bx, 4] int32 point indices TL, TR, BR, BL
    box_edges: np.ndarray         # [Bx, 4] int32 spring indices top, right, bottom, left
    box_edge_surface: np.ndarray  # [Bx, 4] bool: that side has no connection
    box_surface: np.ndarray       # [Bx] bool
    box_type: np.ndarray          # [Bx] int8 voxel type 1..5
    box_object: np.ndarray        # [Bx] int32 object index
    box_cell: np.ndarray          # [Bx, 2] int32 (row, col) in the object's top-down grid
    objects: tuple[SceneObject, ...]
    n_robot_points: int
    n_actuators: int
    robot_cell_corners: np.ndarray  # [H*W, 4] point index of TL, TR, BL, BR per robot cell, -1 empty
    actuator_cells: np.ndarray    # [n_act] int32 flat row-major robot cell index of each actuator
    body: np.ndarray              # [H, W] int64 robot body

    @property
    def n_points(self) -> int:
        return int(self.pos0.shape[0])

    @property
    def n_springs(self) -> int:
        return int(self.spring_ab.shape[0])

    @property
    def n_boxels(self) -> int:
        return int(self.box_type.shape[0])

    def object(self, name: str) -> SceneObject:
        """The object called ``name``; ValueError if absent."""
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise ValueError(f"scene has no object {name!r}; objects: {[o.name for o in self.objects]}")


# --- worlds ---------------------------------------------------------------------------------
# An object spec: (name, top-down type grid [H, W], connection pairs (2, k) or None = full,
# origin (x, y) of the grid's bottom-left cell in voxels).

def _rect(types: int, h: int, w: int) -> np.ndarray:
    return np.full((h, w), types, dtype=np.int64)


def _ground_flat() -> np.ndarray:
    return _rect(FIXED, 1, 100)


# UpStepper-v0.json: one-voxel-thick staircase, (row y from the bottom, x0, x1 inclusive)
UPSTEPPER_ROWS: tuple[tuple[int, int, int], ...] = (
    (0, 0, 20), (1, 20, 29), (2, 29, 36), (3, 36, 42), (4, 42, 47),
    (5, 47, 51), (6, 51, 55), (7, 55, 61), (8, 61, 69),
)


def _ground_upstepper() -> np.ndarray:
    h = 1 + max(r[0] for r in UPSTEPPER_ROWS)
    w = 1 + max(r[2] for r in UPSTEPPER_ROWS)
    grid = np.zeros((h, w), dtype=np.int64)
    for y, x0, x1 in UPSTEPPER_ROWS:
        grid[h - 1 - y, x0:x1 + 1] = FIXED
    return grid


def world_objects(task: str, catcher_offsets: tuple[int, int] = (0, 0)) -> list[tuple[str, np.ndarray, tuple[int, int]]]:
    """The task's non-robot objects as (name, top-down grid [H, W], origin (x, y)), all fully
    4-connected (as in every Evogym world file of the five tasks)."""
    if task in ("Walker-v0",):
        return [("ground", _ground_flat(), (0, 0))]
    if task == "UpStepper-v0":
        return [("ground", _ground_upstepper(), (0, 0))]
    if task == "Pusher-v0":
        return [("ground", _ground_flat(), (0, 0)), ("package", _rect(SOFT, 2, 3), (8, 1))]
    if task == "Carrier-v0":
        return [("ground", _ground_flat(), (0, 0)), ("package", _rect(SOFT, 2, 3), (3, 6))]
    if task == "Catcher-v0":
        ox, oy = (int(v) for v in catcher_offsets)
        return [("ground", _ground_flat(), (0, 0)),
                ("package", _rect(SOFT, 2, 3), (21 + ox, 41 + oy)),
                ("peg1", _rect(FIXED, 1, 5), (17 + ox, 39 + oy)),
                ("peg2", _rect(FIXED, 1, 5), (19 + ox, 25 + oy))]
    raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASK_IDS)}")


def check_task(task: str) -> str:
    """Return ``task`` if it is one of the five task ids, else raise ValueError listing them."""
    if task not in ROBOT_POS:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASK_IDS)}")
    return task


# --- one object -----------------------------------------------------------------------------

def _neighbour_flags(grid: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """flags [H*W, 4] bool (TOP, RIGHT, BOTTOM, LEFT) from (2, k) flat index pairs."""
    h, w = grid.shape
    flags = np.zeros((h * w, 4), dtype=bool)
    for i1, i2 in np.asarray(pairs, dtype=np.int64).reshape(2, -1).T:
        a, b = (int(i1), int(i2)) if i1 <= i2 else (int(i2), int(i1))
        if b - a == 1 and w != 1:
            flags[a, RIGHT] = True
            flags[b, LEFT] = True
        if b - a == w:
            flags[a, BOTTOM] = True
            flags[b, TOP] = True
    return flags


def _connected_via(grid: np.ndarray, flags: np.ndarray) -> bool:
    """Evogym's single-component check: flood fill along the connection flags."""
    h, w = grid.shape
    cells = [i for i in range(h * w) if grid.flat[i] != EMPTY]
    if not cells:
        return False
    seen = {cells[0]}
    stack = [cells[0]]
    while stack:
        i = stack.pop()
        for side, d in ((TOP, -w), (BOTTOM, w), (LEFT, -1), (RIGHT, 1)):
            j = i + d
            if flags[i, side] and j not in seen:
                seen.add(j)
                stack.append(j)
    return len(seen) == len(cells)


class _Builder:
    """Accumulates points, springs and boxels object by object (global indices)."""

    def __init__(self) -> None:
        self.pos: list[tuple[float, float]] = []
        self.fixed: list[bool] = []
        self.ab: list[list[int]] = []
        self.L0: list[float] = []
        self.k: list[float] = []
        self.box_corners: list[tuple[int, int, int, int]] = []
        self.box_edges: list[tuple[int, int, int, int]] = []
        self.box_edge_surface: list[tuple[bool, bool, bool, bool]] = []
        self.box_type: list[int] = []
        self.box_object: list[int] = []
        self.box_cell: list[tuple[int, int]] = []
        self.objects: list[SceneObject] = []
        self.cell_corners: dict[str, np.ndarray] = {}

    def _point(self, x: float, y: float) -> int:
        self.pos.append((x, y))
        self.fixed.append(False)
        return len(self.pos) - 1

    def _edge(self, a: int, b: int, L0: float, k: float) -> int:
        self.ab.append([a, b])
        self.L0.append(L0)
        self.k.append(k)
        return len(self.ab) - 1

    def add(self, name: str, grid: np.ndarray, pairs: np.ndarray | None, origin: tuple[int, int],
            is_robot: bool) -> None:
        grid = np.asarray(grid, dtype=np.int64)
        h, w = grid.shape
        if pairs is None:
            pairs = full_connectivity(grid)
        flags = _neighbour_flags(grid, pairs)
        if not _connected_via(grid, flags):
            raise ValueError(f"object {name!r} must be a single connected component (via its connections)")
        p0, s0, b0 = len(self.pos), len(self.ab), len(self.box_type)
        start_x = origin[0] * CELL_SIZE
        start_y = origin[1] * CELL_SIZE
        max_y = start_y + h * CELL_SIZE
        n = h * w
        # per cell: corner points TL, TR, BL, BR and side edges top, bot, left, right (-1 = unset)
        pt = -np.ones((n, 4), dtype=np.int64)
        ed = -np.ones((n, 4), dtype=np.int64)
        cTR, cBL, cBR = 1, 2, 3                 # corner TL is column 0
        eT, eB, eL, eR = 0, 1, 2, 3
        for y in range(h):
            for x in range(w):
                i = y * w + x
                if grid[y, x] == EMPTY:
                    continue
                f = flags[i]
                top = i - w if f[TOP] else -1
                left = i - 1 if f[LEFT] else -1
                right = i + 1 if f[RIGHT] else -1
                top_left = -1
                if f[TOP] and flags[top, LEFT]:
                    top_left = i - w - 1
                if f[LEFT] and flags[left, TOP]:
                    top_left = i - w - 1
                top_right = -1
                if f[TOP] and flags[top, RIGHT]:
                    top_right = i - w + 1
                if f[RIGHT] and flags[right, TOP]:
                    top_right = i - w + 1
                # (bottom / bottom-diagonal cells are never processed yet: no sharing from them;
                # the right cell is not processed yet either)
                tl = -1
                if top >= 0 and pt[top, cBL] >= 0:
                    tl = pt[top, cBL]
                if left >= 0 and pt[left, cTR] >= 0:
                    tl = pt[left, cTR]
                if top_left >= 0 and pt[top_left, cBR] >= 0:
                    tl = pt[top_left, cBR]
                if tl < 0:
                    tl = self._point(start_x + x * CELL_SIZE, max_y - y * CELL_SIZE)
                tr = -1
                if top >= 0 and pt[top, cBR] >= 0:
                    tr = pt[top, cBR]
                if top_right >= 0 and pt[top_right, cBL] >= 0:
                    tr = pt[top_right, cBL]
                if tr < 0:
                    tr = self._point(start_x + (x + 1) * CELL_SIZE, max_y - y * CELL_SIZE)
                bl = -1
                if left >= 0 and pt[left, cBR] >= 0:
                    bl = pt[left, cBR]
                if bl < 0:
                    bl = self._point(start_x + x * CELL_SIZE, max_y - (y + 1) * CELL_SIZE)
                br = self._point(start_x + (x + 1) * CELL_SIZE, max_y - (y + 1) * CELL_SIZE)
                pt[i] = (tl, tr, bl, br)
                # side edges: top, bot, left, right
                et = ed[top, eB] if top >= 0 else -1
                if et < 0:
                    et = self._edge(tl, tr, SIDE_L0, RIGID_MAIN_K)
                eb = self._edge(bl, br, SIDE_L0, RIGID_MAIN_K)
                el = ed[left, eR] if left >= 0 else -1
                if el < 0:
                    el = self._edge(tl, bl, SIDE_L0, RIGID_MAIN_K)
                er = self._edge(tr, br, SIDE_L0, RIGID_MAIN_K)
                ed[i] = (et, eb, el, er)
        # second pass: diagonals and stiffness overrides
        for i in range(n):
            t = int(grid.flat[i])
            if t == EMPTY:
                continue
            tl, tr, bl, br = (int(v) for v in pt[i])
            if t not in (RIGID, FIXED):
                for e in ed[i]:
                    self.k[int(e)] = MAIN_K[t]
            self._edge(tr, bl, DIAG_L0, DIAG_K[t])
            self._edge(tl, br, DIAG_L0, DIAG_K[t])
        # fixed points
        for i in range(n):
            if grid.flat[i] == FIXED:
                for p in pt[i]:
                    self.fixed[int(p)] = True
        # boxels, surface and outward re-orientation
        obj_index = len(self.objects)
        seen_surface: set[int] = set()
        ref = {TOP: (0.0, 1.0), BOTTOM: (0.0, -1.0), LEFT: (-1.0, 0.0), RIGHT: (1.0, 0.0)}
        side_edge = {TOP: eT, RIGHT: eR, BOTTOM: eB, LEFT: eL}
        for i in range(n):
            t = int(grid.flat[i])
            if t == EMPTY:
                continue
            tl, tr, bl, br = (int(v) for v in pt[i])
            self.box_corners.append((tl, tr, br, bl))
            self.box_edges.append((int(ed[i, eT]), int(ed[i, eR]), int(ed[i, eB]), int(ed[i, eL])))
            surf = tuple(not bool(flags[i, s]) for s in (TOP, RIGHT, BOTTOM, LEFT))
            self.box_edge_surface.append(surf)  # type: ignore[arg-type]
            self.box_type.append(t)
            self.box_object.append(obj_index)
            self.box_cell.append((i // w, i % w))
            for s in (TOP, RIGHT, BOTTOM, LEFT):
                if flags[i, s]:
                    continue
                e = int(ed[i, side_edge[s]])
                if e in seen_surface:
                    continue
                seen_surface.add(e)
                a, b = self.ab[e]
                dx = self.pos[b][0] - self.pos[a][0]
                dy = self.pos[b][1] - self.pos[a][1]
                nx, ny = -dy, dx
                rx, ry = ref[s]
                if rx * nx + ry * ny < 0:
                    self.ab[e] = [b, a]
        p1, s1, b1 = len(self.pos), len(self.ab), len(self.box_type)
        all_fixed = all(self.fixed[p0:p1])
        self.objects.append(SceneObject(name, p0, p1, b0, b1, s0, s1, is_robot, all_fixed, w, h,
                                        (int(origin[0]), int(origin[1]))))
        cc = -np.ones((n, 4), dtype=np.int32)
        filled = grid.reshape(-1) != EMPTY
        cc[filled] = pt[filled]
        self.cell_corners[name] = cc


def _occupancy_check(objs: Sequence[tuple[str, np.ndarray, tuple[int, int]]]) -> None:
    occupied: dict[tuple[int, int], str] = {}
    for name, grid, (ox, oy) in objs:
        h, w = grid.shape
        for r, c in np.argwhere(grid != EMPTY):
            key = (ox + int(c), oy + h - 1 - int(r))
            if key[0] < 0 or key[1] < 0:
                raise ValueError(f"object {name!r} has cells outside the world (x, y >= 0)")
            if key in occupied:
                raise ValueError(f"object {name!r} overlaps object {occupied[key]!r} at voxel {key}")
            occupied[key] = name


def _check_connections(body: np.ndarray, connections: Any) -> np.ndarray:
    conn = np.asarray(connections)
    if conn.ndim != 2 or conn.shape[0] != 2:
        raise ValueError(f"connections must be a (2, k) array of flat cell indices, got shape {conn.shape}")
    if conn.size and not np.issubdtype(conn.dtype, np.integer):
        if not np.all(conn == np.round(conn)):
            raise ValueError("connections must hold integer cell indices")
    conn = conn.astype(np.int64)
    h, w = body.shape
    for a, b in conn.T:
        if not (0 <= a < h * w and 0 <= b < h * w):
            raise ValueError(f"connection ({a}, {b}) is outside the {h}x{w} body")
        if body.flat[a] == EMPTY or body.flat[b] == EMPTY:
            raise ValueError(f"connection ({a}, {b}) touches an empty cell")
        ra, ca = divmod(int(a), w)
        rb, cb = divmod(int(b), w)
        if abs(ra - rb) + abs(ca - cb) != 1:
            raise ValueError(f"connection ({a}, {b}) joins cells that are not 4-neighbours")
    return conn


def build_scene(task: str, body: Any, connections: Any = None,
                catcher_offsets: tuple[int, int] = (0, 0)) -> Scene:
    """Build the world of ``task`` with ``body`` ((H, W) voxel codes, row 0 = top) as the robot.

    ``connections``: (2, k) flat row-major cell index pairs (Evogym's format), None = full
    4-connectivity. ``catcher_offsets`` (ox, oy) only move Catcher's package and pegs.
    Raises ValueError for an unknown task, an invalid body or bad connections.
    """
    check_task(task)
    body = validate_body(body)
    conn = full_connectivity(body) if connections is None else _check_connections(body, connections)
    robot = ("robot", body, ROBOT_POS[task])
    others = sorted(world_objects(task, catcher_offsets), key=lambda o: o[0])
    _occupancy_check([robot, *others])
    b = _Builder()
    b.add("robot", body, conn, ROBOT_POS[task], is_robot=True)
    for name, grid, origin in others:
        b.add(name, grid, None, origin, is_robot=False)

    ab = np.asarray(b.ab, dtype=np.int32).reshape(-1, 2)
    n_s = ab.shape[0]
    # actuators: type 3/4 cells of the body in row-major order
    flat = body.reshape(-1)
    act_cells = np.flatnonzero((flat == H_ACT) | (flat == V_ACT)).astype(np.int32)
    spring_act = -np.ones((n_s, 2), dtype=np.int32)
    robot_obj = b.objects[0]
    cell_to_box = {}
    for bi in range(robot_obj.b0, robot_obj.b1):
        r, c = b.box_cell[bi]
        cell_to_box[r * body.shape[1] + c] = bi
    for ai, cell in enumerate(act_cells):
        bx = cell_to_box[int(cell)]
        top_e, right_e, bot_e, left_e = b.box_edges[bx]
        springs = (top_e, bot_e) if flat[cell] == H_ACT else (left_e, right_e)
        for s in springs:
            slot = 0 if spring_act[s, 0] < 0 else 1
            spring_act[s, slot] = ai
    box_edge_surface = np.asarray(b.box_edge_surface, dtype=bool).reshape(-1, 4)
    return Scene(
        task=task,
        pos0=np.asarray(b.pos, dtype=np.float64).reshape(-1, 2),
        fixed=np.asarray(b.fixed, dtype=bool),
        spring_ab=ab,
        spring_L0=np.asarray(b.L0, dtype=np.float64),
        spring_k=np.asarray(b.k, dtype=np.float64),
        spring_act=spring_act,
        box_corners=np.asarray(b.box_corners, dtype=np.int32).reshape(-1, 4),
        box_edges=np.asarray(b.box_edges, dtype=np.int32).reshape(-1, 4),
        box_edge_surface=box_edge_surface,
        box_surface=box_edge_surface.any(axis=1),
        box_type=np.asarray(b.box_type, dtype=np.int8),
        box_object=np.asarray(b.box_object, dtype=np.int32),
        box_cell=np.asarray(b.box_cell, dtype=np.int32).reshape(-1, 2),
        objects=tuple(b.objects),
        n_robot_points=robot_obj.p1 - robot_obj.p0,
        n_actuators=int(act_cells.size),
        robot_cell_corners=b.cell_corners["robot"],
        actuator_cells=act_cells,
        body=body,
    )


def scene_pos0(scene: Scene, catcher_offsets: tuple[int, int]) -> np.ndarray:
    """Initial positions [N, 2] of ``scene`` with Catcher's package/pegs moved to ``catcher_offsets``.

    The topology (points, springs, boxels) does not depend on the offsets; only the package and
    peg points shift by whole voxels. Identical (bit for bit) to ``build_scene(...).pos0``.
    """
    if scene.task != "Catcher-v0":
        return scene.pos0.copy()
    pos = scene.pos0.copy()
    for name, grid, (ox, oy) in world_objects(scene.task, catcher_offsets):
        obj = scene.object(name)
        if obj.origin == (ox, oy):
            continue
        # recompute exactly as the builder does (start + cx * cell, max_y - cy * cell)
        sub = _Builder()
        sub.add(name, grid, None, (ox, oy), is_robot=False)
        pos[obj.p0:obj.p1] = np.asarray(sub.pos, dtype=np.float64)
    return pos
