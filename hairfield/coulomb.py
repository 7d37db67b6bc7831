"""Coulomb potential and field of point charges: one interface, several engines.

`evaluate` is the contract the rest of hairfield relies on (paper Sec. 2.2, eq. 1-2):

    phi(x) = k sum_j q_j G(|x - x_j|),   E(x) = -grad phi(x),   k = 1 / (4 pi eps0),

SI units (m, C, V, V/m), at given targets or, when no targets are given, at the charges
themselves with the self term excluded. Engines (``method=``):

- ``"direct"``: the exact O(N M) sum, compiled with numba, parallel over target blocks,
  blocked over sources so that memory stays O(N + M) and the source block stays in
  cache. Float64 throughout: it is the reference every other engine is tested against
  (the pairing of FMM3D's ``lfmm3d`` with ``l3ddir``).
- ``"mixed"``: the same O(N M) sum with float32 pair arithmetic (hardware reciprocal
  square root) where it is accurate enough and float64 where it is not (`_mixed_raw`
  says why). At the charges themselves every pair is computed once and added to both
  ends (Newton's third law) over spatially sorted blocks of 64: block pairs closer
  than 1 mm in float64 with the ball kernel in place, the rest in float32
  (`_mixed_sym_raw`); at separate targets it is one-sided with a float64 KD-tree near
  list. On the tress 3.0-3.4 times faster than ``direct`` (1.9 times at targets);
  measured field error there about 1e-7 of the RMS field (validation/fig3_fmm_accuracy.py).
- ``"tree"``: our Cartesian fast multipole method (`hairfield.treecode` says why we
  wrote one), parallel, expansion order and opening angle set from the tolerance.
- ``"fmm"``: the fast multipole method of FMM3D (`fmm3dpy.lfmm3d`), wrapped in one
  adapter, `_fmm_raw`, that handles its (3, n) layout, its 1/(4 pi r) kernel, the sign
  of its gradient and its error code.
- ``"auto"`` (default): the fastest engine by a cost model measured on this machine
  (`estimate_seconds`, validation/bench_coulomb.py) among those whose measured error
  meets the tolerance (`choose_method`; ``mixed`` only for sources-only evaluations).

The tolerance is a relative error of the field; tests and the validation scripts
measure it as the largest pointwise error over the RMS field of the reference
(``max_i |E_i - E_i^ref| / rms_j |E_j^ref|``) and report the relative L2 error too.

Close pairs (`regularisation`). A tracer stands for a piece of fiber (3 mm at the
paper's 330 tracers per metre) whose charge sits on a cylinder about 70 um across, but
tracers of neighbouring fibers can come within a few micrometres of each other, where
the point-charge field is unphysical (in the 300-fiber tress hanging under gravity the
closest pair is 0.6 um apart and the largest unsoftened field is 10,000 times the
mean; 1.3 % of the tracers have a neighbour within 50 um). We treat every *source*
tracer as a uniformly charged ball of radius a (default `DEFAULT_REGULARISATION` =
50 um, about the fiber diameter: two fibers cannot come closer than one diameter
axis to axis, so charge closer than that is a modelling artefact). Its potential and
field at distance r are

    G(r) = 1/r,                      E ~ r_vec / r^3        for r >= a,
    G(r) = (3 a^2 - r^2) / (2 a^3),  E ~ r_vec / a^3        for r <  a,

continuous with its first derivative at r = a, finite at r = 0, and exactly Coulomb
beyond a: the field away from the fibers (farther than a from every tracer) is not
changed at all, unlike Plummer softening 1/sqrt(r^2 + a^2), whose long tail changes
every field a little (validation/fig3_fmm_accuracy.py, on the tress with a = 50 um:
the ball changes 1.3 % of the fields by more than 1 %, Plummer 39 %). The kernel is symmetric in the two
points, so forces obey Newton's third law and derive from the energy
1/2 sum_i q_i phi_i (what the coupled equilibrium needs).

The engines compute the plain 1/r sum (pairs at zero distance skipped, which is how
the self term is excluded); `_close_pair_correction` then replaces 1/r by G for the
few pairs closer than a, found with scipy's cKDTree (the same formula for every
engine; ``mixed`` applies it in its float64 near blocks, or near list at targets).
``regularisation=0`` gives the bare Coulomb sum. Near-coincident pairs cost the FMM
digits: its own rounding of their huge bare terms (0.6 um apart: 1.8e9 V/m) does not
cancel with the correction, which floors its error near 7e-7 of the RMS field on the
tress.

Threads: ``direct``, ``mixed`` and ``tree`` run on numba's thread pool; its size is
numba's default (all cores: ``NUMBA_NUM_THREADS``), and ``threads=`` sets it for one
call (``numba.set_num_threads``, restored afterwards). On a loaded machine one thread
can be as fast as two (validation/fig3_fmm_accuracy.py reports both). The fmm3dpy
wheel is single-threaded (it links no OpenMP runtime), so ``threads`` and
OMP_NUM_THREADS do not change it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Iterator
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from ._optional import require

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: vacuum permittivity, F/m (CODATA 2018)
EPSILON_0 = 8.8541878128e-12
#: Coulomb constant k = 1 / (4 pi eps0), N m^2 / C^2
K_COULOMB = 1.0 / (4.0 * math.pi * EPSILON_0)
#: default radius a of the charged ball each source tracer stands for, m (about the fiber diameter)
DEFAULT_REGULARISATION = 5.0e-5
#: tolerance -> FMM3D eps: FMM3D's eps bounds the error relative to the sum of |terms|,
#: which for hair (charges of one sign) is close to the relative field error; measured
#: field errors at eps = tolerance stay below the tolerance (tests/test_coulomb.py).
FMM_EPS_FACTOR = 1.0

METHODS = ("auto", "direct", "mixed", "tree", "fmm")


# ----------------------------------------------------------------------------- direct sum
_TARGET_BLOCK = 64
_SOURCE_BLOCK = 4096
# no 'nnan'/'ninf': the r = 0 branch must stay exact; 'reassoc' lets the source loop
# vectorise (AVX-512 on the development machine), 'contract' allows FMA
_FLAGS = {"reassoc", "contract", "arcp", "afn", "nsz"}


@numba.njit(cache=True, fastmath=_FLAGS, inline="always")
def _source_chunk(sx, sy, sz, q, xi, yi, zi):  # type: ignore[no-untyped-def]
    """Sum q/r and q (x - x_j)/r^3 over one chunk of sources, skipping r = 0.

    The chunk arrives as slices indexed from 0: with ``range(s0, s1)`` numba cannot
    prove the index non-negative, inserts its negative-index wrap-around and the loop
    no longer vectorises (measured 4x slower).
    """
    p = 0.0
    fx = 0.0
    fy = 0.0
    fz = 0.0
    for j in range(sx.shape[0]):
        dx = xi - sx[j]
        dy = yi - sy[j]
        dz = zi - sz[j]
        r2 = dx * dx + dy * dy + dz * dz
        inv = 1.0 / np.sqrt(r2) if r2 > 0.0 else 0.0
        qi = q[j] * inv
        p += qi
        qi3 = qi * inv * inv
        fx += qi3 * dx
        fy += qi3 * dy
        fz += qi3 * dz
    return p, fx, fy, fz


@numba.njit(cache=True, parallel=True, fastmath=_FLAGS)
def _direct_kernel(sx, sy, sz, q, tx, ty, tz, out):  # type: ignore[no-untyped-def]
    """Raw sums into out (4, M): sum_j q_j / r and sum_j q_j (x - x_j) / r^3.

    Target blocks of `_TARGET_BLOCK` are spread over the threads; each block walks the
    sources in chunks of `_SOURCE_BLOCK` (4 arrays x 4096 x 8 B = 128 kB, stays in L2)
    so that a million sources are not streamed from memory once per target.
    """
    nt = tx.shape[0]
    ns = sx.shape[0]
    nb = (nt + _TARGET_BLOCK - 1) // _TARGET_BLOCK
    for b in numba.prange(nb):
        t0 = b * _TARGET_BLOCK
        t1 = min(nt, t0 + _TARGET_BLOCK)
        acc = np.zeros((4, _TARGET_BLOCK))
        for s0 in range(0, ns, _SOURCE_BLOCK):
            s1 = min(ns, s0 + _SOURCE_BLOCK)
            bx = sx[s0:s1]
            by = sy[s0:s1]
            bz = sz[s0:s1]
            bq = q[s0:s1]
            for i in range(t0, t1):
                p, fx, fy, fz = _source_chunk(bx, by, bz, bq, tx[i], ty[i], tz[i])
                k = i - t0
                acc[0, k] += p
                acc[1, k] += fx
                acc[2, k] += fy
                acc[3, k] += fz
        for i in range(t0, t1):
            for c in range(4):
                out[c, i] = acc[c, i - t0]


def _direct_raw(
    sources: FloatArray, charges: FloatArray, targets: FloatArray, threads: int | None
) -> tuple[FloatArray, FloatArray]:
    """Raw direct sums (1/r kernel, no constant): (M,) sum q/r and (M, 3) sum q (x-y)/r^3."""
    s = np.ascontiguousarray(sources.T)
    t = np.ascontiguousarray(targets.T)
    out = np.empty((4, targets.shape[0]))
    with _numba_threads(threads):
        _direct_kernel(s[0], s[1], s[2], np.ascontiguousarray(charges), t[0], t[1], t[2], out)
    return out[0].copy(), np.ascontiguousarray(out[1:].T)


# ----------------------------------------------------------------------------- mixed precision
#: pairs closer than this are summed in float64 by the mixed engine (see `_mixed_raw`), m
MIXED_NEAR_RADIUS = 1.0e-3
#: the float32 part fades in linearly in r^2 from this fraction of MIXED_NEAR_RADIUS
MIXED_FADE_START = 0.5
_F32 = np.float32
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
    p = _F32(0.0)
    fx = _F32(0.0)
    fy = _F32(0.0)
    fz = _F32(0.0)
    for j in range(sx.shape[0]):
        dx = xi - sx[j]
        dy = yi - sy[j]
        dz = zi - sz[j]
        r2 = dx * dx + dy * dy + dz * dz
        w = min(max((r2 - lo2) * inv_w, _F32(0.0)), _F32(1.0))
        inv = _F32(1.0) / np.sqrt(r2) if w > _F32(0.0) else _F32(0.0)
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

    Targets are visited in `order` (spatially sorted) in blocks of `_TARGET_BLOCK`; for
    each block, coordinates are shifted to the block's first target and scaled by
    `inv_scale` *in float64* before rounding to float32, so the rounding error of a
    difference is relative to the distance from the block, not to the size of the
    cloud. Each source chunk is converted once per block into an L1-sized buffer and
    its float32 partial sums are accumulated in float64.
    """
    nt = tx.shape[0]
    ns = sx.shape[0]
    nb = (nt + _TARGET_BLOCK - 1) // _TARGET_BLOCK
    for b in numba.prange(nb):
        t0 = b * _TARGET_BLOCK
        t1 = min(nt, t0 + _TARGET_BLOCK)
        c0 = order[t0]
        cx = tx[c0]
        cy = ty[c0]
        cz = tz[c0]
        acc = np.zeros((4, _TARGET_BLOCK))
        px = np.empty(_TARGET_BLOCK, dtype=np.float32)
        py = np.empty(_TARGET_BLOCK, dtype=np.float32)
        pz = np.empty(_TARGET_BLOCK, dtype=np.float32)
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


