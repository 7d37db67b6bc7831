"""The scalp: where hair grows on the head, and its interaction with the fibers (paper Sec. 2.4).

Roots (`scalp_roots`)
    Uniform by area on a named region of the head surface, as blue noise: random
    candidates (several per root, uniform by area) are thinned to exactly `count` by
    Yuksel's weighted sample elimination (C. Yuksel, "Sample Elimination for
    Generating Poisson Disk Sample Sets", Eurographics 2015), compiled with numba.
    Regions, in coordinates relative to the head's bounding box (z up, face +y):

    - ``full``: above a hairline that runs from the forehead (about half the
      head's half-length below the vertex) over the temples down to the nape;
    - ``half``: the part of ``full`` on one side, x >= centre (the paper's half
      scalp, Sec. 4, test case 2).

    The root direction is the surface normal, or tilted from it by `comb_angle`
    towards `comb_direction` (projected on the tangent plane).

Scalp repulsion (`ScalpRepulsion`, paper eq. 8)
    A charge q at distance r from the scalp of charge Q_S feels
    f = k_e |q Q_S| / r^2 along grad Phi_S / |grad Phi_S| (SI: k_e = 1 / (4 pi eps0);
    the paper writes it in cgs). As a potential energy, so it enters the energy
    minimisation consistently:

        U(r) = A / r                      r >= r_min        A = k_e |q Q_S|
        U(r) = A / r_min (2 - r / r_min)  r <  r_min (inside the head too)

    i.e. below the minimum distance r_min the force is capped at A / r_min^2 and stays
    constant, pushing outward, through the surface and inside: finite everywhere,
    C^1 at r_min and continuous at the surface.

Head barrier (`HeadBarrier`)
    A contact-like penalty that keeps (also uncharged) fibers out of the head:

        U(d) = k / 2 (delta - d)^2 + c k / 2 min(d, 0)^2   for d < delta,  0 otherwise

    per node, with d the signed distance and delta a thin contact layer above the
    surface. The stiffness k is chosen from the load the layer has to carry (the
    weight of the hair resting on the head), not as large as possible: L-BFGS slows
    down with the condition number, and a stiff penalty (k = 1e-2 N/m per node) needed
    more than 2,000 iterations, see `barrier_stiffness`. That k holds the weight of the
    hair but not the bending of a fiber whose clamped root lies on or in the head (its
    first nodes sank 6-10 mm): inside the head the stiffness grows to (1 + c) k,
    c = `INNER_FACTOR`. The extra term is C^1 at the surface and zero outside the head,
    so a hair style resting in the layer is unchanged; with c = 1000 the nodes of a
    tress rooted on top of an ellipsoid stay within 1 mm of the surface.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import NDArray

from .head import HeadModel, _clamp_to_cell, tricubic_at

if TYPE_CHECKING:
    from .rod import RodSystem
    from .scene import Scene
    from .statics import NodePotential

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: vacuum permittivity, F/m (CODATA 2018)
EPSILON_0 = 8.8541878128e-12
#: Coulomb constant 1 / (4 pi eps0), N m^2 / C^2
K_COULOMB = 1.0 / (4.0 * math.pi * EPSILON_0)
#: candidates per root before sample elimination
OVERSAMPLING = 5
REGIONS = ("full", "half")
#: stiffness of the head barrier inside the head, in units of its contact-layer stiffness
INNER_FACTOR = 1e3
#: typical energy evaluations of an equilibrium with the head barrier, in rod-evaluation
#: equivalents: the per-fiber solver (`hairfield.statics`, method "fibers") takes about 42
#: evaluations per half-scalp fiber, each costing about 3 rod evaluations of CPU (chain,
#: tricubic distance field, gradient and the fiber's L-BFGS update: 4.6e-7 s per joint),
#: on 2 cores (measured: 4,096 fibers 8 s of CPU; 65,000 fibers 119 s wall under load)
CONTACT_EVALS = 42 * 3 // 2


# ----------------------------------------------------------------------------- regions
def region_mask(points: FloatArray, head: HeadModel, region: str) -> NDArray[np.bool_]:
    """(n,) True where surface points lie on the scalp region `region` ("full" or "half").

    The hairline is a plane in box-relative coordinates: z >= z_top - b (1 - y'/2),
    with b the half-length of the head (y), y' = (y - y_centre) / b in [-1, 1] (face
    at +1): half a half-length below the vertex at the forehead, 1.5 at the nape.
    """
    if region not in REGIONS:
        raise ValueError(f"region = {region!r}: must be one of {', '.join(REGIONS)}")
    lo, hi = head.bounds
    p = np.asarray(points, dtype=np.float64)
    cx = 0.5 * (lo[0] + hi[0])
    cy = 0.5 * (lo[1] + hi[1])
    b = 0.5 * (hi[1] - lo[1])
    yrel = (p[:, 1] - cy) / b
    mask = p[:, 2] >= hi[2] - b * (1.0 - 0.5 * yrel)
    if region == "half":
        mask &= p[:, 0] >= cx
    return np.asarray(mask, dtype=bool)


# ----------------------------------------------------------------------------- sampling
def sample_surface(
    head: HeadModel, n: int, rng: np.random.Generator, faces: IntArray | None = None
) -> tuple[FloatArray, IntArray, FloatArray]:
    """`n` points uniform by area on the head (or on a subset of its faces).

    Returns
    -------
    points : (n, 3) float64
    face : (n,) int64
        Triangle of each point.
    bary : (n, 3) float64
        Barycentric coordinates.
    """
    v, f_all = head.vertices, head.faces
    fid = np.arange(len(f_all)) if faces is None else np.asarray(faces, dtype=np.int64)
    f = f_all[fid]
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    cdf = np.cumsum(area)
    pick = np.searchsorted(cdf, rng.uniform(0.0, cdf[-1], n), side="right").clip(0, len(f) - 1)
    r1 = np.sqrt(rng.uniform(size=n))
    r2 = rng.uniform(size=n)
    bary = np.column_stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2])
    tri = f[pick]
    pts = bary[:, :1] * v[tri[:, 0]] + bary[:, 1:2] * v[tri[:, 1]] + bary[:, 2:] * v[tri[:, 2]]
    return pts, fid[pick], bary


@numba.njit(cache=True, inline="always")
def _sift_down(heap, pos, w, i, size):  # type: ignore[no-untyped-def]
    """Sift entry i of the indexed max-heap (keys w[heap]) down; pos maps item -> slot."""
    while True:
        l_ = 2 * i + 1
        r_ = l_ + 1
        big = i
        if l_ < size and w[heap[l_]] > w[heap[big]]:
            big = l_
        if r_ < size and w[heap[r_]] > w[heap[big]]:
            big = r_
        if big == i:
            break
        a = heap[i]
        heap[i] = heap[big]
        heap[big] = a
        pos[heap[i]] = i
        pos[heap[big]] = big
        i = big


@numba.njit(cache=True)
def _eliminate(n_keep, nbr_off, nbr_idx, nbr_w):  # type: ignore[no-untyped-def]
    """Weighted sample elimination: remove the point of largest weight until n_keep remain."""
    m = nbr_off.shape[0] - 1
    w = np.zeros(m)
    for i in range(m):
        for k in range(nbr_off[i], nbr_off[i + 1]):
            w[i] += nbr_w[k]
    # indexed binary max-heap
    heap = np.arange(m)
    pos = np.arange(m)
    # heapify
    for start in range(m // 2 - 1, -1, -1):
        i = start
        _sift_down(heap, pos, w, i, m)
    alive = np.ones(m, dtype=np.bool_)
    size = m
    while size > n_keep:
        top = heap[0]
        alive[top] = False
        size -= 1
        last = heap[size]
        heap[0] = last
        pos[last] = 0
        # sift down from root
        i = 0
        _sift_down(heap, pos, w, i, size)
        # neighbours lose the removed point's contribution: their weights fall, sift down
        for k in range(nbr_off[top], nbr_off[top + 1]):
            j = nbr_idx[k]
            if not alive[j]:
                continue
            w[j] -= nbr_w[k]
            i = pos[j]
            _sift_down(heap, pos, w, i, size)
    return alive


def blue_noise(points: FloatArray, n_keep: int, area: float) -> NDArray[np.bool_]:
    """Mask of `n_keep` of `points` (on a surface of `area`) forming a Poisson-disk set.

    Yuksel (2015) weighted sample elimination with the 2-D r_max = sqrt(A / (2 sqrt(3) N)),
    weights (1 - d / (2 r_max))^8.
    """
    from scipy.spatial import cKDTree

    m = len(points)
    if n_keep >= m:
        return np.ones(m, dtype=bool)
    r_max = math.sqrt(area / (2.0 * math.sqrt(3.0) * n_keep))
    rad = 2.0 * r_max
    pairs = cKDTree(points).query_pairs(rad, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    d = np.linalg.norm(points[i] - points[j], axis=1)
    wgt = (1.0 - np.minimum(d, rad) / rad) ** 8
    order = np.argsort(i, kind="stable")
    i, j, wgt = i[order], j[order], wgt[order]
    off = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(i, minlength=m), out=off[1:])
    return np.asarray(_eliminate(int(n_keep), off, j.astype(np.int64), wgt), dtype=bool)


@dataclass(frozen=True)
class ScalpRoots:
    """Roots grown on the scalp.

    Attributes
    ----------
    position : (F, 3) float64
        Root points on the surface, m.
    normal : (F, 3) float64
        Outward surface normals (interpolated vertex normals).
    direction : (F, 3) float64
        Root tangents (normal, tilted by the combing direction).
    area : float
        Area of the region, m^2.
    seconds : float
        Generation time.
    """

    position: FloatArray
    normal: FloatArray
    direction: FloatArray
    area: float
    seconds: float


def scalp_roots(
    head: HeadModel,
    count: int,
    *,
    region: str = "half",
    comb_direction: tuple[float, float, float] | None = None,
    comb_angle: float = math.radians(60.0),
    seed: int = 0,
) -> ScalpRoots:
    """`count` roots, blue noise uniform by area, on a region of the head.

    Parameters
    ----------
    head : HeadModel
    count : int
        Number of roots (>= 1; tested to 100,000 and more).
    region : {"half", "full"}
    comb_direction : (3,) float, optional
        Direction the hair is combed towards (e.g. (0, -1, -1): back and down); its
        projection on the tangent plane tilts each root by `comb_angle`. None: roots
        along the normal.
    comb_angle : float
        Tilt from the normal, rad.
    seed : int

    Returns
    -------
    ScalpRoots
    """
    if count < 1:
        raise ValueError(f"count = {count!r}: must be >= 1")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    v, f = head.vertices, head.faces
    inside_v = region_mask(v, head, region)
    cand_faces = np.flatnonzero(inside_v[f].any(axis=1))
    if len(cand_faces) == 0:
        raise ValueError(f"region {region!r} contains no part of the head surface")
    # area of the region, estimated from the same kind of samples
    probe, _, _ = sample_surface(head, 20_000, rng, cand_faces)
    fa = f[cand_faces]
    cand_area = float(
        0.5
        * np.linalg.norm(
            np.cross(v[fa[:, 1]] - v[fa[:, 0]], v[fa[:, 2]] - v[fa[:, 0]]), axis=1
        ).sum()
    )
    frac = float(region_mask(probe, head, region).mean())
    area = cand_area * frac
    m = int(OVERSAMPLING * count / max(frac, 1e-3)) + 16
    pts, fid, bary = sample_surface(head, m, rng, cand_faces)
    keep = region_mask(pts, head, region)
    pts, fid, bary = pts[keep], fid[keep], bary[keep]
    if len(pts) < count:  # pragma: no cover - only for absurdly thin regions
        raise ValueError(f"region {region!r} too small for {count} roots")
    sel = blue_noise(pts, count, area)
    pts, fid, bary = pts[sel], fid[sel], bary[sel]
    vn = head.vertex_normals()
    tri = f[fid]
    nrm = bary[:, :1] * vn[tri[:, 0]] + bary[:, 1:2] * vn[tri[:, 1]] + bary[:, 2:] * vn[tri[:, 2]]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    direction = comb(nrm, comb_direction, comb_angle)
    seconds = time.perf_counter() - t0
    log.info("%d scalp roots on %.0f cm^2 (%s) in %.2f s", count, area * 1e4, region, seconds)
    return ScalpRoots(pts, nrm, direction, area, seconds)


def comb(
    normal: FloatArray, comb_direction: tuple[float, float, float] | FloatArray | None, angle: float
) -> FloatArray:
    """(F, 3) unit root directions: `normal` tilted by `angle` towards `comb_direction`.

    Where the combing direction is (nearly) along the normal the root stays normal.
    """
    n = np.asarray(normal, dtype=np.float64)
    if comb_direction is None or angle == 0.0:
        return n.copy()
    c = np.asarray(comb_direction, dtype=np.float64)
    c = c / np.linalg.norm(c)
    t = c[None, :] - (n @ c)[:, None] * n
    tn = np.linalg.norm(t, axis=1, keepdims=True)
    ok = tn[:, 0] > 1e-6
    t[ok] /= tn[ok]
    out = n.copy()
    out[ok] = math.cos(angle) * n[ok] + math.sin(angle) * t[ok]
    return out


# ----------------------------------------------------------------------------- potentials
class ScalpRepulsion:
    """Scalp repulsion of paper eq. (8) as a node potential (`hairfield.statics.NodePotential`).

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

    def restrict(self, nodes: slice) -> ScalpRepulsion:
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


