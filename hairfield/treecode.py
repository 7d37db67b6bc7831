"""A Barnes-Hut treecode for large sets of hair-like charges (``method="tree"``).

Why our own: the only installable fast multipole library, the fmm3dpy wheel, is
single-threaded, built without SIMD, has no source distribution on the package index,
and needs an estimated 26-37 GB for the half scalp's 6.4 million charges (issue 3).
At the accuracies a hair simulation needs (1e-3 on the field) a cluster-particle
treecode with quadrupoles is simple, parallel, O(N log N) and O(N) in memory.

Method (Barnes & Hut 1986, with target grouping as in Barnes 1990):

1. Points are sorted along a Morton (Z-order) curve; the octree is the set of ranges
   sharing a code prefix, split until a box holds at most `LEAF_SIZE` points (levels
   where all points share a digit are skipped, so every internal box has >= 2
   children and there are fewer than 2N boxes).
2. Every box gets its expansion about its centre of |charge|: monopole, dipole and
   traceless quadrupole, and the radius of the sphere about that centre holding its
   points.
3. Target leaves are spread over the threads; each walks the source tree once. A box
   of radius r_s at distance d from a target leaf of radius r_t is far when
   (r_s + r_t) < theta d: its expansion is evaluated at every target of the leaf
   (error about (theta / (1 + theta))^3 of the box's field). Otherwise its children
   are visited, and a near leaf is summed directly. The near field dominates the cost
   (measured: 11 of 14 s for 3e5 hair charges), so from `NEAR32_MIN_TOLERANCE` up it
   is summed in float32 with coordinates relative to the target leaf (formed in
   float64 first) and the close-pair ball kernel applied in place, which runs about 3x
   faster and adds about 1e-5 of error; below it in float64, pairs at r = 0 skipped,
   with the caller's close-pair correction.

`theta_for_tolerance` maps the requested field tolerance to theta, calibrated on
hair-like sets (tests/test_coulomb.py and validation/bench_coulomb.py measure it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from .coulomb import _source_chunk

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: most points per leaf box (leaves then hold about 45 on hair: near-field blocks long
#: enough to vectorise; 64 gave leaves of 16 and 4x the error at the same time)
LEAF_SIZE = 128
_LEVELS = 21  # Morton bits per axis
_FLAGS = {"reassoc", "contract", "arcp", "afn", "nsz"}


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
def _morton(x, lo, inv_cell):  # type: ignore[no-untyped-def]
    n = x.shape[0]
    codes = np.empty(n, dtype=np.uint64)
    top = (1 << _LEVELS) - 1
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
            while lv < _LEVELS:
                shift = np.uint64(3 * (_LEVELS - 1 - lv))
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


@numba.njit(cache=True, parallel=True)
def _moments(x, q, start, end):  # type: ignore[no-untyped-def]
    """Centre, radius, monopole, dipole and traceless quadrupole of every box."""
    nb = start.shape[0]
    cen = np.empty((nb, 3))
    rad = np.empty(nb)
    mom = np.zeros((nb, 10))  # Q, Dx, Dy, Dz, Qxx, Qyy, Qzz, Qxy, Qxz, Qyz
    for b in numba.prange(nb):
        s = start[b]
        e = end[b]
        w = 0.0
        cx = 0.0
        cy = 0.0
        cz = 0.0
        for i in range(s, e):
            a = abs(q[i])
            w += a
            cx += a * x[i, 0]
            cy += a * x[i, 1]
            cz += a * x[i, 2]
        if w > 0:
            cx /= w
            cy /= w
            cz /= w
        else:
            cx = 0.0
            cy = 0.0
            cz = 0.0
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
            d2 = dx * dx + dy * dy + dz * dz
            r2max = max(r2max, d2)
            qi = q[i]
            mom[b, 0] += qi
            mom[b, 1] += qi * dx
            mom[b, 2] += qi * dy
            mom[b, 3] += qi * dz
            mom[b, 4] += qi * (3 * dx * dx - d2)
            mom[b, 5] += qi * (3 * dy * dy - d2)
            mom[b, 6] += qi * (3 * dz * dz - d2)
            mom[b, 7] += qi * 3 * dx * dy
            mom[b, 8] += qi * 3 * dx * dz
            mom[b, 9] += qi * 3 * dy * dz
        rad[b] = np.sqrt(r2max)
    return cen, rad, mom


# the near field is the direct engine's source-chunk kernel (same fastmath flags)
_near = _source_chunk


_F32 = np.float32


@numba.njit(cache=True, fastmath=True, inline="always")
def _near32(sx, sy, sz, q, xi, yi, zi, a2, ball_c, ball_k, ia3, skip):  # type: ignore[no-untyped-def]
    """Float32 near-field sums with the ball kernel inside a (scaled units).

    G = ball_c - ball_k r^2 and g = ia3 for r^2 < a2 (a uniformly charged ball),
    1/r and 1/r^3 outside; index `skip` (the target itself) contributes nothing, and
    with a2 = 0 neither does a pair at r = 0.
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
        inv = _F32(1.0) / np.sqrt(r2) if r2 > _F32(0.0) else _F32(0.0)
        inside = r2 < a2
        big_g = ball_c - ball_k * r2 if inside else inv
        small_g = ia3 if inside else inv * inv * inv
        w = q[j] if j != skip else _F32(0.0)
        p += w * big_g
        w3 = w * small_g
        fx += w3 * dx
        fy += w3 * dy
        fz += w3 * dz
    return p, fx, fy, fz


