"""Batched Evolution Gym physics in Taichi (float64): E environments, one kernel call per env step.

The rules are Evogym's (docs/simulator.md), reproduced operation by operation so that positions
agree with the C++ simulator to ~1e-13 over a few hundred steps:

per env step   actuator goals (springs shared by two actuators take the mean)
per substep    (30 of dt = 1e-4)
  1 contact forces CF from pos and vel_true (surface boxels, closed AABBs, both directions,
    self pairs doubled), held constant over the RK4 step; the AABBs are kept for step 6
  2 rest lengths: length_eq = d + 0.006 (goal - d) for every spring (fused with the RK4 stage-1
    spring forces, which measure the same d)
  3 RK4 on (pos, vel): springs, drag 0.1, gravity 110, CF, ground plane y < 0; fixed points frozen
  4 strain limits: phase 1 (Jacobi, all springs, 25 %, factor 0.8, fixed points skipped), phase 2
    (Gauss-Seidel over rigid boxels in scan order, edges top/right/bottom/left, 3 %, factor 0.5)
  5 vel_true = (pos - pos_last) / dt
  6 instability: more ordered pairs of non-adjacent overlapping robot surface boxels (AABBs of
    step 1) than the robot has surface boxels -> stop; this env's snapshot is not updated.

Speed: one kernel launch per env step with the 30 substeps inside; the parallel loop
runs over environments and each environment's substeps run serially in its thread, so there are no
atomics and no cross-thread synchronisation; spring forces are gathered per point from a
per-point list of incident springs (in Eigen's accumulation order); only non-fixed points are
integrated and only springs with a non-fixed end are evaluated; terrain (all-fixed objects) is
static and looked up through a per-env grid of terrain cells, so only the terrain boxels next to a
moving boxel are tested; moving boxels are grouped by (object, row) and a pair of groups with
disjoint AABBs is skipped whole. Taichi's CPU backend hands out the parallel range in chunks of
512 iterations, so the range is padded: chunk q serves a slice of the envs and every thread works
even when E <= 512. Actions come in and snapshots go out as numpy kernel arguments (no extra
copies on the CPU).

Storage: the same kernel code is instantiated for Taichi ndarrays (one compiled kernel for every
Engine of the process, memory freed with the Engine) and for Taichi fields (compile-time shapes:
~25 % faster, but each Engine compiles its own kernel in a few seconds; ``close()`` frees it).

Engine point order inside the kernel: the env's non-fixed points first (scene order), then its
fixed points. ``pos``/``vel`` snapshots are written back in scene order.
"""

from typing import Sequence

import numpy as np
import taichi as ti

from hmlib.sim import backend

# --- constants (Evogym's), computed in Python double precision like the C++ ------------
DT = 0.0001
SUBSTEPS = 30
GRAVITY = 110.0
DRAG = 0.1
K_GROUND = 2e6 * 7
K_OBJ = 3e5 * 7
DAMP = 140.0
OFFSET = 0.005
MU = 0.2
FRICTION = 150.0 * 8
GROUND_FRICTION = -10 * MU
CONVERGENCE = 0.006
PBD_HI = 1 + 0.25
PBD_LO = 1 - 0.25
RIGID_HI = 1 + 0.03
RIGID_LO = 1 - 0.03
RIGID = 1
CELL = 0.1

# column layout of the per-point state array pt [E, NP, 18]
P_POS, P_VEL, P_PS, P_VS, P_AP, P_AV, P_LAST, P_VT, P_CF = 0, 2, 4, 6, 8, 10, 12, 14, 16
PT_COLS = 18
# per-spring row ss [E, NS, 8] (one cache line): leq, k, force x/y, goal, L0, phase-1 correction x/y
S_LEQ, S_K, S_FX, S_FY, S_GOAL, S_L0, S_CX, S_CY = range(8)
SS_COLS = 8
# per-boxel ints bi [E, NB, 20]: corners TL,TR,BR,BL (0-3); side edge a (4-7), b (8-11) for
# top,right,bottom,left; side is surface (12-15); object (16); row (17); col (18); type (19)
BI_COLS = 20
# per-boxel floats bf [E, NB, 8]: side L0 (0-3), AABB x0,y0,x1,y1 (4-7)
BF_COLS = 8
# per-env ints meta [E, 16]
M_ND, M_NP, M_NS, M_NDB, M_NRIG, M_NTER, M_GX0, M_GY0, M_NOBJ, M_OFF_RIG, M_OFF_TER, M_NG = range(12)
META_COLS = 16
# per-object ints oi [E, NOBJ, 4]: is_robot, n_surface, dynamic, self-collision count (state)
OI_COLS = 4

_ARR = ti.types.ndarray()


# --- small geometry helpers ---------------------------------------------------------------------
@ti.func
def _intersect(pt: ti.template(), e: int, a1: int, b1: int, a2: int, b2: int) -> ti.i32:
    """Closed segment intersection of edges (a1, b1) and (a2, b2) (PhysicsEngine.cpp get_intersecting)."""
    d1x = pt[e, b1, 0] - pt[e, a1, 0]
    d1y = pt[e, b1, 1] - pt[e, a1, 1]
    d2x = pt[e, b2, 0] - pt[e, a2, 0]
    d2y = pt[e, b2, 1] - pt[e, a2, 1]
    det = -d1x * d2y + d2x * d1y
    res = 0
    if ti.abs(det) >= 0.0001:
        xd = pt[e, a2, 0] - pt[e, a1, 0]
        yd = pt[e, a2, 1] - pt[e, a1, 1]
        t = (-d2y * xd + d2x * yd) / det
        s = (-d1y * xd + d1x * yd) / det
        if 0.0 <= t and t <= 1.0 and 0.0 <= s and s <= 1.0:
            res = 1
    return res


@ti.func
def _dist_point_edge(pt: ti.template(), e: int, p: int, a: int, b: int) -> float:
    bx = pt[e, b, 0] - pt[e, a, 0]
    by = pt[e, b, 1] - pt[e, a, 1]
    base = ti.sqrt(bx * bx + by * by)
    res = 1000.0
    if base >= 0.000001:
        sx = pt[e, p, 0] - pt[e, a, 0]
        sy = pt[e, p, 1] - pt[e, a, 1]
        res = ti.abs(bx * sy - sx * by) / base
    return res


@ti.func
def _point_in_boxel(pt: ti.template(), bi: ti.template(), e: int, B: int, px: float, py: float) -> ti.i32:
    """Closed point-in-quad test of Boxel.cpp (triangles TL-TR-BR and BR-TL-BL)."""
    c0 = bi[e, B, 0]
    c1 = bi[e, B, 1]
    c2 = bi[e, B, 2]
    c3 = bi[e, B, 3]
    tlx = pt[e, c0, 0] - px
    tly = pt[e, c0, 1] - py
    trx = pt[e, c1, 0] - px
    try_ = pt[e, c1, 1] - py
    brx = pt[e, c2, 0] - px
    bry = pt[e, c2, 1] - py
    blx = pt[e, c3, 0] - px
    bly = pt[e, c3, 1] - py
    a = tlx * try_ - tly * trx
    b = trx * bry - try_ * brx
    c = brx * tly - bry * tlx
    res = 0
    if c * a >= 0.0 and c * b >= 0.0:
        res = 1
    else:
        d = tlx * bly - tly * blx
        f = blx * bry - bly * brx
        if c * d >= 0.0 and c * f >= 0.0:
            res = 1
    return res


