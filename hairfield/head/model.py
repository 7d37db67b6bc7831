"""The head: its surface mesh, mesh checks, and its signed distance field (paper Sec. 2.4).

A head is a closed (or nearly closed) triangle surface in metres, z up, the face
towards +y. `load` makes one from

- ``shape="parametric"``: the adult head of ``meshes/make_head.py`` (cranium, face
  and neck fused with gmsh's OCC kernel), shipped as ``hairfield/data/head.ply``;
- ``shape="ellipsoid"``: an ellipsoid with `semi_axes` about `center`;
- ``mesh=path``: any triangle mesh meshio reads (STL, OBJ, PLY, MSH), in `units`.

Mesh checks on load (`check_mesh`): empty meshes and meshes without triangles are
errors; duplicate vertices (STL) are welded, degenerate triangles removed, an
inconsistent or inward orientation repaired, and holes or non-manifold edges reported
as a `HeadMeshWarning` (the distance field survives them: the sign comes from the
generalised winding number).

The signed distance Phi_S of paper eq. (7), negative inside, is tabulated on a
rectilinear grid around the head: the unsigned distance exactly (libigl's AABB
point-mesh distance), the sign from libigl's fast winding number (inside where the
winding number exceeds 1/2, which survives holes and flipped faces). Between grid
points it is tricubic (or trilinear); `signed_distance` returns the interpolant and its
exact gradient, so an energy of the distance and its gradient are consistent. Outside
the grid box the distance is continued by the Hopf-Lax formula
d(x) = min over the box boundary of d(y) + |x - y| (`_beyond_box`: continuous, unit
gradient). Grids are cached on disk (`cache_dir`), keyed by the mesh content and the grid.

`HeadModel.signed_distance` is exact for every head: an ellipsoid's by a 1-D root find
(`Ellipsoid`; its grid is tabulated from it and cached as the mesh grids are), a mesh
head's from its triangles (`MeshDistance`: libigl's closest point and winding number,
unit gradient; the grid's interpolant reached gradients 1.22 long). The compiled contact
barrier (`hairfield.loads.barrier`) computes the same exact distances in numba (the
ellipsoid's `ellipsoid_point`; a closed mesh's triangles over a narrow band of the grid's
cells, `hairfield.head.band`); the grid remains its sign far from the surface, its value
deep inside the head, and the whole of it for open meshes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.errors import HairfieldError
from hairfield.machine import cache_root
from hairfield.optional import require

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


#: metres per unit of a mesh file
UNITS: dict[str, float] = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6}
#: bump when the grid computation changes, so old cache files are not reused
CACHE_VERSION = 1
#: grid margin around the mesh's bounding box, as a fraction of its largest extent
DEFAULT_PADDING = 0.25
#: measured cost of the exact distance + winding number per grid point, 2 processes on 2 busy cores, s
SDF_SECONDS_PER_POINT = 6e-6

PARAMETRIC_MESH = Path(__file__).parents[1] / "data" / "head.ply"


class HeadMeshError(HairfieldError, ValueError):
    """A head mesh that cannot be used (empty, no triangles, unreadable)."""


class HeadMeshWarning(UserWarning):
    """A head mesh with defects that were repaired or tolerated (holes, orientation)."""


# ----------------------------------------------------------------------------- mesh
@dataclass(frozen=True)
class MeshReport:
    """What `check_mesh` found.

    Attributes
    ----------
    n_vertices, n_faces : int
        After welding and removing degenerate triangles.
    welded_vertices : int
        Duplicate vertices merged.
    degenerate_faces : int
        Zero-area or repeated-vertex triangles removed.
    boundary_edges : int
        Edges with one triangle (0 = closed).
    holes : int
        Boundary loops.
    nonmanifold_edges : int
        Edges shared by more than two triangles.
    reoriented : bool
        Whether faces were flipped to a consistent outward orientation.
    area : float
        Surface area, m^2.
    volume : float
        Enclosed volume (divergence theorem; approximate for open meshes), m^3.
    """

    n_vertices: int
    n_faces: int
    welded_vertices: int
    degenerate_faces: int
    boundary_edges: int
    holes: int
    nonmanifold_edges: int
    reoriented: bool
    area: float
    volume: float

    @property
    def closed(self) -> bool:
        """Whether every edge has exactly two triangles."""
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0


def _edge_counts(faces: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """Count faces per undirected edge: edges (E, 2), counts (E,), misoriented flags (E,)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    edges, inv, counts = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    forward = (directed[:, 0] == undirected[:, 0]).astype(np.int64)
    n_fwd = np.bincount(inv.ravel(), weights=forward, minlength=len(edges)).astype(np.int64)
    # a consistently oriented manifold edge is used once in each direction
    bad = (counts == 2) & (n_fwd != 1)
    return edges, counts, bad.astype(np.int64)