@numba.njit(cache=True, parallel=True, fastmath=_FLAGS)
def _walk(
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
    s_mom,
    tx,
    ty,
    tz,
    t_leaves,
    t_start,
    t_end,
    t_cen,
    t_rad,
    theta,
    out,
    near32,
    same,
    inv_scale,
    qscale,
    a_scaled,
    max_leaf,
    a_far,
):  # type: ignore[no-untyped-def]
    """Raw sums at the (sorted) targets into out (4, M) (1/r kernel, r = 0 skipped)."""
    nl = t_leaves.shape[0]
    for li in numba.prange(nl):
        leaf = t_leaves[li]
        t0 = t_start[leaf]
        t1 = t_end[leaf]
        m = t1 - t0
        acc = np.zeros((4, m))
        stack = np.empty(8 * (_LEVELS + 2) + 8, dtype=np.int64)
        cxl = t_cen[leaf, 0]
        cyl = t_cen[leaf, 1]
        czl = t_cen[leaf, 2]
        px32 = np.empty(m, dtype=np.float32)
        py32 = np.empty(m, dtype=np.float32)
        pz32 = np.empty(m, dtype=np.float32)
        bx32 = np.empty(max_leaf, dtype=np.float32)
        by32 = np.empty(max_leaf, dtype=np.float32)
        bz32 = np.empty(max_leaf, dtype=np.float32)
        bq32 = np.empty(max_leaf, dtype=np.float32)
        if near32:
            for k in range(m):
                px32[k] = (tx[t0 + k] - cxl) * inv_scale
                py32[k] = (ty[t0 + k] - cyl) * inv_scale
                pz32[k] = (tz[t0 + k] - czl) * inv_scale
        a2 = _F32(a_scaled * a_scaled)
        ball_c = _F32(1.5 / a_scaled) if a_scaled > 0 else _F32(0.0)
        ball_k = _F32(0.5 / a_scaled**3) if a_scaled > 0 else _F32(0.0)
        ia3 = _F32(1.0 / a_scaled**3) if a_scaled > 0 else _F32(0.0)
        # far-field and float64 sums are in metres and coulombs, float32 ones scaled:
        # u converts the latter (potential q/(r), field q/r^2 units)
        u_pot = qscale * inv_scale
        u_field = qscale * inv_scale * inv_scale
        sp = 0
        stack[0] = 0
        sp = 1
        while sp > 0:
            sp -= 1
            c = stack[sp]
            dx0 = s_cen[c, 0] - t_cen[leaf, 0]
            dy0 = s_cen[c, 1] - t_cen[leaf, 1]
            dz0 = s_cen[c, 2] - t_cen[leaf, 2]
            d2 = dx0 * dx0 + dy0 * dy0 + dz0 * dz0
            rr = s_rad[c] + t_rad[leaf]
            # far: the MAC, and no pair of the two boxes closer than the ball radius
            # (so every regularised pair is summed in the near field)
            if rr * rr < theta * theta * d2 and (rr + a_far) * (rr + a_far) < d2:
                qm = s_mom[c, 0]
                px = s_mom[c, 1]
                py = s_mom[c, 2]
                pz = s_mom[c, 3]
                qxx = s_mom[c, 4]
                qyy = s_mom[c, 5]
                qzz = s_mom[c, 6]
                qxy = s_mom[c, 7]
                qxz = s_mom[c, 8]
                qyz = s_mom[c, 9]
                cx = s_cen[c, 0]
                cy = s_cen[c, 1]
                cz = s_cen[c, 2]
                for k in range(m):
                    rx = tx[t0 + k] - cx
                    ry = ty[t0 + k] - cy
                    rz = tz[t0 + k] - cz
                    r2 = rx * rx + ry * ry + rz * rz
                    inv = 1.0 / np.sqrt(r2)
                    inv2 = inv * inv
                    inv3 = inv * inv2
                    inv5 = inv3 * inv2
                    inv7 = inv5 * inv2
                    pr = px * rx + py * ry + pz * rz
                    qrx = qxx * rx + qxy * ry + qxz * rz
                    qry = qxy * rx + qyy * ry + qyz * rz
                    qrz = qxz * rx + qyz * ry + qzz * rz
                    rqr = rx * qrx + ry * qry + rz * qrz
                    # phi = Q/r + p.r/r^3 + r.Qr/(2 r^5); E = -grad phi
                    acc[0, k] += qm * inv + pr * inv3 + 0.5 * rqr * inv5
                    a = qm * inv3 + 3.0 * pr * inv5 + 2.5 * rqr * inv7
                    acc[1, k] += a * rx - px * inv3 - qrx * inv5
                    acc[2, k] += a * ry - py * inv3 - qry * inv5
                    acc[3, k] += a * rz - pz * inv3 - qrz * inv5
            elif s_nchild[c] == 0:
                s0 = s_start[c]
                s1 = s_end[c]
                if near32:
                    ns = s1 - s0
                    for j in range(ns):
                        bx32[j] = (sx[s0 + j] - cxl) * inv_scale
                        by32[j] = (sy[s0 + j] - cyl) * inv_scale
                        bz32[j] = (sz[s0 + j] - czl) * inv_scale
                        bq32[j] = sq[s0 + j] / qscale
                    for k in range(m):
                        skip = t0 + k - s0 if same else -1
                        p, fx, fy, fz = _near32(
                            bx32[:ns],
                            by32[:ns],
                            bz32[:ns],
                            bq32[:ns],
                            px32[k],
                            py32[k],
                            pz32[k],
                            a2,
                            ball_c,
                            ball_k,
                            ia3,
                            skip,
                        )
                        acc[0, k] += p * u_pot
                        acc[1, k] += fx * u_field
                        acc[2, k] += fy * u_field
                        acc[3, k] += fz * u_field
                else:
                    bx = sx[s0:s1]
                    by = sy[s0:s1]
                    bz = sz[s0:s1]
                    bq = sq[s0:s1]
                    for k in range(m):
                        p, fx, fy, fz = _near(bx, by, bz, bq, tx[t0 + k], ty[t0 + k], tz[t0 + k])
                        acc[0, k] += p
                        acc[1, k] += fx
                        acc[2, k] += fy
                        acc[3, k] += fz
            else:
                for ch in range(s_nchild[c]):
                    stack[sp] = s_child0[c] + ch
                    sp += 1
        for k in range(m):
            for cc in range(4):
                out[cc, t0 + k] = acc[cc, k]


