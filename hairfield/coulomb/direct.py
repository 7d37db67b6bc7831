"""The float64 direct sum (``method="direct"``): the reference every engine is tested against."""

from __future__ import annotations

import logging

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.coulomb.kernels import FAST_MATH, numba_threads, source_chunk

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



# ----------------------------------------------------------------------------- direct sum
TARGET_BLOCK = 64
_SOURCE_BLOCK = 4096


@numba.njit(cache=True, parallel=True, fastmath=FAST_MATH)
def _direct_kernel(sx, sy, sz, q, tx, ty, tz, out):  # type: ignore[no-untyped-def]
    """Raw sums into out (4, M): sum_j q_j / r and sum_j q_j (x - x_j) / r^3.

    Target blocks of `TARGET_BLOCK` are spread over the threads; each block walks the
    sources in chunks of `_SOURCE_BLOCK` (4 arrays x 4096 x 8 B = 128 kB, stays in L2)
    so that a million sources are not streamed from memory once per target.
    """
    nt = tx.shape[0]
    ns = sx.shape[0]
    nb = (nt + TARGET_BLOCK - 1) // TARGET_BLOCK
    for b in numba.prange(nb):
        t0 = b * TARGET_BLOCK
        t1 = min(nt, t0 + TARGET_BLOCK)
        acc = np.zeros((4, TARGET_BLOCK))
        for s0 in range(0, ns, _SOURCE_BLOCK):
            s1 = min(ns, s0 + _SOURCE_BLOCK)
            bx = sx[s0:s1]
            by = sy[s0:s1]
            bz = sz[s0:s1]
            bq = q[s0:s1]
            for i in range(t0, t1):
                p, fx, fy, fz = source_chunk(bx, by, bz, bq, tx[i], ty[i], tz[i])
                k = i - t0
                acc[0, k] += p
                acc[1, k] += fx
                acc[2, k] += fy
                acc[3, k] += fz
        for i in range(t0, t1):
            for c in range(4):
                out[c, i] = acc[c, i - t0]


def direct_raw(
    sources: FloatArray, charges: FloatArray, targets: FloatArray, threads: int | None
) -> tuple[FloatArray, FloatArray]:
    """Raw direct sums (1/r kernel, no constant): (M,) sum q/r and (M, 3) sum q (x-y)/r^3."""
    s = np.ascontiguousarray(sources.T)
    t = np.ascontiguousarray(targets.T)
    out = np.empty((4, targets.shape[0]))
    with numba_threads(threads):
        _direct_kernel(s[0], s[1], s[2], np.ascontiguousarray(charges), t[0], t[1], t[2], out)
    return out[0].copy(), np.ascontiguousarray(out[1:].T)