class HeadBarrier:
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
        d, g = self.head.signed_distance(nodes)
        pen = np.maximum(self.thickness - d, 0.0)
        deep = np.maximum(-d, 0.0)
        k = np.broadcast_to(self.stiffness, d.shape)
        if self.exclude is not None:
            pen = np.where(self.exclude, 0.0, pen)
            deep = np.where(self.exclude, 0.0, deep)
        k_in = self.inner_factor * k
        e = 0.5 * k * pen**2 + 0.5 * k_in * deep**2
        return float(e.sum()), (-(k * pen + k_in * deep))[:, None] * g

    def restrict(self, nodes: slice) -> HeadBarrier:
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
            cells = _barrier_cells(fld.values, self.thickness)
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
def _barrier_cells(values, delta):  # type: ignore[no-untyped-def]
    """(nx-1, ny-1, nz-1) uint8: 1 where the tricubic interpolant may be below delta in the cell.

    The Catmull-Rom weights of a cell's 4x4x4 stencil sum to one and their negative
    parts to at most (1.25^3 - 1) / 2 < 0.48, so the interpolant is at least
    v_min - 0.48 (v_max - v_min) over the stencil; beyond the grid box the distance only
    grows (d(c) + |x - c|). Cells whose bound (with 0.5) is >= delta cannot touch the barrier.
    """
    nx, ny, nz = values.shape
    out = np.zeros((nx - 1, ny - 1, nz - 1), dtype=np.uint8)
    for i in numba.prange(nx - 1):
        for j in range(ny - 1):
            for k in range(nz - 1):
                lo = np.inf
                hi = -np.inf
                for ii in range(-1, 3):
                    xi = min(max(i + ii, 0), nx - 1)
                    for jj in range(-1, 3):
                        yj = min(max(j + jj, 0), ny - 1)
                        for kk in range(-1, 3):
                            v = values[xi, yj, min(max(k + kk, 0), nz - 1)]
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
        _clamp_to_cell(x, origin, spacing, (nx, ny, nz), c, idx, t, inside)
        if cells[idx[0], idx[1], idx[2]] == 0:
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
            "need the whole set of nodes; hairfield.statics solves fibers in chunks and passes "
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