class _Tree:
    """Sorted points and their octree."""

    def __init__(self, x: FloatArray, q: FloatArray, lo: FloatArray, size: float) -> None:
        codes = _morton(x, lo, (1 << _LEVELS) / size)
        self.order = np.argsort(codes, kind="stable")
        codes = codes[self.order]
        self.x = np.ascontiguousarray(x[self.order])
        self.q = np.ascontiguousarray(q[self.order])
        self.start, self.end, self.child0, self.nchild = _build(codes, LEAF_SIZE)
        self.cen, self.rad, self.mom = _moments(self.x, self.q, self.start, self.end)
        self.leaves = np.flatnonzero(self.nchild == 0).astype(np.int64)
        self.xt = np.ascontiguousarray(self.x.T)


def theta_for_tolerance(tolerance: float) -> float:
    """Return the opening angle theta for a requested relative field error.

    Calibrated as the largest pointwise error over the RMS field, with the default
    close-pair regularisation and leaves of at most 128 points. Random-sign charges in
    a cube, a 1 cm bundle and 30,000 hair-like charges: at most 1.4e-4 at theta 0.3,
    5.9e-4 at 0.4, 2.0e-3 at 0.5, 5.8e-3 at 0.6, 1.1e-2 at 0.7. The tress at its
    equilibrium (29,700 tracers, tight strand, close pairs) is the worst seen: 2.0e-4,
    1.2e-3, 3.1e-3, 1.2e-2, 1.5e-2. The bound used, error <= 0.3 theta^5, leaves a
    margin of about 2 on the tress.

    Parameters
    ----------
    tolerance : float
        Requested relative field error.
    """
    t = (tolerance / 0.3) ** 0.2
    return float(min(max(t, 0.05), 0.7))


