"""The scalp repulsion (paper eq. 8): the head barrier through the signed distance field, and its compiled kernel."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.constants import K_COULOMB
from hairfield.head.model import HeadModel, clamp_to_cell, ghost_padded, tricubic_at
from hairfield.loads.protocol import NodeLoad

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: stiffness of the head barrier inside the head, in units of its contact-layer stiffness
INNER_FACTOR = 1e3
#: typical energy evaluations of an equilibrium with the head barrier, in rod-evaluation
#: equivalents: the per-fiber solver (`hairfield.rod.statics`, method "fibers") takes about 42
#: evaluations per half-scalp fiber, each costing about 3 rod evaluations of CPU (chain,
#: tricubic distance field, gradient and the fiber's L-BFGS update: 4.6e-7 s per joint),
#: on 2 cores (measured: 4,096 fibers 8 s of CPU; 65,000 fibers 119 s wall under load)
CONTACT_EVALS = 42 * 3 // 2


# ----------------------------------------------------------------------------- potentials
class ScalpRepulsion(NodeLoad):
    """Scalp repulsion of paper eq. (8) as a node potential (`hairfield.loads.NodePotential`).

    Parameters
    ----------
    head : HeadModel
    charges : (N,) float64 or float
        Charge per node, C (the fiber charge lumped to the nodes).
    surface_charge : float
        Q_S, C. Only |q Q_S| enters (the paper takes q_i Q_S > 0: repulsion).
    min_distance : float
        r_min, m: below it the force is capped at k_e |q Q_S| / r_min^2.
    """

    separable = True

    def __init__(
        self,
        head: HeadModel,
        charges: FloatArray | float,
        surface_charge: float,
        *,
        min_distance: float = 1e-3,
    ) -> None:
        if not min_distance > 0:
            raise ValueError(f"min_distance = {min_distance!r}: must be > 0")
        self.head = head
        self.strength = (
            K_COULOMB * np.abs(np.asarray(charges, dtype=np.float64)) * abs(float(surface_charge))
        )
        self.min_distance = float(min_distance)

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and gradient (N, 3) (J/m) at node positions (N, 3), m."""
        _check_size(self.strength, nodes, "charges")
        d, g = self.head.signed_distance(nodes)
        e, de = repulsion_law(d, self.strength, self.min_distance)
        return float(e.sum()), de[:, None] * g

    def restrict(self, nodes: slice | NDArray[np.int64]) -> ScalpRepulsion:
        """Return the same potential on a slice of the nodes (per-node charges sliced)."""
        out = ScalpRepulsion.__new__(ScalpRepulsion)
        out.head, out.min_distance = self.head, self.min_distance
        out.strength = self.strength if self.strength.ndim == 0 else self.strength[nodes]
        return out

    def force(self, nodes: FloatArray) -> FloatArray:
        """(N, 3) repulsive forces, N (= minus the energy gradient)."""
        return -self(nodes)[1]


def repulsion_law(
    r: FloatArray, strength: FloatArray | float, r_min: float
) -> tuple[FloatArray, FloatArray]:
    """Energy U(r) (n,) and dU/dr (n,) of the capped 1/r law (module docstring), J and N."""
    a = np.broadcast_to(np.asarray(strength, dtype=np.float64), np.shape(r))
    far = r >= r_min
    rs = np.where(far, r, r_min)
    e = np.where(far, a / rs, a / r_min * (2.0 - r / r_min))
    de = np.where(far, -a / rs**2, -a / r_min**2)
    return e, de