# ----------------------------------------------------------------------------- pipeline
def node_charges(system: RodSystem, line_density: float) -> FloatArray:
    """(N,) fiber charge lumped to the nodes (trapezoidal, root nodes 0), C."""
    h = np.repeat(system.segment_length, system.segments_per_fiber + 1)
    q = line_density * h
    off = system.node_offsets
    q[off[:-1]] = 0.0  # clamped roots: their force does no work
    q[off[1:] - 1] *= 0.5
    return q


def head_potentials(scene: Scene, system: RodSystem, head: HeadModel) -> list[NodePotential]:
    """Make the head's node potentials: the barrier, and eq. (8) when both are charged.

    The barrier stiffness is ``[head] contact_stiffness`` or `barrier_stiffness` from the
    material's weight (per fiber); the repulsion runs when ``[head] surface_charge`` and
    ``[charge] line_density`` are both non-zero.
    """
    hs = scene.head
    assert hs is not None
    # Scalars only: the chunked solver hands a separable potential a chunk's nodes without
    # their indices, so per-node arrays cannot be used (see `_check_size`). The clamped
    # roots need no exclusion: their forces do no work and their energy is a constant.
    if hs.contact_stiffness is not None:
        k = float(hs.contact_stiffness)
    else:
        lo, hi = head.bounds
        radius = 0.25 * float((hi - lo)[:2].sum())  # mean half-width of the head, m
        g = float(np.linalg.norm(scene.environment.gravity))
        lin = float(system.node_mass.sum()) / max(float(system.lengths.sum()), 1e-300)
        k = barrier_stiffness(
            lin,
            float(system.lengths.mean()),
            g,
            float(system.segment_length.mean()),
            thickness=hs.contact_layer,
            radius=radius,
        )
    pots: list[NodePotential] = [HeadBarrier(head, k, thickness=hs.contact_layer)]
    if scene.charged and hs.surface_charge != 0.0:
        assert scene.charge is not None
        # charge per node lambda h (the tip node's half share is not resolved by a scalar)
        q = scene.charge.line_density * float(system.segment_length.mean())
        pots.append(ScalpRepulsion(head, q, hs.surface_charge, min_distance=hs.min_distance))
    return pots


