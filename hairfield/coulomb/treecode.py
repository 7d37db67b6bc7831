"""A fast multipole method of our own for large sets of hair-like charges (``method="tree"``).

Why our own: the only installable fast multipole library, the fmm3dpy wheel, is
single-threaded, built without SIMD, has no source distribution on the package index,
and needs an estimated 26-37 GB for the half scalp's 6.4 million charges (issue 3).
At the accuracies a hair simulation needs (1e-3 on the field) a Cartesian FMM on a
Morton octree is short, runs on all cores with numba, is O(N) in time and memory,
and applies the close-pair ball kernel inside its own near field. (The method name
stays ``"tree"``: until issue 3's large-N goals this module was a Barnes-Hut
treecode with quadrupoles, 4-5 times slower at 1e6 charges and 1e-3.)

Method (Dehnen 2002, "A hierarchical O(N) force calculation algorithm", with
Cartesian Taylor expansions of total order p):

1. Points are sorted along a Morton (Z-order) curve; the octree is the set of ranges
   sharing a code prefix, split until a box holds at most `LEAF_SIZE` points (levels
   where all points share a digit are skipped, so every internal box has >= 2
   children and there are fewer than 2N boxes). Every box has a centre (of |charge|
   for sources, the centroid for separate targets) and the radius of the sphere about
   it holding its points.
2. Multipoles (P2M at the leaves, M2M upwards): M_n = sum_j q_j (c - y_j)^n / n! for
   the multi-indices |n| <= p (`_Tables` numbers them).
3. Dual tree walk: a target box and a source box of radii r_t, r_s at distance d are
   far when r_s + r_t < theta d (and no pair of them is closer than the ball radius,
   so every regularised pair is near); then M2L adds
   L_k += sum_{|n| <= p - |k|} M_n D^{n+k}(1/|R|) to the target box, with the
   derivatives from the Coulomb kernel's Taylor recurrence (`_derivatives`). Else the
   larger box is split; two leaves that fail it are near and summed directly.
4. L2L downwards and L2P at the targets: phi = sum_k L_k r^k / k!, E = -grad phi.
   The field's relative error falls as (theta)^p (tests/test_treecode.py fits it).

Parallel without locks: the target tree is cut into subtrees (`_Tree.tasks`, about
`TASKS_PER_THREAD` per thread, handed out one at a time); each walks the whole source
tree and writes only its own boxes and targets. Within a task the walk first collects
the far and near pairs, then evaluates them grouped by target box: M2L in batches of
`_M2L_BATCH` source boxes vectorised across them, and the near field of a target leaf
over the concatenation of all its near source leaves (long vector loops), from
`NEAR32_MIN_TOLERANCE` up in float32 relative to the target leaf with the ball kernel
in place (about 1e-5 of error); sources-only, a leaf pair of one subtree that is near
both ways is summed once for both leaves (Newton's third law: 35 % fewer pair
evaluations at 1e6 hair charges). Below `NEAR32_MIN_TOLERANCE` the near field is
float64 with the caller's close-pair correction.

Measured on 1e6 hair-like charges (validation/bench_coulomb.py `hair_like`, theta =
0.5): 22,000 leaves of 46 points, 7.0e6 M2L (about 250 ns each on one core at p = 5,
420 ns at p = 6) and 3.2e9 near pairs; 4.8 CPU seconds in all at p = 5 (near field
45 %, M2L 40 %, tree, moments, walk and L2P 15 %) and 6.2-6.7 at p = 6, the choice for
1e-3. Leaf sizes 96-256 change it by < 5 %. Against the fmm3dpy wheel and the earlier
treecode in one run (load 4-5): 1e6 charges at 1e-3 in 15.4 s (wheel 27.6 s, earlier
treecode 46.6 s), the half scalp's 6.4e6 in 60 s and 1.5 GB (wheel 165 s and 6.6 GB,
earlier treecode 405 s); largest errors 6.6e-5 and 5.1e-5 of the RMS field.

`expansion_for_tolerance` picks (p, theta) for a requested tolerance from a measured
calibration (`CALIBRATION`) and cost model; tests/test_treecode.py checks the result.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.coulomb.kernels import F32, FAST_MATH, source_chunk

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


#: most points per leaf box (the octree's leaves then hold about 46 on hair); the
#: total cost is flat between 96 and 256 at 1e6 hair charges (measured)
LEAF_SIZE = 128
#: target subtrees per thread (the parallel tasks of the walk): few, so that most
#: near leaf pairs lie within one task and get Newton's third law; 8 per thread
#: measured 3.2e9 pair evaluations at 1e6 hair charges, 32 per thread 3.8e9
TASKS_PER_THREAD = 8
MORTON_LEVELS = 21  # Morton bits per axis
_M2L_BATCH = 64  # source boxes per vectorised M2L batch


@numba.njit(cache=True, inline="always")
def _spread(v):  # type: ignore[no-untyped-def]
    """Spread the low 21 bits of v to every third bit."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


@numba.njit(cache=True, parallel=True)
def morton(x, lo, inv_cell):  # type: ignore[no-untyped-def]
    n = x.shape[0]
    codes = np.empty(n, dtype=np.uint64)
    top = (1 << MORTON_LEVELS) - 1
    for i in numba.prange(n):
        ix = min(max(int((x[i, 0] - lo[0]) * inv_cell), 0), top)
        iy = min(max(int((x[i, 1] - lo[1]) * inv_cell), 0), top)
        iz = min(max(int((x[i, 2] - lo[2]) * inv_cell), 0), top)
        codes[i] = (
            _spread(np.uint64(ix)) | (_spread(np.uint64(iy)) << np.uint64(1)) | (_spread(np.uint64(iz)) << np.uint64(2))
        )
    return codes


@numba.njit(cache=True)
def _build(codes, leaf):  # type: ignore[no-untyped-def]
    """Octree boxes over sorted Morton codes: (start, end, first child, child count)."""
    n = codes.shape[0]
    cap = 2 * n + 8
    start = np.empty(cap, dtype=np.int64)
    end = np.empty(cap, dtype=np.int64)
    level = np.empty(cap, dtype=np.int64)
    child0 = np.full(cap, -1, dtype=np.int64)
    nchild = np.zeros(cap, dtype=np.int64)
    start[0] = 0
    end[0] = n
    level[0] = 0
    count = 1
    k = 0
    bounds = np.empty(9, dtype=np.int64)
    while k < count:
        s = start[k]
        e = end[k]
        lv = level[k]
        if e - s > leaf:
            while lv < MORTON_LEVELS:
                shift = np.uint64(3 * (MORTON_LEVELS - 1 - lv))
                # digits are non-decreasing within the range: find the 8 boundaries
                bounds[0] = s
                j = s
                for dgt in range(8):
                    while j < e and ((codes[j] >> shift) & np.uint64(7)) == np.uint64(dgt):
                        j += 1
                    bounds[dgt + 1] = j
                nonempty = 0
                for dgt in range(8):
                    if bounds[dgt + 1] > bounds[dgt]:
                        nonempty += 1
                if nonempty > 1:
                    child0[k] = count
                    for dgt in range(8):
                        if bounds[dgt + 1] > bounds[dgt]:
                            start[count] = bounds[dgt]
                            end[count] = bounds[dgt + 1]
                            level[count] = lv + 1
                            count += 1
                    nchild[k] = nonempty
                    break
                lv += 1
        k += 1
    return start[:count].copy(), end[:count].copy(), child0[:count].copy(), nchild[:count].copy()


