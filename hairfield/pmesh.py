"""Coarse particle-mesh potential of a change of the charge configuration.

The split coupling (`hairfield.charged`) freezes the far Coulomb field while the rods
move. On dense hair the far field is collectively about as stiff as the fibers: a
layer of hair that moves outwards as a whole weakens the repulsion that pushed it. The
frozen field cannot feel that, and the outer iteration then contracts slowly (0.9 per
iteration measured on the 65,000-fiber half scalp). This module gives the inner solve
a cheap model of that collective response: the potential of the *change* of the
charge density since the far field was frozen,

    rho'(x) = sum_i q_i [W(x - x_i) - W(x - x_i^0)],    phi'(x) = sum_c G(x - c) rho'_c,

on a coarse grid (cloud-in-cell weights W, trilinear interpolation with the same
weights, so that the force q_i grad phi'(x_i) is the exact gradient of the mesh energy
1/2 rho'.G.rho'), solved in free space by zero-padded FFT convolution with the sampled
Coulomb kernel (Hockney & Eastwood, *Computer Simulation Using Particles*, 1988,
Sec. 6-5). Where the configuration does not move, rho' and phi' vanish: the model
changes how the inner solve gets to the outer fixed point, never the fixed point.

Why our own: the inner solve needs phi' updated after every colour of its sweep and
interpolated inside the compiled per-fiber energy; FFT-based particle-mesh solvers in
libraries (pmesh, nbodykit) are periodic and MPI-bound, and the grid is small.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: self value of the sampled kernel, G(0) = SELF_FACTOR / h (times k): about the mean of
#: 1/r over a cell (the exact cube value is 2.38 / h); it keeps the lattice kernel's
#: Fourier transform positive, so that 1/2 rho'.G.rho' is a convex energy (tested)
SELF_FACTOR = 2.38


@numba.njit(cache=True)
def _deposit(rho, origin, inv_h, pos, q, sign):  # type: ignore[no-untyped-def]
    """Add sign * q_i with cloud-in-cell weights to rho (nx, ny, nz); tracers off the grid are skipped."""
    nx, ny, nz = rho.shape
    for i in range(pos.shape[0]):
        ux = (pos[i, 0] - origin[0]) * inv_h
        uy = (pos[i, 1] - origin[1]) * inv_h
        uz = (pos[i, 2] - origin[2]) * inv_h
        ix = int(math.floor(ux))
        iy = int(math.floor(uy))
        iz = int(math.floor(uz))
        if ix < 0 or iy < 0 or iz < 0 or ix >= nx - 1 or iy >= ny - 1 or iz >= nz - 1:
            continue
        fx = ux - ix
        fy = uy - iy
        fz = uz - iz
        w = sign * q[i]
        for a in range(2):
            wa = w * (fx if a else 1.0 - fx)
            for b in range(2):
                wb = wa * (fy if b else 1.0 - fy)
                rho[ix + a, iy + b, iz] += wb * (1.0 - fz)
                rho[ix + a, iy + b, iz + 1] += wb * fz


@numba.njit(cache=True, inline="always")
def mesh_at(phi, origin, inv_h, x, y, z):  # type: ignore[no-untyped-def]
    """Trilinear phi and its gradient at (x, y, z): (phi, d/dx, d/dy, d/dz); zeros off the grid."""
    nx, ny, nz = phi.shape
    ux = (x - origin[0]) * inv_h
    uy = (y - origin[1]) * inv_h
    uz = (z - origin[2]) * inv_h
    ix = int(math.floor(ux))
    iy = int(math.floor(uy))
    iz = int(math.floor(uz))
    if ix < 0 or iy < 0 or iz < 0 or ix >= nx - 1 or iy >= ny - 1 or iz >= nz - 1:
        return 0.0, 0.0, 0.0, 0.0
    fx = ux - ix
    fy = uy - iy
    fz = uz - iz
    val = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for a in range(2):
        wx = fx if a else 1.0 - fx
        dx = 1.0 if a else -1.0
        for b in range(2):
            wy = fy if b else 1.0 - fy
            dy = 1.0 if b else -1.0
            for c in range(2):
                wz = fz if c else 1.0 - fz
                dz = 1.0 if c else -1.0
                p = phi[ix + a, iy + b, iz + c]
                val += wx * wy * wz * p
                gx += dx * wy * wz * p
                gy += wx * dy * wz * p
                gz += wx * wy * dz * p
    return val, gx * inv_h, gy * inv_h, gz * inv_h


@numba.njit(cache=True, parallel=True)
def _interpolate(phi, origin, inv_h, pos, out):  # type: ignore[no-untyped-def]
    for i in numba.prange(pos.shape[0]):
        v, gx, gy, gz = mesh_at(phi, origin, inv_h, pos[i, 0], pos[i, 1], pos[i, 2])
        out[i, 0] = v
        out[i, 1] = gx
        out[i, 2] = gy
        out[i, 3] = gz


class CoarseField:
    """Free-space potential of a charge change on a coarse cubic grid around the tracers.

    Parameters
    ----------
    pos : (M, 3) float64
        Tracer positions the grid must cover, m.
    cells : int
        Cells along the longest side of the box.
    margin : float
        Room left around the tracers' bounding box, as a share of its longest side
        (tracers that leave the grid feel no mesh force).
    k : float
        Coulomb constant 1 / (4 pi eps0) (SI).

    Attributes
    ----------
    rho : (nx, ny, nz) float64
        Deposited charge change, C.
    phi : (nx, ny, nz) float64
        Its potential at the grid points, V, after `solve`; updated in place, so a
        compiled kernel holding this array sees every update.
    """

    def __init__(self, pos: FloatArray, cells: int = 48, margin: float = 0.1, k: float = 8.9875517923e9) -> None:
        if int(cells) < 2:
            raise ValueError(f"cells = {cells!r}: must be at least 2")
        pos = np.asarray(pos, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or not len(pos) or not np.all(np.isfinite(pos)):
            raise ValueError(f"pos: need finite (M, 3) positions with M >= 1, got shape {pos.shape}")
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        side = float((hi - lo).max()) or 1e-3
        pad = margin * side
        self.h = (side + 2.0 * pad) / int(cells)
        self.origin = np.ascontiguousarray(lo - pad - self.h)
        self.inv_h = 1.0 / self.h
        dims = tuple(int(np.ceil((hi[i] - lo[i] + 2.0 * pad) / self.h)) + 3 for i in range(3))
        self.rho = np.zeros(dims)
        self.phi = np.zeros(dims)
        self._shape = tuple(2 * d for d in dims)
        axes = [np.minimum(np.arange(s), s - np.arange(s)) for s in self._shape]
        r = np.sqrt(axes[0][:, None, None] ** 2 + axes[1][None, :, None] ** 2 + axes[2][None, None, :] ** 2)
        with np.errstate(divide="ignore"):
            g = np.where(r > 0, 1.0 / np.where(r > 0, r, 1.0), SELF_FACTOR) * (k / self.h)
        from scipy import fft

        self._g_hat = fft.rfftn(g)

    def deposit(self, pos: FloatArray, q: FloatArray, sign: float = 1.0) -> None:
        """Add sign * q (M,) at pos (M, 3) to `rho` (cloud in cell)."""
        _deposit(self.rho, self.origin, self.inv_h, np.ascontiguousarray(pos, dtype=np.float64),
                 np.ascontiguousarray(q, dtype=np.float64), float(sign))

    def solve(self) -> None:
        """phi = G * rho in free space (zero-padded FFT convolution), in place."""
        from scipy import fft

        nx, ny, nz = self.rho.shape
        conv = fft.irfftn(fft.rfftn(self.rho, s=self._shape, workers=-1) * self._g_hat, s=self._shape, workers=-1)
        self.phi[...] = conv[:nx, :ny, :nz]

    def at(self, pos: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Potential (M,) and its gradient (M, 3) at pos (M, 3), trilinear."""
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        out = np.empty((len(pos), 4))
        _interpolate(self.phi, self.origin, self.inv_h, pos, out)
        return out[:, 0], out[:, 1:]

    def energy(self) -> float:
        """1/2 rho . phi, J (after `solve`)."""
        return 0.5 * float(np.sum(self.rho * self.phi))