def _mixed_raw(
    sources: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None,
    threads: int | None,
    a: float = 0.0,
) -> tuple[FloatArray, FloatArray, int]:
    """Mixed-precision direct sum, in the convention of `_direct_raw`.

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
    tree_y = cKDTree(y, leafsize=_TARGET_BLOCK)
    order = np.ascontiguousarray(tree_y.indices, dtype=np.int64)
    rc = MIXED_NEAR_RADIUS
    r_lo = MIXED_FADE_START * rc
    lo2 = (r_lo / scale) ** 2
    inv_w = 1.0 / ((rc / scale) ** 2 - lo2)
    s = np.ascontiguousarray(sources.T)
    t = np.ascontiguousarray(y.T)
    out = np.empty((4, y.shape[0]))
    q32 = np.ascontiguousarray(charges / qscale, dtype=np.float32)
    with _numba_threads(threads):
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
    pa = _F32(0.0)
    fxa = _F32(0.0)
    fya = _F32(0.0)
    fza = _F32(0.0)
    pb = _F32(0.0)
    fxb = _F32(0.0)
    fyb = _F32(0.0)
    fzb = _F32(0.0)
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
        inv = _F32(1.0) / np.sqrt(dx * dx + dy * dy + dz * dz)
        jnv = _F32(1.0) / np.sqrt(ex * ex + ey * ey + ez * ez)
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


@numba.njit(cache=True, fastmath=_FLAGS, error_model="numpy", inline="always")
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


@numba.njit(cache=True, fastmath=_FLAGS, error_model="numpy")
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
    as in `_mixed_raw`.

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
    with _numba_threads(threads):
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


@contextlib.contextmanager
def _numba_threads(threads: int | None) -> Iterator[None]:
    """Set numba's thread count to `threads` (clipped to 1..NUMBA_NUM_THREADS) for the block, then restore it.

    None leaves it unchanged.
    """
    if threads is None:
        yield
        return
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
    try:
        yield
    finally:
        numba.set_num_threads(old)


def _with_threads(threads: int | None, fn: Any, *args: Any) -> Any:
    """Call fn(*args) with numba's thread count set to `threads` (None: unchanged)."""
    with _numba_threads(threads):
        return fn(*args)


