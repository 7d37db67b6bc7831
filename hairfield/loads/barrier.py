"""The scalp repulsion (paper eq. 8), the head barrier, and the barrier's compiled kernel.

Eq. (8) reads the head's exact signed distance (`HeadModel.signed_distance`), the
barrier `barrier_distance`, its compiled counterpart (the per-fiber solver runs it without
the GIL, so it cannot call libigl): an ellipsoid's root find; a closed mesh's own
triangles over a narrow band (`hairfield.head.band`) with mesh_distance="exact", else
(the default: `HeadBarrier` says why) and on open meshes the tricubic grid. The laws are
those of `hairfield.head.scalp`'s docstring.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass, replace

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.constants import K_COULOMB
from hairfield.head.band import FAR_INSIDE, FAR_OUTSIDE, band_distance, mesh_band
from hairfield.head.model import (
    Ellipsoid,
    HeadModel,
    MeshDistance,
    clamp_to_cell,
    ellipsoid_point,
    ghost_padded,
    tricubic_at,
)
from hairfield.loads.protocol import NodeLoad

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: stiffness of the head barrier inside the head, in units of its contact-layer stiffness
INNER_FACTOR = 1e3
#: typical energy evaluations of an equilibrium with the head barrier, in rod-evaluation
#: equivalents: the per-fiber solver (`hairfield.rod.statics`, method "fibers") takes about 42
#: evaluations per half-scalp fiber, each costing about 3 rod evaluations of CPU (chain,
#: head distance, gradient and the fiber's L-BFGS update: 4.6e-7 s per joint, with the grid),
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
    mesh_distance : {"grid", "exact"}
        The distance on a closed mesh head (an ellipsoid's is always its exact root find):
        "exact", the triangles' own over a narrow band (`hairfield.head.band`: unit
        gradient, equal to libigl's); "grid" (the default), the tricubic grid (gradients
        up to 1.21 long, values off by up to 0.7 mm at 128^3). Why not exact by default: the
        distance to a polyhedron has medial-axis kinks inside the layer at concave creases
        (the parametric head: 1,084 of 9,627 edges concave, up to 108 deg), a C^0 barrier
        force there; fibers resting in a crease cannot meet the torque tolerance (4,096-fiber
        half scalp: 2 fibers stopped at 6.1e-5 and 4.2e-5 against 1e-7, next to a 60 deg
        crease); the grid's interpolant is C^1 (it rounds the creases at its spacing).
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
        mesh_distance: str = "grid",
    ) -> None:
        if not thickness > 0:
            raise ValueError(f"thickness = {thickness!r}: must be > 0")
        if not (inner_factor >= 0 and np.isfinite(inner_factor)):
            raise ValueError(f"inner_factor = {inner_factor!r}: must be a finite number >= 0")
        if mesh_distance not in ("grid", "exact"):
            raise ValueError(f"mesh_distance = {mesh_distance!r}: must be 'grid' or 'exact'")
        self.mesh_distance = mesh_distance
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
        # the compiled kernel's distance, as in `barrier_fiber`: both solvers see the same barrier
        geo = barrier_geometry(self.head, self.thickness, self.mesh_distance)
        if geo is None:  # a trilinear grid on a mesh: its interpolant
            d, g = self.head.field(nodes)
        else:
            d, g = geo.distance(nodes, self.thickness)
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
        return HeadBarrier(self.head, k, thickness=self.thickness, exclude=ex, inner_factor=self.inner_factor,
                           mesh_distance=self.mesh_distance)

    def grid_kernel(self) -> BarrierGrid | None:
        """The barrier as plain arrays for compiled per-fiber solvers (`barrier_fiber`).

        None when it cannot be expressed so: per-node stiffness, excluded nodes, or a
        mesh head read through a distance grid that is not tricubic.
        """
        if self.stiffness.ndim != 0 or self.exclude is not None:
            return None
        geo = barrier_geometry(self.head, self.thickness, self.mesh_distance)
        if geo is None:
            return None
        k = float(self.stiffness)
        return BarrierGrid(k, self.thickness, self.inner_factor * k, geo)


#: `BarrierGeometry.kind`: the tricubic grid (open meshes), an ellipsoid's root find, a closed mesh's triangles
GRID, ELLIPSOID, MESH = 0, 1, 2


@dataclass(frozen=True)
class BarrierGeometry:
    """The head's signed distance as the barrier's compiled kernel reads it (`barrier_distance`).

    Exact where the barrier acts: an ellipsoid head by its root find
    (`hairfield.head.model.ellipsoid_point`), a closed mesh head by its triangles over the
    narrow band (`hairfield.head.band`: every point within `reach` of the surface) when
    asked for (`HeadBarrier` mesh_distance="exact"); else a mesh by the tricubic grid (an
    open one always: its pseudo-normals give no sign at the holes). Built once per head
    and barrier thickness (`barrier_geometry`).

    Attributes
    ----------
    kind : int
        `GRID`, `ELLIPSOID` or `MESH`.
    reach : float
        D, m: exact where |d| <= D (MESH: delta + the cell's half-diagonal; ELLIPSOID: inf; GRID: 0).
    origin, spacing : (3,) float64
        The distance grid's corner and steps, m.
    values : (nx, ny, nz) float64
        Its signed distances, m.
    cells : (nx - 1, ny - 1, nz - 1) int32
        Per grid cell: `FAR_OUTSIDE` where the barrier cannot act, `FAR_INSIDE` where it
        reads the grid's interpolant (GRID: wherever it may act, `_barrier_cells`; MESH:
        farther than D inside), else the cell's candidate list (MESH).
    clearance : float
        The head's least distance to the grid box, m: beyond the box d >= clearance.
    axes, center : (3,) float64
        The ellipsoid's semi-axes and centre, m (ELLIPSOID).
    triangles, face_normals, edge_normals, vertex_normals, start, candidates, centre_distance
        The `hairfield.head.band.MeshBand` arrays (MESH; one-entry dummies otherwise).
    """

    kind: int
    reach: float
    origin: FloatArray
    spacing: FloatArray
    values: FloatArray
    cells: NDArray[np.int32]
    clearance: float
    axes: FloatArray
    center: FloatArray
    triangles: FloatArray
    face_normals: FloatArray
    edge_normals: FloatArray
    vertex_normals: FloatArray
    start: NDArray[np.int64]
    candidates: NDArray[np.int32]
    centre_distance: FloatArray

    def args(self) -> tuple:  # type: ignore[type-arg]
        """The arrays in the order `barrier_distance` takes them (after x and delta)."""
        return (self.kind, self.origin, self.spacing, np.ascontiguousarray(self.values), self.cells,
                self.clearance, self.reach, self.axes, self.center, self.triangles, self.face_normals,
                self.edge_normals, self.vertex_normals, self.start, self.candidates, self.centre_distance)

    def distance(self, points: FloatArray, delta: float) -> tuple[FloatArray, FloatArray]:
        """Signed distance (n,), m, and gradient (n, 3) at points (n, 3), m, as the compiled barrier sees them.

        inf and a zero gradient where the barrier provably cannot act (d >= delta).
        """
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        d = np.empty(len(p))
        g = np.zeros((len(p), 3))
        if len(p):
            _barrier_distances(p, float(delta), self.args(), d, g)
        return d, g


def empty_geometry(kind: int, reach: float = 0.0) -> BarrierGeometry:
    """A `BarrierGeometry` of `kind` with a one-entry dummy for every array (one compiled signature for all kinds)."""
    return BarrierGeometry(
        kind=kind, reach=reach, origin=np.zeros(3), spacing=np.ones(3), values=np.zeros((2, 2, 2)),
        cells=np.full((1, 1, 1), FAR_OUTSIDE, dtype=np.int32), clearance=0.0, axes=np.ones(3), center=np.zeros(3),
        triangles=np.zeros((1, 3, 3)), face_normals=np.zeros((1, 3)), edge_normals=np.zeros((1, 3, 3)),
        vertex_normals=np.zeros((1, 3, 3)), start=np.zeros(1, dtype=np.int64), candidates=np.zeros(0, dtype=np.int32),
        centre_distance=np.zeros(0),
    )


#: geometries built, per (id of the head, thickness, mesh_distance); an entry goes with its head
#: (weakref.finalize)
_GEOMETRIES: dict[tuple[int, float, str], BarrierGeometry | None] = {}


def barrier_geometry(head: HeadModel, thickness: float, mesh_distance: str = "grid") -> BarrierGeometry | None:
    """The `BarrierGeometry` of a head for a barrier of `thickness` delta, m (built once per head and delta).

    mesh_distance "exact": a closed mesh head's triangles over the narrow band, its
    candidate lists cached on disk beside its distance grid (`hairfield.head.band.mesh_band`;
    in memory only when the grid is not on disk); "grid": its tricubic grid (`HeadBarrier`
    says why that is the default). Open meshes always read the grid; None for a mesh head
    on a trilinear grid (the compiled kernel is tricubic).
    """
    key = (id(head), float(thickness), mesh_distance)
    if key in _GEOMETRIES:
        return _GEOMETRIES[key]
    fld = head.field
    lo, hi = head.bounds
    box_hi = fld.origin + fld.spacing * (np.asarray(fld.shape) - 1)
    clearance = float(min((lo - fld.origin).min(), (box_hi - hi).min()))
    geo: BarrierGeometry | None
    if isinstance(head.exact, Ellipsoid):
        geo = replace(empty_geometry(ELLIPSOID, np.inf), axes=np.asarray(head.exact.semi_axes, dtype=np.float64),
                      center=np.asarray(head.exact.center, dtype=np.float64))
    elif mesh_distance == "exact" and isinstance(head.exact, MeshDistance) and head.report.closed:
        reach = float(thickness) + 0.5 * float(np.linalg.norm(fld.spacing))
        band = mesh_band(head.vertices, head.faces, fld.origin, fld.spacing, fld.values, reach,
                         cache_folder=None if fld.cache_file is None else fld.cache_file.parent)
        geo = replace(empty_geometry(MESH, reach), origin=fld.origin, spacing=fld.spacing,
                      values=np.ascontiguousarray(fld.values), clearance=clearance, cells=band.cells,
                      triangles=band.triangles, face_normals=band.face_normals, edge_normals=band.edge_normals,
                      vertex_normals=band.vertex_normals, start=band.start, candidates=band.candidates,
                      centre_distance=band.centre_distance)
    elif fld.order == 3:
        if mesh_distance == "exact":
            log.info("head %s: an open mesh (its pseudo-normals give no sign at the holes); the contact barrier "
                     "reads the tricubic distance grid", head.name)
        # the stencil's points beyond the grid are extrapolations (`ghost_padded`)
        flagged = _barrier_cells(ghost_padded(fld.values), float(thickness))
        geo = replace(empty_geometry(GRID), origin=fld.origin, spacing=fld.spacing,
                      values=np.ascontiguousarray(fld.values), clearance=clearance,
                      cells=np.where(flagged == 1, FAR_INSIDE, FAR_OUTSIDE).astype(np.int32))
    else:
        geo = None
    _GEOMETRIES[key] = geo
    weakref.finalize(head, _GEOMETRIES.pop, key, None)
    return geo


@dataclass(frozen=True)
class BarrierGrid:
    """A `HeadBarrier` as the arguments of its compiled kernel `barrier_fiber` (`hairfield.rod.statics.barrier_args`).

    Attributes
    ----------
    stiffness : float
        k per node, N/m.
    thickness : float
        delta, m.
    inner_stiffness : float
        Extra stiffness inside the head (d < 0), N/m.
    geometry : BarrierGeometry
        The head's distance as the kernel reads it.
    """

    stiffness: float
    thickness: float
    inner_stiffness: float
    geometry: BarrierGeometry

    def args(self) -> tuple:  # type: ignore[type-arg]
        """`barrier_fiber`'s `bar`: (k, delta, k_in, *geometry.args())."""
        return (self.stiffness, self.thickness, self.inner_stiffness, *self.geometry.args())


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
def barrier_distance(x, delta, kind, origin, spacing, values, cells, clearance, reach, axes, center,  # type: ignore[no-untyped-def]
                     triangles, face_normals, edge_normals, vertex_normals, start, candidates, centre_distance,
                     c, idx, t, inside, w, dw, g):
    """The barrier's signed distance at x (3,), m, its gradient into g (3,): (d, acts).

    acts False where the barrier provably cannot act (d >= delta; d is then inf and g
    untouched). The geometry arguments are `BarrierGeometry.args()`; c, t (3,) float, idx
    (3,) int, inside (3,) bool, w, dw (3, 4) float are work arrays.

    ELLIPSOID: the root find (`ellipsoid_point`) where |x - centre| - a_max < delta (the
    distance is at least that). MESH: the triangles of x's cell list (`band_distance`),
    exact wherever |d| <= reach; farther than reach inside (cells `FAR_INSIDE`, or a listed
    cell's point with the grid's interpolant < 0) the tricubic grid, whose value there is
    off by its error (0.7 mm at 128^3) where it meets the exact one at depth reach (the
    energy jumps there, deep under the contact layer). GRID: the tricubic grid in the cells
    it may act in. Beyond the grid box d >= clearance; below delta (a box too tight)
    the grid's continuation (`tricubic_at`).
    """
    if kind == ELLIPSOID:
        r2 = 0.0
        for a in range(3):
            r2 += (x[a] - center[a]) ** 2
        if np.sqrt(r2) - max(axes[0], axes[1], axes[2]) >= delta:
            return np.inf, False
        d = ellipsoid_point(x, axes, center, g)
        return d, d < delta
    nx, ny, nz = values.shape
    for a in range(3):
        inside[a] = True
    ext2 = clamp_to_cell(x, origin, spacing, (nx, ny, nz), c, idx, t, inside)
    if ext2 > 0.0 and clearance >= delta:
        return np.inf, False
    slot = FAR_INSIDE
    if ext2 == 0.0:
        slot = cells[idx[0], idx[1], idx[2]]
        if slot == FAR_OUTSIDE:
            return np.inf, False
        if slot >= 0:
            gap = 0.0
            for a in range(3):
                gap += (x[a] - origin[a] - (idx[a] + 0.5) * spacing[a]) ** 2
            d, exact = band_distance(x, slot, np.sqrt(gap), reach, triangles, face_normals, edge_normals,
                                     vertex_normals, start, candidates, centre_distance, g)
            if exact:
                return d, d < delta
    d, gx, gy, gz = tricubic_at(x, origin, spacing, values, c, idx, t, inside, w, dw)
    if slot >= 0 and d > 0.0:
        return np.inf, False  # farther than reach (> delta) outside, by the grid's sign
    g[0] = gx
    g[1] = gy
    g[2] = gz
    return d, d < delta