# ----------------------------------------------------------------------------- expansions
def _multi_indices(p: int) -> IntArray:
    """(C(p + 3, 3), 3) multi-indices (a, b, c) with a + b + c <= p, by order, then a, b descending."""
    idx = [(a, b, t - a - b) for t in range(p + 1) for a in range(t, -1, -1) for b in range(t - a, -1, -1)]
    return np.array(idx, dtype=np.int64)


class _Tables:
    """Multi-index tables of the Cartesian expansions up to order p (Dehnen 2002 style).

    Multi-indices n = (a, b, c), |n| = a + b + c <= p, are numbered by order; for each:
    its order, factorial a! b! c!, the index reached by removing one unit along each
    axis (-1 if none) or two units, the index reached by adding one unit (-1 if beyond
    p), and one lower index with its axis for building monomials x^n / n!. Triples
    (n, m, n - m) with m <= n drive the M2M and L2L shifts, triples (n, k, n + k) with
    |n| + |k| <= p the M2L.
    """

    def __init__(self, p: int) -> None:
        idx = [tuple(int(v) for v in n) for n in _multi_indices(p)]
        lut = {n: i for i, n in enumerate(idx)}
        nc = len(idx)
        self.p = p
        self.nc = nc
        self.order = np.array([sum(n) for n in idx], dtype=np.int64)
        self.fact = np.array([math.factorial(a) * math.factorial(b) * math.factorial(c) for a, b, c in idx])
        self.minus1 = np.full((nc, 3), -1, dtype=np.int64)
        self.minus2 = np.full((nc, 3), -1, dtype=np.int64)
        self.plus1 = np.full((nc, 3), -1, dtype=np.int64)
        self.up = np.zeros(nc, dtype=np.int64)
        self.updim = np.zeros(nc, dtype=np.int64)
        self.upinv = np.ones(nc)
        for i, n in enumerate(idx):
            for d in range(3):
                e = list(n)
                e[d] -= 1
                if e[d] >= 0:
                    self.minus1[i, d] = lut[tuple(e)]
                e[d] -= 1
                if e[d] >= 0:
                    self.minus2[i, d] = lut[tuple(e)]
                e = list(n)
                e[d] += 1
                self.plus1[i, d] = lut.get(tuple(e), -1)
            if i:
                d = next(d for d in range(3) if n[d] > 0)
                self.up[i] = self.minus1[i, d]
                self.updim[i] = d
                self.upinv[i] = 1.0 / n[d]
        shift = [
            (i, lut[m], lut[(n[0] - m[0], n[1] - m[1], n[2] - m[2])])
            for i, n in enumerate(idx)
            for m in idx
            if all(m[d] <= n[d] for d in range(3))
        ]
        self.shift = np.array(shift, dtype=np.int64).reshape(-1, 3)
        m2l = [
            (lut[n], lut[k], lut[(n[0] + k[0], n[1] + k[1], n[2] + k[2])])
            for k in idx
            for n in idx
            if sum(n) + sum(k) <= p
        ]
        self.m2l = np.array(m2l, dtype=np.int64).reshape(-1, 3)
        # the same with -1 replaced by nc (a zero row in the batched M2L)
        self.minus1z = np.where(self.minus1 < 0, nc, self.minus1)
        self.minus2z = np.where(self.minus2 < 0, nc, self.minus2)
        self.kptr = np.searchsorted(self.m2l[:, 1], np.arange(nc + 1)).astype(np.int64)


@numba.njit(cache=True, inline="always")
def _monomials(rx, ry, rz, up, updim, upinv, out):  # type: ignore[no-untyped-def]
    """out[n] = r^n / n! for every multi-index n (numbered as in `_Tables`)."""
    out[0] = 1.0
    for k in range(1, out.shape[0]):
        d = updim[k]
        v = rx if d == 0 else (ry if d == 1 else rz)
        out[k] = out[up[k]] * v * upinv[k]


@numba.njit(cache=True, error_model="numpy", inline="always")
def _derivatives(rx, ry, rz, order, minus1, minus2, fact, t, out):  # type: ignore[no-untyped-def]
    """out[n] = d^n/dR^n (1/|R|) at R = (rx, ry, rz), through T_n = out[n] / n!.

    T_n obeys |n| R^2 T_n + (2|n| - 1) sum_i R_i T_{n - e_i} + (|n| - 1) sum_i T_{n - 2 e_i} = 0
    (the Taylor-coefficient recurrence of the Coulomb kernel, Lindsay & Krasny 2001).
    """
    r2 = rx * rx + ry * ry + rz * rz
    inv_r2 = 1.0 / r2
    t[0] = np.sqrt(inv_r2)
    out[0] = t[0]
    for k in range(1, t.shape[0]):
        nk = order[k]
        s1 = 0.0
        j = minus1[k, 0]
        if j >= 0:
            s1 += rx * t[j]
        j = minus1[k, 1]
        if j >= 0:
            s1 += ry * t[j]
        j = minus1[k, 2]
        if j >= 0:
            s1 += rz * t[j]
        s2 = 0.0
        for i in range(3):
            j = minus2[k, i]
            if j >= 0:
                s2 += t[j]
        t[k] = -((2 * nk - 1) * s1 + (nk - 1) * s2) * inv_r2 / nk
        out[k] = t[k] * fact[k]


@numba.njit(cache=True, parallel=True)
def _centres(x, w, start, end):  # type: ignore[no-untyped-def]
    """Centre of weight |w| (the centroid where all w = 0) and enclosing radius of every box."""
    nb = start.shape[0]
    cen = np.empty((nb, 3))
    rad = np.empty(nb)
    for b in numba.prange(nb):
        s = start[b]
        e = end[b]
        tw = 0.0
        cx = 0.0
        cy = 0.0
        cz = 0.0
        for i in range(s, e):
            a = abs(w[i])
            tw += a
            cx += a * x[i, 0]
            cy += a * x[i, 1]
            cz += a * x[i, 2]
        if tw > 0:
            cx /= tw
            cy /= tw
            cz /= tw
        else:
            for i in range(s, e):
                cx += x[i, 0]
                cy += x[i, 1]
                cz += x[i, 2]
            cx /= e - s
            cy /= e - s
            cz /= e - s
        cen[b, 0] = cx
        cen[b, 1] = cy
        cen[b, 2] = cz
        r2max = 0.0
        for i in range(s, e):
            dx = x[i, 0] - cx
            dy = x[i, 1] - cy
            dz = x[i, 2] - cz
            r2max = max(r2max, dx * dx + dy * dy + dz * dz)
        rad[b] = np.sqrt(r2max)
    return cen, rad