# ----------------------------------------------------------------------------- FMM3D adapter
def _fmm_raw(
    sources: FloatArray, charges: FloatArray, targets: FloatArray | None, eps: float
) -> tuple[FloatArray, FloatArray]:
    """FMM3D's Laplace FMM, returned in the convention of `_direct_raw`.

    fmm3dpy.lfmm3d takes (3, n) arrays and sums c_j / (4 pi r) (pinned in
    tests/test_coulomb.py against a hand computation); its ``grad`` is the gradient of
    that potential with respect to the target, so sum q (x - y) / r^3 = -4 pi grad.
    Pairs closer than its box-size-relative threshold (~1e-16 of the box) are skipped,
    which excludes the self term. A nonzero ``ier`` raises RuntimeError.
    """
    fmm3dpy = require("fmm3dpy")
    src = np.ascontiguousarray(sources.T)
    q = np.ascontiguousarray(charges, dtype=np.float64)
    if targets is None:
        out = fmm3dpy.lfmm3d(eps=eps, sources=src, charges=q, pg=2)
        pot, grad = out.pot, out.grad
    else:
        out = fmm3dpy.lfmm3d(eps=eps, sources=src, charges=q, targets=np.ascontiguousarray(targets.T), pgt=2)
        pot, grad = out.pottarg, out.gradtarg
    ier = int(getattr(out, "ier", 0) or 0)
    if ier != 0:
        raise RuntimeError(f"fmm3dpy.lfmm3d failed with ier = {ier} (eps = {eps:g}, {len(q)} sources)")
    if not (np.all(np.isfinite(pot)) and np.all(np.isfinite(grad))):
        raise RuntimeError(f"fmm3dpy.lfmm3d returned non-finite values (eps = {eps:g}, {len(q)} sources)")
    four_pi = 4.0 * math.pi
    return np.asarray(pot) * four_pi, np.ascontiguousarray(np.asarray(grad).T) * (-four_pi)


