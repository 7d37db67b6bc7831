"""A coarse particle-mesh Coulomb field: charges on a grid, free-space Poisson by FFT.

The split coupling (`hairfield.charged`) freezes the far field between full
evaluations. Its slow modes are collective: the charged layer compresses and fibers
slide off it, and a frozen field (a dead load) feels neither. A coarse grid field
captures them at a cost of O(M + n log n) per evaluation, cheap enough to refresh
between the sweeps of one inner solve (`FarCorrection`).

The method is Hockney's (Hockney & Eastwood, *Computer Simulation Using Particles*,
1988, Sec. 6-5-4): cloud-in-cell (trilinear) deposition of the charges on a grid of
cell h, convolution with the free-space Green's function 1 / (4 pi eps0 r) on the
grid doubled in every direction (zero padding, so that the periodic FFT convolution is
the free-space one), the field by central differences of the potential and trilinear
interpolation back to the charges. The kernel at r = 0 is the mean of 1/r over a cube
of side h about its centre, 2.3800774 / h. Near a charge (within ~2 h) it is a smoothed
field, not the Coulomb one; differences between two configurations on one grid are
what the split coupling uses (exact near field, FMM far field otherwise).

Why our own: the pieces are a deposition and an interpolation loop (numba) and
scipy's FFT; the PM codes we know (pmesh, nbodykit) are periodic cosmology codes with
MPI dependencies.
"""

from __future__ import annotations

import logging
import math

import numba
import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


#: mean of 1/r over the unit cube about its centre (the grid kernel at r = 0, times 1/h)
CUBE_SELF = 2.3800774
#: cells per direction at most (the padded grid is twice that); a wider box gets a coarser cell
MAX_CELLS = 128


@numba.njit(cache=True, inline="always")
def _cell(pos, m, lo, h, dims, i0, f):  # type: ignore[no-untyped-def]
    """Lower grid node i0 (3,) and fractions f (3,) of point m (clamped into the grid)."""
    for d in range(3):
        s = (pos[m, d] - lo[d]) / h
        s = min(max(s, 0.0), dims[d] - 1.000001)
        i0[d] = int(s)
        f[d] = s - i0[d]


@numba.njit(cache=True)
def _deposit(pos, q, lo, h, dims, out):  # type: ignore[no-untyped-def]
    """Cloud-in-cell: out[i, j, k] += q w (trilinear weights); positions clamped into the grid."""
    for m in range(pos.shape[0]):
        i0 = np.empty(3, np.int64)
        f = np.empty(3)
        _cell(pos, m, lo, h, dims, i0, f)
        for a in range(2):
            wa = f[0] if a else 1.0 - f[0]
            for b in range(2):
                wb = f[1] if b else 1.0 - f[1]
                for c in range(2):
                    wc = f[2] if c else 1.0 - f[2]
                    out[i0[0] + a, i0[1] + b, i0[2] + c] += q[m] * wa * wb * wc


@numba.njit(cache=True, parallel=True)
def _interpolate(pos, lo, h, dims, ex, ey, ez, out):  # type: ignore[no-untyped-def]
    """out[m] = trilinear interpolation of the grid field (ex, ey, ez) at pos[m] (clamped)."""
    for m in numba.prange(pos.shape[0]):
        i0 = np.empty(3, np.int64)
        f = np.empty(3)
        _cell(pos, m, lo, h, dims, i0, f)
        vx = vy = vz = 0.0
        for a in range(2):
            wa = f[0] if a else 1.0 - f[0]
            for b in range(2):
                wb = f[1] if b else 1.0 - f[1]
                for c in range(2):
                    w = wa * wb * (f[2] if c else 1.0 - f[2])
                    i, j, k = i0[0] + a, i0[1] + b, i0[2] + c
                    vx += w * ex[i, j, k]
                    vy += w * ey[i, j, k]
                    vz += w * ez[i, j, k]
        out[m, 0] = vx
        out[m, 1] = vy
        out[m, 2] = vz


class ParticleMesh:
    """The grid field of point charges inside a fixed box.

    Parameters
    ----------
    lower, upper : (3,) float64
        Corners of the box, m; charges outside are clamped onto its faces.
    cell : float
        Cell size h, m (made coarser where the box would need more than `MAX_CELLS`
        cells in a direction).
    """

    def __init__(self, lower: FloatArray, upper: FloatArray, cell: float) -> None:
        from hairfield.constants import EPSILON_0

        lower = np.asarray(lower, dtype=np.float64)
        upper = np.asarray(upper, dtype=np.float64)
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(upper > lower)):
            raise ValueError(f"box {lower.tolist()} .. {upper.tolist()}: must be finite with upper > lower")
        if not (cell > 0.0 and math.isfinite(cell)):
            raise ValueError(f"cell = {cell!r}: must be a positive length in m")
        h = max(float(cell), float((upper - lower).max()) / (MAX_CELLS - 1))
        self.h = h
        self.lower = lower
        self.dims = np.floor((upper - lower) / h).astype(np.int64) + 2
        n2 = 2 * self.dims
        # the free-space kernel on the padded grid, offsets taken periodically (i and 2n - i)
        axes = [np.minimum(np.arange(n), n - np.arange(n)) * h for n in n2]
        r = np.sqrt(axes[0][:, None, None] ** 2 + axes[1][None, :, None] ** 2 + axes[2][None, None, :] ** 2)
        with np.errstate(divide="ignore"):
            g = 1.0 / r
        g[0, 0, 0] = CUBE_SELF / h
        self._kernel = np.fft.rfftn(g / (4.0 * math.pi * EPSILON_0))
        log.debug("particle mesh: %s cells of %.3g m", self.dims.tolist(), h)

    def potential_grid(self, pos: FloatArray, charges: FloatArray) -> FloatArray:
        """Potential (V) at the grid nodes, shape `dims`, of charges (M,) C at pos (M, 3) m."""
        from scipy import fft

        rho = np.zeros(tuple(2 * self.dims))
        _deposit(np.ascontiguousarray(pos, dtype=np.float64), np.ascontiguousarray(charges, dtype=np.float64),
                 self.lower, self.h, self.dims, rho)
        phi = fft.irfftn(fft.rfftn(rho, workers=-1) * self._kernel, s=rho.shape, workers=-1)
        d = self.dims
        return np.ascontiguousarray(phi[: d[0], : d[1], : d[2]])

    def field(self, pos: FloatArray, charges: FloatArray, at: FloatArray | None = None) -> FloatArray:
        """(K, 3) grid field E = -grad phi (V/m) of the charges at pos, interpolated at `at` (default pos)."""
        phi = self.potential_grid(pos, charges)
        ex, ey, ez = (-np.ascontiguousarray(g) for g in np.gradient(phi, self.h))
        at = pos if at is None else at
        out = np.empty((len(at), 3))
        _interpolate(np.ascontiguousarray(at, dtype=np.float64), self.lower, self.h, self.dims, ex, ey, ez, out)
        return out