@ti.func
def _add_cf(pt: ti.template(), e: int, i: int, nd: int, fx: float, fy: float):
    if i < nd:
        pt[e, i, P_CF] += fx
        pt[e, i, P_CF + 1] += fy


@ti.func
def _sub_cf(pt: ti.template(), e: int, i: int, nd: int, fx: float, fy: float):
    if i < nd:
        pt[e, i, P_CF] -= fx
        pt[e, i, P_CF + 1] -= fy


@ti.func
def _resolve(pt: ti.template(), bi: ti.template(), e: int, nd: int, p: int, A: int, k: int, B: int,
             reps: int):
    """Contact of point p (corner k of boxel A) inside boxel B (PhysicsEngine.cpp:910-1092)."""
    # main candidate edges incident to corner k (TL, TR, BR, BL): (top|bottom, left|right)
    e1 = 0
    if k >= 2:
        e1 = 2
    e2 = 1
    if k == 0 or k == 3:
        e2 = 3
    m1a = bi[e, A, 4 + e1]
    m1b = bi[e, A, 8 + e1]
    m2a = bi[e, A, 4 + e2]
    m2b = bi[e, A, 8 + e2]
    best = -1
    best_d = 0.0
    for j in range(4):
        if bi[e, B, 12 + j] != 0:
            ra = bi[e, B, 4 + j]
            rb = bi[e, B, 8 + j]
            viable = _intersect(pt, e, m1a, m1b, ra, rb)
            if viable == 0:
                viable = _intersect(pt, e, m2a, m2b, ra, rb)
            if viable != 0:
                score = _dist_point_edge(pt, e, p, ra, rb)
                if best < 0 or score < best_d:
                    best = j
                    best_d = score
    if best >= 0:
        a = bi[e, B, 4 + best]
        b = bi[e, B, 8 + best]
        sx = pt[e, b, 0] - pt[e, a, 0]
        sy = pt[e, b, 1] - pt[e, a, 1]
        n0x = -sy
        n0y = sx
        z = ti.sqrt(n0x * n0x + n0y * n0y)
        nx = n0x / z                      # Edge::get_normal (normalized)
        ny = n0y / z
        Nx = nx * K_OBJ * (OFFSET + best_d)
        Ny = ny * K_OBJ * (OFFSET + best_d)
        z2 = ti.sqrt(nx * nx + ny * ny)   # normal.normalized() once more
        ux = nx / z2
        uy = ny / z2
        vpx = pt[e, p, P_VT]
        vpy = pt[e, p, P_VT + 1]
        vax = pt[e, a, P_VT]
        vay = pt[e, a, P_VT + 1]
        vbx = pt[e, b, P_VT]
        vby = pt[e, b, P_VT + 1]
        dp = ux * vpx + uy * vpy
        da = ux * vax + uy * vay
        db = ux * vbx + uy * vby
        v1x = ux * (-1.0) * dp * DAMP
        v1y = uy * (-1.0) * dp * DAMP
        v2x = ux * 1.0 * da * DAMP
        v2y = uy * 1.0 * da * DAMP
        v3x = ux * 1.0 * db * DAMP
        v3y = uy * 1.0 * db * DAMP
        tx = -uy
        ty = ux
        w = tx * vpx + ty * vpy
        nfm = ti.sqrt(Nx * Nx + Ny * Ny)
        if w < 0:
            w = w * -1.0
            tx = tx * -1.0
            ty = ty * -1.0
        th = ti.tanh(w / (MU * nfm))
        Tx = FRICTION * tx * (-1.0) * MU * nfm * th
        Ty = FRICTION * ty * (-1.0) * MU * nfm * th
        for _r in range(reps):
            _add_cf(pt, e, p, nd, Nx + v1x, Ny + v1y)
            _sub_cf(pt, e, a, nd, Nx / 2 + v2x / 2, Ny / 2 + v2y / 2)
            _sub_cf(pt, e, b, nd, Nx / 2 + v3x / 2, Ny / 2 + v3y / 2)
            _add_cf(pt, e, p, nd, Tx, Ty)
            _sub_cf(pt, e, a, nd, Tx / 2, Ty / 2)
            _sub_cf(pt, e, b, nd, Tx / 2, Ty / 2)


@ti.func
def _overlap(bf: ti.template(), e: int, A: int, B: int) -> ti.i32:
    res = 0
    if (bf[e, A, 4] <= bf[e, B, 6] and bf[e, B, 4] <= bf[e, A, 6]
            and bf[e, A, 5] <= bf[e, B, 7] and bf[e, B, 5] <= bf[e, A, 7]):
        res = 1
    return res


# --- the step kernel -----------------------------------------------------------------------------
@ti.func
def _spring_pass(pt: ti.template(), si: ti.template(), sf: ti.template(), ss: ti.template(), e: int,
                 ns: int):
    """Spring forces at the stage positions Ps (PhysicsEngine.cpp get_pos_vel_slope)."""
    for s in range(ns):
        a = si[e, s, 0]
        b = si[e, s, 1]
        ux = pt[e, a, P_PS] - pt[e, b, P_PS]
        uy = pt[e, a, P_PS + 1] - pt[e, b, P_PS + 1]
        d = ti.sqrt(ux * ux + uy * uy)
        mag = (d - ss[e, s, S_LEQ]) * ss[e, s, S_K] / d
        ss[e, s, S_FX] = ux * mag
        ss[e, s, S_FY] = uy * mag