# ----------------------------------------------------------------------------- close pairs
def regularised_kernel(r: FloatArray, a: float) -> tuple[FloatArray, FloatArray]:
    """Evaluate the pair kernel G(r) and the field factor g(r), E = k q g(r) r_vec.

    Parameters
    ----------
    r : (n,) float64
        Distances, m (> 0 unless a > 0).
    a : float
        Regularisation radius, m; 0 gives the bare 1/r.

    Returns
    -------
    G : (n,) float64
        1/r for r >= a, (3 a^2 - r^2) / (2 a^3) inside, 1/m.
    g : (n,) float64
        1/r^3 for r >= a, 1/a^3 inside, 1/m^3.
    """
    r = np.asarray(r, dtype=np.float64)
    with np.errstate(divide="ignore"):
        g_out = 1.0 / r
    if a <= 0:
        return g_out, g_out**3
    inside = r < a
    big_g = np.where(inside, (3.0 * a * a - r * r) / (2.0 * a**3), g_out)
    small_g = np.where(inside, 1.0 / a**3, g_out**3)
    return big_g, small_g


def _close_pair_correction(
    sources: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None,
    a: float,
    pot: FloatArray,
    field: FloatArray,
) -> int:
    """Replace the 1/r kernel by the ball kernel for pairs closer than `a`, in place.

    `pot` and `field` hold raw sums (no constant) as returned by the engines, which
    skipped pairs at r = 0. Returns the number of (ordered) pairs corrected.
    """
    if a <= 0:
        return 0
    from scipy.spatial import cKDTree

    tree_s = cKDTree(sources)
    if targets is None:
        pairs = tree_s.query_pairs(a, output_type="ndarray")
        if len(pairs) == 0:
            return 0
        i = np.concatenate([pairs[:, 0], pairs[:, 1]])
        j = np.concatenate([pairs[:, 1], pairs[:, 0]])
        x = sources
    else:
        sdm = cKDTree(targets).sparse_distance_matrix(tree_s, a, output_type="ndarray")
        if len(sdm) == 0:
            return 0
        i = sdm["i"].astype(np.int64)
        j = sdm["j"].astype(np.int64)
        x = targets
    d = x[i] - sources[j]
    r = np.sqrt(np.einsum("ij,ij->i", d, d))
    keep = r < a
    i, j, d, r = i[keep], j[keep], d[keep], r[keep]
    big_g, small_g = regularised_kernel(r, a)
    # the engines added 1/r and d/r^3 for r > 0 and nothing at r = 0
    pos = r > 0
    inv = np.zeros_like(r)
    inv[pos] = 1.0 / r[pos]
    qj = charges[j]
    np.add.at(pot, i, qj * (big_g - inv))
    np.add.at(field, i, (qj * (small_g - inv**3))[:, None] * d)
    return int(len(i))