@numba.njit(cache=True, parallel=True)
def _p2m(x, q, start, end, leaves, cen, up, updim, upinv, mom):  # type: ignore[no-untyped-def]
    """Leaf moments mom[b, n] = sum_j q_j (c_b - y_j)^n / n! (the sign of M2L folded in)."""
    nc = mom.shape[1]
    for li in numba.prange(leaves.shape[0]):
        b = leaves[li]
        mono = np.empty(nc)
        for i in range(start[b], end[b]):
            _monomials(cen[b, 0] - x[i, 0], cen[b, 1] - x[i, 1], cen[b, 2] - x[i, 2], up, updim, upinv, mono)
            for k in range(nc):
                mom[b, k] += q[i] * mono[k]


@numba.njit(cache=True)
def _m2m(child0, nchild, cen, up, updim, upinv, shift, mom):  # type: ignore[no-untyped-def]
    """Parent moments from their children's, shifted to the parent's centre (leaves up)."""
    nc = mom.shape[1]
    mono = np.empty(nc)
    for b in range(child0.shape[0] - 1, -1, -1):  # children are numbered after parents
        for c in range(child0[b], child0[b] + nchild[b]):
            _monomials(cen[b, 0] - cen[c, 0], cen[b, 1] - cen[c, 1], cen[b, 2] - cen[c, 2], up, updim, upinv, mono)
            for r in range(shift.shape[0]):
                mom[b, shift[r, 0]] += mom[c, shift[r, 1]] * mono[shift[r, 2]]


# the near field is the direct engine's source-chunk kernel (same fastmath flags)
_near = source_chunk




@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _near32(sx, sy, sz, q, xi, yi, zi, a2, ball_c, ball_k, ia3, skip):  # type: ignore[no-untyped-def]
    """Float32 near-field sums with the ball kernel inside a (scaled units).

    G = ball_c - ball_k r^2 and g = ia3 for r^2 < a2 (a uniformly charged ball),
    1/r and 1/r^3 outside; index `skip` (the target itself) contributes nothing, and
    with a2 = 0 neither does a pair at r = 0.
    """
    p = F32(0.0)
    fx = F32(0.0)
    fy = F32(0.0)
    fz = F32(0.0)
    for j in range(sx.shape[0]):
        dx = xi - sx[j]
        dy = yi - sy[j]
        dz = zi - sz[j]
        r2 = dx * dx + dy * dy + dz * dz
        inv = F32(1.0) / np.sqrt(r2) if r2 > F32(0.0) else F32(0.0)
        inside = r2 < a2
        big_g = ball_c - ball_k * r2 if inside else inv
        small_g = ia3 if inside else inv * inv * inv
        w = q[j] if j != skip else F32(0.0)
        p += w * big_g
        w3 = w * small_g
        fx += w3 * dx
        fy += w3 * dy
        fz += w3 * dz
    return p, fx, fy, fz


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _near32_mutual(sx, sy, sz, q, ap, ax, ay, az, xi, yi, zi, qi, a2, ball_c, ball_k, ia3):  # type: ignore[no-untyped-def]
    """`_near32` over distinct sources that also take the target's charge qi back.

    Adds qi G and -qi g d into (ap, ax, ay, az) of every source (Newton's third law:
    the kernel is symmetric, the separation changes sign) and returns the target's sums.
    """
    p = F32(0.0)
    fx = F32(0.0)
    fy = F32(0.0)
    fz = F32(0.0)
    for j in range(sx.shape[0]):
        dx = xi - sx[j]
        dy = yi - sy[j]
        dz = zi - sz[j]
        r2 = dx * dx + dy * dy + dz * dz
        inv = F32(1.0) / np.sqrt(r2) if r2 > F32(0.0) else F32(0.0)
        inside = r2 < a2
        big_g = ball_c - ball_k * r2 if inside else inv
        small_g = ia3 if inside else inv * inv * inv
        w = q[j]
        p += w * big_g
        w3 = w * small_g
        fx += w3 * dx
        fy += w3 * dy
        fz += w3 * dz
        ap[j] += qi * big_g
        v3 = qi * small_g
        ax[j] -= v3 * dx
        ay[j] -= v3 * dy
        az[j] -= v3 * dz
    return p, fx, fy, fz


@numba.njit(cache=True)
def _grow(a, need):  # type: ignore[no-untyped-def]
    """a, or a copy twice as long when `need` entries no longer fit."""
    if need <= a.shape[0]:
        return a
    b = np.empty(max(need, 2 * a.shape[0]), dtype=a.dtype)
    b[: a.shape[0]] = a
    return b


