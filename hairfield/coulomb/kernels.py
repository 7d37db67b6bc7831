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