# ----------------------------------------------------------------------------- interface
def _check_points(name: str, x: Any) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} has shape {arr.shape}; expected (n, 3) in metres")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty; expected at least one point")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{name} has a non-finite (NaN or inf) entry, first at row {bad}")
    return np.ascontiguousarray(arr)


# The cost model below was measured in one run of validation/bench_coulomb.py on the
# 2-core development machine while other jobs kept its load average near 4: absolute
# figures are pessimistic, the ratios between engines (what "auto" uses) hold.
#: direct-sum throughput on 2 threads, source-target pairs per second. ``mixed`` at the
#: charges themselves (the symmetric engine, each pair computed once) measured 3.0-3.5
#: times ``direct`` for N = 1e4 to 3e4 (hair-like charges and the tress, same runs, load
#: average near 5); at separate targets (one-sided, ``mixed_targets``) 1.9 times
PAIRS_PER_SECOND = {"direct": 7.1e8, "mixed": 2.5e9, "mixed_targets": 1.3e9}
#: fixed and per-point overheads (thread launch, KD-tree ordering or near pairs, FMM tree set-up), s
OVERHEAD_SECONDS = {"direct": 1e-4, "mixed": 2e-3, "tree": 2e-3, "fmm": 5e-3}
OVERHEAD_SECONDS_PER_POINT = {"direct": 0.0, "mixed": 5e-7, "tree": 0.0, "fmm": 0.0}
#: treecode (our FMM, `hairfield.treecode`) cost per point (sources + targets) at
#: tolerance 1e-3 (theta 0.5), 2 threads, s, from its 1e5 and 1e6 hair-like runs in
#: validation/bench_coulomb.py (load average 4-5); the model's theta^-3 and
#: (1 + log10(N / 6e4)) terms are kept
TREE_SECONDS_PER_POINT = 2.0e-6
#: "auto" offers the treecode from this tolerance up: its expansion order and theta
#: are calibrated, and tested on hair-like sets, from 1e-4 up (tests/test_treecode.py)
TREE_AUTO_MIN_TOLERANCE = 1e-4
#: measured fmm3dpy wheel (single-threaded) cost per point (sources + targets), s,
#: at eps 1e-3 and 1e-6, same benchmark; interpolated log-linearly in the digits
FMM_SECONDS_PER_POINT = {3: 1.0e-5, 6: 3.0e-5}
#: the mixed engine is offered by "auto" from this tolerance up (its measured error on
#: the tress: relative L2 1.1e-8, largest pointwise 1.1e-7 of the RMS field,
#: validation/fig3_fmm_accuracy.py)
MIXED_MIN_TOLERANCE = 1e-6
#: the FMM is offered by "auto" from this tolerance up: below it the near-coincident
#: tracer pairs of a tress cost FMM3D digits (measured floor about 3e-7 pointwise)
AUTO_FMM_MIN_TOLERANCE = 1e-6


