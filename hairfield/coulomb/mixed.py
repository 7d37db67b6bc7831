"""The mixed-precision direct sum (``method="mixed"``): float32 far pairs, float64 near field."""

from __future__ import annotations

import logging

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.coulomb.direct import TARGET_BLOCK
from hairfield.coulomb.kernels import F32, FAST_MATH, numba_threads, regularised_kernel

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



# ----------------------------------------------------------------------------- mixed precision
#: pairs closer than this are summed in float64 by the mixed engine (see `mixed_raw`), m
MIXED_NEAR_RADIUS = 1.0e-3
#: the float32 part fades in linearly in r^2 from this fraction of MIXED_NEAR_RADIUS
MIXED_FADE_START = 0.5
# The float32 kernels compile with error_model="numpy": under numba's default ("python")
# every float division checks for zero to raise ZeroDivisionError, and that branch keeps
# LLVM from vectorising the loop (checked with inspect_asm: scalar vrsqrtss before,
# vrsqrt14ps on zmm registers after). Numba's inline="always" inlines at its own IR
# level, so an inlined kernel gets its caller's fastmath and error model: the callers
# carry the same flags.


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _source_chunk32(sx, sy, sz, q, xi, yi, zi, lo2, inv_w):  # type: ignore[no-untyped-def]
    """Float32 sums of w(r) q/r and w(r) q d/r^3 over one chunk, w the near-field fade.

    w = clamp((r^2 - lo2) * inv_w, 0, 1) is continuous, so whether a pair near the
    fade radius lands on one side or the other in float32 or float64 changes the sum
    only by rounding (a hard cut would drop or double a whole pair now and then).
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
        w = min(max((r2 - lo2) * inv_w, F32(0.0)), F32(1.0))
        inv = F32(1.0) / np.sqrt(r2) if w > F32(0.0) else F32(0.0)
        qi = w * q[j] * inv
        p += qi
        qi3 = qi * inv * inv
        fx += qi3 * dx
        fy += qi3 * dy
        fz += qi3 * dz
    return p, fx, fy, fz


_MIXED_SOURCE_BLOCK = 1024


@numba.njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _mixed_kernel(sx, sy, sz, q, tx, ty, tz, order, inv_scale, lo2, inv_w, out):  # type: ignore[no-untyped-def]
    """Far part of the mixed engine into out (4, M), in scaled units.

    Targets are visited in `order` (spatially sorted) in blocks of `TARGET_BLOCK`; for
    each block, coordinates are shifted to the block's first target and scaled by
    `inv_scale` *in float64* before rounding to float32, so the rounding error of a
    difference is relative to the distance from the block, not to the size of the
    cloud. Each source chunk is converted once per block into an L1-sized buffer and
    its float32 partial sums are accumulated in float64.
    """
    nt = tx.shape[0]
    ns = sx.shape[0]
    nb = (nt + TARGET_BLOCK - 1) // TARGET_BLOCK
    for b in numba.prange(nb):
        t0 = b * TARGET_BLOCK
        t1 = min(nt, t0 + TARGET_BLOCK)
        c0 = order[t0]
        cx = tx[c0]
        cy = ty[c0]
        cz = tz[c0]
        acc = np.zeros((4, TARGET_BLOCK))
        px = np.empty(TARGET_BLOCK, dtype=np.float32)
        py = np.empty(TARGET_BLOCK, dtype=np.float32)
        pz = np.empty(TARGET_BLOCK, dtype=np.float32)
        for k in range(t1 - t0):
            i = order[t0 + k]
            px[k] = (tx[i] - cx) * inv_scale
            py[k] = (ty[i] - cy) * inv_scale
            pz[k] = (tz[i] - cz) * inv_scale
        bx = np.empty(_MIXED_SOURCE_BLOCK, dtype=np.float32)
        by = np.empty(_MIXED_SOURCE_BLOCK, dtype=np.float32)
        bz = np.empty(_MIXED_SOURCE_BLOCK, dtype=np.float32)
        bq = np.empty(_MIXED_SOURCE_BLOCK, dtype=np.float32)
        for s0 in range(0, ns, _MIXED_SOURCE_BLOCK):
            m = min(ns, s0 + _MIXED_SOURCE_BLOCK) - s0
            for j in range(m):
                bx[j] = (sx[s0 + j] - cx) * inv_scale
                by[j] = (sy[s0 + j] - cy) * inv_scale
                bz[j] = (sz[s0 + j] - cz) * inv_scale
                bq[j] = q[s0 + j]
            for k in range(t1 - t0):
                p, fx, fy, fz = _source_chunk32(bx[:m], by[:m], bz[:m], bq[:m], px[k], py[k], pz[k], lo2, inv_w)
                acc[0, k] += p
                acc[1, k] += fx
                acc[2, k] += fy
                acc[3, k] += fz
        for k in range(t1 - t0):
            i = order[t0 + k]
            for c in range(4):
                out[c, i] = acc[c, k]


def mixed_raw(
    sources: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None,
    threads: int | None,
    a: float = 0.0,
) -> tuple[FloatArray, FloatArray, int]:
    """Mixed-precision direct sum, in the convention of `direct_raw`.

    At the charges themselves (``targets is None``) this is the symmetric engine,
    `_mixed_sym_raw`: every pair computed once. At separate targets the symmetry does
    not apply and the sum is one-sided (below): `_mixed_kernel` in float32 over spatially
    sorted target blocks, plus a float64 near list (pairs closer than
    `MIXED_NEAR_RADIUS`, from a KD-tree) with a continuous fade between the two. That
    list holds every pair closer than the regularisation radius `a` (when a <= the fade
    start), so the ball kernel is applied there directly, with no add-then-subtract of
    the huge bare terms; the third return value counts those pairs (-1: not applied,
    the caller corrects as for the other engines).

    Why our own engine: on the tress (29,700 charges) the fmm3dpy wheel is
    single-threaded without SIMD, 2.5 s at 1e-6 and 0.56 s even at 1e-3 (issue 3; a
    native AVX-512 FMM3D build 0.34 s at 1e-6 on 2 cores), while the float64 direct sum
    is bounded by AVX-512 square roots and divisions (0.43 s). Float32 pair arithmetic
    with the hardware reciprocal square root is several times cheaper per pair, and
    computing each pair once halves the pairs: the symmetric engine measured 3.0-3.4x
    faster than the float64 sum in the same runs (validation/fig3_fmm_accuracy.py
    gives the tress's figures, time and error against direct and fmm3dpy). Its error
    is controlled by forming differences relative to a nearby centre in float64 before
    rounding (so they carry float32's relative precision, not the cloud size's), float64
    accumulation of float32 partial sums, and float64 for the pairs that dominate a
    tracer's field (those closer than `MIXED_NEAR_RADIUS`).
    """
    if targets is None:
        return _mixed_sym_raw(sources, charges, threads, a)
    from scipy.spatial import cKDTree

    y = targets
    lo = np.minimum(sources.min(axis=0), y.min(axis=0))
    hi = np.maximum(sources.max(axis=0), y.max(axis=0))
    scale = float(max(np.max(hi - lo), MIXED_NEAR_RADIUS))
    qscale = float(np.max(np.abs(charges))) or 1.0
    tree_y = cKDTree(y, leafsize=TARGET_BLOCK)
    order = np.ascontiguousarray(tree_y.indices, dtype=np.int64)
    rc = MIXED_NEAR_RADIUS
    r_lo = MIXED_FADE_START * rc
    lo2 = (r_lo / scale) ** 2
    inv_w = 1.0 / ((rc / scale) ** 2 - lo2)
    s = np.ascontiguousarray(sources.T)
    t = np.ascontiguousarray(y.T)
    out = np.empty((4, y.shape[0]))
    q32 = np.ascontiguousarray(charges / qscale, dtype=np.float32)
    with numba_threads(threads):
        _mixed_kernel(
            s[0],
            s[1],
            s[2],
            q32,
            t[0],
            t[1],
            t[2],
            order,
            1.0 / scale,
            np.float32(lo2),
            np.float32(inv_w),
            out,
        )
    pot = out[0] * (qscale / scale)
    field = np.ascontiguousarray(out[1:].T) * (qscale / scale**2)
    # near part in float64: the complement (1 - w) of the fade, the ball kernel inside a
    own_reg = 0.0 <= a <= r_lo
    sdm = tree_y.sparse_distance_matrix(cKDTree(sources), rc, output_type="ndarray")
    i = sdm["i"].astype(np.int64)
    j = sdm["j"].astype(np.int64)
    nclose = 0
    if len(i):
        d = y[i] - sources[j]
        r2 = np.einsum("ij,ij->i", d, d)
        w = np.clip((r2 / scale**2 - lo2) * inv_w, 0.0, 1.0)
        keep = ((r2 > 0) | (own_reg and a > 0)) & (w < 1.0)
        i, j, d, r2, w = i[keep], j[keep], d[keep], r2[keep], w[keep]
        if own_reg and a > 0:
            big_g, small_g = regularised_kernel(np.sqrt(r2), a)
            nclose = int(np.count_nonzero(r2 < a * a))
        else:
            big_g = 1.0 / np.sqrt(r2)
            small_g = big_g**3
        qw = charges[j] * (1.0 - w)
        np.add.at(pot, i, qw * big_g)
        np.add.at(field, i, (qw * small_g)[:, None] * d)
    return pot, field, (nclose if own_reg else -1)


# ----------------------------------------------------------------------------- mixed, symmetric
#: points per block of the symmetric mixed engine (its unit of near/far classification)
_SYM_BLOCK = 64
#: far blocks summed in one pass of its inner loop (inner loop length up to 4 x 64)
_SYM_SPAN = 4
_SYM_STRIDE = _SYM_BLOCK * _SYM_SPAN
#: a block pair is "near" (float64) when its boxes are closer than this fraction of the
#: larger box, as well as when closer than `MIXED_NEAR_RADIUS`: it bounds the float32
#: rounding of a far pair's difference, relative to its distance, by about 11 times
#: float32's unit roundoff (7e-7) whatever the cloud (the tress: 1 mm decides)
MIXED_NEAR_BOX_FRACTION = 0.1


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _far_rows32(xa, ya, za, qa, xb, yb, zb, qb, buf, m):  # type: ignore[no-untyped-def]
    """Two targets a, b against m sources in float32, both ways (Newton's third law).

    `buf` holds the sources' x, y, z, q and then their potential and field
    accumulators, `_SYM_STRIDE` apart (one array with constant offsets: the loop
    vectorises; with separate arrays LLVM cannot rule out aliasing and does not).
    Returns the targets' sums and adds their terms to the sources' accumulators; two
    targets per pass share the loads and stores of the sources (measured 1.1x).
    No r = 0 branch: far pairs are at least the near radius apart.
    """
    pa = F32(0.0)
    fxa = F32(0.0)
    fya = F32(0.0)
    fza = F32(0.0)
    pb = F32(0.0)
    fxb = F32(0.0)
    fyb = F32(0.0)
    fzb = F32(0.0)
    for j in range(m):
        sx = buf[j]
        sy = buf[_SYM_STRIDE + j]
        sz = buf[2 * _SYM_STRIDE + j]
        sq = buf[3 * _SYM_STRIDE + j]
        dx = xa - sx
        dy = ya - sy
        dz = za - sz
        ex = xb - sx
        ey = yb - sy
        ez = zb - sz
        inv = F32(1.0) / np.sqrt(dx * dx + dy * dy + dz * dz)
        jnv = F32(1.0) / np.sqrt(ex * ex + ey * ey + ez * ez)
        inv2 = inv * inv
        jnv2 = jnv * jnv
        pj = sq * inv
        pa += pj
        cj = pj * inv2
        fxa += cj * dx
        fya += cj * dy
        fza += cj * dz
        pk = sq * jnv
        pb += pk
        ck = pk * jnv2
        fxb += ck * ex
        fyb += ck * ey
        fzb += ck * ez
        pi = qa * inv
        pl = qb * jnv
        ci = pi * inv2
        cl = pl * jnv2
        buf[4 * _SYM_STRIDE + j] += pi + pl
        buf[5 * _SYM_STRIDE + j] -= ci * dx + cl * ex
        buf[6 * _SYM_STRIDE + j] -= ci * dy + cl * ey
        buf[7 * _SYM_STRIDE + j] -= ci * dz + cl * ez
    return pa, fxa, fya, fza, pb, fxb, fyb, fzb


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def _far_span32(tx, ty, tz, tq, buf, m, tacc):  # type: ignore[no-untyped-def]
    """A target block (float32 coordinates tx, ty, tz, charges tq; even length) against the m sources in buf."""
    for k in range(0, tx.shape[0], 2):
        pa, fxa, fya, fza, pb, fxb, fyb, fzb = _far_rows32(
            tx[k], ty[k], tz[k], tq[k], tx[k + 1], ty[k + 1], tz[k + 1], tq[k + 1], buf, m
        )
        tacc[0, k] += pa
        tacc[1, k] += fxa
        tacc[2, k] += fya
        tacc[3, k] += fza
        tacc[0, k + 1] += pb
        tacc[1, k + 1] += fxb
        tacc[2, k + 1] += fyb
        tacc[3, k + 1] += fzb


@numba.njit(cache=True, fastmath=FAST_MATH, error_model="numpy", inline="always")
def _near_row64(xi, yi, zi, qi, buf, a2, c3a2, h, ia3):  # type: ignore[no-untyped-def]
    """One target against one source block in float64 with the ball kernel, both ways.

    `buf` as in `_far_rows32` with stride `_SYM_BLOCK`. G = 1/r, g = 1/r^3 beyond a;
    G = (3 a^2 - r^2) / (2 a^3), g = 1/a^3 inside (a = 0: never inside); pairs at r = 0
    add G(0) = 3 / (2a) to the potential and nothing to the field (nothing at all when
    a = 0). Also returns how many sources are closer than a.
    """
    p = 0.0
    fx = 0.0
    fy = 0.0
    fz = 0.0
    nclose = 0.0
    for j in range(_SYM_BLOCK):
        dx = xi - buf[j]
        dy = yi - buf[_SYM_BLOCK + j]
        dz = zi - buf[2 * _SYM_BLOCK + j]
        r2 = dx * dx + dy * dy + dz * dz
        inv = 1.0 / np.sqrt(r2) if r2 > 0.0 else 0.0
        inside = r2 < a2
        big = (c3a2 - r2) * h if inside else inv
        small = ia3 if inside else inv * inv * inv
        nclose += 1.0 if inside else 0.0
        pj = buf[3 * _SYM_BLOCK + j]
        p += pj * big
        cj = pj * small
        fx += cj * dx
        fy += cj * dy
        fz += cj * dz
        buf[4 * _SYM_BLOCK + j] += qi * big
        ci = qi * small
        buf[5 * _SYM_BLOCK + j] -= ci * dx
        buf[6 * _SYM_BLOCK + j] -= ci * dy
        buf[7 * _SYM_BLOCK + j] -= ci * dz
    return p, fx, fy, fz, nclose


@numba.njit(cache=True, fastmath=FAST_MATH, error_model="numpy")
def _near_pair64(x0, x1, x2, qs, t0, s0, buf, a, tacc):  # type: ignore[no-untyped-def]
    """Block t0 against block s0 (float64, ball kernel); s0 == t0: one-sided, self excluded.

    Leaves the source block's accumulators in buf[4 B:] and returns the number of
    ordered pairs closer than a (self pairs not counted).
    """
    b = _SYM_BLOCK
    for j in range(b):
        buf[j] = x0[s0 + j]
        buf[b + j] = x1[s0 + j]
        buf[2 * b + j] = x2[s0 + j]
        buf[3 * b + j] = qs[s0 + j]
    for j in range(4 * b, 8 * b):
        buf[j] = 0.0
    a2 = a * a
    h = 0.5 / (a * a2) if a > 0.0 else 0.0
    ia3 = 2.0 * h
    diag = s0 == t0
    n = 0.0
    for k in range(b):
        i = t0 + k
        if diag:
            buf[3 * b + k] = 0.0  # the self term: no charge in the target's own slot
        p, fx, fy, fz, nc = _near_row64(x0[i], x1[i], x2[i], qs[i], buf, a2, 3.0 * a2, h, ia3)
        if diag:
            buf[3 * b + k] = qs[i]
            if a > 0.0:
                nc -= 1.0  # the own slot (r = 0) counted as inside
        n += nc
        tacc[0, k] += p
        tacc[1, k] += fx
        tacc[2, k] += fy
        tacc[3, k] += fz
    return n


@numba.njit(cache=True, error_model="numpy")
def _sym_row(x0, x1, x2, qs, q32, lo, hi, ext, bi, jlo, jhi, rnear, frac, a, acc):  # type: ignore[no-untyped-def]
    """Block row bi of the symmetric mixed engine against the blocks max(bi, jlo) .. jhi - 1.

    Block bi against itself if bi is in the range, and against every later block in it.
    Adds block bi's sums and every other block's share to acc (4, Np); returns the close pairs.
    Consecutive far blocks go through the float32 inner loop together (up to
    `_SYM_SPAN`), with coordinates relative to the centre of block bi rounded from
    float64, so a difference's rounding is relative to the distance from block bi.
    """
    b = _SYM_BLOCK
    nb = jhi
    t0 = bi * b
    acc0 = acc[0]
    acc1 = acc[1]
    acc2 = acc[2]
    acc3 = acc[3]
    cx = 0.5 * (lo[0, bi] + hi[0, bi])
    cy = 0.5 * (lo[1, bi] + hi[1, bi])
    cz = 0.5 * (lo[2, bi] + hi[2, bi])
    tx = np.empty(b, dtype=np.float32)
    ty = np.empty(b, dtype=np.float32)
    tz = np.empty(b, dtype=np.float32)
    tq = np.empty(b, dtype=np.float32)
    for k in range(b):
        tx[k] = x0[t0 + k] - cx
        ty[k] = x1[t0 + k] - cy
        tz[k] = x2[t0 + k] - cz
        tq[k] = q32[t0 + k]
    tacc = np.zeros((4, b))
    buf32 = np.empty(8 * _SYM_STRIDE, dtype=np.float32)
    buf64 = np.empty(8 * b)
    nclose = 0.0
    bj = max(bi, jlo)
    if bj == bi:
        nclose += _near_pair64(x0, x1, x2, qs, t0, t0, buf64, a, tacc)
        bj += 1
    while bj < nb:
        # box gap between blocks bi and bj against the near radius of the pair
        gap2 = 0.0
        for c in range(3):
            g = max(lo[c, bj] - hi[c, bi], lo[c, bi] - hi[c, bj], 0.0)
            gap2 += g * g
        rn = max(rnear, frac * max(ext[bi], ext[bj]))
        if gap2 < rn * rn:
            s0 = bj * b
            nclose += 2.0 * _near_pair64(x0, x1, x2, qs, t0, s0, buf64, a, tacc)
            for j in range(b):
                acc0[s0 + j] += buf64[4 * b + j]
                acc1[s0 + j] += buf64[5 * b + j]
                acc2[s0 + j] += buf64[6 * b + j]
                acc3[s0 + j] += buf64[7 * b + j]
            bj += 1
            continue
        # a span of consecutive far blocks bj0 .. bj - 1
        bj0 = bj
        bj += 1
        while bj < nb and bj - bj0 < _SYM_SPAN:
            gap2 = 0.0
            for c in range(3):
                g = max(lo[c, bj] - hi[c, bi], lo[c, bi] - hi[c, bj], 0.0)
                gap2 += g * g
            rn = max(rnear, frac * max(ext[bi], ext[bj]))
            if gap2 < rn * rn:
                break
            bj += 1
        s0 = bj0 * b
        m = (bj - bj0) * b
        for j in range(m):
            buf32[j] = x0[s0 + j] - cx
            buf32[_SYM_STRIDE + j] = x1[s0 + j] - cy
            buf32[2 * _SYM_STRIDE + j] = x2[s0 + j] - cz
            buf32[3 * _SYM_STRIDE + j] = q32[s0 + j]
        for c in range(4, 8):
            for j in range(m):
                buf32[c * _SYM_STRIDE + j] = 0.0
        _far_span32(tx, ty, tz, tq, buf32, m, tacc)
        for j in range(m):
            acc0[s0 + j] += buf32[4 * _SYM_STRIDE + j]
            acc1[s0 + j] += buf32[5 * _SYM_STRIDE + j]
            acc2[s0 + j] += buf32[6 * _SYM_STRIDE + j]
            acc3[s0 + j] += buf32[7 * _SYM_STRIDE + j]
    for k in range(b):
        acc0[t0 + k] += tacc[0, k]
        acc1[t0 + k] += tacc[1, k]
        acc2[t0 + k] += tacc[2, k]
        acc3[t0 + k] += tacc[3, k]
    return nclose


#: blocks per row group and per column tile of the symmetric engine's work items: a
#: column tile's sources and accumulators (32 x 64 points, 120 kB) stay in cache while
#: the 8 rows of a group pass over them
_SYM_ROWS = 8
_SYM_COLS = 32


@numba.njit(cache=True, parallel=True, error_model="numpy")
def _sym_kernel(x0, x1, x2, qs, q32, lo, hi, ext, rnear, frac, a, items, acc, counts):  # type: ignore[no-untyped-def]
    """All work items (row group, column tile) of `items` (n, 2); thread t adds into acc[t]."""
    nb = lo.shape[1]
    for w in numba.prange(items.shape[0]):
        t = numba.get_thread_id()  # type: ignore[attr-defined]
        g0 = items[w, 0]
        c0 = items[w, 1]
        c1 = min(nb, c0 + _SYM_COLS)
        n = 0.0
        for bi in range(g0, min(nb, g0 + _SYM_ROWS, c1)):
            n += _sym_row(x0, x1, x2, qs, q32, lo, hi, ext, bi, c0, c1, rnear, frac, a, acc[t])
        counts[w] = n


def _mixed_sym_raw(
    x: FloatArray, charges: FloatArray, threads: int | None, a: float
) -> tuple[FloatArray, FloatArray, int]:
    """Symmetric mixed-precision sum at the charges themselves (self term excluded).

    The points are sorted along a KD-tree (scipy's cKDTree, leaf order) and cut into
    blocks of `_SYM_BLOCK` (the last padded with zero charges far outside the cloud).
    Every pair of blocks I <= J is visited once and each pair's terms go to both ends
    (Newton's third law: half the pair arithmetic of a one-sided sum). Block pairs
    whose bounding boxes come closer than max(`MIXED_NEAR_RADIUS`, a,
    `MIXED_NEAR_BOX_FRACTION` x the larger box) are summed in float64 with the ball
    kernel in place - they hold every pair closer than a, so no KD-tree pass and no
    correction afterwards; the rest in float32 with no fade and no r = 0 branch.
    Work items are tiles of `_SYM_ROWS` rows by `_SYM_COLS` column blocks, the largest
    first, handed out one at a time; each thread accumulates into its own arrays,
    summed at the end. Coordinates are scaled to the cloud and charges to the largest,
    as in `mixed_raw`.

    Measured per core (single thread, CPU time): the float32 far loop 2.5e9 pair
    terms per second (each both ways), the float64 near loop 0.8e9. On the tress 5 %
    of the block pairs are near and 98 % of the far blocks run in spans of four; of the
    sum's 0.23 s of CPU time the far loop takes 0.17 s, the near blocks 0.03 s, and
    converting and flushing the spans' sources 0.03 s.
    """
    from scipy.spatial import cKDTree

    n = x.shape[0]
    b = _SYM_BLOCK
    lo0 = x.min(axis=0)
    scale = float(max(np.max(x.max(axis=0) - lo0), MIXED_NEAR_RADIUS))
    qscale = float(np.max(np.abs(charges))) or 1.0
    order = cKDTree(x, leafsize=b, balanced_tree=False, compact_nodes=False).indices
    nb = (n + b - 1) // b
    npad = nb * b
    xs = np.empty((3, npad))
    xs[:, :n] = ((x[order] - lo0) / scale).T
    # padding: zero charges on a diagonal line outside the cloud, farther than a from
    # every point and from each other (so they count as no close pair)
    a_s = a / scale
    xs[:, n:] = 4.0 + 2.0 * a_s + np.arange(npad - n) * max(1.0 / b, 2.0 * a_s)
    qs = np.zeros(npad)
    qs[:n] = charges[order] / qscale
    # bounding boxes of the real points of each block
    full = n // b
    lo = np.empty((3, nb))
    hi = np.empty((3, nb))
    blocks = xs[:, : full * b].reshape(3, full, b)
    lo[:, :full] = blocks.min(axis=2)
    hi[:, :full] = blocks.max(axis=2)
    if full < nb:
        lo[:, full] = xs[:, full * b : n].min(axis=1)
        hi[:, full] = xs[:, full * b : n].max(axis=1)
    ext = np.ascontiguousarray((hi - lo).max(axis=0))
    rnear = max(MIXED_NEAR_RADIUS, a) / scale
    # work items: every (row group, column tile) with some block pair bi <= bj; the
    # largest first (the tiles farthest right of a group's rows), for the dynamic schedule
    g, c = np.meshgrid(np.arange(0, nb, _SYM_ROWS), np.arange(0, nb, _SYM_COLS), indexing="ij")
    keep = c + _SYM_COLS > g
    items = np.stack([g[keep], c[keep]], axis=1).astype(np.int64)
    items = items[np.argsort(items[:, 0] - items[:, 1], kind="stable")]
    with numba_threads(threads):
        acc = np.zeros((numba.get_num_threads(), 4, npad))
        counts = np.zeros(len(items))
        with numba.parallel_chunksize(1):
            _sym_kernel(
                xs[0],
                xs[1],
                xs[2],
                qs,
                qs.astype(np.float32),
                lo,
                hi,
                ext,
                rnear,
                MIXED_NEAR_BOX_FRACTION,
                a_s,
                items,
                acc,
                counts,
            )
    tot = acc.sum(axis=0) if acc.shape[0] > 1 else acc[0]
    pot = np.empty(n)
    field = np.empty((n, 3))
    pot[order] = tot[0, :n] * (qscale / scale)
    field[order] = tot[1:, :n].T * (qscale / scale**2)
    return pot, field, int(round(float(counts.sum())))