class HeadBarrier(NodeLoad):
    """Contact-like barrier that keeps fibers out of the head (a node potential).

    Parameters
    ----------
    head : HeadModel
    stiffness : (N,) float64 or float
        k per node, N/m.
    thickness : float
        delta, m: the barrier acts for signed distances below delta.
    exclude : (N,) bool, optional
        Nodes it does not act on (the clamped roots, which sit on the surface).
    inner_factor : float
        Inside the head (d < 0) the stiffness grows to (1 + inner_factor) k: the energy
        gains inner_factor k / 2 d^2, which is C^1 at the surface and leaves every node
        outside the head untouched (module docstring). 0: the plain layer penalty.
    """

    separable = True

    def __init__(
        self,
        head: HeadModel,
        stiffness: FloatArray | float,
        *,
        thickness: float = 2e-3,
        exclude: NDArray[np.bool_] | None = None,
        inner_factor: float = INNER_FACTOR,
    ) -> None:
        if not thickness > 0:
            raise ValueError(f"thickness = {thickness!r}: must be > 0")
        if not (inner_factor >= 0 and np.isfinite(inner_factor)):
            raise ValueError(f"inner_factor = {inner_factor!r}: must be a finite number >= 0")
        self.head = head
        self.stiffness = np.asarray(stiffness, dtype=np.float64)
        self.thickness = float(thickness)
        self.exclude = exclude
        self.inner_factor = float(inner_factor)

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and gradient (N, 3) (J/m) at node positions (N, 3), m."""
        _check_size(self.stiffness, nodes, "stiffness")
        if self.exclude is not None:
            _check_size(self.exclude, nodes, "exclude")
        # the grid's interpolant, as in the compiled `barrier_fiber` (for an ellipsoid it
        # is tabulated from the exact distance): both solvers see the same barrier
        d, g = self.head.field(nodes)
        pen = np.maximum(self.thickness - d, 0.0)
        deep = np.maximum(-d, 0.0)
        k = np.broadcast_to(self.stiffness, d.shape)
        if self.exclude is not None:
            pen = np.where(self.exclude, 0.0, pen)
            deep = np.where(self.exclude, 0.0, deep)
        k_in = self.inner_factor * k
        e = 0.5 * k * pen**2 + 0.5 * k_in * deep**2
        return float(e.sum()), (-(k * pen + k_in * deep))[:, None] * g

    def restrict(self, nodes: slice | NDArray[np.int64]) -> HeadBarrier:
        """Return the same barrier on a slice of the nodes (per-node arrays sliced)."""
        k = self.stiffness if self.stiffness.ndim == 0 else self.stiffness[nodes]
        ex = None if self.exclude is None else self.exclude[nodes]
        return HeadBarrier(self.head, k, thickness=self.thickness, exclude=ex, inner_factor=self.inner_factor)

    def grid_kernel(self) -> BarrierGrid | None:
        """The barrier as plain arrays for compiled per-fiber solvers (`barrier_fiber`).

        None when it cannot be expressed so: per-node stiffness, excluded nodes, or a
        distance field that is not tricubic.
        """
        fld = self.head.field
        if self.stiffness.ndim != 0 or self.exclude is not None or fld.order != 3:
            return None
        cached = getattr(self, "_grid", None)
        if cached is None:
            # the stencil's points beyond the grid are extrapolations (`ghost_padded`)
            cells = _barrier_cells(ghost_padded(fld.values), self.thickness)
            cached = BarrierGrid(float(self.stiffness), self.thickness, self.inner_factor * float(self.stiffness),
                                 fld.origin, fld.spacing, fld.values, cells)
            self._grid = cached
        return cached


@dataclass(frozen=True)
class BarrierGrid:
    """A `HeadBarrier` as the arrays its compiled kernel `barrier_fiber` reads.

    Attributes
    ----------
    stiffness : float
        k per node, N/m.
    thickness : float
        delta, m.
    inner_stiffness : float
        Extra stiffness inside the head (d < 0), N/m.
    origin, spacing : (3,) float64
        The distance grid's corner and steps, m.
    values : (nx, ny, nz) float64
        Signed distance at the grid points, m.
    cells : (nx - 1, ny - 1, nz - 1) uint8
        1 where the tricubic distance may fall below delta inside the cell (the barrier
        may act), 0 where it provably cannot (`_barrier_cells`).
    """

    stiffness: float
    thickness: float
    inner_stiffness: float
    origin: FloatArray
    spacing: FloatArray
    values: FloatArray
    cells: NDArray[np.uint8]


@numba.njit(cache=True, parallel=True)
def _barrier_cells(padded, delta):  # type: ignore[no-untyped-def]
    """(nx-1, ny-1, nz-1) uint8: 1 where the tricubic interpolant may be below delta in the cell.

    `padded` (nx+2, ny+2, nz+2) is the grid with its extrapolated ghost layer (`ghost_padded`).
    The Catmull-Rom weights of a cell's 4x4x4 stencil sum to one and their negative
    parts to at most (1.25^3 - 1) / 2 < 0.48, so the interpolant is at least
    v_min - 0.48 (v_max - v_min) over the stencil. Cells whose bound (with 0.5) is >= delta
    cannot touch the barrier. Beyond the box `barrier_fiber` does not skip.
    """
    nx, ny, nz = padded.shape[0] - 2, padded.shape[1] - 2, padded.shape[2] - 2
    out = np.zeros((nx - 1, ny - 1, nz - 1), dtype=np.uint8)
    for i in numba.prange(nx - 1):
        for j in range(ny - 1):
            for k in range(nz - 1):
                lo = np.inf
                hi = -np.inf
                for ii in range(4):
                    for jj in range(4):
                        for kk in range(4):
                            v = padded[i + ii, j + jj, k + kk]
                            lo = min(lo, v)
                            hi = max(hi, v)
                if lo - 0.5 * (hi - lo) < delta:
                    out[i, j, k] = 1
    return out


@numba.njit(cache=True, inline="always")
def barrier_fiber(nodes, forces, k, delta, k_in, origin, spacing, values, cells):  # type: ignore[no-untyped-def]
    """Barrier of one fiber: add its forces -dU/dx to forces (n, 3); return (energy, sum_m g_m . (x_m - x_0)).

    U = k/2 (delta - d)^2 per node where d < delta, + k_in/2 d^2 where d < 0 (module
    docstring), d the tricubic distance; nodes (n, 3) are the fiber's, node 0 its root. The second value, with
    g = dU/dx, lets the caller turn the rod energy of dead loads F - g into U_rod + U.
    """
    nx, ny, nz = values.shape
    c = np.empty(3)
    idx = np.empty(3, dtype=np.int64)
    t = np.empty(3)
    inside = np.ones(3, dtype=np.bool_)
    w = np.empty((3, 4))
    dw = np.empty((3, 4))
    energy = 0.0
    work = 0.0
    for m in range(nodes.shape[0]):
        x = nodes[m]
        for a in range(3):
            inside[a] = True
        ext2 = clamp_to_cell(x, origin, spacing, (nx, ny, nz), c, idx, t, inside)
        if ext2 == 0.0 and cells[idx[0], idx[1], idx[2]] == 0:
            continue
        d, gx, gy, gz = tricubic_at(x, origin, spacing, values, c, idx, t, inside, w, dw)
        pen = delta - d
        if pen > 0.0:
            energy += 0.5 * k * pen * pen
            push = k * pen
            if d < 0.0:
                energy += 0.5 * k_in * d * d
                push -= k_in * d
            fx = push * gx
            fy = push * gy
            fz = push * gz
            forces[m, 0] += fx
            forces[m, 1] += fy
            forces[m, 2] += fz
            work -= fx * (x[0] - nodes[0, 0]) + fy * (x[1] - nodes[0, 1]) + fz * (x[2] - nodes[0, 2])
    return energy, work


def _check_size(arr: NDArray[np.generic], nodes: FloatArray, what: str) -> None:
    """Per-node parameters must match the nodes (a chunked solve passes only a chunk's)."""
    if arr.ndim and arr.shape[0] != len(nodes):
        raise ValueError(
            f"{what} has {arr.shape[0]} entries for {len(nodes)} nodes: per-node parameters "
            "need the whole set of nodes; hairfield.rod.statics solves fibers in chunks and passes "
            "a chunk's nodes only, so use a scalar (or solve_equilibrium(chunk=None))"
        )


def barrier_stiffness(
    linear_mass: float,
    length: float,
    gravity: float,
    segment_length: float,
    *,
    thickness: float = 2e-3,
    radius: float = 0.08,
) -> float:
    """Per-node barrier stiffness k, N/m, from the load the contact layer carries.

    A fiber lying over the head under the weight T = lambda g L of its hanging part
    presses each node onto a head of radius R with N = T h / R (capstan); k is set so
    that this load sinks half-way into the layer: k = 2 N / delta. Stiffer barriers
    keep nodes a little further out but make L-BFGS slower (the condition number grows
    with k).
    """
    weight = linear_mass * max(gravity, 1.0) * length
    return 2.0 * weight * segment_length / radius / thickness