def estimate_seconds(
    n_sources: int,
    n_targets: int,
    method: str = "auto",
    tolerance: float = 1e-6,
    *,
    targets: bool = False,
) -> float:
    """Estimate the wall time of `evaluate` from the measured cost model, s (rough).

    Parameters
    ----------
    n_sources, n_targets : int
        Problem size.
    method : str
        ``"auto"``, ``"direct"``, ``"mixed"`` or ``"fmm"``.
    tolerance : float
        Requested relative field error.
    targets : bool
        Whether the evaluation points are separate targets (see `choose_method`; the
        mixed engine is one-sided and slower there).
    """
    if method == "auto":
        method = choose_method(n_sources, n_targets, tolerance, targets=targets)
    fixed = OVERHEAD_SECONDS[method] + OVERHEAD_SECONDS_PER_POINT[method] * (n_sources + n_targets)
    if method in PAIRS_PER_SECOND:
        rate = PAIRS_PER_SECOND["mixed_targets" if method == "mixed" and targets else method]
        return fixed + float(n_sources) * float(n_targets) / rate
    if method == "tree":
        from .treecode import theta_for_tolerance

        n = n_sources + n_targets
        per = TREE_SECONDS_PER_POINT * (0.5 / theta_for_tolerance(tolerance)) ** 3
        per *= 1.0 + max(0.0, math.log10(n / 6e4))
        return fixed + (n_sources + n_targets) * per
    digits = -math.log10(max(min(tolerance, 1.0), 1e-15))
    c3, c6 = FMM_SECONDS_PER_POINT[3], FMM_SECONDS_PER_POINT[6]
    per_point = c3 * (c6 / c3) ** ((digits - 3.0) / 3.0)
    return float(fixed + (n_sources + n_targets) * per_point)