def head_summary(
    head: HeadModel, nodes: FloatArray, system: RodSystem, thickness: float
) -> dict[str, object]:
    """Figures of the head stage for ``summary.json`` (grid, mesh checks, contact)."""
    free = np.ones(system.n_nodes, dtype=bool)
    free[system.node_offsets[:-1]] = False
    d, _ = head.signed_distance(nodes[free]) if free.any() else (np.zeros(0), None)
    r = head.report
    return {
        "head": {
            "name": head.name,
            "vertices": r.n_vertices,
            "triangles": r.n_faces,
            "closed": r.closed,
            "holes": r.holes,
            "area": r.area,
            "volume": r.volume,
            "sdf_grid": list(head.field.shape),
            "sdf_seconds": head.field.seconds,
            "sdf_cached": head.field.seconds == 0.0,
            "min_node_distance": float(d.min()) if d.size else None,
            "nodes_inside": int((d < 0).sum()),
            "nodes_in_contact_layer": int((d < thickness).sum()),
        }
    }


def plan_stage(scene: Scene) -> tuple[bool, str, float]:
    """Say whether the head stage runs: (runs, reason, estimated seconds), for the plan."""
    hs = scene.head
    if hs is None:
        return False, "no [head] section: no distance field, no scalp repulsion", 0.0
    if hs.mesh is None and hs.shape == "none":
        return False, '[head] shape = "none": no distance field, no scalp repulsion', 0.0
    from .head import SDF_SECONDS_PER_POINT

    n = hs.sdf_resolution
    what = hs.mesh.name if hs.mesh is not None else hs.shape
    rep = (
        "eq. (8) repulsion"
        if (scene.charged and hs.surface_charge != 0.0)
        else "no repulsion (no surface charge)"
    )
    reason = (
        f"{what} head, distance grid {n}^3 = {n**3:,} points (cached on disk after the first run), "
        f"contact barrier {hs.contact_layer * 1e3:.3g} mm, {rep}"
    )
    return True, reason, SDF_SECONDS_PER_POINT * n**3


__all__ = [
    "BarrierGrid",
    "EPSILON_0",
    "HeadBarrier",
    "INNER_FACTOR",
    "K_COULOMB",
    "ScalpRepulsion",
    "ScalpRoots",
    "barrier_fiber",
    "barrier_stiffness",
    "blue_noise",
    "comb",
    "head_potentials",
    "head_summary",
    "node_charges",
    "plan_stage",
    "region_mask",
    "repulsion_law",
    "sample_surface",
    "scalp_roots",
]