@ti.func
def _point_pass(pt: ti.template(), ss: ti.template(), inc: ti.template(), e: int, nd: int,
                stage: ti.template()):
    """Forces per point (gathered), slope * dt, RK4 accumulation and the next stage state."""
    for i in range(nd):
        fx = 0.0
        fy = 0.0
        n = inc[e, i, 0]
        for j in range(n):
            code = inc[e, i, 1 + j]
            s = code >> 1
            # branch-free: role a subtracts f, role b subtracts -f (both exact, as Eigen's -=/+=)
            sgn = 1.0 - 2.0 * (code & 1)
            fx -= sgn * ss[e, s, S_FX]
            fy -= sgn * ss[e, s, S_FY]
        vx = pt[e, i, P_VS]
        vy = pt[e, i, P_VS + 1]
        fx += vx * (-DRAG)
        fy += vy * (-DRAG)
        fy += -GRAVITY
        fx += pt[e, i, P_CF]
        fy += pt[e, i, P_CF + 1]
        py = pt[e, i, P_PS + 1]
        if py < 0:
            nf = py * (-K_GROUND)
            fy += nf
            fx += GROUND_FRICTION * (nf * ti.tanh(vx * nf * MU))
        kx = vx * DT
        ky = vy * DT
        kvx = fx * DT
        kvy = fy * DT
        if ti.static(stage == 0):
            pt[e, i, P_AP] = kx
            pt[e, i, P_AP + 1] = ky
            pt[e, i, P_AV] = kvx
            pt[e, i, P_AV + 1] = kvy
        elif ti.static(stage == 1 or stage == 2):
            pt[e, i, P_AP] = pt[e, i, P_AP] + 2 * kx
            pt[e, i, P_AP + 1] = pt[e, i, P_AP + 1] + 2 * ky
            pt[e, i, P_AV] = pt[e, i, P_AV] + 2 * kvx
            pt[e, i, P_AV + 1] = pt[e, i, P_AV + 1] + 2 * kvy
        if ti.static(stage <= 1):
            pt[e, i, P_PS] = pt[e, i, P_POS] + kx * 0.5
            pt[e, i, P_PS + 1] = pt[e, i, P_POS + 1] + ky * 0.5
            pt[e, i, P_VS] = pt[e, i, P_VEL] + kvx * 0.5
            pt[e, i, P_VS + 1] = pt[e, i, P_VEL + 1] + kvy * 0.5
        elif ti.static(stage == 2):
            pt[e, i, P_PS] = pt[e, i, P_POS] + kx
            pt[e, i, P_PS + 1] = pt[e, i, P_POS + 1] + ky
            pt[e, i, P_VS] = pt[e, i, P_VEL] + kvx
            pt[e, i, P_VS + 1] = pt[e, i, P_VEL + 1] + kvy
        else:
            pt[e, i, P_POS] = pt[e, i, P_POS] + (pt[e, i, P_AP] + kx) / 6
            pt[e, i, P_POS + 1] = pt[e, i, P_POS + 1] + (pt[e, i, P_AP + 1] + ky) / 6
            pt[e, i, P_VEL] = pt[e, i, P_VEL] + (pt[e, i, P_AV] + kvx) / 6
            pt[e, i, P_VEL + 1] = pt[e, i, P_VEL + 1] + (pt[e, i, P_AV + 1] + kvy) / 6


@ti.func
def _contacts(pt: ti.template(), bi: ti.template(), bf: ti.template(), lists: ti.template(),
              grid: ti.template(), oi: ti.template(), grp: ti.template(), gf: ti.template(),
              pairs: ti.template(), e: int, nd: int, ng: int, nobj: int, gx0: int,
              gy0: int) -> ti.i32:
    """Step 1 of a substep: AABBs, broad phase, narrow phase, CF (zeroed by the previous substep).
    Returns the instability verdict of this substep's (start-of-substep) AABBs.

    Broad phase: the dynamic surface boxels come in groups (one row of one object, contiguous in
    the list); a pair of groups whose AABBs do not overlap is skipped as a whole (exact pruning:
    the same boxel pairs are found as by testing all of them)."""
    inf = 1e300
    for o in range(nobj):
        oi[e, o, 3] = 0
    for g in range(ng):
        gx0_ = inf
        gy0_ = inf
        gx1_ = -inf
        gy1_ = -inf
        for i in range(grp[e, g, 0], grp[e, g, 1]):
            B = lists[e, i]
            c0 = bi[e, B, 0]
            x0 = pt[e, c0, 0]
            y0 = pt[e, c0, 1]
            x1 = x0
            y1 = y0
            for k in range(1, 4):
                c = bi[e, B, k]
                x = pt[e, c, 0]
                y = pt[e, c, 1]
                x0 = ti.min(x0, x)
                x1 = ti.max(x1, x)
                y0 = ti.min(y0, y)
                y1 = ti.max(y1, y)
            bf[e, B, 4] = x0
            bf[e, B, 5] = y0
            bf[e, B, 6] = x1
            bf[e, B, 7] = y1
            gx0_ = ti.min(gx0_, x0)
            gy0_ = ti.min(gy0_, y0)
            gx1_ = ti.max(gx1_, x1)
            gy1_ = ti.max(gy1_, y1)
        gf[e, g, 0] = gx0_
        gf[e, g, 1] = gy0_
        gf[e, g, 2] = gx1_
        gf[e, g, 3] = gy1_
    # broad phase -> pairs (A, B, reps)
    npairs = 0
    cap = pairs.shape[1]
    gx = grid.shape[1]
    gy = grid.shape[2]
    for g1 in range(ng):
        o1 = grp[e, g1, 2]
        robot = oi[e, o1, 0]
        for g2 in range(g1, ng):
            ok = True
            if g2 != g1:
                ok = (gf[e, g1, 0] <= gf[e, g2, 2] and gf[e, g2, 0] <= gf[e, g1, 2]
                      and gf[e, g1, 1] <= gf[e, g2, 3] and gf[e, g2, 1] <= gf[e, g1, 3])
            if ok:
                o2 = grp[e, g2, 2]
                reps = 1
                if o1 == o2:
                    reps = 2
                for i in range(grp[e, g1, 0], grp[e, g1, 1]):
                    A = lists[e, i]
                    ax0 = bf[e, A, 4]
                    ay0 = bf[e, A, 5]
                    ax1 = bf[e, A, 6]
                    ay1 = bf[e, A, 7]
                    j0 = grp[e, g2, 0]
                    if g2 == g1:
                        j0 = i + 1
                    for j in range(j0, grp[e, g2, 1]):
                        B = lists[e, j]
                        if (ax0 <= bf[e, B, 6] and bf[e, B, 4] <= ax1 and ay0 <= bf[e, B, 7]
                                and bf[e, B, 5] <= ay1):
                            if reps == 2 and robot != 0:
                                dr = ti.abs(bi[e, A, 17] - bi[e, B, 17])
                                dc = ti.abs(bi[e, A, 18] - bi[e, B, 18])
                                if dr > 1 or dc > 1:
                                    oi[e, o1, 3] += 2      # ordered pairs (A, B) and (B, A)
                            if npairs < cap:
                                pairs[e, npairs, 0] = A
                                pairs[e, npairs, 1] = B
                                pairs[e, npairs, 2] = reps
                                npairs += 1
        # static terrain through the grid of terrain cells (a group whose AABB misses every
        # terrain cell is skipped)
        GX0 = ti.max(int(ti.ceil(gf[e, g1, 0] * 10.0 - 1.0 - 1e-6)) - gx0, 0)
        GX1 = ti.min(int(ti.floor(gf[e, g1, 2] * 10.0 + 1e-6)) - gx0, gx - 1)
        GY0 = ti.max(int(ti.ceil(gf[e, g1, 1] * 10.0 - 1.0 - 1e-6)) - gy0, 0)
        GY1 = ti.min(int(ti.floor(gf[e, g1, 3] * 10.0 + 1e-6)) - gy0, gy - 1)
        if GX0 <= GX1 and GY0 <= GY1:
            for i in range(grp[e, g1, 0], grp[e, g1, 1]):
                A = lists[e, i]
                X0 = ti.max(int(ti.ceil(bf[e, A, 4] * 10.0 - 1.0 - 1e-6)) - gx0, 0)
                X1 = ti.min(int(ti.floor(bf[e, A, 6] * 10.0 + 1e-6)) - gx0, gx - 1)
                Y0 = ti.max(int(ti.ceil(bf[e, A, 5] * 10.0 - 1.0 - 1e-6)) - gy0, 0)
                Y1 = ti.min(int(ti.floor(bf[e, A, 7] * 10.0 + 1e-6)) - gy0, gy - 1)
                for X in range(X0, X1 + 1):
                    for Y in range(Y0, Y1 + 1):
                        T = grid[e, X, Y]
                        if T >= 0:
                            if _overlap(bf, e, A, T) != 0 and npairs < cap:
                                pairs[e, npairs, 0] = A
                                pairs[e, npairs, 1] = T
                                pairs[e, npairs, 2] = 1
                                npairs += 1
    # narrow phase: test(A -> B) then test(B -> A), each applied reps times
    for q in range(npairs):
        for dirn in range(2):
            M = pairs[e, q, 0]
            R = pairs[e, q, 1]
            if dirn == 1:
                M = pairs[e, q, 1]
                R = pairs[e, q, 0]
            reps = pairs[e, q, 2]
            rx0 = bf[e, R, 4]
            ry0 = bf[e, R, 5]
            rx1 = bf[e, R, 6]
            ry1 = bf[e, R, 7]
            r0 = bi[e, R, 0]
            r1 = bi[e, R, 1]
            r2 = bi[e, R, 2]
            r3 = bi[e, R, 3]
            for k in range(4):
                p = bi[e, M, k]
                if p != r0 and p != r1 and p != r2 and p != r3:
                    px = pt[e, p, 0]
                    py = pt[e, p, 1]
                    # the quad lies inside its closed AABB: a cheap exact pre-filter
                    if px >= rx0 and px <= rx1 and py >= ry0 and py <= ry1:
                        if _point_in_boxel(pt, bi, e, R, px, py) != 0:
                            _resolve(pt, bi, e, nd, p, M, k, R, reps)
    unstable = 0
    for o in range(nobj):
        if oi[e, o, 0] != 0:
            if oi[e, o, 3] * 1.0 > oi[e, o, 1] * 1.0:
                unstable = 1
    return unstable