def _signed_volume(vertices: FloatArray, faces: IntArray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def check_mesh(
    vertices: FloatArray, faces: IntArray, *, name: str = "mesh"
) -> tuple[FloatArray, IntArray, MeshReport]:
    """Check and repair a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float64
        Vertex positions, m.
    faces : (T, 3) int
        Triangle vertex indices.
    name : str
        Used in messages.

    Returns
    -------
    vertices : (V', 3) float64
    faces : (T', 3) int64
        Welded, without degenerate triangles, consistently oriented outward.
    report : MeshReport

    Raises
    ------
    HeadMeshError
        Empty mesh, bad shapes, indices out of range, non-finite vertices.

    Warns
    -----
    HeadMeshWarning
        Holes, non-manifold edges, faces that had to be reoriented.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise HeadMeshError(
            f"{name}: expected (V, 3) vertices, got shape {v.shape}: the mesh is empty"
        )
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise HeadMeshError(f"{name}: expected (T, 3) triangles, got shape {f.shape}: no triangles")
    if not np.all(np.isfinite(v)):
        raise HeadMeshError(f"{name}: vertex coordinates contain NaN or inf")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise HeadMeshError(f"{name}: triangle indices out of range 0..{len(v) - 1}")
    # weld duplicate vertices (STL stores three per triangle)
    extent = float(np.ptp(v, axis=0).max()) or 1.0
    key = np.round(v / (extent * 1e-9)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    remap = np.empty(len(order), dtype=np.int64)
    remap[order] = np.arange(len(order))
    v_w = v[first[order]]
    f = remap[inv.ravel()][f]
    welded = len(v) - len(v_w)
    # degenerate triangles: repeated vertex or (relative) zero area
    a, b, c = (v_w[f[:, i]] for i in range(3))
    dbl = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = rep | (dbl <= 1e-12 * max(float(np.median(dbl)), 1e-300))
    n_deg = int(degenerate.sum())
    f = f[~degenerate]
    if len(f) == 0:
        raise HeadMeshError(f"{name}: every triangle is degenerate (zero area)")
    if n_deg:
        log.warning("%s: removed %d degenerate triangle(s)", name, n_deg)
    # drop unused vertices
    used = np.zeros(len(v_w), dtype=bool)
    used[f.ravel()] = True
    idx = np.cumsum(used) - 1
    v_w = v_w[used]
    f = idx[f]
    edges, counts, bad = _edge_counts(f)
    reoriented = False
    if bad.any():
        igl = require("igl")
        ff, comp = igl.bfs_orient(f)
        ff, _ = igl.orient_outward(v_w, ff, comp.reshape(-1, 1) if comp.ndim == 1 else comp)
        f = np.asarray(ff, dtype=np.int64)
        reoriented = True
        warnings.warn(
            f"{name}: {int(bad.sum())} edge(s) with inconsistent orientation; faces reoriented "
            "outward",
            HeadMeshWarning,
            stacklevel=3,
        )
        edges, counts, bad = _edge_counts(f)
    vol = _signed_volume(v_w, f)
    if vol < 0:
        f = f[:, [0, 2, 1]]
        vol = -vol
        reoriented = True
        log.info("%s: faces pointed inward; flipped to outward", name)
    n_boundary = int((counts == 1).sum())
    n_nonman = int((counts > 2).sum())
    holes = 0
    if n_boundary:
        igl = require("igl")
        try:
            holes = len(igl.boundary_loop_all(f))
        except Exception:  # non-manifold input: count loops approximately
            holes = -1
        warnings.warn(
            f"{name}: the mesh is open: {n_boundary} boundary edge(s) in "
            f"{holes if holes >= 0 else 'some'} hole(s); the sign of the distance comes from the "
            "winding number, which tolerates holes",
            HeadMeshWarning,
            stacklevel=3,
        )
    if n_nonman:
        warnings.warn(
            f"{name}: {n_nonman} non-manifold edge(s) (more than two triangles)",
            HeadMeshWarning,
            stacklevel=3,
        )
    area = float(
        0.5
        * np.linalg.norm(
            np.cross(v_w[f[:, 1]] - v_w[f[:, 0]], v_w[f[:, 2]] - v_w[f[:, 0]]), axis=1
        ).sum()
    )
    report = MeshReport(
        n_vertices=len(v_w),
        n_faces=len(f),
        welded_vertices=welded,
        degenerate_faces=n_deg,
        boundary_edges=n_boundary,
        holes=holes,
        nonmanifold_edges=n_nonman,
        reoriented=reoriented,
        area=area,
        volume=vol,
    )
    return np.ascontiguousarray(v_w), np.ascontiguousarray(f), report


def read_mesh(path: str | Path, *, units: str = "m") -> tuple[FloatArray, IntArray]:
    """Read a triangle mesh with meshio; vertices in metres.

    Parameters
    ----------
    path : path
        Any format meshio reads (STL, OBJ, PLY, MSH, ...).
    units : {"m", "cm", "mm", "um"}
        Units of the file's coordinates.

    Returns
    -------
    vertices : (V, 3) float64, m
    faces : (T, 3) int64
        Triangles; a tetrahedral mesh gives its boundary triangles.

    Raises
    ------
    HeadMeshError
        Unreadable file, no cells, or faces that are not triangles.
    """
    if units not in UNITS:
        raise ValueError(f"units = {units!r}: must be one of {', '.join(UNITS)}")
    meshio = require("meshio")
    path = Path(path)
    try:
        with np.errstate(over="ignore"):  # meshio's binary-STL size check overflows a uint32
            m = meshio.read(path)
    except Exception as err:
        raise HeadMeshError(f"{path}: cannot read the mesh ({type(err).__name__}: {err})") from err
    pts = np.asarray(m.points, dtype=np.float64)
    if pts.ndim != 2 or len(pts) == 0:
        raise HeadMeshError(f"{path}: the mesh is empty (no points)")
    if pts.shape[1] == 2:
        raise HeadMeshError(f"{path}: 2-D points; a head needs 3-D coordinates")
    pts = pts[:, :3] * UNITS[units]
    types = {c.type: len(c.data) for c in m.cells}
    tris = [c.data for c in m.cells if c.type == "triangle"]
    if tris:
        other2d = {
            t: n
            for t, n in types.items()
            if t in ("quad", "polygon", "triangle6", "quad8", "quad9")
        }
        if other2d:
            raise HeadMeshError(
                f"{path}: non-triangle faces {other2d}; triangulate the surface first"
            )
        faces = np.concatenate(tris).astype(np.int64)
    elif "tetra" in types:
        igl = require("igl")
        tets = np.concatenate([c.data for c in m.cells if c.type == "tetra"]).astype(np.int64)
        faces = np.asarray(igl.boundary_facets(tets), dtype=np.int64)
        if isinstance(faces, tuple):  # pragma: no cover - older libigl returns (F, J, K)
            faces = faces[0]
        faces = faces[:, [0, 2, 1]] if _signed_volume(pts, faces) < 0 else faces
    elif not types:
        raise HeadMeshError(
            f"{path}: the mesh has no cells (a point cloud?); a head needs triangles"
        )
    else:
        raise HeadMeshError(
            f"{path}: no triangles (cells: {types}); a head needs a triangle surface"
        )
    return pts, faces


def ellipsoid_mesh(
    semi_axes: tuple[float, float, float],
    center: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    subdivisions: int = 4,
) -> tuple[FloatArray, IntArray]:
    """Triangulate an ellipsoid: a subdivided icosahedron mapped to the semi-axes.

    Parameters
    ----------
    semi_axes : (3,) float
        a, b, c along x, y, z, m.
    center : (3,) float
        m.
    subdivisions : int
        Loop subdivisions of the icosahedron (4 gives 5,120 triangles).

    Returns
    -------
    vertices : (V, 3) float64
    faces : (T, 3) int64
        Outward oriented.
    """
    t = (1.0 + np.sqrt(5.0)) / 2.0
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        dtype=np.float64,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ],
        dtype=np.int64,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.ravel().reshape(3, -1).T + len(v)  # midpoints of edges (01, 12, 20)
        v = np.vstack([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate(
            [
                np.column_stack([a, m01, m20]),
                np.column_stack([b, m12, m01]),
                np.column_stack([c, m20, m12]),
                np.column_stack([m01, m12, m20]),
            ]
        )
    v = v * np.asarray(semi_axes, dtype=np.float64) + np.asarray(center, dtype=np.float64)
    if _signed_volume(v, f) < 0:
        f = f[:, [0, 2, 1]]
    return v, f


# ----------------------------------------------------------------------------- grid
@numba.njit(cache=True, inline="always")
def clamp_to_cell(x, origin, spacing, dims, c, idx, t, inside):  # type: ignore[no-untyped-def]
    """Clamp point x (3,) to the grid box into c; cell index idx, local coordinate t, per axis.

    inside[a] is False where x lay outside the box along axis a; returns |x - c|^2.
    """
    ext2 = 0.0
    for a in range(3):
        lo = origin[a]
        hi = origin[a] + spacing[a] * (dims[a] - 1)
        if x[a] < lo:
            c[a] = lo
            inside[a] = False
        elif x[a] > hi:
            c[a] = hi
            inside[a] = False
        else:
            c[a] = x[a]
        ext2 += (x[a] - c[a]) ** 2
        s = (c[a] - lo) / spacing[a]
        i = int(np.floor(s))
        if i > dims[a] - 2:
            i = dims[a] - 2
        if i < 0:
            i = 0
        idx[a] = i
        t[a] = s - i
    return ext2


@numba.njit(cache=True, parallel=True)
def _trilinear(points, origin, spacing, values, out_d, out_g):  # type: ignore[no-untyped-def]
    """Trilinear interpolant of `values` and its exact gradient at `points` (inside or outside)."""
    nx, ny, nz = values.shape
    n = points.shape[0]
    for p in numba.prange(n):
        # clamp to the grid box; outside it d = d(c) + |p - c|
        c = np.empty(3)
        idx = np.empty(3, dtype=np.int64)
        t = np.empty(3)
        inside = np.ones(3, dtype=np.bool_)
        ext2 = clamp_to_cell(points[p], origin, spacing, (nx, ny, nz), c, idx, t, inside)
        i, j, k = idx[0], idx[1], idx[2]
        tx, ty, tz = t[0], t[1], t[2]
        c000 = values[i, j, k]
        c100 = values[i + 1, j, k]
        c010 = values[i, j + 1, k]
        c110 = values[i + 1, j + 1, k]
        c001 = values[i, j, k + 1]
        c101 = values[i + 1, j, k + 1]
        c011 = values[i, j + 1, k + 1]
        c111 = values[i + 1, j + 1, k + 1]
        c00 = c000 + tx * (c100 - c000)
        c10 = c010 + tx * (c110 - c010)
        c01 = c001 + tx * (c101 - c001)
        c11 = c011 + tx * (c111 - c011)
        c0 = c00 + ty * (c10 - c00)
        c1 = c01 + ty * (c11 - c01)
        d = c0 + tz * (c1 - c0)
        # derivatives in the local coordinates
        dx0 = (c100 - c000) + ty * ((c110 - c010) - (c100 - c000))
        dx1 = (c101 - c001) + ty * ((c111 - c011) - (c101 - c001))
        gx = (dx0 + tz * (dx1 - dx0)) / spacing[0]
        gy = ((c10 - c00) + tz * ((c11 - c01) - (c10 - c00))) / spacing[1]
        gz = (c1 - c0) / spacing[2]
        if ext2 > 0.0:
            e = np.sqrt(ext2)
            d += e
            gx = (gx if inside[0] else 0.0) + (points[p, 0] - c[0]) / e
            gy = (gy if inside[1] else 0.0) + (points[p, 1] - c[1]) / e
            gz = (gz if inside[2] else 0.0) + (points[p, 2] - c[2]) / e
        out_d[p] = d
        out_g[p, 0] = gx
        out_g[p, 1] = gy
        out_g[p, 2] = gz


@numba.njit(cache=True, inline="always")
def _catmull_rom(t: float, w: FloatArray, dw: FloatArray) -> None:
    """Catmull-Rom weights w (4,) and their derivatives dw (4,) at t in [0, 1]."""
    t2 = t * t
    t3 = t2 * t
    w[0] = 0.5 * (-t3 + 2.0 * t2 - t)
    w[1] = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
    w[2] = 0.5 * (-3.0 * t3 + 4.0 * t2 + t)
    w[3] = 0.5 * (t3 - t2)
    dw[0] = 0.5 * (-3.0 * t2 + 4.0 * t - 1.0)
    dw[1] = 0.5 * (9.0 * t2 - 10.0 * t)
    dw[2] = 0.5 * (-9.0 * t2 + 8.0 * t + 1.0)
    dw[3] = 0.5 * (3.0 * t2 - 2.0 * t)


@numba.njit(cache=True, inline="always")
def _fold_ends(w: FloatArray, i: int, n: int) -> None:
    """Fold the stencil weights w (4,) of cell i (points i-1..i+2) onto the grid at its ends.

    The point beyond an end is the quadratic extrapolation v[-1] = 3 v[0] - 3 v[1] + v[2]
    (and v[n] = 3 v[n-1] - 3 v[n-2] + v[n-3]; `ghost_padded`), not a copy of the end
    value: a copy halves the slope in the outermost cell (measured 0.498 instead of 1 on a
    sphere's grid), and a linear extrapolation flips the sign of the curvature there (which
    the Newton steps of `_beyond_box` need); the quadratic keeps the interpolant exact
    for quadratics up to the box, like Catmull-Rom inside it.
    """
    if i - 1 < 0:
        w[1] += 3.0 * w[0]
        w[2] -= 3.0 * w[0]
        w[3] += w[0]
        w[0] = 0.0
    if i + 2 > n - 1:
        w[2] += 3.0 * w[3]
        w[1] -= 3.0 * w[3]
        w[0] += w[3]
        w[3] = 0.0


def ghost_padded(values: FloatArray) -> FloatArray:
    """(nx+2, ny+2, nz+2): the grid with the ghost layer the tricubic stencil reads (`_fold_ends`)."""
    out = np.asarray(values, dtype=np.float64)
    for a in range(3):
        v = np.moveaxis(out, a, 0)
        first = 3.0 * v[0] - 3.0 * v[1] + v[2]
        last = 3.0 * v[-1] - 3.0 * v[-2] + v[-3]
        out = np.moveaxis(np.concatenate([first[None], v, last[None]]), 0, a)
    return np.ascontiguousarray(out)


@numba.njit(cache=True)
def _tricubic_box(x, origin, spacing, values, idx, t, w, dw, ddw, hess):  # type: ignore[no-untyped-def]
    """Tricubic Catmull-Rom value and gradient at x (3,) inside the grid box; Hessian into hess (6,) if given.

    idx, t: the cell and local coordinates (`clamp_to_cell`); w, dw, ddw (3, 4) work
    arrays; hess (6,) (xx, yy, zz, xy, xz, yz) is filled when it has 6 entries (any
    other length: no Hessian, and ddw is not touched).
    """
    nx, ny, nz = values.shape
    dims = (nx, ny, nz)
    want = hess.shape[0] == 6
    for a in range(3):
        _catmull_rom(t[a], w[a], dw[a])
        _fold_ends(w[a], idx[a], dims[a])
        _fold_ends(dw[a], idx[a], dims[a])
        if want:
            tt = t[a]
            ddw[a, 0] = 0.5 * (-6.0 * tt + 4.0)
            ddw[a, 1] = 0.5 * (18.0 * tt - 10.0)
            ddw[a, 2] = 0.5 * (-18.0 * tt + 8.0)
            ddw[a, 3] = 0.5 * (6.0 * tt - 2.0)
            _fold_ends(ddw[a], idx[a], dims[a])
    d = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    hxx = 0.0
    hyy = 0.0
    hzz = 0.0
    hxy = 0.0
    hxz = 0.0
    hyz = 0.0
    for ii in range(4):
        xi = min(max(idx[0] - 1 + ii, 0), nx - 1)
        for jj in range(4):
            yj = min(max(idx[1] - 1 + jj, 0), ny - 1)
            wxy = w[0, ii] * w[1, jj]
            dxy = dw[0, ii] * w[1, jj]
            xdy = w[0, ii] * dw[1, jj]
            for kk in range(4):
                zk = min(max(idx[2] - 1 + kk, 0), nz - 1)
                v = values[xi, yj, zk]
                d += wxy * w[2, kk] * v
                gx += dxy * w[2, kk] * v
                gy += xdy * w[2, kk] * v
                gz += wxy * dw[2, kk] * v
                if want:
                    hxx += ddw[0, ii] * w[1, jj] * w[2, kk] * v
                    hyy += w[0, ii] * ddw[1, jj] * w[2, kk] * v
                    hzz += wxy * ddw[2, kk] * v
                    hxy += dw[0, ii] * dw[1, jj] * w[2, kk] * v
                    hxz += dxy * dw[2, kk] * v
                    hyz += xdy * dw[2, kk] * v
    if want:
        hess[0] = hxx / spacing[0] ** 2
        hess[1] = hyy / spacing[1] ** 2
        hess[2] = hzz / spacing[2] ** 2
        hess[3] = hxy / (spacing[0] * spacing[1])
        hess[4] = hxz / (spacing[0] * spacing[2])
        hess[5] = hyz / (spacing[1] * spacing[2])
    return d, gx / spacing[0], gy / spacing[1], gz / spacing[2]


#: Newton iterations of the distance beyond the grid box (`_beyond_box`); converged in 3-6
BEYOND_ITERATIONS = 30
#: grid points per face side scanned for the second start of `_beyond_box`
SCAN_POINTS = 8


@numba.njit(cache=True)
def _face_phi(x, y, origin, spacing, values, idx, t, inside, c, w, dw, ddw, hess):  # type: ignore[no-untyped-def]
    """phi(y) = d(y) + |x - y| for y (3,) on the box boundary: (phi, d, gx, gy, gz, L); hess filled."""
    nx, ny, nz = values.shape
    clamp_to_cell(y, origin, spacing, (nx, ny, nz), c, idx, t, inside)
    d, gx, gy, gz = _tricubic_box(c, origin, spacing, values, idx, t, w, dw, ddw, hess)
    e = np.sqrt((x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2 + (x[2] - c[2]) ** 2)
    return d + e, d, gx, gy, gz, e


@numba.njit(cache=True)
def _beyond_box(x, origin, spacing, values, out):  # type: ignore[no-untyped-def]
    """Signed distance and unit gradient at x (3,) outside the grid box, into out (4,).

    Every path from x to the head crosses the box's boundary B, so the distance is
    d(x) = min over y in B of d(y) + |x - y| (the Hopf-Lax formula of the eikonal
    equation |grad d| = 1; exact when the head lies inside the box). The minimum is taken
    on each face that x lies beyond, by Newton's method in the face's two coordinates
    (the tricubic's Hessian plus that of |x - y|), projected onto the face and with
    backtracking, from the nearest box point (where the old continuation d(c) + |x - c|
    stopped: up to 4.5 cm too large 30 cm out, gradients up to 1.36 long). The gradient
    is (x - y*) / |x - y*|: unit length, and the derivative of the minimum (envelope
    theorem); the value is continuous at the box (y* -> x).
    """
    nx, ny, nz = values.shape
    dims = (nx, ny, nz)
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = origin[a]
        hi[a] = origin[a] + spacing[a] * (dims[a] - 1)
    c = np.empty(3)
    idx = np.empty(3, dtype=np.int64)
    t = np.empty(3)
    inside = np.ones(3, dtype=np.bool_)
    w = np.empty((3, 4))
    dw = np.empty((3, 4))
    ddw = np.empty((3, 4))
    hess = np.empty(6)
    y = np.empty(3)
    trial = np.empty(3)
    best = np.inf
    best_y = np.empty(3)
    for a in range(3):
        for side in range(2):
            face = lo[a] if side == 0 else hi[a]
            if (side == 0 and x[a] >= lo[a]) or (side == 1 and x[a] <= hi[a]):
                continue
            b = (a + 1) % 3
            bb = (a + 2) % 3
            # second start: the best of a coarse scan of the face's grid points (a
            # non-convex head, chin and neck, has several local minima on a face)
            ia = 0 if side == 0 else dims[a] - 1
            sb = max(1, dims[b] // SCAN_POINTS)
            sc = max(1, dims[bb] // SCAN_POINTS)
            scan_best = np.inf
            for jb in range(0, dims[b] + sb - 1, sb):
                jb = min(jb, dims[b] - 1)
                for jc in range(0, dims[bb] + sc - 1, sc):
                    jc = min(jc, dims[bb] - 1)
                    node = [0, 0, 0]
                    node[a] = ia
                    node[b] = jb
                    node[bb] = jc
                    yb = origin[b] + spacing[b] * jb
                    yc = origin[bb] + spacing[bb] * jc
                    val = values[node[0], node[1], node[2]] + np.sqrt(
                        (x[a] - face) ** 2 + (x[b] - yb) ** 2 + (x[bb] - yc) ** 2)
                    if val < scan_best:
                        scan_best = val
                        scan_b = yb
                        scan_c = yc
            for start in range(2):
                if start == 0:
                    for m in range(3):
                        y[m] = min(max(x[m], lo[m]), hi[m])
                else:
                    y[b] = scan_b
                    y[bb] = scan_c
                y[a] = face
                phi = _face_newton(x, y, a, b, bb, face, lo, hi, origin, spacing, values, idx, t, inside,
                                   c, w, dw, ddw, hess, trial)
                if phi < best:
                    best = phi
                    for m in range(3):
                        best_y[m] = y[m]
    e = 0.0
    for m in range(3):
        e += (x[m] - best_y[m]) ** 2
    e = np.sqrt(e)
    out[0] = best
    for m in range(3):
        out[1 + m] = (x[m] - best_y[m]) / e
    return out


@numba.njit(cache=True)
def _face_newton(x, y, a, b, bb, face, lo, hi, origin, spacing, values, idx, t, inside,  # type: ignore[no-untyped-def]
                 c, w, dw, ddw, hess, trial):
    """Minimise phi(y) = d(y) + |x - y| over the face y[a] = face from y (3,), updated in place; return phi."""
    hij = ((0, 3, 4), (3, 1, 5), (4, 5, 2))
    phi, _d, gx, gy, gz, e = _face_phi(x, y, origin, spacing, values, idx, t, inside, c, w, dw, ddw, hess)
    for _ in range(BEYOND_ITERATIONS):
        g = (gx, gy, gz)
        if e <= 0.0:
            break
        r_b = (x[b] - y[b]) / e
        r_c = (x[bb] - y[bb]) / e
        f1 = g[b] - r_b
        f2 = g[bb] - r_c
        # active set: a coordinate on the edge of the face whose slope points out
        free1 = not ((y[b] <= lo[b] and f1 > 0.0) or (y[b] >= hi[b] and f1 < 0.0))
        free2 = not ((y[bb] <= lo[bb] and f2 > 0.0) or (y[bb] >= hi[bb] and f2 < 0.0))
        f1 = f1 if free1 else 0.0
        f2 = f2 if free2 else 0.0
        if abs(f1) + abs(f2) < 1e-12:
            break  # stationary on the face
        h11 = hess[hij[b][b]] + (1.0 - r_b * r_b) / e
        h22 = hess[hij[bb][bb]] + (1.0 - r_c * r_c) / e
        h12 = hess[hij[b][bb]] - r_b * r_c / e
        if not free2:
            h12 = 0.0
            h22 = 1.0
        if not free1:
            h12 = 0.0
            h11 = 1.0
        det = h11 * h22 - h12 * h12
        if h11 > 0.0 and det > 1e-6 * h11 * h22:
            s1 = -(h22 * f1 - h12 * f2) / det
            s2 = -(h11 * f2 - h12 * f1) / det
        else:  # not convex here: a gradient step of the size of |x - y|
            s1 = -f1 * e
            s2 = -f2 * e
        step = 1.0
        moved = False
        for _k in range(12):
            trial[a] = face
            trial[b] = min(max(y[b] + step * s1, lo[b]), hi[b])
            trial[bb] = min(max(y[bb] + step * s2, lo[bb]), hi[bb])
            p2, _d2, g2x, g2y, g2z, e2 = _face_phi(x, trial, origin, spacing, values, idx, t,
                                                  inside, c, w, dw, ddw, hess)
            if p2 <= phi:
                moved = abs(trial[b] - y[b]) + abs(trial[bb] - y[bb]) > 1e-14 * (1.0 + e)
                y[b] = trial[b]
                y[bb] = trial[bb]
                phi, gx, gy, gz, e = p2, g2x, g2y, g2z, e2
                break
            step *= 0.5
        if not moved:
            break
    return phi


@numba.njit(cache=True, inline="always")
def tricubic_at(x, origin, spacing, values, c, idx, t, inside, w, dw):  # type: ignore[no-untyped-def]
    """Tricubic Catmull-Rom interpolant (C^1) of `values` and its exact gradient at one point x (3,).

    Returns (d, gx, gy, gz). Beyond the ends of the grid the stencil takes the linear
    extrapolation of the last two points (`_fold_ends`), so the interpolant stays C^1
    with the right slope up to the box; outside the box the distance is continued by the
    Hopf-Lax formula (`_beyond_box`: continuous, unit gradient). c, t (3,) float,
    idx (3,) int, inside (3,) bool, w, dw (3, 4) float are work arrays.
    """
    nx, ny, nz = values.shape
    for a in range(3):
        inside[a] = True
    ext2 = clamp_to_cell(x, origin, spacing, (nx, ny, nz), c, idx, t, inside)
    if ext2 > 0.0:
        out = np.empty(4)
        _beyond_box(x, origin, spacing, values, out)
        return out[0], out[1], out[2], out[3]
    # no Hessian (t, of length 3, stands in for it): no allocation on the solvers' hot path
    return _tricubic_box(c, origin, spacing, values, idx, t, w, dw, w, t)


@numba.njit(cache=True, parallel=True)
def _tricubic(points, origin, spacing, values, out_d, out_g):  # type: ignore[no-untyped-def]
    """Tricubic interpolant of `values` and its exact gradient at `points` (see `tricubic_at`)."""
    n = points.shape[0]
    for p in numba.prange(n):
        c = np.empty(3)
        idx = np.empty(3, dtype=np.int64)
        inside = np.ones(3, dtype=np.bool_)
        t = np.empty(3)
        w = np.empty((3, 4))
        dw = np.empty((3, 4))
        d, gx, gy, gz = tricubic_at(points[p], origin, spacing, values, c, idx, t, inside, w, dw)
        out_d[p] = d
        out_g[p, 0] = gx
        out_g[p, 1] = gy
        out_g[p, 2] = gz


@dataclass(frozen=True)
class DistanceField:
    """A signed distance tabulated on a rectilinear grid, trilinear in between.

    Attributes
    ----------
    origin : (3,) float64
        Position of grid point (0, 0, 0), m.
    spacing : (3,) float64
        Grid step per axis, m.
    values : (nx, ny, nz) float64
        Signed distance at the grid points, m (negative inside).
    seconds : float
        Time it took to compute (0 when read from the cache).
    cache_file : Path or None
        Where it is cached.
    order : {1, 3}
        Interpolation between grid points: 1 = trilinear (C^0, gradient jumps across
        cell faces), 3 = tricubic Catmull-Rom (C^1, the default: a contact barrier
        on a C^0 gradient stalls L-BFGS at the cell faces).
    """

    origin: FloatArray
    spacing: FloatArray
    values: FloatArray
    seconds: float = 0.0
    cache_file: Path | None = None
    order: int = 3

    def with_order(self, order: int) -> DistanceField:
        """Return the same grid with another interpolation order (1 or 3)."""
        if order not in (1, 3):
            raise ValueError(f"order = {order!r}: must be 1 (trilinear) or 3 (tricubic)")
        return DistanceField(
            self.origin, self.spacing, self.values, self.seconds, self.cache_file, order
        )

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid points per axis."""
        s = self.values.shape
        return (int(s[0]), int(s[1]), int(s[2]))

    def __call__(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Distance (n,) and gradient (n, 3) at (n, 3) points, m and dimensionless."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        d = np.empty(len(p))
        g = np.empty((len(p), 3))
        if len(p):
            kernel = _trilinear if self.order == 1 else _tricubic
            kernel(p, self.origin, self.spacing, self.values, d, g)
        return d, g

    def grid_points(self) -> FloatArray:
        """(nx*ny*nz, 3) grid point positions, C order (x slowest)."""
        return grid_points(self.origin, self.spacing, self.shape)


def grid_points(origin: FloatArray, spacing: FloatArray, shape: tuple[int, int, int]) -> FloatArray:
    """(nx*ny*nz, 3) positions of a rectilinear grid, C order (x slowest)."""
    axes = [origin[a] + spacing[a] * np.arange(shape[a]) for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def default_grid(
    vertices: FloatArray, resolution: int, padding: float = DEFAULT_PADDING
) -> tuple[FloatArray, FloatArray, tuple[int, int, int]]:
    """Origin (3,), spacing (3,) and shape of a `resolution`^3 grid around a mesh's bounding box."""
    lo = vertices.min(axis=0)
    hi = vertices.max(axis=0)
    pad = padding * float((hi - lo).max())
    lo = lo - pad
    hi = hi + pad
    n = int(resolution)
    spacing = (hi - lo) / (n - 1)
    return lo, spacing, (n, n, n)


def _sdf_chunk(args: tuple[FloatArray, FloatArray, IntArray]) -> FloatArray:
    """Exact signed distance at points (sign by fast winding number)."""
    p, v, f = args
    igl = require("igl")
    d2, _, _ = igl.point_mesh_squared_distance(p, v, f)
    w = igl.fast_winding_number(v, f, p)
    d = np.sqrt(np.maximum(d2, 0.0))
    return np.asarray(np.where(w > 0.5, -d, d), dtype=np.float64)


def compute_sdf(
    vertices: FloatArray, faces: IntArray, points: FloatArray, *, workers: int | None = None
) -> FloatArray:
    """Exact signed distance (negative inside) at (n, 3) points, m.

    Unsigned distance by libigl's AABB tree, sign by its fast winding number
    (w > 1/2 inside). Large point sets are split over `workers` processes (default:
    the CPU count), since the libigl calls hold the GIL.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    workers = workers if workers is not None else (os.cpu_count() or 1)
    if workers <= 1 or len(p) < 200_000:
        return _sdf_chunk((p, v, f))
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    parts = np.array_split(p, 4 * workers)
    # fork: the children only call libigl and numpy (no numba threads, no locks we hold)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork")) as ex:
                out = list(ex.map(_sdf_chunk, [(q, v, f) for q in parts]))
    except (OSError, RuntimeError) as err:  # pragma: no cover - e.g. no fork on this platform
        log.warning("parallel distance computation failed (%s); computing serially", err)
        return _sdf_chunk((p, v, f))
    return np.concatenate(out)


def default_cache_dir() -> Path:
    """``$HAIRFIELD_CACHE`` or ``~/.cache/hairfield`` (`hairfield.machine.cache_root`)."""
    return cache_root()


def _cache_key(
    vertices: FloatArray,
    faces: IntArray,
    origin: FloatArray,
    spacing: FloatArray,
    shape: tuple[int, int, int],
) -> str:
    h = hashlib.sha256()
    h.update(f"sdf-v{CACHE_VERSION}".encode())
    for a in (vertices, faces, origin, spacing, np.asarray(shape, dtype=np.int64)):
        arr = np.ascontiguousarray(a)
        h.update(str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()[:32]


def build_field(
    vertices: FloatArray,
    faces: IntArray,
    *,
    resolution: int = 128,
    padding: float = DEFAULT_PADDING,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    order: int = 3,
) -> DistanceField:
    """Build (or read from the disk cache) the signed distance field on a `resolution`^3 grid.

    Parameters
    ----------
    vertices : (V, 3) float64
    faces : (T, 3) int64
    resolution : int
        Grid points per axis (>= 4).
    padding : float
        Margin around the bounding box, fraction of its largest extent.
    cache_dir : path, optional
        Cache folder (default `default_cache_dir()`, subfolder ``sdf``).
    use_cache : bool
        Read and write the cache.
    order : {1, 3}
        Trilinear or tricubic (Catmull-Rom) interpolation.

    Returns
    -------
    DistanceField
    """
    if order not in (1, 3):
        raise ValueError(f"order = {order!r}: must be 1 (trilinear) or 3 (tricubic)")
    if resolution < 4:
        raise ValueError(f"resolution = {resolution!r}: need at least 4 grid points per axis")
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    origin, spacing, shape = default_grid(v, resolution, padding)
    key = _cache_key(v, f, origin, spacing, shape)
    folder = (Path(cache_dir) if cache_dir is not None else default_cache_dir()) / "sdf"
    path = folder / f"{key}.npz"
    if use_cache:  # a bad entry (truncated, wrong version, checksum) is discarded and recomputed
        from hairfield.io.cache import discard, read_arrays

        entry = read_arrays(path, version=f"sdf-v{CACHE_VERSION}")
        if entry is not None:
            values = entry.get("values")
            if values is not None and values.shape == shape and values.dtype == np.float64:
                log.info("distance field %s^3 read from the cache %s", resolution, path)
                return DistanceField(origin, spacing, np.ascontiguousarray(values), 0.0, path, order)
            discard(path, f"values of shape {None if values is None else values.shape}, expected {shape}")
    t0 = time.perf_counter()
    values = compute_sdf(v, f, grid_points(origin, spacing, shape)).reshape(shape)
    seconds = time.perf_counter() - t0
    log.info("distance field %d^3 computed in %.1f s", resolution, seconds)
    if use_cache:
        from hairfield.io.cache import write_arrays

        if not write_arrays(path, {"values": values, "origin": origin, "spacing": spacing},
                            version=f"sdf-v{CACHE_VERSION}"):
            path = None  # type: ignore[assignment]
    return DistanceField(origin, spacing, values, seconds, path if use_cache else None, order)


# ----------------------------------------------------------------------------- exact heads
@numba.njit(cache=True, inline="always")
def _ellipsoid_f(x, axes, s):  # type: ignore[no-untyped-def]
    """F(s) = sum_i (a_i x_i / (a_i^2 + s))^2 - 1 and F'(s) for `ellipsoid_point`."""
    f = -1.0
    df = 0.0
    for i in range(3):
        r = axes[i] * x[i] / (axes[i] ** 2 + s)
        f += r * r
        df -= 2.0 * r * r / (axes[i] ** 2 + s)
    return f, df


@numba.njit(cache=True, inline="always")
def ellipsoid_point(x0, axes, center, g):  # type: ignore[no-untyped-def]
    """Exact signed distance (returned), m, of one point x0 (3,) to an ellipsoid, its gradient into g (3,).

    The gradient is the unit normal at the closest point. Compiled callers (the contact
    barrier, `hairfield.loads.barrier.barrier_fiber`) call it per point.

    The closest point of x (relative to the centre, |x_i| by symmetry) is
    y_i = a_i^2 x_i / (a_i^2 + s) with s the largest root of
    F(s) = sum_i (a_i x_i / (a_i^2 + s))^2 - 1 (Lagrange; D. Eberly, "Distance from a
    point to an ellipse, an ellipsoid, or a hyperellipsoid", 2013). F falls strictly on
    s > -a_min^2, so the root lies in [a_min |x_min| - a_min^2, |a x| - a_min^2] (and in
    [|a x| - a_max^2, 0] inside, [0, ...] outside) and is found to round-off by Newton's
    method from its lower end, safeguarded by bisection. When x_min = 0 inside and F stays below zero the
    closest point has y_min = a_min (1 - sum_others (y_i / a_i)^2)^(1/2) at s = -a_min^2.
    """
    m = 0
    for i in range(3):
        if axes[i] < axes[m]:
            m = i
    am = axes[m]
    x = np.empty(3)
    sgn = np.empty(3)
    q = 0.0
    for i in range(3):
        v = x0[i] - center[i]
        sgn[i] = 1.0 if v >= 0.0 else -1.0
        x[i] = abs(v)
        q += (v / axes[i]) ** 2
    y = np.empty(3)
    ax = 0.0
    for i in range(3):
        ax += (axes[i] * x[i]) ** 2
    ax = np.sqrt(ax)
    lo = am * x[m] - am * am
    hi = ax - am * am
    # tighter ends: F(s) >= |a x|^2 / (a_max^2 + s)^2 - 1 >= 0 for s <= |a x| - a_max^2, and
    # F(0) = q - 1 has the sign of the side x lies on
    lo = max(lo, ax - max(axes[0], axes[1], axes[2]) ** 2)
    if q >= 1.0:
        lo = max(lo, 0.0)
    else:
        hi = min(hi, 0.0)
    # x on the plane(s) of the smallest axis, inside: F may stay below 0 (no root)
    degenerate = False
    if q < 1.0:
        f = -1.0
        on_plane = True
        for i in range(3):
            if axes[i] == am:
                on_plane = on_plane and x[i] == 0.0
            else:
                f += (axes[i] * x[i] / (axes[i] ** 2 - am * am)) ** 2
        degenerate = on_plane and f <= 0.0
    if degenerate:
        r = 0.0
        for i in range(3):
            if axes[i] != am:
                y[i] = axes[i] ** 2 * x[i] / (axes[i] ** 2 - am * am)
                r += (y[i] / axes[i]) ** 2
            else:
                y[i] = 0.0
        y[m] = am * np.sqrt(max(1.0 - r, 0.0))
    else:
        # Newton from the left end, safeguarded by bisection: F is convex, so Newton steps
        # from a point with F > 0 stay left of the root (each a new lower end) and converge
        # quadratically; a bisection step per iteration keeps the slow start near the pole
        # s = -a_min^2 in bounds (5-8 iterations against about 60 of plain bisection)
        f_lo, df_lo = _ellipsoid_f(x, axes, lo)
        s = lo
        for _ in range(200):
            if f_lo <= 0.0:
                break
            step = -f_lo / df_lo
            if step <= 4e-16 * (am * am + abs(lo)):
                s = lo + step
                break
            sn = lo + step
            if sn < hi:
                fn, dfn = _ellipsoid_f(x, axes, sn)
                if fn > 0.0:
                    lo, f_lo, df_lo = sn, fn, dfn
                else:
                    hi = sn
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi:
                s = mid
                break
            fm, dfm = _ellipsoid_f(x, axes, mid)
            if fm > 0.0:
                lo, f_lo, df_lo = mid, fm, dfm
            else:
                hi = mid
            s = 0.5 * (lo + hi)
        for i in range(3):
            den = axes[i] ** 2 + s
            y[i] = axes[i] ** 2 * x[i] / den if den > 0.0 else 0.0
    dist = 0.0
    nn = 0.0
    for i in range(3):
        dist += (x[i] - y[i]) ** 2
        nn += (y[i] / axes[i] ** 2) ** 2
    dist = np.sqrt(dist)
    nn = np.sqrt(nn)
    for i in range(3):
        g[i] = sgn[i] * y[i] / axes[i] ** 2 / nn if nn > 0.0 else (1.0 if i == 2 else 0.0)
    return dist if q >= 1.0 else -dist


@numba.njit(cache=True, parallel=True)
def _ellipsoid_distance(points, axes, center, out_d, out_g):  # type: ignore[no-untyped-def]
    """`ellipsoid_point` at points (n, 3) into out_d (n,) and out_g (n, 3)."""
    for p in numba.prange(points.shape[0]):
        out_d[p] = ellipsoid_point(points[p], axes, center, out_g[p])


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid head's exact signed distance (the analytic surface, not its mesh).

    Attributes
    ----------
    semi_axes : (3,) float64
        a, b, c along x, y, z, m.
    center : (3,) float64
        m.
    """

    semi_axes: FloatArray
    center: FloatArray

    def __call__(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Signed distance (n,), m, and its gradient (n, 3) (unit) at (n, 3) points, m."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        d = np.empty(len(p))
        g = np.empty((len(p), 3))
        if len(p):
            _ellipsoid_distance(p, np.asarray(self.semi_axes, dtype=np.float64),
                                np.asarray(self.center, dtype=np.float64), d, g)
        return d, g


class MeshDistance:
    """A mesh head's exact signed distance and its gradient (the triangles themselves, not a grid).

    The unsigned distance and the closest point c by libigl's AABB tree (built once per
    head, on first use), the sign by its fast winding number (inside where it exceeds
    1/2, as `compute_sdf`); the gradient is (x - c)/|x - c| times the sign, of length
    one wherever the closest point is unique (the distance to a closed set is C^1 off
    its medial axis), the closest face's normal on the surface itself. Why not the grid:
    its tricubic interpolant's gradient is 1 + O(h^2) long, and no C^1 interpolant of a
    distance stays at 1 across the kinks of the medial axis (1D: data |x| at the nodes
    gives a Catmull-Rom slope of 4/3); measured on the parametric head, 400,000 points
    uniform over the grid box: longest gradient 1.22 at 64^3 (30.6 % of the points over
    1 + 1e-3) and 1.18 at 128^3 (17.0 %), values off by up to 1.3 and 0.56 mm.
    Cost: about 8-12 us per point on one core (the grid: under 1 us), paid by eq. (8)
    (`hairfield.loads.barrier.ScalpRepulsion`) and the head's summaries; the compiled
    contact barrier, which cannot call libigl, computes the same distance over a narrow
    band of candidate triangles (`hairfield.head.band`: equal to the bit in the layer).
    """

    def __init__(self, vertices: FloatArray, faces: IntArray) -> None:
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self._tree: Any = None

    def __getstate__(self) -> dict[str, Any]:
        # the libigl tree does not pickle (sweeps send heads to other processes): rebuilt there
        return {"vertices": self.vertices, "faces": self.faces}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["vertices"], state["faces"])  # type: ignore[misc]

    def __call__(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Signed distance (n,), m, and its gradient (n, 3) (unit) at (n, 3) points, m."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if not len(p):
            return np.zeros(0), np.zeros((0, 3))
        igl = require("igl")
        if self._tree is None:
            tree = igl.AABB()
            tree.init(self.vertices, self.faces)
            self._tree = tree
        d2, face, closest = self._tree.squared_distance(self.vertices, self.faces, p)
        sign = np.where(igl.fast_winding_number(self.vertices, self.faces, p) > 0.5, -1.0, 1.0)
        d = np.sqrt(np.maximum(d2, 0.0))
        v = self.vertices[self.faces[face]]
        normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        tiny = d <= 1e-12 * (1.0 + np.abs(p).max())
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.where(tiny[:, None], normal, sign[:, None] * (p - closest) / d[:, None])
        return sign * d, np.ascontiguousarray(g)


#: version of the ellipsoid grids' cache entries (bump when `ellipsoid_point` changes)
ELLIPSOID_CACHE_VERSION = 2


def ellipsoid_field(
    exact: Ellipsoid,
    vertices: FloatArray,
    *,
    resolution: int = 128,
    padding: float = DEFAULT_PADDING,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    order: int = 3,
) -> DistanceField:
    """The grid of an ellipsoid's exact signed distance about its mesh `vertices`, cached on disk.

    Tabulated from `Ellipsoid` (a root find per grid point: 128^3 took 2.6 s on a quiet
    2-core machine, about 6 s under load, every run before the cache) and cached like
    `build_field`'s mesh grids, in the same ``sdf`` folder, keyed by the semi-axes, the
    centre and the grid.
    """
    origin, spacing, shape = default_grid(vertices, resolution, padding)
    h = hashlib.sha256()
    h.update(f"ellipsoid-sdf-v{ELLIPSOID_CACHE_VERSION}".encode())
    for a in (exact.semi_axes, exact.center, origin, spacing, np.asarray(shape, dtype=np.int64)):
        arr = np.ascontiguousarray(a)
        h.update(str(arr.dtype).encode() + str(arr.shape).encode() + arr.tobytes())
    version = f"ellipsoid-sdf-v{ELLIPSOID_CACHE_VERSION}"
    folder = (Path(cache_dir) if cache_dir is not None else default_cache_dir()) / "sdf"
    path = folder / f"ellipsoid-{h.hexdigest()[:32]}.npz"
    if use_cache:
        from hairfield.io.cache import discard, read_arrays

        entry = read_arrays(path, version=version)
        if entry is not None:
            values = entry.get("values")
            if values is not None and values.shape == shape and values.dtype == np.float64:
                log.info("ellipsoid distance grid %s read from the cache %s", shape, path)
                return DistanceField(origin, spacing, np.ascontiguousarray(values), 0.0, path, order)
            discard(path, f"values of shape {None if values is None else values.shape}, expected {shape}")
    t0 = time.perf_counter()
    values = np.ascontiguousarray(exact(grid_points(origin, spacing, shape))[0].reshape(shape))
    seconds = time.perf_counter() - t0
    log.info("ellipsoid distance grid %s computed in %.1f s", shape, seconds)
    cached: Path | None = None
    if use_cache:
        from hairfield.io.cache import write_arrays

        if write_arrays(path, {"values": values, "origin": origin, "spacing": spacing}, version=version):
            cached = path
    return DistanceField(origin, spacing, values, seconds, cached, order)


# ----------------------------------------------------------------------------- head
@dataclass(frozen=True)
class HeadModel:
    """A head surface with its signed distance field.

    Attributes
    ----------
    vertices : (V, 3) float64
        m, z up, face towards +y.
    faces : (T, 3) int64
        Outward-oriented triangles.
    report : MeshReport
    field : DistanceField
    name : str
        Where it came from (``"parametric"``, ``"ellipsoid"`` or the file name).
    exact : Ellipsoid or MeshDistance or None
        What `signed_distance` evaluates, exact everywhere: the analytic surface of an
        ellipsoid head, the triangles of a mesh head (the compiled barrier computes the
        same, `hairfield.loads.barrier.barrier_geometry`).
    """

    vertices: FloatArray
    faces: IntArray
    report: MeshReport
    field: DistanceField
    name: str = "head"
    # dataclasses.field spelt out: the attribute `field` above shadows it in this class body
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    exact: Ellipsoid | MeshDistance | None = None

    def signed_distance(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Signed distance to the head surface and its gradient.

        Parameters
        ----------
        points : (n, 3) float64
            m.

        Returns
        -------
        distance : (n,) float64
            m, negative inside the head.
        gradient : (n, 3) float64
            d distance / d x: the unit vector from the closest point (`exact`: an
            ellipsoid's or a mesh's), else the exact gradient of the grid's interpolant
            (about unit).
        """
        if self.exact is not None:
            return self.exact(points)
        return self.field(points)

    @property
    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """(lo, hi) corners of the mesh's bounding box, m."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def face_normals(self) -> FloatArray:
        """(T, 3) outward unit normals."""
        v, f = self.vertices, self.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def vertex_normals(self) -> FloatArray:
        """(V, 3) outward unit normals, area-weighted average of the faces'."""
        v, f = self.vertices, self.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 * area * normal
        out = np.zeros_like(v)
        for i in range(3):
            np.add.at(out, f[:, i], n)
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)

    def write(self, path: str | Path) -> Path:
        """Write the surface for ParaView (format from the suffix: .vtp, .stl, .ply, ...)."""
        path = Path(path)
        if path.suffix == ".vtp":
            from hairfield.io.vtk import write_surface_vtp  # the package's one VTK writer

            write_surface_vtp(path, self.vertices, self.faces)
        else:
            meshio = require("meshio")
            meshio.write(path, meshio.Mesh(self.vertices, [("triangle", self.faces)]))
        return path


def load(
    shape: str = "parametric",
    *,
    semi_axes: tuple[float, float, float] = (0.075, 0.095, 0.115),
    center: tuple[float, float, float] = (0.0, 0.0, 0.0),
    mesh: str | Path | None = None,
    units: str = "m",
    resolution: int = 128,
    padding: float = DEFAULT_PADDING,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    order: int = 3,
) -> HeadModel:
    """Load a head and build (or read from the cache) its signed distance field.

    Parameters
    ----------
    shape : {"parametric", "ellipsoid", "mesh"}
        Ignored when `mesh` is given.
    semi_axes : (3,) float
        Ellipsoid semi-axes along x, y, z, m.
    center : (3,) float
        Translation of the head (every shape), m.
    mesh : path, optional
        A triangle mesh file (meshio formats).
    units : {"m", "cm", "mm", "um"}
        Units of the mesh file.
    resolution : int
        Distance grid points per axis.
    padding : float
        Grid margin, fraction of the head's largest extent.
    cache_dir : path, optional
        Distance field cache folder (default ``$HAIRFIELD_CACHE`` or ~/.cache/hairfield).
    use_cache : bool
        Whether to read and write the cache.
    order : {1, 3}
        Interpolation of the distance grid: 1 trilinear, 3 tricubic Catmull-Rom (C^1).

    Returns
    -------
    HeadModel
    """
    c = np.asarray(center, dtype=np.float64)
    if mesh is not None:
        v, f = read_mesh(mesh, units=units)
        v = v + c
        name = Path(mesh).name
    elif shape == "parametric":
        if not PARAMETRIC_MESH.is_file():  # pragma: no cover - shipped with the package
            raise HeadMeshError(
                f"{PARAMETRIC_MESH}: the parametric head mesh is missing; run meshes/make_head.py"
            )
        v, f = read_mesh(PARAMETRIC_MESH, units="m")
        v = v + c
        name = "parametric"
    elif shape == "ellipsoid":
        if len(semi_axes) != 3 or not all(s > 0 for s in semi_axes):
            raise ValueError(f"semi_axes = {semi_axes!r}: expected three lengths > 0")
        v, f = ellipsoid_mesh(tuple(semi_axes), tuple(c))  # type: ignore[arg-type]
        name = "ellipsoid"
    else:
        raise ValueError(
            f"shape = {shape!r}: must be 'parametric' or 'ellipsoid', or give mesh=path"
        )
    v, f, report = check_mesh(v, f, name=name)
    exact: Ellipsoid | MeshDistance | None = MeshDistance(v, f)
    if mesh is None and shape == "ellipsoid":
        # the grid from the analytic surface, not from its 5,120-triangle mesh (whose
        # distances were 27-87 um too large, gradients 1.9 deg off radial)
        exact = Ellipsoid(np.asarray(semi_axes, dtype=np.float64), c)
        fld = ellipsoid_field(exact, v, resolution=resolution, padding=padding, cache_dir=cache_dir,
                              use_cache=use_cache, order=order)
    else:
        fld = build_field(
            v,
            f,
            resolution=resolution,
            padding=padding,
            cache_dir=cache_dir,
            use_cache=use_cache,
            order=order,
        )
    return HeadModel(
        v,
        f,
        report,
        fld,
        name,
        {"shape": shape if mesh is None else "mesh", "resolution": resolution},
        exact,
    )


def from_scene(head: Any, *, cache_dir: str | Path | None = None) -> HeadModel | None:
    """Load the head of a scene's ``[head]`` section (`hairfield.scene.Head`); None if "none"."""
    if head is None or (head.mesh is None and head.shape == "none"):
        return None
    return load(
        head.shape,
        semi_axes=head.semi_axes,
        center=head.center,
        mesh=head.mesh,
        units=head.units,
        resolution=head.sdf_resolution,
        cache_dir=cache_dir,
    )


__all__ = [
    "DistanceField",
    "Ellipsoid",
    "HeadMeshError",
    "HeadMeshWarning",
    "HeadModel",
    "MeshDistance",
    "MeshReport",
    "build_field",
    "check_mesh",
    "compute_sdf",
    "ellipsoid_field",
    "ellipsoid_mesh",
    "from_scene",
    "ghost_padded",
    "load",
    "read_mesh",
]