def choose_method(n_sources: int, n_targets: int, tolerance: float, *, targets: bool = False) -> str:
    """Return the engine ``method="auto"`` picks for a problem size and tolerance.

    The fastest engine by the measured cost model (`estimate_seconds`) among those
    whose measured error meets the tolerance: ``mixed`` from `MIXED_MIN_TOLERANCE`,
    ``fmm`` from `AUTO_FMM_MIN_TOLERANCE`, ``tree`` from `TREE_AUTO_MIN_TOLERANCE`,
    ``direct`` always. Measured
    crossovers for a sources-only evaluation on hair-like charges (M = N,
    validation/bench_coulomb.py): the fmm3dpy wheel at 1e-3 beats the float64 direct
    sum from N = 2.1e4 and the mixed sum from N = 4.4e4; at 1e-6 from 7.9e4 and
    1.5e5; our treecode beats the wheel at 1e-3 up to N = 2.0e5. (The mixed figures
    are of the earlier one-sided mixed engine; for the symmetric one the cost model
    puts them at N = 4.7e4 and 1.5e5, and its crossover with ``direct`` at 1.9e3.)

    Parameters
    ----------
    n_sources, n_targets : int
        Numbers of charges and evaluation points.
    tolerance : float
        Requested relative field error.
    targets : bool
        Whether the evaluation points are separate targets. The mixed engine is
        offered for sources-only evaluations alone: its accuracy rests on compact
        target blocks, which scattered targets (probes, coarse grids) do not give
        (measured up to 1e-5 there).

    Returns
    -------
    str
        ``"direct"``, ``"mixed"`` or ``"fmm"``.
    """
    options = ["direct"]
    if tolerance >= MIXED_MIN_TOLERANCE and not targets:
        options.append("mixed")
    if tolerance >= AUTO_FMM_MIN_TOLERANCE:
        options.append("fmm")
    if tolerance >= TREE_AUTO_MIN_TOLERANCE:
        options.append("tree")
    return min(options, key=lambda m: estimate_seconds(n_sources, n_targets, m, tolerance))