@numba.njit(cache=True, fastmath=FAST_MATH, error_model="numpy")
def _m2l_batch(t, srcs, s_cen, t_cen, mom, order, minus1, minus2, fact, m2l, kptr, tb, mb, rx, ry, rz, r2i, acc, loc):  # type: ignore[no-untyped-def]
    """M2L from the boxes `srcs` (at most tb.shape[1]) into box t, vectorised over sources.

    T_n = D^n (1/|R|) / n! by the recurrence of `_derivatives`, one row of tb per
    multi-index (row nc stays zero and stands for a missing lower index), then
    D = T n!, and L_k += sum_n M_n D_{n+k}, summed per source lane first. The batch is
    padded to a multiple of 8 lanes (zero moments at a unit distance).
    """
    nc = mom.shape[1]
    nb = srcs.shape[0]
    nbp = min(tb.shape[1], (nb + 7) // 8 * 8)
    for b in range(nbp):
        if b < nb:
            s = srcs[b]
            x = t_cen[t, 0] - s_cen[s, 0]
            y = t_cen[t, 1] - s_cen[s, 1]
            z = t_cen[t, 2] - s_cen[s, 2]
            for k in range(nc):
                mb[k, b] = mom[s, k]
        else:
            x = 1.0
            y = 0.0
            z = 0.0
            for k in range(nc):
                mb[k, b] = 0.0
        rx[b] = x
        ry[b] = y
        rz[b] = z
        inv = 1.0 / (x * x + y * y + z * z)
        r2i[b] = inv
        tb[0, b] = np.sqrt(inv)
    for k in range(1, nc):
        nk = order[k]
        c1 = (2.0 * nk - 1.0) / nk
        c2 = (nk - 1.0) / nk
        j0 = minus1[k, 0]
        j1 = minus1[k, 1]
        j2 = minus1[k, 2]
        i0 = minus2[k, 0]
        i1 = minus2[k, 1]
        i2 = minus2[k, 2]
        for b in range(nbp):
            s1 = rx[b] * tb[j0, b] + ry[b] * tb[j1, b] + rz[b] * tb[j2, b]
            s2 = tb[i0, b] + tb[i1, b] + tb[i2, b]
            tb[k, b] = -(c1 * s1 + c2 * s2) * r2i[b]
    # D = T n! in place: the recurrence is done, row nc stays zero
    for k in range(nc):
        f = fact[k]
        for b in range(nbp):
            tb[k, b] *= f
    for k in range(nc):
        for b in range(nbp):
            acc[b] = 0.0
        for r in range(kptr[k], kptr[k + 1]):
            n = m2l[r, 0]
            nkk = m2l[r, 2]
            for b in range(nbp):
                acc[b] += mb[n, b] * tb[nkk, b]
        lk = 0.0
        for b in range(nbp):
            lk += acc[b]
        loc[t, k] += lk


@numba.njit(cache=True, parallel=True, fastmath=FAST_MATH, error_model="numpy")
def _fmm(  # type: ignore[no-untyped-def]
    tasks,
    sx,
    sy,
    sz,
    sq,
    s_start,
    s_end,
    s_child0,
    s_nchild,
    s_cen,
    s_rad,
    mom,
    tx,
    ty,
    tz,
    tq,
    t_start,
    t_end,
    t_child0,
    t_nchild,
    t_cen,
    t_rad,
    loc,
    tab_order,
    tab_minus1z,
    tab_minus2z,
    tab_plus1,
    tab_fact,
    tab_up,
    tab_updim,
    tab_upinv,
    tab_shift,
    tab_m2l,
    tab_kptr,
    theta,
    t_weight,
    a_far,
    near32,
    same,
    inv_scale,
    qscale,
    a_scaled,
    out,
    counts,
):
    """Dual tree walk, M2L, near field, L2L and L2P for each task's target subtree.

    Every task owns one target subtree (`tasks`), walks it against the whole source
    tree, collecting its far (M2L) and near (leaf-leaf) pairs, then evaluates them
    grouped by target box: M2L in batches vectorised over the sources, the near field
    of a target leaf over the concatenation of all its near source leaves (long,
    vectorised loops). It writes only its own boxes' local expansions and its own
    targets' sums, so the tasks run in parallel without locks. Raw sums into
    out (4, M), in tree order.
    """
    nc = mom.shape[1]
    nsh = tab_shift.shape[0]
    for ti in numba.prange(tasks.shape[0]):
        root_t = tasks[ti]
        st_t = np.empty(16 * (2 * MORTON_LEVELS + 4), dtype=np.int64)
        st_s = np.empty(16 * (2 * MORTON_LEVELS + 4), dtype=np.int64)
        far_t = np.empty(1024, dtype=np.int64)
        far_s = np.empty(1024, dtype=np.int64)
        near_t = np.empty(1024, dtype=np.int64)
        near_s = np.empty(1024, dtype=np.int64)
        nfar = 0
        nnear = 0
        # 1. the walk: MAC (and no pair closer than the ball radius) -> far, else split
        # the larger box; two leaves that fail it are near
        st_t[0] = root_t
        st_s[0] = 0
        sp = 1
        while sp > 0:
            sp -= 1
            t = st_t[sp]
            s = st_s[sp]
            rx = t_cen[t, 0] - s_cen[s, 0]
            ry = t_cen[t, 1] - s_cen[s, 1]
            rz = t_cen[t, 2] - s_cen[s, 2]
            d2 = rx * rx + ry * ry + rz * rz
            rr = s_rad[s] + t_weight * t_rad[t]
            if rr * rr < theta * theta * d2 and (rr + a_far) * (rr + a_far) < d2:
                far_t = _grow(far_t, nfar + 1)
                far_s = _grow(far_s, nfar + 1)
                far_t[nfar] = t
                far_s[nfar] = s
                nfar += 1
            elif t_nchild[t] == 0 and s_nchild[s] == 0:
                near_t = _grow(near_t, nnear + 1)
                near_s = _grow(near_s, nnear + 1)
                near_t[nnear] = t
                near_s[nnear] = s
                nnear += 1
            elif s_nchild[s] == 0 or (t_nchild[t] > 0 and t_rad[t] >= s_rad[s]):
                for c in range(t_child0[t], t_child0[t] + t_nchild[t]):
                    st_t[sp] = c
                    st_s[sp] = s
                    sp += 1
            else:
                for c in range(s_child0[s], s_child0[s] + s_nchild[s]):
                    st_t[sp] = t
                    st_s[sp] = c
                    sp += 1
        counts[ti, 0] = nfar
        counts[ti, 1] = nnear
        # 2. M2L, grouped by target box
        if nfar > 0:
            o = np.argsort(far_t[:nfar], kind="mergesort")
            ft = far_t[:nfar][o]
            fs = far_s[:nfar][o]
            tb = np.zeros((nc + 1, _M2L_BATCH))
            mb = np.empty((nc, _M2L_BATCH))
            bx = np.empty(_M2L_BATCH)
            by = np.empty(_M2L_BATCH)
            bz = np.empty(_M2L_BATCH)
            b2 = np.empty(_M2L_BATCH)
            bacc = np.empty(_M2L_BATCH)
            i = 0
            while i < nfar:
                j = i
                while j < nfar and ft[j] == ft[i] and j - i < _M2L_BATCH:
                    j += 1
                _m2l_batch(
                    ft[i], fs[i:j], s_cen, t_cen, mom, tab_order, tab_minus1z, tab_minus2z, tab_fact,
                    tab_m2l, tab_kptr, tb, mb, bx, by, bz, b2, bacc, loc,
                )  # fmt: skip
                i = j
        # 3. near field, grouped by target leaf, over the concatenated source leaves;
        # sources-only, a pair of leaves of this subtree that is near both ways is
        # summed once for both (Newton's third law), by the smaller leaf number
        if nnear > 0:
            nbox = s_start.shape[0]
            key = near_t[:nnear] * nbox + near_s[:nnear]
            o = np.argsort(key)
            key = key[o]
            nt = near_t[:nnear][o]
            ns_ = near_s[:nnear][o]
            kind = np.zeros(nnear, dtype=np.int64)  # 0 one way, 1 both ways, 2 done by the other
            if same and near32:
                lo_t = t_start[root_t]
                hi_t = t_end[root_t]
                for r in range(nnear):
                    s = ns_[r]
                    t = nt[r]
                    if s != t and s_start[s] >= lo_t and s_end[s] <= hi_t:
                        kk = s * nbox + t
                        at = np.searchsorted(key, kk)
                        if at < nnear and key[at] == kk:
                            kind[r] = 1 if t < s else 2
            cap = 4096
            bx32 = np.empty(cap, dtype=np.float32)
            by32 = np.empty(cap, dtype=np.float32)
            bz32 = np.empty(cap, dtype=np.float32)
            bq32 = np.empty(cap, dtype=np.float32)
            ap = np.empty(cap, dtype=np.float32)
            ax = np.empty(cap, dtype=np.float32)
            ay = np.empty(cap, dtype=np.float32)
            az = np.empty(cap, dtype=np.float32)
            bx64 = np.empty(cap)
            by64 = np.empty(cap)
            bz64 = np.empty(cap)
            bq64 = np.empty(cap)
            a2 = F32(a_scaled * a_scaled)
            ball_c = F32(1.5 / a_scaled) if a_scaled > 0 else F32(0.0)
            ball_k = F32(0.5 / a_scaled**3) if a_scaled > 0 else F32(0.0)
            ia3 = F32(1.0 / a_scaled**3) if a_scaled > 0 else F32(0.0)
            # float32 sums are in scaled units (lengths / size, charges / qscale)
            u_pot = qscale * inv_scale
            u_field = qscale * inv_scale * inv_scale
            i = 0
            while i < nnear:
                t = nt[i]
                j = i
                tot = 0
                while j < nnear and nt[j] == t:
                    if kind[j] != 2:
                        tot += s_end[ns_[j]] - s_start[ns_[j]]
                    j += 1
                if tot > bx32.shape[0]:
                    cap = 2 * tot
                    bx32 = np.empty(cap, dtype=np.float32)
                    by32 = np.empty(cap, dtype=np.float32)
                    bz32 = np.empty(cap, dtype=np.float32)
                    bq32 = np.empty(cap, dtype=np.float32)
                    ap = np.empty(cap, dtype=np.float32)
                    ax = np.empty(cap, dtype=np.float32)
                    ay = np.empty(cap, dtype=np.float32)
                    az = np.empty(cap, dtype=np.float32)
                    bx64 = np.empty(cap)
                    by64 = np.empty(cap)
                    bz64 = np.empty(cap)
                    bq64 = np.empty(cap)
                cxl = t_cen[t, 0]
                cyl = t_cen[t, 1]
                czl = t_cen[t, 2]
                t0 = t_start[t]
                m = t_end[t] - t0
                self_at = -1
                pos = 0
                split = 0
                # one-way sources first, then the both-ways ones from `split` on
                for pas in range(2):
                    if pas == 1:
                        split = pos
                    for jj in range(i, j):
                        if kind[jj] != pas:
                            continue
                        s = ns_[jj]
                        s0 = s_start[s]
                        if same and s == t:
                            self_at = pos
                        for js in range(s_end[s] - s0):
                            if near32:
                                bx32[pos] = (sx[s0 + js] - cxl) * inv_scale
                                by32[pos] = (sy[s0 + js] - cyl) * inv_scale
                                bz32[pos] = (sz[s0 + js] - czl) * inv_scale
                                bq32[pos] = sq[s0 + js] / qscale
                            else:
                                bx64[pos] = sx[s0 + js]
                                by64[pos] = sy[s0 + js]
                                bz64[pos] = sz[s0 + js]
                                bq64[pos] = sq[s0 + js]
                            pos += 1
                counts[ti, 2] += m * tot
                if near32:
                    for jj in range(split, tot):
                        ap[jj] = F32(0.0)
                        ax[jj] = F32(0.0)
                        ay[jj] = F32(0.0)
                        az[jj] = F32(0.0)
                for k in range(m):
                    if near32:
                        xi = F32((tx[t0 + k] - cxl) * inv_scale)
                        yi = F32((ty[t0 + k] - cyl) * inv_scale)
                        zi = F32((tz[t0 + k] - czl) * inv_scale)
                        skip = self_at + k if self_at >= 0 else -1
                        p, fx, fy, fz = _near32(
                            bx32[:split], by32[:split], bz32[:split], bq32[:split], xi, yi, zi,
                            a2, ball_c, ball_k, ia3, skip,
                        )  # fmt: skip
                        if split < tot:
                            p2, fx2, fy2, fz2 = _near32_mutual(
                                bx32[split:tot], by32[split:tot], bz32[split:tot], bq32[split:tot],
                                ap[split:tot], ax[split:tot], ay[split:tot], az[split:tot],
                                xi, yi, zi, F32(tq[t0 + k] / qscale), a2, ball_c, ball_k, ia3,
                            )  # fmt: skip
                            p += p2
                            fx += fx2
                            fy += fy2
                            fz += fz2
                        out[0, t0 + k] += p * u_pot
                        out[1, t0 + k] += fx * u_field
                        out[2, t0 + k] += fy * u_field
                        out[3, t0 + k] += fz * u_field
                    else:
                        p, fx, fy, fz = _near(
                            bx64[:tot], by64[:tot], bz64[:tot], bq64[:tot], tx[t0 + k], ty[t0 + k], tz[t0 + k]
                        )
                        out[0, t0 + k] += p
                        out[1, t0 + k] += fx
                        out[2, t0 + k] += fy
                        out[3, t0 + k] += fz
                if near32 and split < tot:
                    # hand the both-ways sums back to those sources (targets of this subtree)
                    pos = split
                    for jj in range(i, j):
                        if kind[jj] != 1:
                            continue
                        s = ns_[jj]
                        for js in range(s_start[s], s_end[s]):
                            out[0, js] += ap[pos] * u_pot
                            out[1, js] += ax[pos] * u_field
                            out[2, js] += ay[pos] * u_field
                            out[3, js] += az[pos] * u_field
                            pos += 1
                i = j
        # 4. downward pass inside the subtree: L2L to the children, L2P at the leaves
        mono = np.empty(nc)
        st_t[0] = root_t
        sp = 1
        while sp > 0:
            sp -= 1
            b = st_t[sp]
            if t_nchild[b] > 0:
                for c in range(t_child0[b], t_child0[b] + t_nchild[b]):
                    _monomials(
                        t_cen[c, 0] - t_cen[b, 0], t_cen[c, 1] - t_cen[b, 1], t_cen[c, 2] - t_cen[b, 2],
                        tab_up, tab_updim, tab_upinv, mono,
                    )  # fmt: skip
                    for r in range(nsh):  # L2L: L_m(child) += sum_{k >= m} L_k d^(k-m) / (k-m)!
                        loc[c, tab_shift[r, 1]] += loc[b, tab_shift[r, 0]] * mono[tab_shift[r, 2]]
                    st_t[sp] = c
                    sp += 1
            else:
                for i in range(t_start[b], t_end[b]):
                    _monomials(
                        tx[i] - t_cen[b, 0],
                        ty[i] - t_cen[b, 1],
                        tz[i] - t_cen[b, 2],
                        tab_up,
                        tab_updim,
                        tab_upinv,
                        mono,
                    )
                    p = 0.0
                    fx = 0.0
                    fy = 0.0
                    fz = 0.0
                    for k in range(nc):
                        p += loc[b, k] * mono[k]
                        j = tab_plus1[k, 0]
                        if j >= 0:
                            fx -= loc[b, j] * mono[k]
                        j = tab_plus1[k, 1]
                        if j >= 0:
                            fy -= loc[b, j] * mono[k]
                        j = tab_plus1[k, 2]
                        if j >= 0:
                            fz -= loc[b, j] * mono[k]
                    out[0, i] += p
                    out[1, i] += fx
                    out[2, i] += fy
                    out[3, i] += fz


class _Tree:
    """Sorted points, their octree, box centres and radii."""

    def __init__(self, x: FloatArray, w: FloatArray, lo: FloatArray, size: float, leaf: int) -> None:
        codes = morton(x, lo, (1 << MORTON_LEVELS) / size)
        self.order = np.argsort(codes, kind="stable")
        codes = codes[self.order]
        self.x = np.ascontiguousarray(x[self.order])
        self.w = np.ascontiguousarray(w[self.order])
        self.start, self.end, self.child0, self.nchild = _build(codes, leaf)
        del codes
        self.cen, self.rad = _centres(self.x, self.w, self.start, self.end)
        self.leaves = np.flatnonzero(self.nchild == 0).astype(np.int64)
        self.xt = np.ascontiguousarray(self.x.T)

    def tasks(self, threads: int, per_thread: int) -> IntArray:
        """Disjoint subtrees covering every leaf, about `per_thread` per thread.

        The topmost boxes of at most n / (per_thread threads) points (or leaves),
        largest first (`tree_raw` hands them out one at a time) and dealt round-robin,
        so that even a static split of the loop gives every thread a similar mix.
        """
        npts = self.end - self.start
        cut = max(1, len(self.w) // (per_thread * threads))
        ok = (npts <= cut) | (self.nchild == 0)
        parent_ok = np.zeros(len(npts), dtype=bool)
        for ch in range(8):
            has = self.nchild > ch
            parent_ok[self.child0[has] + ch] = ok[has]
        sel = np.flatnonzero(ok & ~parent_ok)
        sel = sel[np.argsort(-npts[sel], kind="stable")]
        return np.concatenate([sel[i::threads] for i in range(threads)]).astype(np.int64)


#: calibration: largest pointwise field error over the RMS field (the tolerance's
#: measure) at theta = 0.3, 0.4, 0.5, 0.6, 0.7 for expansion order p, the worst of
#: three sets with float64 near field and the default ball radius: 30,000 hair-like
#: charges (validation/bench_coulomb.py `hair_like`), the 9,000-charge bundle and the
#: 9,000 random-sign charges in a cube of tests/test_coulomb.py (the cube is the worst
#: from p = 5 up, hair from 1.5 to 3 times better; hair-like sets of 1e5 and 1e6
#: charges have smaller errors than 3e4: 4.2e-4 and 2.1e-4 at p = 5, theta = 0.5)
CALIBRATION_THETAS = (0.3, 0.4, 0.5, 0.6, 0.7)
CALIBRATION = {
    2: (3.4e-3, 9.6e-3, 1.9e-2, 3.2e-2, 4.9e-2),
    3: (7.6e-4, 2.7e-3, 5.7e-3, 1.0e-2, 1.9e-2),
    4: (1.6e-4, 8.2e-4, 2.0e-3, 5.3e-3, 1.1e-2),
    5: (3.0e-5, 2.2e-4, 1.0e-3, 2.4e-3, 6.0e-3),
    6: (6.6e-6, 7.4e-5, 4.2e-4, 1.4e-3, 4.7e-3),
    7: (2.1e-6, 3.2e-5, 1.8e-4, 7.6e-4, 2.5e-3),
    8: (5.1e-7, 1.0e-5, 1.1e-4, 4.4e-4, 2.0e-3),
    9: (1.5e-7, 3.2e-6, 4.7e-5, 2.1e-4, 1.1e-3),
    10: (4.6e-8, 1.2e-6, 3.0e-5, 1.3e-4, 7.7e-4),
}
#: the calibrated error must be this many times below the requested tolerance. 3, not 2:
#: on a half scalp's hair layer (fibers lying over a head, denser than any calibration set)
#: a margin of 2 gave 1.53 and 2.52 times the tolerance at 1e-3 and 1e-4 (512 x 40 fibers,
#: 50,688 tracers) and 1.44 and 1.96 times on a charged 1,024 x 50 state; 3 gives 0.43-0.48
#: and 0.20-0.45 at 10-20 % more time (tests/test_coulomb_contract.py, issue 21 section 3)
CALIBRATION_MARGIN = 3.0


def _calibrated_error(p: int, theta: float) -> float:
    """Calibrated error at (p, theta): log-linear in theta between the calibration points."""
    th = np.log(CALIBRATION_THETAS)
    e = np.log(CALIBRATION[p])
    lt = math.log(theta)
    if lt <= th[0]:  # below 0.3: the slope of the first interval
        return float(np.exp(e[0] + (lt - th[0]) * (e[1] - e[0]) / (th[1] - th[0])))
    return float(np.exp(np.interp(lt, th, e)))


def _relative_cost(p: int, theta: float, near32: bool) -> float:
    """Cost per point in near-field pair evaluations (measured on 1e5-1e6 hair-like sets).

    Near pairs per point 4,000 (0.5 / theta)^2.85, three times dearer in float64; M2L
    per point 4.7 (0.5 / theta)^1.6, each worth 300 (r + 100) / 562 pairs, r = C(p + 6, 6)
    the number of multi-index pairs it sums.
    """
    near = 4000.0 * (0.5 / theta) ** 2.85 * (1.0 if near32 else 3.0)
    rows = math.comb(p + 6, 6)
    return float(near + 4.7 * (0.5 / theta) ** 1.6 * 300.0 * (rows + 100.0) / 562.0)


@functools.lru_cache(maxsize=256)
def expansion_for_tolerance(tolerance: float) -> tuple[int, float]:
    """Return (order p, opening angle theta) for a requested relative field error.

    The cheapest pair (`_relative_cost`) whose calibrated error (`CALIBRATION`, with
    theta on a grid of 0.025) is `CALIBRATION_MARGIN` times below the tolerance. Below
    the calibrated range: p = 10 and theta from the calibration's trend, at least 0.05.

    Parameters
    ----------
    tolerance : float
        Requested relative field error (largest pointwise error over the RMS field).
    """
    goal = tolerance / CALIBRATION_MARGIN
    near32 = tolerance >= NEAR32_MIN_TOLERANCE
    best: tuple[float, int, float] | None = None
    for p in CALIBRATION:
        for theta in np.arange(0.25, 0.7001, 0.025):
            if _calibrated_error(p, float(theta)) <= goal:
                c = _relative_cost(p, float(theta), near32)
                if best is None or c < best[0]:
                    best = (c, p, round(float(theta), 3))
    if best is not None:
        return best[1], best[2]
    # beyond the table: err ~ theta^slope at p = 10
    th = CALIBRATION_THETAS
    e = CALIBRATION[10]
    slope = math.log(e[1] / e[0]) / math.log(th[1] / th[0])
    theta = th[0] * (goal / e[0]) ** (1.0 / slope)
    return 10, max(0.05, float(theta))


def theta_for_tolerance(tolerance: float) -> float:
    """Return the opening angle theta `expansion_for_tolerance` picks for a tolerance."""
    return expansion_for_tolerance(tolerance)[1]


#: separate targets: the target box radius counts this many times in the MAC. The
#: local expansion gives the field one order less than the multipole expansion
#: (measured: a point-like source box and a target box of radius r at distance d give
#: about 10 times the error of the reverse), and sparse targets (probes, grids) make
#: target boxes much larger than source boxes, which sources-only sets never do
TARGET_RADIUS_WEIGHT = 2.0

#: from this tolerance up the near field is summed in float32 (with the ball kernel
#: applied inside it): its rounding, about 1e-5 of the field next to a fiber, is far
#: below the tolerance, and it runs about 3x faster than the float64 near field
NEAR32_MIN_TOLERANCE = 3e-4


@functools.lru_cache(maxsize=16)
def _tables(p: int) -> _Tables:
    """The multi-index tables of order p, built once."""
    return _Tables(p)


def _far_field(
    sources: FloatArray,
    charges: FloatArray,
    source_centre: FloatArray,
    targets: FloatArray,
    target_centre: FloatArray,
    p: int,
) -> tuple[FloatArray, FloatArray]:
    """One box's field through the FMM's own kernels: P2M, one M2L, L2P (for tests).

    Returns the raw sums (M,) sum q/r and (M, 3) sum q (x - y)/r^3 at the targets.
    """
    tab = _tables(p)
    nc = tab.nc
    mono = np.empty(nc)
    mom = np.zeros((1, nc))
    cs = np.asarray(source_centre, dtype=np.float64)
    ct = np.asarray(target_centre, dtype=np.float64)
    for y, q in zip(sources, charges, strict=True):
        _monomials(cs[0] - y[0], cs[1] - y[1], cs[2] - y[2], tab.up, tab.updim, tab.upinv, mono)
        mom[0] += q * mono
    loc = np.zeros((1, nc))
    b = _M2L_BATCH
    _m2l_batch(
        0, np.zeros(1, dtype=np.int64), cs[None], ct[None], mom, tab.order, tab.minus1z, tab.minus2z, tab.fact,
        tab.m2l, tab.kptr, np.zeros((nc + 1, b)), np.empty((nc, b)), np.empty(b), np.empty(b), np.empty(b),
        np.empty(b), np.empty(b), loc,
    )  # fmt: skip
    pot = np.empty(len(targets))
    field = np.empty((len(targets), 3))
    for i, x in enumerate(targets):
        _monomials(x[0] - ct[0], x[1] - ct[1], x[2] - ct[2], tab.up, tab.updim, tab.upinv, mono)
        pot[i] = loc[0] @ mono
        for d in range(3):
            j = tab.plus1[:, d]
            field[i, d] = -np.sum(loc[0, j[j >= 0]] * mono[j >= 0])
    return pot, field


def _moments(src: _Tree, tab: _Tables) -> FloatArray:
    """Multipole moments (boxes, nc) of the source tree: P2M at the leaves, M2M up."""
    mom = np.zeros((len(src.start), tab.nc))
    _p2m(src.x, src.w, src.start, src.end, src.leaves, src.cen, tab.up, tab.updim, tab.upinv, mom)
    _m2m(src.child0, src.nchild, src.cen, tab.up, tab.updim, tab.upinv, tab.shift, mom)
    return mom


def _walk(src: _Tree, tgt: _Tree, mom: FloatArray, tab: _Tables, th: float, same: bool, regularisation: float,
          near32: bool, size: float, qscale: float, tasks_per_thread: int | None,
          tasks: IntArray | None = None) -> tuple[FloatArray, IntArray, int]:
    """The dual tree walk (`_fmm`): raw sums out (4, M) in target-tree order, the counts per kind, the tasks."""
    loc = np.zeros((len(tgt.start), tab.nc))
    out = np.zeros((4, tgt.x.shape[0]))
    s = src.xt
    t = tgt.xt
    if tasks is None:
        tasks = tgt.tasks(numba.get_num_threads(), TASKS_PER_THREAD if tasks_per_thread is None else tasks_per_thread)
    counts = np.zeros((len(tasks), 3), dtype=np.int64)
    # tasks are handed out one at a time, not split into one static block per thread
    old_chunk = numba.set_parallel_chunksize(1)
    try:
        _fmm(
        tasks,
        s[0], s[1], s[2], src.w, src.start, src.end, src.child0, src.nchild, src.cen, src.rad, mom,
        t[0], t[1], t[2], tgt.w, tgt.start, tgt.end, tgt.child0, tgt.nchild, tgt.cen, tgt.rad, loc,
        tab.order, tab.minus1z, tab.minus2z, tab.plus1, tab.fact, tab.up, tab.updim, tab.upinv, tab.shift,
        tab.m2l, tab.kptr, th, 1.0 if same else TARGET_RADIUS_WEIGHT, regularisation, near32,
        same, 1.0 / size, qscale, regularisation / size if near32 else 0.0, out, counts,
        )  # fmt: skip
    finally:
        numba.set_parallel_chunksize(old_chunk)
    return out, counts.sum(axis=0), len(tasks)


def tree_raw(
    sources: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None,
    tolerance: float,
    regularisation: float = 0.0,
    *,
    order: int | None = None,
    theta: float | None = None,
    leaf_size: int | None = None,
    tasks_per_thread: int | None = None,
    stats: dict[str, Any] | None = None,
) -> tuple[FloatArray, FloatArray, bool]:
    """FMM sums in the convention of `hairfield.coulomb.direct_raw`.

    Parameters
    ----------
    sources : (N, 3) float64
        m.
    charges : (N,) float64
        C.
    targets : (M, 3) float64 or None
        None: at the sources, self term excluded.
    tolerance : float
        Requested relative field error (sets p, theta and the near-field precision).
    regularisation : float
        Ball radius a, m; applied inside the float32 near field.
    order, theta, leaf_size, tasks_per_thread : optional
        Override the expansion order, opening angle, leaf size and task count
        (calibration and benchmarks).
    stats : dict, optional
        Filled with the stage times (s), p, theta and the numbers of boxes, leaves,
        tasks, M2L, near leaf pairs and near point pairs.

    Returns
    -------
    pot : (M,) float64
        sum q G(r).
    field : (M, 3) float64
        sum q g(r) (x - y).
    regularised : bool
        Whether the ball kernel was applied here (else the caller corrects close pairs).
    """
    y = sources if targets is None else targets
    lo = np.minimum(sources.min(axis=0), y.min(axis=0))
    hi = np.maximum(sources.max(axis=0), y.max(axis=0))
    size = float(np.max(hi - lo)) * (1.0 + 1e-9) or 1.0
    p, th = expansion_for_tolerance(tolerance)
    p = p if order is None else order
    th = th if theta is None else theta
    leaf = LEAF_SIZE if leaf_size is None else leaf_size
    tab = _tables(p)
    clock = [time.perf_counter()]
    stages: dict[str, float] = {}

    def lap(name: str) -> None:
        clock.append(time.perf_counter())
        stages[name] = clock[-1] - clock[-2]

    src = _Tree(sources, charges, lo, size, leaf)
    tgt = src if targets is None else _Tree(targets, np.zeros(len(targets)), lo, size, leaf)
    lap("trees")
    mom = _moments(src, tab)
    lap("moments")
    near32 = tolerance >= NEAR32_MIN_TOLERANCE
    out, c, ntasks = _walk(src, tgt, mom, tab, th, targets is None, regularisation, near32, size,
                   float(np.max(np.abs(charges))) or 1.0, tasks_per_thread)
    lap("walk")
    log.debug(
        "tree: p %d, theta %.2f, %d boxes, %d leaves, %d tasks, %d M2L, %d near leaf pairs, %.3g near pairs per target",
        p, th, len(tgt.start), len(tgt.leaves), ntasks, c[0], c[1], c[2] / y.shape[0],
    )  # fmt: skip
    pot = np.empty(y.shape[0])
    field = np.empty((y.shape[0], 3))
    pot[tgt.order] = out[0]
    field[tgt.order] = out[1:].T
    lap("unsort")
    if stats is not None:
        stats.update(stages, order=p, theta=th, m2l=int(c[0]), near_leaf_pairs=int(c[1]), near_pairs=int(c[2]))
        stats.update(leaves=len(tgt.leaves), boxes=len(tgt.start), tasks=ntasks)
    log.debug("tree stages (s): %s", ", ".join(f"{k} {v:.3f}" for k, v in stages.items()))
    return pot, field, near32


class FixedTree:
    """One octree kept for many evaluations at nearby positions: a consistent FMM energy.

    The octree, its box centres and radii (grown by `skin`) and so the interaction lists
    of the walk (which pairs of boxes are far, which near) are fixed when the tree is
    built; an evaluation at moved sources recomputes only the moments (P2M, M2M about
    the fixed centres), the walk's M2L/L2P and the near field. The approximate energy is
    then one smooth function of the positions as long as no source has moved more than
    `skin` from where the tree was built (every box still encloses its sources in its
    grown radius, so the expansions stay valid): its gradient is its exact gradient and
    directional differences of it are Hessian-vector products (issue 20, step 2). A tree
    rebuilt from the positions at every evaluation (`tree_raw`) changes its lists, and so
    its error pattern, whenever the points move (measured: 2.8e-6 of the largest fiber
    residual on the 4,096 x 100 stand-in at 1e-3, docs/notes/charged-half-scalp.md).

    Parameters
    ----------
    sources : (N, 3) float64
        m.
    charges : (N,) float64
        C, fixed for the tree's life.
    tolerance : float
        Relative field error (sets p, theta, near-field precision as in `tree_raw`).
    regularisation : float
        Ball radius a, m.
    skin : float
        How far (m) a source may move from its position at the build; the box radii grow
        by it.
    box : ((3,) float64, float), optional
        Root box corner and edge length, m (default: the sources' bounding cube). A box
        fixed by the scene (head and hair reach) gives every solve the same tree root.
    """

    def __init__(self, sources: FloatArray, charges: FloatArray, tolerance: float, regularisation: float = 0.0,
                 *, skin: float, box: tuple[FloatArray, float] | None = None, order: int | None = None,
                 theta: float | None = None, leaf_size: int | None = None) -> None:
        if not (math.isfinite(skin) and skin >= 0):
            raise ValueError(f"skin = {skin!r}: must be a distance >= 0 in metres")
        x = np.ascontiguousarray(sources, dtype=np.float64)
        q = np.ascontiguousarray(charges, dtype=np.float64)
        if box is None:
            lo = x.min(axis=0)
            size = float(np.max(x.max(axis=0) - lo)) * (1.0 + 1e-9) or 1.0
        else:
            lo = np.asarray(box[0], dtype=np.float64)
            size = float(box[1])
            if not (np.all(x >= lo) and np.all(x < lo + size)):
                raise ValueError("box does not enclose the sources")
        p, th = expansion_for_tolerance(tolerance)
        self.order = p if order is None else order
        self.theta = th if theta is None else theta
        self.tolerance = tolerance
        self.regularisation = float(regularisation)
        self.skin = float(skin)
        self.near32 = tolerance >= NEAR32_MIN_TOLERANCE
        self.lo, self.size = lo, size
        self._tab = _tables(self.order)
        self._tree = _Tree(x, q, lo, size, LEAF_SIZE if leaf_size is None else leaf_size)
        self._tree.rad = self._tree.rad + self.skin
        self._qscale = float(np.max(np.abs(q))) or 1.0
        self._tasks = self._tree.tasks(numba.get_num_threads(), TASKS_PER_THREAD)
        self.reference = x.copy()
        self.evaluations = 0

    def displacement(self, sources: FloatArray) -> float:
        """Largest distance (m) of a source from its position at the build."""
        return float(np.sqrt(np.max(np.sum((sources - self.reference) ** 2, axis=1))))

    def holds(self, sources: FloatArray) -> bool:
        """Whether the tree is valid for `sources` (N, 3): no source moved beyond `skin`."""
        return self.displacement(sources) <= self.skin

    def evaluate(self, sources: FloatArray) -> tuple[FloatArray, FloatArray, bool]:
        """Raw sums (pot (N,), field (N, 3), regularised) at the sources (self excluded), as `tree_raw`.

        Raises ValueError when a source has moved beyond the skin (build a new tree).
        """
        x = np.asarray(sources, dtype=np.float64)
        if x.shape != self.reference.shape:
            raise ValueError(f"sources has shape {x.shape}; the tree was built for {self.reference.shape}")
        d = self.displacement(x)
        if not d <= self.skin:
            raise ValueError(f"a source moved {d:.3g} m from the tree's build, beyond its skin {self.skin:.3g} m")
        t = self._tree
        t.x = np.ascontiguousarray(x[t.order])
        t.xt = np.ascontiguousarray(t.x.T)
        mom = _moments(t, self._tab)
        out, _, _ = _walk(t, t, mom, self._tab, self.theta, True, self.regularisation, self.near32, self.size,
                          self._qscale, None, self._tasks)
        self.evaluations += 1
        pot = np.empty(x.shape[0])
        field = np.empty((x.shape[0], 3))
        pot[t.order] = out[0]
        field[t.order] = out[1:].T
        return pot, field, self.near32


__all__ = ["FixedTree", "LEAF_SIZE", "NEAR32_MIN_TOLERANCE", "expansion_for_tolerance", "theta_for_tolerance",
           "tree_raw"]