#: from this tolerance up the near field is summed in float32 (with the ball kernel
#: applied inside it): its rounding, about 1e-5 of the field next to a fiber, is far
#: below the tolerance, and it runs about 3x faster than the float64 near field
NEAR32_MIN_TOLERANCE = 3e-4


def tree_raw(
    sources: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None,
    tolerance: float,
    regularisation: float = 0.0,
) -> tuple[FloatArray, FloatArray, bool]:
    """Treecode sums in the convention of `hairfield.coulomb._direct_raw`.

    Parameters
    ----------
    sources : (N, 3) float64
        m.
    charges : (N,) float64
        C.
    targets : (M, 3) float64 or None
        None: at the sources, self term excluded.
    tolerance : float
        Requested relative field error (sets theta, and the near-field precision).
    regularisation : float
        Ball radius a, m; applied inside the float32 near field.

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
    theta = theta_for_tolerance(tolerance)
    src = _Tree(sources, charges, lo, size)
    tgt = src if targets is None else _Tree(targets, np.ones(len(targets)), lo, size)
    near32 = tolerance >= NEAR32_MIN_TOLERANCE
    qscale = float(np.max(np.abs(charges))) or 1.0
    max_leaf = int(np.max(src.end[src.leaves] - src.start[src.leaves]))
    out = np.empty((4, y.shape[0]))
    s = src.xt
    t = tgt.xt
    _walk(
        s[0], s[1], s[2], src.q, src.start, src.end, src.child0, src.nchild, src.cen, src.rad, src.mom,
        t[0], t[1], t[2], tgt.leaves, tgt.start, tgt.end, tgt.cen, tgt.rad, theta, out,
        near32, targets is None, 1.0 / size, qscale, regularisation / size if near32 else 0.0, max_leaf,
        regularisation,
    )  # fmt: skip
    pot = np.empty(y.shape[0])
    field = np.empty((y.shape[0], 3))
    pot[tgt.order] = out[0]
    field[tgt.order] = out[1:].T
    return pot, field, near32


__all__ = ["LEAF_SIZE", "NEAR32_MIN_TOLERANCE", "theta_for_tolerance", "tree_raw"]