def evaluate(
    positions: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None = None,
    *,
    method: str = "auto",
    tolerance: float = 1e-6,
    regularisation: float = DEFAULT_REGULARISATION,
    threads: int | None = None,
    info: dict[str, Any] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Coulomb potential and electric field of point charges (SI).

    Parameters
    ----------
    positions : (N, 3) float64
        Charge positions, m.
    charges : (N,) float64
        Charges, C.
    targets : (M, 3) float64, optional
        Evaluation points, m. When None the field is evaluated at the charges with
        the self term excluded.
    method : {"auto", "direct", "fmm"}
        Engine (see the module docstring); ``"auto"`` picks by size and tolerance.
    tolerance : float
        Requested relative error of the field (> 0); the direct sum is exact to
        rounding whatever the tolerance, the FMM uses eps = tolerance.
    regularisation : float
        Radius a (m, >= 0) of the uniformly charged ball every source stands for:
        exactly Coulomb beyond a, finite inside (default 50 um, about one fiber
        diameter). 0 gives the bare Coulomb sum.
    threads : int, optional
        Thread count of the direct engine (default: numba's, all cores).
    info : dict, optional
        If given, filled with ``method``, ``seconds`` and ``close_pairs``.

    Returns
    -------
    potential : (M,) float64
        V (M = N when targets is None).
    field : (M, 3) float64
        V/m.

    Raises
    ------
    ValueError
        Non-finite or empty positions or targets, mismatched shapes, an unknown
        method, tolerance <= 0 or a negative regularisation; the message names the
        argument.
    """
    x = _check_points("positions", positions)
    q = np.asarray(charges, dtype=np.float64)
    if q.ndim != 1 or q.shape[0] != x.shape[0]:
        raise ValueError(f"charges has shape {q.shape}; expected ({x.shape[0]},) to match positions")
    if not np.all(np.isfinite(q)):
        raise ValueError("charges has a non-finite (NaN or inf) entry")
    y = None if targets is None else _check_points("targets", targets)
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {', '.join(repr(m) for m in METHODS)}")
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance = {tolerance!r}: must be a finite number > 0 (relative field error)")
    if not (math.isfinite(regularisation) and regularisation >= 0):
        raise ValueError(f"regularisation = {regularisation!r}: must be a radius >= 0 in metres")
    m = x.shape[0] if y is None else y.shape[0]
    chosen = choose_method(x.shape[0], m, tolerance, targets=y is not None) if method == "auto" else method
    t0 = time.perf_counter()
    if chosen == "direct":
        pot, e = _direct_raw(x, q, x if y is None else y, threads)
    elif chosen == "mixed":
        pot, e, ncorr = _mixed_raw(x, q, y, threads, regularisation)
    elif chosen == "tree":
        from .treecode import tree_raw

        pot, e, tree_reg = _with_threads(threads, tree_raw, x, q, y, tolerance, regularisation)
        ncorr = 0 if tree_reg else -1
    elif np.ptp(x if y is None else np.concatenate([x, y]), axis=0).max() == 0.0:
        # FMM3D divides by its box size: all points coincident gives NaN (measured)
        log.debug("coulomb fmm: all points coincide, using the direct sum")
        chosen = "direct"
        pot, e = _direct_raw(x, q, x if y is None else y, threads)
    else:
        pot, e = _fmm_raw(x, q, y, FMM_EPS_FACTOR * tolerance)
    t1 = time.perf_counter()
    if chosen not in ("mixed", "tree") or ncorr < 0:
        ncorr = _close_pair_correction(x, q, y, regularisation, pot, e)
    t2 = time.perf_counter()
    log.debug(
        "coulomb %s: %d sources, %d targets, %.3f s + %d close pairs in %.3f s",
        chosen,
        len(q),
        m,
        t1 - t0,
        ncorr,
        t2 - t1,
    )
    if info is not None:
        info.update(method=chosen, seconds=t2 - t0, engine_seconds=t1 - t0, close_pairs=ncorr)
    return pot * K_COULOMB, e * K_COULOMB


# -------------------------------------------------------------------------- energy of the tracers
class TracerCoulombPotential:
    """The Coulomb energy of the tracers as a function of the rod nodes.

    Implements `hairfield.statics.NodePotential` for the coupled equilibrium:

        U(nodes) = 1/2 sum_i q_i phi_i(W nodes),    dU/dnodes = -W^T (q E),

    with W the tracer map (`hairfield.tracers.TracerMap`) and phi, E from `evaluate`
    at the tracers (self term excluded). The ball kernel is symmetric, so -q E is the
    exact gradient of U for the ``direct`` engine and to the engine's accuracy for the
    others (tests/test_coulomb.py checks it by finite differences).

    Parameters
    ----------
    tracers : TracerMap
        Built once for the rod system.
    method, tolerance, regularisation, threads
        Passed to `evaluate`.
    """

    separable = False

    def __init__(
        self,
        tracers: Any,
        *,
        method: str = "auto",
        tolerance: float = 1e-6,
        regularisation: float = DEFAULT_REGULARISATION,
        threads: int | None = None,
    ) -> None:
        self.tracers = tracers
        self.options: dict[str, Any] = {
            "method": method,
            "tolerance": tolerance,
            "regularisation": regularisation,
            "threads": threads,
        }
        self.last_info: dict[str, Any] = {}

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and its gradient with respect to the nodes (N, 3), J/m."""
        x = self.tracers.positions(nodes)
        q = self.tracers.charges
        self.last_info = {}
        pot, e = evaluate(x, q, info=self.last_info, **self.options)
        energy = 0.5 * float(np.dot(q, pot))
        return energy, -self.tracers.to_nodes(q[:, None] * e)


__all__ = [
    "DEFAULT_REGULARISATION",
    "EPSILON_0",
    "K_COULOMB",
    "METHODS",
    "TracerCoulombPotential",
    "choose_method",
    "estimate_seconds",
    "evaluate",
    "regularised_kernel",
]
