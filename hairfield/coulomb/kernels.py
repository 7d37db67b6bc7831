"""Pieces every Coulomb engine shares: the regularised kernel, the fast-math flags, numba threads.

One definition each, below the engines (`direct`, `mixed`, `treecode`, `engine`), so that
no engine imports another's internals.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

F32 = np.float32


@contextlib.contextmanager
def numba_threads(threads: int | None) -> Iterator[None]:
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


def with_threads(threads: int | None, fn: Any, *args: Any) -> Any:
    """Call fn(*args) with numba's thread count set to `threads` (None: unchanged)."""
    with numba_threads(threads):
        return fn(*args)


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

@numba.njit(cache=True)
def pair_forces(pos_i, pos_j, i, j, qq, a, m, both):  # type: ignore[no-untyped-def]
    """Sum of qq G_a over listed pairs, and the forces on their tracers (m, 3), fused.

    Pair p joins tracer i[p] at pos_i[i[p]] to j[p] at pos_j[j[p]] (charge product qq[p]);
    the kernel is `regularised_kernel`'s (1/r beyond a, the uniform ball inside; a >= 0).
    Returns (sum_p qq_p G(r_p), F) with F[i[p]] += qq_p g(r_p) d_p and, when `both`,
    F[j[p]] -= the same (pairs within one set; else j indexes tracers held elsewhere),
    d_p = pos_i[i[p]] - pos_j[j[p]], in units of k (multiply by K_COULOMB). One pass
    instead of numpy's gather, kernel and two bincounts per component (the close pairs
    of the curly tress: 60 % of a default run's time before).
    """
    f = np.zeros((m, 3))
    e = 0.0
    a3 = a * a * a
    for p in range(len(i)):
        ii = i[p]
        jj = j[p]
        dx = pos_i[ii, 0] - pos_j[jj, 0]
        dy = pos_i[ii, 1] - pos_j[jj, 1]
        dz = pos_i[ii, 2] - pos_j[jj, 2]
        r2 = dx * dx + dy * dy + dz * dz
        r = np.sqrt(r2)
        if r < a:
            big = (3.0 * a * a - r2) / (2.0 * a3)
            small = 1.0 / a3
        else:
            big = 1.0 / r
            small = big * big * big
        e += qq[p] * big
        c = qq[p] * small
        f[ii, 0] += c * dx
        f[ii, 1] += c * dy
        f[ii, 2] += c * dz
        if both:
            f[jj, 0] -= c * dx
            f[jj, 1] -= c * dy
            f[jj, 2] -= c * dz
    return e, f


# no 'nnan'/'ninf': the r = 0 branch must stay exact; 'reassoc' lets the source loop
# vectorise (AVX-512 on the development machine), 'contract' allows FMA
FAST_MATH = {"reassoc", "contract", "arcp", "afn", "nsz"}


@numba.njit(cache=True, fastmath=FAST_MATH, inline="always")
def source_chunk(sx, sy, sz, q, xi, yi, zi):  # type: ignore[no-untyped-def]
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