@numba.njit(cache=True, parallel=True)
def _barrier_distances(points, delta, geo, out_d, out_g):  # type: ignore[no-untyped-def]
    """`barrier_distance` at points (n, 3) into out_d (n,) (inf where it cannot act) and out_g (n, 3)."""
    (kind, origin, spacing, values, cells, clearance, reach, axes, center, triangles, face_normals, edge_normals,
     vertex_normals, start, candidates, centre_distance) = geo
    for p in numba.prange(points.shape[0]):
        c = np.empty(3)
        idx = np.empty(3, dtype=np.int64)
        t = np.empty(3)
        inside = np.ones(3, dtype=np.bool_)
        w = np.empty((3, 4))
        dw = np.empty((3, 4))
        d, _ = barrier_distance(points[p], delta, kind, origin, spacing, values, cells, clearance, reach, axes,
                                center, triangles, face_normals, edge_normals, vertex_normals, start, candidates,
                                centre_distance, c, idx, t, inside, w, dw, out_g[p])
        out_d[p] = d


@numba.njit(cache=True, inline="always")
def barrier_fiber(nodes, forces, bar):  # type: ignore[no-untyped-def]
    """Barrier of one fiber: add its forces -dU/dx to forces (n, 3); return (energy, sum_m g_m . (x_m - x_0)).

    U = k/2 (delta - d)^2 per node where d < delta, + k_in/2 d^2 where d < 0 (module
    docstring), d the head's distance as `barrier_distance` gives it (exact for
    ellipsoids and closed meshes); nodes (n, 3) are the fiber's, node 0 its root; bar =
    `BarrierGrid.args()`. The second value, with g = dU/dx, lets the caller turn the rod
    energy of dead loads F - g into U_rod + U.
    """
    (k, delta, k_in, kind, origin, spacing, values, cells, clearance, reach, axes, center, triangles, face_normals,
     edge_normals, vertex_normals, start, candidates, centre_distance) = bar
    c = np.empty(3)
    idx = np.empty(3, dtype=np.int64)
    t = np.empty(3)
    inside = np.ones(3, dtype=np.bool_)
    w = np.empty((3, 4))
    dw = np.empty((3, 4))
    g = np.empty(3)
    energy = 0.0
    work = 0.0
    for m in range(nodes.shape[0]):
        x = nodes[m]
        d, acts = barrier_distance(x, delta, kind, origin, spacing, values, cells, clearance, reach, axes, center,
                                   triangles, face_normals, edge_normals, vertex_normals, start, candidates,
                                   centre_distance, c, idx, t, inside, w, dw, g)
        if not acts:
            continue
        pen = delta - d
        energy += 0.5 * k * pen * pen
        push = k * pen
        if d < 0.0:
            energy += 0.5 * k_in * d * d
            push -= k_in * d
        fx = push * g[0]
        fy = push * g[1]
        fz = push * g[2]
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