_T = ti.template()


@ti.func
def _step_impl(n_envs: int, per_chunk: int, n_iter: int,
               meta: _T, pt: _T, si: _T, sf: _T, ss: _T, inc: _T, bi: _T, bf: _T,
               lists: _T, grid: _T, oi: _T, grp: _T, gf: _T, pairs: _T, viol: _T, sidx: _T,
               actions: _T, out_pos: _T, out_vel: _T, unstable_out: _T):
    """The step for every env; the loop over ``it`` is the kernel's parallel loop."""
    for it in range(n_iter):
        # Taichi's CPU backend hands out the range in chunks of 512 iterations: chunk q serves
        # envs q*per_chunk .. q*per_chunk+per_chunk-1 so that every thread gets work.
        slot = it % 512
        e = (it // 512) * per_chunk + slot
        if slot < per_chunk and e < n_envs:
            nd = meta[e, M_ND]
            ns = meta[e, M_NS]
            ng = meta[e, M_NG]
            nrig = meta[e, M_NRIG]
            nobj = meta[e, M_NOBJ]
            gx0 = meta[e, M_GX0]
            gy0 = meta[e, M_GY0]
            off_rig = meta[e, M_OFF_RIG]
            # actuator goals (PhysicsEngine.cpp update_actuator_goals)
            for s in range(ns):
                a0 = si[e, s, 2]
                if a0 >= 0:
                    g = 0.0
                    cnt = 1.0
                    g += actions[e, a0]
                    a1 = si[e, s, 3]
                    if a1 >= 0:
                        g += actions[e, a1]
                        cnt = 2.0
                    ss[e, s, S_GOAL] = g * (ss[e, s, S_L0] / cnt)
            unstable = 0
            for _sub in range(SUBSTEPS):
                if unstable == 0:
                    # 1 contacts (and the instability verdict from the same AABBs)
                    bad = _contacts(pt, bi, bf, lists, grid, oi, grp, gf, pairs, e, nd, ng, nobj, gx0, gy0)
                    # 2 rest lengths, fused with the spring forces of RK4 stage 1: both measure
                    # the same spring vector at pos (= the stage-1 state Ps, set at the end of the
                    # last substep), so d is the very same number
                    for s in range(ns):
                        a = si[e, s, 0]
                        b = si[e, s, 1]
                        ux = pt[e, a, P_POS] - pt[e, b, P_POS]
                        uy = pt[e, a, P_POS + 1] - pt[e, b, P_POS + 1]
                        d = ti.sqrt(ux * ux + uy * uy)
                        leq = d + (ss[e, s, S_GOAL] - d) * CONVERGENCE
                        ss[e, s, S_LEQ] = leq
                        mag = (d - leq) * ss[e, s, S_K] / d
                        ss[e, s, S_FX] = ux * mag
                        ss[e, s, S_FY] = uy * mag
                    # 3 RK4 (stage 1 spring forces above)
                    _point_pass(pt, ss, inc, e, nd, 0)
                    _spring_pass(pt, si, sf, ss, e, ns)
                    _point_pass(pt, ss, inc, e, nd, 1)
                    _spring_pass(pt, si, sf, ss, e, ns)
                    _point_pass(pt, ss, inc, e, nd, 2)
                    _spring_pass(pt, si, sf, ss, e, ns)
                    _point_pass(pt, ss, inc, e, nd, 3)
                    # 4a strain limits, phase 1 (Jacobi over all springs)
                    nv = 0
                    for s in range(ns):
                        a = si[e, s, 0]
                        b = si[e, s, 1]
                        ux = pt[e, a, P_POS] - pt[e, b, P_POS]
                        uy = pt[e, a, P_POS + 1] - pt[e, b, P_POS + 1]
                        d = ti.sqrt(ux * ux + uy * uy)
                        L0 = ss[e, s, S_L0]
                        mag = 0.0
                        hit = False
                        stress = d / L0
                        if stress > PBD_HI:
                            mag = (d - L0 * PBD_HI) / (d * 2)
                            hit = True
                        elif stress < PBD_LO:
                            mag = (d - L0 * PBD_LO) / (d * 2)
                            hit = True
                        if hit:
                            ss[e, s, S_CX] = ux * mag * 0.8
                            ss[e, s, S_CY] = uy * mag * 0.8
                            viol[e, nv] = s
                            nv += 1
                    for q in range(nv):
                        s = viol[e, q]
                        a = si[e, s, 0]
                        if a < nd:
                            pt[e, a, P_POS] -= ss[e, s, S_CX]
                            pt[e, a, P_POS + 1] -= ss[e, s, S_CY]
                    for q in range(nv):
                        s = viol[e, q]
                        b = si[e, s, 1]
                        if b < nd:
                            pt[e, b, P_POS] += ss[e, s, S_CX]
                            pt[e, b, P_POS + 1] += ss[e, s, S_CY]
                    # 4b phase 2: rigid boxels in order, edges top, right, bottom, left
                    for r in range(nrig):
                        B = lists[e, off_rig + r]
                        for k in range(4):
                            a = bi[e, B, 4 + k]
                            b = bi[e, B, 8 + k]
                            ux = pt[e, a, P_POS] - pt[e, b, P_POS]
                            uy = pt[e, a, P_POS + 1] - pt[e, b, P_POS + 1]
                            d = ti.sqrt(ux * ux + uy * uy)
                            L0 = bf[e, B, k]
                            mag = 0.0
                            hit = False
                            stress = d / L0
                            if not stress < RIGID_HI:
                                mag = (d - L0 * RIGID_HI) / (d * 2)
                                hit = True
                            elif not stress > RIGID_LO:
                                mag = (d - L0 * RIGID_LO) / (d * 2)
                                hit = True
                            if hit:
                                cx = ux * mag * 0.5
                                cy = uy * mag * 0.5
                                pt[e, a, P_POS] -= cx
                                pt[e, a, P_POS + 1] -= cy
                                pt[e, b, P_POS] += cx
                                pt[e, b, P_POS + 1] += cy

                    # 5 true velocity
                    for i in range(nd):
                        x = pt[e, i, P_POS]
                        y = pt[e, i, P_POS + 1]
                        pt[e, i, P_VT] = (x - pt[e, i, P_LAST]) / DT
                        pt[e, i, P_VT + 1] = (y - pt[e, i, P_LAST + 1]) / DT
                        pt[e, i, P_LAST] = x
                        pt[e, i, P_LAST + 1] = y
                        # ready for the next substep: RK4 stage 1 state, contact forces cleared
                        pt[e, i, P_PS] = x
                        pt[e, i, P_PS + 1] = y
                        pt[e, i, P_VS] = pt[e, i, P_VEL]
                        pt[e, i, P_VS + 1] = pt[e, i, P_VEL + 1]
                        pt[e, i, P_CF] = 0.0
                        pt[e, i, P_CF + 1] = 0.0
                    # 6 instability (stale AABBs of step 1)
                    if bad != 0:
                        unstable = 1
            if unstable != 0:
                unstable_out[e] = 1
            else:
                unstable_out[e] = 0
                for i in range(nd):
                    q = sidx[e, i]
                    out_pos[e, q, 0] = pt[e, i, P_POS]
                    out_pos[e, q, 1] = pt[e, i, P_POS + 1]
                    out_vel[e, q, 0] = pt[e, i, P_VEL]
                    out_vel[e, q, 1] = pt[e, i, P_VEL + 1]


@ti.func
def _reset_impl(n_envs: int, mask: _T, pos0: _T, perm: _T, meta: _T, pt: _T, si: _T,
                sf: _T, ss: _T, bi: _T, bf: _T, lists: _T, grid: _T, err: _T):
    """Snapshot 0 for the envs with mask[e] != 0: pos from pos0 (scene order), zero velocities,
    pos_last = pos, rest lengths/goals = L0, static terrain AABBs and the terrain grid."""
    for e in range(n_envs):
        if mask[e] != 0:
            n_pts = meta[e, M_NP]
            ns = meta[e, M_NS]
            nter = meta[e, M_NTER]
            off_ter = meta[e, M_OFF_TER]
            gx0 = meta[e, M_GX0]
            gy0 = meta[e, M_GY0]
            for i in range(n_pts):
                q = perm[e, i]
                for c in range(PT_COLS):
                    pt[e, i, c] = 0.0
                x = pos0[e, q, 0]
                y = pos0[e, q, 1]
                pt[e, i, P_POS] = x
                pt[e, i, P_POS + 1] = y
                pt[e, i, P_PS] = x
                pt[e, i, P_PS + 1] = y
                pt[e, i, P_LAST] = x
                pt[e, i, P_LAST + 1] = y
            for s in range(ns):
                ss[e, s, S_LEQ] = sf[e, s, 0]
                ss[e, s, S_GOAL] = sf[e, s, 0]
                ss[e, s, S_L0] = sf[e, s, 0]
                ss[e, s, S_K] = sf[e, s, 1]
            for X in range(grid.shape[1]):
                for Y in range(grid.shape[2]):
                    grid[e, X, Y] = -1
            err[e] = 0
            for t in range(nter):
                B = lists[e, off_ter + t]
                c0 = bi[e, B, 0]
                x0 = pt[e, c0, 0]
                y0 = pt[e, c0, 1]
                x1 = x0
                y1 = y0
                for k in range(1, 4):
                    c = bi[e, B, k]
                    x0 = ti.min(x0, pt[e, c, 0])
                    x1 = ti.max(x1, pt[e, c, 0])
                    y0 = ti.min(y0, pt[e, c, 1])
                    y1 = ti.max(y1, pt[e, c, 1])
                bf[e, B, 4] = x0
                bf[e, B, 5] = y0
                bf[e, B, 6] = x1
                bf[e, B, 7] = y1
                X = int(ti.floor(x0 * 10.0 + 0.5)) - gx0
                Y = int(ti.floor(y0 * 10.0 + 0.5)) - gy0
                # the grid lookup assumes terrain boxels are unit cells on the voxel lattice
                if (X < 0 or X >= grid.shape[1] or Y < 0 or Y >= grid.shape[2]
                        or ti.abs(x1 - x0 - CELL) > 1e-9 or ti.abs(y1 - y0 - CELL) > 1e-9
                        or ti.abs(x0 * 10.0 - (X + gx0)) > 1e-6 or ti.abs(y0 * 10.0 - (Y + gy0)) > 1e-6):
                    err[e] = 1
                elif grid[e, X, Y] >= 0:
                    err[e] = 2
                else:
                    grid[e, X, Y] = B


# Two instantiations of the same code: Taichi ndarrays (one compiled kernel for every Engine in the
# process; data freed with the Engine) and Taichi fields (compile-time shapes make indexing cheaper,
# ~25 % faster, but every Engine compiles its own kernel, a few seconds).
@ti.kernel
def _step_nd(n_envs: int, per_chunk: int, n_iter: int,
             meta: _ARR, pt: _ARR, si: _ARR, sf: _ARR, ss: _ARR, inc: _ARR, bi: _ARR, bf: _ARR,
             lists: _ARR, grid: _ARR, oi: _ARR, grp: _ARR, gf: _ARR, pairs: _ARR, viol: _ARR, sidx: _ARR,
             actions: _ARR, out_pos: _ARR, out_vel: _ARR, unstable_out: _ARR):
    _step_impl(n_envs, per_chunk, n_iter, meta, pt, si, sf, ss, inc, bi, bf, lists, grid, oi, grp, gf,
               pairs, viol, sidx, actions, out_pos, out_vel, unstable_out)


@ti.kernel
def _step_field(n_envs: int, per_chunk: int, n_iter: int,
                meta: _T, pt: _T, si: _T, sf: _T, ss: _T, inc: _T, bi: _T, bf: _T,
                lists: _T, grid: _T, oi: _T, grp: _T, gf: _T, pairs: _T, viol: _T, sidx: _T,
                actions: _ARR, out_pos: _ARR, out_vel: _ARR, unstable_out: _ARR):
    _step_impl(n_envs, per_chunk, n_iter, meta, pt, si, sf, ss, inc, bi, bf, lists, grid, oi, grp, gf,
               pairs, viol, sidx, actions, out_pos, out_vel, unstable_out)


@ti.kernel
def _reset_nd(n_envs: int, mask: _ARR, pos0: _ARR, perm: _ARR, meta: _ARR, pt: _ARR, si: _ARR,
              sf: _ARR, ss: _ARR, bi: _ARR, bf: _ARR, lists: _ARR, grid: _ARR, err: _ARR):
    _reset_impl(n_envs, mask, pos0, perm, meta, pt, si, sf, ss, bi, bf, lists, grid, err)


@ti.kernel
def _reset_field(n_envs: int, mask: _ARR, pos0: _ARR, perm: _T, meta: _T, pt: _T, si: _T,
                 sf: _T, ss: _T, bi: _T, bf: _T, lists: _T, grid: _T, err: _ARR):
    _reset_impl(n_envs, mask, pos0, perm, meta, pt, si, sf, ss, bi, bf, lists, grid, err)


# --- host side -----------------------------------------------------------------------------------
class _Allocator:
    """Allocates the engine's arrays as Taichi ndarrays or as fields of one SNode tree."""

    def __init__(self, storage: str) -> None:
        self.storage = storage
        self._fb = ti.FieldsBuilder() if storage == "field" else None
        self.tree = None
        self._pending: list[tuple[object, np.ndarray]] = []

    def __call__(self, dtype, shape, init: np.ndarray | None = None):
        shape = tuple(int(max(1, d)) for d in shape)
        if self._fb is None:
            arr = ti.ndarray(dtype=dtype, shape=shape)
            if init is not None:
                arr.from_numpy(np.ascontiguousarray(init))
            return arr
        f = ti.field(dtype)
        self._fb.dense(ti.axes(*range(len(shape))), shape).place(f)
        if init is not None:
            self._pending.append((f, init))
        return f

    def finalize(self) -> None:
        if self._fb is not None:
            self.tree = self._fb.finalize()
            for f, init in self._pending:
                f.from_numpy(np.ascontiguousarray(init))
            self._pending.clear()


class Engine:
    """E environments of Evogym physics, advanced together one env step per :meth:`step`.

    ``scenes``: one :class:`hmlib.sim.build.Scene` per environment (any mix of bodies and tasks;
    points, springs and boxels are padded to the maximum). After construction every env is at
    snapshot 0. Readable numpy arrays, updated in place by :meth:`step` / :meth:`reset`:

    * ``pos``: [E, N_max, 2] float64 snapshot positions (scene point order), zeros past N_e
    * ``vel``: [E, N_max, 2] float64 snapshot RK4 velocities

    ``storage``: "ndarray" (one kernel compiled per process, instant construction), "field"
    (~25 % faster steps, but each Engine compiles its own kernel: a few seconds; call
    :meth:`close` to free its memory) or "auto" (field from ``FIELD_MIN_ENVS`` envs up). Both run
    the same code and give bit-identical results.
    """

    SEARCH_MARGIN_X = 12  # terrain grid margin in cells (Catcher offsets move the pegs by < 11)
    SEARCH_MARGIN_Y = 8

    FIELD_MIN_ENVS = 64

    def __init__(self, scenes: Sequence, arch: str = "cpu", threads: int | None = None,
                 storage: str = "auto") -> None:
        scenes = list(scenes)
        if not scenes:
            raise ValueError("Engine needs at least one scene")
        if storage not in ("auto", "field", "ndarray"):
            raise ValueError(f"storage must be 'auto', 'field' or 'ndarray', got {storage!r}")
        if storage == "auto":
            storage = "field" if len(scenes) >= self.FIELD_MIN_ENVS else "ndarray"
        self.storage = storage
        self.arch = backend.init(arch, threads)
        self.threads = backend.current()[1] or 1
        self.scenes = scenes
        E = self.num_envs = len(scenes)
        self.n_points = np.array([s.n_points for s in scenes], dtype=np.int64)       # [E]
        self.n_actuators = np.array([s.n_actuators for s in scenes], dtype=np.int64)  # [E]
        self.max_points = int(self.n_points.max())
        self.max_actuators = int(max(1, self.n_actuators.max()))
        self._build_static(scenes)
        self.pos = np.zeros((E, self.max_points, 2), dtype=np.float64)
        self.vel = np.zeros((E, self.max_points, 2), dtype=np.float64)
        self._pos0 = np.zeros((E, self.max_points, 2), dtype=np.float64)
        for e, s in enumerate(scenes):
            self._pos0[e, : s.n_points] = s.pos0
        self._unstable = np.zeros(E, dtype=np.int32)
        self._actions = np.zeros((E, self.max_actuators), dtype=np.float64)
        if self.arch == "cpu":
            n_chunks = max(1, min(E, 4 * self.threads))
            self._per_chunk = min(512, -(-E // n_chunks))
        else:
            self._per_chunk = 512
        n_chunks = -(-E // self._per_chunk)
        self._n_iter = n_chunks * 512
        self.reset()

    # -- static data -------------------------------------------------------------------------------
    def _build_static(self, scenes: Sequence) -> None:
        E = len(scenes)
        memo: dict[int, dict] = {}     # copies of one Scene object share their tables
        per = []
        for sc in scenes:
            if id(sc) not in memo:
                memo[id(sc)] = self._scene_tables(sc)
            per.append(memo[id(sc)])
        NP = max(p["n_pts"] for p in per)
        ND = max(max(1, p["nd"]) for p in per)
        NS = max(max(1, p["ns"]) for p in per)
        NB = max(max(1, p["nb"]) for p in per)
        KMAX = max(max(1, p["kmax"]) for p in per)
        NOBJ = max(len(sc.objects) for sc in scenes)
        NDB = max(max(1, len(p["dyn"])) for p in per)
        NL = max(max(1, len(p["dyn"]) + len(p["rig"]) + len(p["ter"])) for p in per)
        # terrain grid extents over every scene, plus margins for moved terrain (Catcher)
        cells = [p["ter_cells"] for p in per if len(p["ter_cells"])]
        if cells:
            allc = np.concatenate(cells)
            gx0 = int(allc[:, 0].min()) - self.SEARCH_MARGIN_X
            gy0 = int(allc[:, 1].min()) - self.SEARCH_MARGIN_Y
            GX = int(allc[:, 0].max()) - gx0 + 1 + self.SEARCH_MARGIN_X
            GY = int(allc[:, 1].max()) - gy0 + 1 + self.SEARCH_MARGIN_Y
        else:
            gx0, gy0, GX, GY = 0, 0, 1, 1
        meta = np.zeros((E, META_COLS), np.int32)
        perm = np.zeros((E, NP), np.int32)
        sidx = np.zeros((E, ND), np.int32)
        si = np.full((E, NS, 4), -1, np.int32)
        si[:, :, :2] = 0
        sf = np.ones((E, NS, 2), np.float64)
        inc = np.zeros((E, ND, KMAX + 1), np.int32)
        bi = np.zeros((E, NB, BI_COLS), np.int32)
        bf = np.zeros((E, NB, BF_COLS), np.float64)
        bf[:, :, :4] = 1.0
        lists = np.zeros((E, NL), np.int32)
        oi = np.zeros((E, NOBJ, OI_COLS), np.int32)
        NG = max(max(1, len(p["groups"])) for p in per)
        grp = np.zeros((E, NG, 4), np.int32)
        for e, p in enumerate(per):
            meta[e, M_ND] = p["nd"]
            meta[e, M_NP] = p["n_pts"]
            meta[e, M_NS] = p["ns"]
            meta[e, M_NDB] = len(p["dyn"])
            meta[e, M_NRIG] = len(p["rig"])
            meta[e, M_NTER] = len(p["ter"])
            meta[e, M_GX0] = gx0
            meta[e, M_GY0] = gy0
            meta[e, M_NOBJ] = len(scenes[e].objects)
            meta[e, M_OFF_RIG] = len(p["dyn"])
            meta[e, M_OFF_TER] = len(p["dyn"]) + len(p["rig"])
            perm[e, : p["n_pts"]] = p["perm"]
            sidx[e, : p["nd"]] = p["perm"][: p["nd"]]
            si[e, : p["ns"]] = p["si"]
            sf[e, : p["ns"]] = p["sf"]
            inc[e, : p["nd"], : p["inc"].shape[1]] = p["inc"]
            bi[e, : p["nb"]] = p["bi"]
            bf[e, : p["nb"], :4] = p["bL0"]
            lst = np.concatenate([p["dyn"], p["rig"], p["ter"]]).astype(np.int32)
            lists[e, : lst.size] = lst
            oi[e, : len(scenes[e].objects)] = p["oi"]
            meta[e, M_NG] = len(p["groups"])
            if len(p["groups"]):
                grp[e, : len(p["groups"])] = p["groups"]
        self._dims = dict(NP=NP, ND=ND, NS=NS, NB=NB, KMAX=KMAX, NOBJ=NOBJ, NDB=NDB, GX=GX, GY=GY)
        max_pairs = NDB * (NDB - 1) // 2 + NDB * 25 + 1
        alloc = _Allocator(self.storage)
        self._meta = alloc(ti.i32, meta.shape, meta)
        self._perm = alloc(ti.i32, perm.shape, perm)
        self._sidx = alloc(ti.i32, sidx.shape, sidx)
        self._si = alloc(ti.i32, si.shape, si)
        self._sf = alloc(ti.f64, sf.shape, sf)
        self._inc = alloc(ti.i32, inc.shape, inc)
        self._bi = alloc(ti.i32, bi.shape, bi)
        self._bf = alloc(ti.f64, bf.shape, bf)
        self._lists = alloc(ti.i32, lists.shape, lists)
        self._oi = alloc(ti.i32, oi.shape, oi)
        self._grp = alloc(ti.i32, grp.shape, grp)
        self._gf = alloc(ti.f64, (E, NG, 4))
        self._grid = alloc(ti.i32, (E, GX, GY))
        self._pt = alloc(ti.f64, (E, NP, PT_COLS))
        self._ss = alloc(ti.f64, (E, NS, SS_COLS))
        self._pairs = alloc(ti.i32, (E, max_pairs, 3))
        self._viol = alloc(ti.i32, (E, NS))
        alloc.finalize()
        self._alloc = alloc
        self._err = np.zeros(E, dtype=np.int32)
        self._perm_np = perm
        self._nd_np = meta[:, M_ND].copy()

    @staticmethod
    def _scene_tables(sc) -> dict:
        """Per-scene index tables in engine point order (non-fixed points first)."""
        n = sc.n_points
        fixed = np.asarray(sc.fixed, dtype=bool)
        order = np.concatenate([np.flatnonzero(~fixed), np.flatnonzero(fixed)]).astype(np.int32)
        eng = np.empty(n, np.int32)
        eng[order] = np.arange(n, dtype=np.int32)     # scene index -> engine index
        nd = int((~fixed).sum())
        ab = np.asarray(sc.spring_ab, dtype=np.int64)
        active = ~(fixed[ab[:, 0]] & fixed[ab[:, 1]])
        act_idx = np.flatnonzero(active)
        sa = eng[ab[act_idx, 0]]
        sb = eng[ab[act_idx, 1]]
        si = np.stack([sa, sb, sc.spring_act[act_idx, 0], sc.spring_act[act_idx, 1]], axis=1).astype(np.int32)
        sf = np.stack([sc.spring_L0[act_idx], sc.spring_k[act_idx]], axis=1).astype(np.float64)
        # incident springs per non-fixed point: role a (minus) in spring order, then role b (plus)
        lists_ = [[] for _ in range(nd)]
        for s_new in range(act_idx.size):
            if sa[s_new] < nd:
                lists_[sa[s_new]].append(2 * s_new)
        for s_new in range(act_idx.size):
            if sb[s_new] < nd:
                lists_[sb[s_new]].append(2 * s_new + 1)
        kmax = max([len(x) for x in lists_] + [1])
        inc = np.zeros((nd, kmax + 1), np.int32)
        for i, x in enumerate(lists_):
            inc[i, 0] = len(x)
            inc[i, 1: 1 + len(x)] = x
        # boxels
        nb = sc.n_boxels
        corners = eng[np.asarray(sc.box_corners, dtype=np.int64)]
        edges = np.asarray(sc.box_edges, dtype=np.int64)
        ea = eng[ab[edges, 0]]
        eb = eng[ab[edges, 1]]
        bi = np.zeros((nb, BI_COLS), np.int32)
        bi[:, 0:4] = corners
        bi[:, 4:8] = ea
        bi[:, 8:12] = eb
        bi[:, 12:16] = np.asarray(sc.box_edge_surface, dtype=bool)
        bi[:, 16] = sc.box_object
        bi[:, 17] = sc.box_cell[:, 0]
        bi[:, 18] = sc.box_cell[:, 1]
        bi[:, 19] = sc.box_type
        bL0 = np.asarray(sc.spring_L0, dtype=np.float64)[edges]
        obj_fixed = np.array([o.all_fixed for o in sc.objects], dtype=bool)
        surf = np.asarray(sc.box_surface, dtype=bool)
        bobj = np.asarray(sc.box_object, dtype=np.int64)
        dyn = np.flatnonzero(surf & ~obj_fixed[bobj]).astype(np.int32)
        ter = np.flatnonzero(surf & obj_fixed[bobj]).astype(np.int32)
        rig = np.flatnonzero(np.asarray(sc.box_type) == RIGID).astype(np.int32)
        # groups of the dynamic list: runs of the same (object, row) -> (start, end, object, row)
        groups = []
        for i, b in enumerate(dyn):
            key = (int(bobj[b]), int(sc.box_cell[b, 0]))
            if groups and (groups[-1][2], groups[-1][3]) == key:
                groups[-1][1] = i + 1
            else:
                groups.append([i, i + 1, key[0], key[1]])
        oi = np.zeros((len(sc.objects), OI_COLS), np.int32)
        for k, o in enumerate(sc.objects):
            oi[k, 0] = int(o.is_robot)
            oi[k, 1] = int(surf[o.b0:o.b1].sum())
            oi[k, 2] = int(not o.all_fixed)
        pos0 = np.asarray(sc.pos0, dtype=np.float64)
        if len(ter):
            tc = pos0[np.asarray(sc.box_corners)[ter]]           # [T, 4, 2]
            ter_cells = np.floor(tc.min(axis=1) * 10.0 + 0.5).astype(np.int64)
        else:
            ter_cells = np.zeros((0, 2), np.int64)
        return dict(n_pts=n, nd=nd, ns=int(act_idx.size), nb=nb, kmax=kmax, perm=order, si=si, sf=sf,
                    inc=inc, bi=bi, bL0=bL0, dyn=dyn, rig=rig, ter=ter, oi=oi, ter_cells=ter_cells,
                    groups=np.asarray(groups, np.int32).reshape(-1, 4))

    # -- public API --------------------------------------------------------------------------------
    def reset(self, env_ids: Sequence[int] | np.ndarray | None = None,
              pos0: Sequence[np.ndarray] | np.ndarray | None = None) -> None:
        """Put ``env_ids`` (None: all) back to snapshot 0: positions from their pos0, zero velocities.

        ``pos0``: optional new initial positions, one [N_e, 2] array per env in ``env_ids`` (or an
        [len(env_ids), N_max, 2] array); they become that env's snapshot 0 (Catcher offsets).
        """
        E = self.num_envs
        ids = np.arange(E) if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)
        if ids.size == 0:
            return
        if ids.min() < 0 or ids.max() >= E:
            raise ValueError(f"env ids must lie in [0, {E}), got {ids.min()}..{ids.max()}")
        old_pos0 = self._pos0[ids].copy()
        if pos0 is not None:
            if len(pos0) != ids.size:
                raise ValueError(f"pos0 has {len(pos0)} entries for {ids.size} env ids")
            new = []
            for e, p in zip(ids, pos0):
                n = int(self.n_points[e])
                p = np.asarray(p, dtype=np.float64)
                if (p.ndim != 2 or p.shape[0] < n or p.shape[1] != 2
                        or not np.all(np.isfinite(p[:n]))):
                    raise ValueError(f"pos0 for env {e} must be a finite [{n}, 2] array, got {p.shape}")
                new.append(p[:n])
            for e, p in zip(ids, new):
                self._pos0[e, : p.shape[0]] = p
        self._reset_kernel(ids)
        error = None
        if self._err[ids].any():
            bad = ids[self._err[ids] != 0]
            error = (f"terrain of env(s) {bad.tolist()} is off the engine's terrain grid or not "
                     "on the voxel lattice; those envs were reset to their previous snapshot 0")
            self._pos0[ids] = old_pos0
            self._reset_kernel(ids)
        self.pos[ids] = self._pos0[ids]
        self.vel[ids] = 0.0
        self._unstable[ids] = 0
        if error is not None:
            raise ValueError(error)

    def _reset_kernel(self, ids: np.ndarray) -> None:
        mask = np.zeros(self.num_envs, dtype=np.int32)
        mask[ids] = 1
        kernel = _reset_field if self.storage == "field" else _reset_nd
        kernel(self.num_envs, mask, self._pos0, self._perm, self._meta, self._pt, self._si,
               self._sf, self._ss, self._bi, self._bf, self._lists, self._grid, self._err)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Advance every env one env step (30 substeps). ``actions``: [E, A_max] float64 Evogym
        actions at the actuators (already clipped; entries past an env's n_actuators are ignored).
        Returns ``unstable`` [E] bool; those envs keep their previous ``pos``/``vel`` snapshot."""
        a = np.asarray(actions, dtype=np.float64)
        E, A = self.num_envs, self.max_actuators
        if a.ndim != 2 or a.shape[0] != E or a.shape[1] < int(self.n_actuators.max()):
            raise ValueError(f"actions must have shape [{E}, {A}], got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("actions contain NaN or inf")
        if a.shape[1] != A or not a.flags.c_contiguous:
            buf = self._actions
            buf[:] = 0.0
            w = min(A, a.shape[1])
            buf[:, :w] = a[:, :w]
            a = buf
        kernel = _step_field if self.storage == "field" else _step_nd
        kernel(E, self._per_chunk, self._n_iter, self._meta, self._pt, self._si, self._sf,
                     self._ss, self._inc, self._bi, self._bf, self._lists, self._grid, self._oi,
                     self._grp, self._gf, self._pairs, self._viol, self._sidx, a, self.pos, self.vel,
                     self._unstable)
        return self._unstable.astype(bool)

    #: the Taichi arrays that :meth:`reset` and :meth:`step` write (the rest is built once from the scenes)
    DYNAMIC_ARRAYS: tuple[str, ...] = ("_pt", "_ss", "_bi", "_bf", "_lists", "_grid", "_gf", "_pairs", "_viol")
    #: the host arrays that carry state from one step to the next
    HOST_ARRAYS: tuple[str, ...] = ("pos", "vel", "_pos0", "_unstable")

    def get_state(self) -> dict[str, np.ndarray]:
        """Copies of everything a later :meth:`step` reads that :meth:`reset` / :meth:`step` wrote:
        the name of each array -> its values (what :meth:`set_state` restores)."""
        out = {name: getattr(self, name).to_numpy() for name in self.DYNAMIC_ARRAYS}
        out.update({name: getattr(self, name).copy() for name in self.HOST_ARRAYS})
        return out

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Put the engine where :meth:`get_state` of an engine over the same scenes found it.
        ValueError (the engine unchanged) for missing arrays or other shapes or dtypes."""
        current = self.get_state()
        for name, ref in current.items():
            a = state.get(name)
            if a is None:
                raise ValueError(f"engine state lacks {name!r}")
            a = np.asarray(a)
            if a.shape != ref.shape or a.dtype != ref.dtype:
                raise ValueError(f"engine state {name!r} is {a.shape} {a.dtype}, this engine's {ref.shape} "
                                 f"{ref.dtype}: it comes from other scenes")
        for name in self.DYNAMIC_ARRAYS:
            getattr(self, name).from_numpy(np.ascontiguousarray(state[name]))
        for name in self.HOST_ARRAYS:
            getattr(self, name)[...] = state[name]

    def close(self) -> None:
        """Free the Taichi memory of a field-storage Engine (ndarrays are freed by the GC)."""
        tree = getattr(getattr(self, "_alloc", None), "tree", None)
        if tree is not None:
            self._alloc.tree = None
            tree.destroy()

    def object_slice(self, env: int, name: str) -> slice:
        """Scene point range of object ``name`` in env ``env`` (e.g. ``pos[env, sl]``)."""
        o = self.scenes[env].object(name)
        return slice(o.p0, o.p1)
