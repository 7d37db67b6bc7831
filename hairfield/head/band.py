"""A mesh head's exact signed distance in compiled code, over a narrow band of the distance grid.

The contact barrier runs inside the compiled per-fiber solver (`hairfield.rod.statics.
lbfgs_fibers`, numba nopython, without the GIL), which cannot call libigl (`MeshDistance`,
a Python extension). The tricubic grid it read until now has gradients up to 1.18-1.21
long at 128^3 on the parametric head and values off by up to 0.7 mm inside a 2-5 mm
contact layer (issue 21). So the barrier computes the distance to the triangles itself:

- per cell of the head's distance grid, the triangles that can be closest for a point of
  the cell whose distance is at most `reach` (`band_lists`): a point x of a cell with
  centre c and half-diagonal r, |d(x)| <= D, has its closest triangle T within D of x,
  so dist(c, T) <= r + D; the list holds every triangle that close to c. The minimum over
  the list is then the exact distance whenever it is <= D, and proves |d(x)| > D
  otherwise;
- the point-triangle distance by Ericson's region test ("Real-Time Collision Detection",
  2005, sec. 5.1.5), which also says whether the closest point lies on a vertex, an edge
  or inside the face;
- the sign from that feature's angle-weighted pseudo-normal (J. A. Baerentzen, H. Aanaes,
  "Signed distance computation using the angle weighted pseudonormal", IEEE TVCG 11, 2005):
  (x - c) . n >= 0 outside, exact on a closed manifold mesh (open meshes keep the grid:
  `hairfield.loads.barrier`);
- the gradient (x - c) / |x - c| times the sign: unit length, the derivative of the
  distance off its medial axis.

Cells with no candidate lie farther than D from the surface everywhere; their sign is that
of the grid value at their corner (exact at the grid points: libigl's winding number). A
point of a listed cell farther than D takes the sign of the grid's interpolant there (its
error, 0.7 mm at 128^3, is below the margin D - delta). The lists are cached on disk beside
the distance grid, keyed by the mesh, the grid and D.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: version of the band's cache entries (bump when `band_lists` changes)
BAND_CACHE_VERSION = 1
#: cell codes of `MeshBand.cells` for cells without candidates: farther than D outside (the
#: barrier cannot act) / inside (the barrier reads the grid's interpolant there)
FAR_OUTSIDE, FAR_INSIDE = -1, -2
#: closest-feature codes of `closest_on_triangle`: 0-2 vertex j, 3-5 edge j (vertex j to j+1), 6 face
FACE = 6


@dataclass(frozen=True)
class MeshBand:
    """The narrow band of a closed mesh head, as the arrays the compiled distance reads.

    Attributes
    ----------
    reach : float
        D, m: the distance is exact wherever |d| <= D (`band_distance`).
    triangles : (T, 3, 3) float64
        Corner positions per triangle, m.
    face_normals : (T, 3) float64
        Unit outward normals.
    edge_normals : (T, 3, 3) float64
        Pseudo-normal of edge j (corner j to j + 1): the sum of its two faces' normals, unit.
    vertex_normals : (T, 3, 3) float64
        Angle-weighted pseudo-normal of corner j's vertex, unit.
    cells : (nx - 1, ny - 1, nz - 1) int32
        Per grid cell: the first entry of its candidate list in `start`, or `FAR_OUTSIDE`
        / `FAR_INSIDE` where none lies within r + D of its centre.
    start : (S + 1,) int64
        List s holds candidates[start[s]:start[s + 1]].
    candidates : (M,) int32
        Triangle indices, per list nearest to the cell's centre first.
    centre_distance : (M,) float64
        Each candidate's distance to its cell's centre, m (the lists' early stop).
    seconds : float
        Time it took to build (0 when read from the cache).
    """

    reach: float
    triangles: FloatArray
    face_normals: FloatArray
    edge_normals: FloatArray
    vertex_normals: FloatArray
    cells: NDArray[np.int32]
    start: IntArray
    candidates: NDArray[np.int32]
    centre_distance: FloatArray
    seconds: float = 0.0


def pseudo_normals(vertices: FloatArray, faces: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Face, edge and vertex pseudo-normals of a closed, outward-oriented mesh (Baerentzen & Aanaes 2005).

    Parameters
    ----------
    vertices : (V, 3) float64
    faces : (T, 3) int64

    Returns
    -------
    face : (T, 3) float64
        Unit normals.
    edge : (T, 3, 3) float64
        Per triangle and edge j (corner j to j + 1): n_f1 + n_f2 of the edge's two faces, unit.
    vertex : (T, 3, 3) float64
        Per triangle and corner j: sum over the faces at the vertex of (angle there) n_f, unit.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # edges: the same undirected edge's faces summed
    directed = np.stack([f, np.roll(f, -1, axis=1)], axis=-1).reshape(-1, 2)  # (3T, 2), edge j of face t at 3t + j
    _, inv = np.unique(np.sort(directed, axis=1), axis=0, return_inverse=True)
    inv = inv.ravel()
    per_edge = np.zeros((inv.max() + 1, 3))
    np.add.at(per_edge, inv, np.repeat(n, 3, axis=0))
    edge = per_edge[inv].reshape(-1, 3, 3)
    # vertices: angle-weighted
    corners = np.stack([a, b, c], axis=1)  # (T, 3, 3)
    e1 = np.roll(corners, -1, axis=1) - corners
    e2 = np.roll(corners, 1, axis=1) - corners
    cosang = np.einsum("tjk,tjk->tj", e1, e2) / (np.linalg.norm(e1, axis=2) * np.linalg.norm(e2, axis=2))
    angle = np.arccos(np.clip(cosang, -1.0, 1.0))  # (T, 3)
    per_vertex = np.zeros((len(v), 3))
    for j in range(3):
        np.add.at(per_vertex, f[:, j], angle[:, j, None] * n)
    vertex = per_vertex[f]
    for arr in (edge, vertex):
        arr /= np.maximum(np.linalg.norm(arr, axis=2, keepdims=True), 1e-300)
    return np.ascontiguousarray(n), np.ascontiguousarray(edge), np.ascontiguousarray(vertex)


@numba.njit(cache=True, inline="always")
def closest_on_triangle(p, tris, t):  # type: ignore[no-untyped-def]
    """Closest point of triangle tris[t] (tris (T, 3, 3)) to p (3,): (feature code, x, y, z) of the point, m.

    Ericson, "Real-Time Collision Detection" (2005), sec. 5.1.5, ClosestPtPointTriangle:
    Voronoi regions of the vertices, then of the edges, else the face. Codes: j = vertex
    j, 3 + j = edge from corner j to j + 1, `FACE` = inside the face.
    """
    a0, a1, a2 = tris[t, 0, 0], tris[t, 0, 1], tris[t, 0, 2]
    ab0, ab1, ab2 = tris[t, 1, 0] - a0, tris[t, 1, 1] - a1, tris[t, 1, 2] - a2
    ac0, ac1, ac2 = tris[t, 2, 0] - a0, tris[t, 2, 1] - a1, tris[t, 2, 2] - a2
    ap0, ap1, ap2 = p[0] - a0, p[1] - a1, p[2] - a2
    d1 = ab0 * ap0 + ab1 * ap1 + ab2 * ap2
    d2 = ac0 * ap0 + ac1 * ap1 + ac2 * ap2
    if d1 <= 0.0 and d2 <= 0.0:
        return 0, a0, a1, a2
    bp0, bp1, bp2 = p[0] - tris[t, 1, 0], p[1] - tris[t, 1, 1], p[2] - tris[t, 1, 2]
    d3 = ab0 * bp0 + ab1 * bp1 + ab2 * bp2
    d4 = ac0 * bp0 + ac1 * bp1 + ac2 * bp2
    if d3 >= 0.0 and d4 <= d3:
        return 1, tris[t, 1, 0], tris[t, 1, 1], tris[t, 1, 2]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return 3, a0 + v * ab0, a1 + v * ab1, a2 + v * ab2
    cp0, cp1, cp2 = p[0] - tris[t, 2, 0], p[1] - tris[t, 2, 1], p[2] - tris[t, 2, 2]
    d5 = ab0 * cp0 + ab1 * cp1 + ab2 * cp2
    d6 = ac0 * cp0 + ac1 * cp1 + ac2 * cp2
    if d6 >= 0.0 and d5 <= d6:
        return 2, tris[t, 2, 0], tris[t, 2, 1], tris[t, 2, 2]
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return 5, a0 + w * ac0, a1 + w * ac1, a2 + w * ac2
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (4, tris[t, 1, 0] + w * (tris[t, 2, 0] - tris[t, 1, 0]),
                tris[t, 1, 1] + w * (tris[t, 2, 1] - tris[t, 1, 1]),
                tris[t, 1, 2] + w * (tris[t, 2, 2] - tris[t, 1, 2]))
    den = 1.0 / (va + vb + vc)
    v = vb * den
    w = vc * den
    return FACE, a0 + ab0 * v + ac0 * w, a1 + ab1 * v + ac1 * w, a2 + ab2 * v + ac2 * w


@numba.njit(cache=True)
def _cell_candidates(triangles, origin, spacing, ncell, radius, counts, fill, start, out, out_dist):  # type: ignore[no-untyped-def]
    """Count (fill False) or list (fill True) the triangles within `radius` of each cell centre.

    counts (ncx * ncy * ncz,) int64 is incremented per hit when counting; when listing,
    it is the running write position per cell, from `start`, and `out` receives the
    indices, `out_dist` their distances to the cell's centre.
    """
    ncy, ncz = ncell[1], ncell[2]
    c = np.empty(3)
    r2 = radius * radius
    for t in range(triangles.shape[0]):
        lo = np.empty(3, dtype=np.int64)
        hi = np.empty(3, dtype=np.int64)
        for a in range(3):
            tmin = min(triangles[t, 0, a], triangles[t, 1, a], triangles[t, 2, a]) - radius
            tmax = max(triangles[t, 0, a], triangles[t, 1, a], triangles[t, 2, a]) + radius
            # cell i spans [o + i h, o + (i + 1) h], centre o + (i + 1/2) h
            lo[a] = max(0, int(np.ceil((tmin - origin[a]) / spacing[a] - 0.5)))
            hi[a] = min(ncell[a] - 1, int(np.floor((tmax - origin[a]) / spacing[a] - 0.5)))
        for i in range(lo[0], hi[0] + 1):
            c[0] = origin[0] + (i + 0.5) * spacing[0]
            for j in range(lo[1], hi[1] + 1):
                c[1] = origin[1] + (j + 0.5) * spacing[1]
                for k in range(lo[2], hi[2] + 1):
                    c[2] = origin[2] + (k + 0.5) * spacing[2]
                    _, q0, q1, q2 = closest_on_triangle(c, triangles, t)
                    e2 = (c[0] - q0) ** 2 + (c[1] - q1) ** 2 + (c[2] - q2) ** 2
                    if e2 <= r2:
                        cell = (i * ncy + j) * ncz + k
                        if fill:
                            out[start[cell] + counts[cell]] = t
                            out_dist[start[cell] + counts[cell]] = np.sqrt(e2)
                        counts[cell] += 1


def band_lists(
    vertices: FloatArray,
    faces: IntArray,
    origin: FloatArray,
    spacing: FloatArray,
    values: FloatArray,
    reach: float,
) -> tuple[NDArray[np.int32], IntArray, NDArray[np.int32], FloatArray]:
    """Per cell of the grid (origin (3,), spacing (3,), values (nx, ny, nz)) the candidate triangles.

    Every triangle within r + D of the cell's centre (r the cell's half-diagonal, D =
    `reach`, m). Returns the `MeshBand` arrays cells (nx-1, ny-1, nz-1) int32, start
    (S + 1,) int64, candidates (M,) int32 and centre_distance (M,) float64; cells without candidates take the sign of
    the grid value at their lowest corner (`FAR_OUTSIDE`, `FAR_INSIDE`).
    """
    tri = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64)[np.asarray(faces)])
    ncell = np.asarray(values.shape, dtype=np.int64) - 1
    radius = 0.5 * float(np.linalg.norm(spacing)) + float(reach)
    counts = np.zeros(int(np.prod(ncell)), dtype=np.int64)
    dummy = np.zeros(1, dtype=np.int64)
    _cell_candidates(tri, origin, spacing, ncell, radius, counts, False, dummy, np.zeros(1, dtype=np.int32),
                     np.zeros(1))
    listed = np.flatnonzero(counts)
    per_cell_start = np.zeros(len(counts), dtype=np.int64)
    per_cell_start[listed] = np.concatenate([[0], np.cumsum(counts[listed])[:-1]])
    cand = np.empty(int(counts.sum()), dtype=np.int32)
    dist = np.empty(len(cand))
    write = np.zeros_like(counts)
    _cell_candidates(tri, origin, spacing, ncell, radius, write, True, per_cell_start, cand, dist)
    # nearest to the centre first, so that `band_distance` can stop early
    slot = np.repeat(np.arange(len(listed)), counts[listed])
    order = np.lexsort((cand, dist, slot))
    cand, dist = cand[order], dist[order]
    corner = np.asarray(values)[:-1, :-1, :-1].ravel()
    cells = np.where(corner > 0.0, FAR_OUTSIDE, FAR_INSIDE).astype(np.int32)
    cells[listed] = np.arange(len(listed), dtype=np.int32)
    start = np.append(per_cell_start[listed], len(cand)).astype(np.int64)
    return cells.reshape(tuple(ncell)), start, cand, dist


def mesh_band(
    vertices: FloatArray,
    faces: IntArray,
    origin: FloatArray,
    spacing: FloatArray,
    values: FloatArray,
    reach: float,
    *,
    cache_folder: str | Path | None = None,
) -> MeshBand:
    """The `MeshBand` of a closed, outward-oriented mesh on a distance grid, read from or written to the cache.

    Parameters
    ----------
    vertices : (V, 3) float64
        m.
    faces : (T, 3) int64
    origin, spacing : (3,) float64
        The distance grid's corner and steps, m.
    values : (nx, ny, nz) float64
        Its signed distances, m (the sign of far cells).
    reach : float
        D, m.
    cache_folder : path, optional
        Where to keep the lists (the distance grid's folder); None: not cached.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    fn, en, vn = pseudo_normals(v, f)
    tri = np.ascontiguousarray(v[f])
    version = f"band-v{BAND_CACHE_VERSION}"
    path = None
    if cache_folder is not None:
        h = hashlib.sha256(version.encode())
        for arr in (v, f, origin, spacing, np.asarray(values.shape, dtype=np.int64), np.array([reach])):
            arr = np.ascontiguousarray(arr)
            h.update(str(arr.dtype).encode() + str(arr.shape).encode() + arr.tobytes())
        h.update(np.sign(np.ascontiguousarray(values)).tobytes())  # the far cells' signs
        path = Path(cache_folder) / f"band-{h.hexdigest()[:32]}.npz"
        from hairfield.io.cache import discard, read_arrays

        entry = read_arrays(path, version=version)
        if entry is not None:
            try:
                cells, start, cand, cdist = (entry["cells"], entry["start"], entry["candidates"],
                                             entry["centre_distance"])
                if cells.shape != tuple(np.asarray(values.shape) - 1) or cells.dtype != np.int32:
                    raise KeyError("cells")
                log.info("mesh band (%d cells, %d candidates) read from the cache %s", len(start) - 1,
                         len(cand), path)
                return MeshBand(float(reach), tri, fn, en, vn, cells, start, cand, cdist, 0.0)
            except KeyError as err:
                discard(path, f"missing or malformed array {err}")
    t0 = time.perf_counter()
    cells, start, cand, cdist = band_lists(v, f, origin, spacing, values, reach)
    seconds = time.perf_counter() - t0
    log.info("mesh band: %d cells, %d candidates (%.1f per cell, at most %d) within %.1f mm, built in %.2f s",
             len(start) - 1, len(cand), len(cand) / max(len(start) - 1, 1), int(np.diff(start).max(initial=0)),
             1e3 * reach, seconds)
    if path is not None:
        from hairfield.io.cache import write_arrays

        write_arrays(path, {"cells": cells, "start": start, "candidates": cand, "centre_distance": cdist},
                     version=version)
    return MeshBand(float(reach), tri, fn, en, vn, cells, start, cand, cdist, seconds)


@numba.njit(cache=True, inline="always")
def band_distance(x, slot, centre_gap, reach, triangles, face_normals, edge_normals, vertex_normals, start,  # type: ignore[no-untyped-def]
                  candidates, centre_distance, g):
    """Exact signed distance of x (3,) to the mesh over cell list `slot` (>= 0); gradient into g (3,).

    centre_gap = |x - c|, m, c the centre of x's cell: a candidate at distance e from c is
    at least e - |x - c| from x, so the list (nearest to c first) is cut there. Returns
    (d, exact): exact False when the list's minimum exceeds `reach` (then |d| > reach and
    g is not set: the caller takes the sign elsewhere, module docstring). The sign is that
    of (x - c*) . n, c* the closest point and n the pseudo-normal of its feature; g =
    sign (x - c*) / |x - c*| (the face normal on the surface itself).
    """
    best = reach * reach  # farther candidates cannot make the distance exact
    best_t = -1
    best_f = 0
    c0 = c1 = c2 = 0.0
    for s in range(start[slot], start[slot + 1]):
        lower = centre_distance[s] - centre_gap
        if lower > 0.0 and lower * lower >= best:
            break
        t = candidates[s]
        feat, q0, q1, q2 = closest_on_triangle(x, triangles, t)
        d2 = (x[0] - q0) ** 2 + (x[1] - q1) ** 2 + (x[2] - q2) ** 2
        if d2 < best:
            best = d2
            best_t = t
            best_f = feat
            c0, c1, c2 = q0, q1, q2
    if best_t < 0:
        return np.inf, False
    r0, r1, r2 = x[0] - c0, x[1] - c1, x[2] - c2
    if best_f == FACE:
        n0, n1, n2 = face_normals[best_t, 0], face_normals[best_t, 1], face_normals[best_t, 2]
    elif best_f >= 3:
        e = best_f - 3
        n0, n1, n2 = edge_normals[best_t, e, 0], edge_normals[best_t, e, 1], edge_normals[best_t, e, 2]
    else:
        n0, n1, n2 = (vertex_normals[best_t, best_f, 0], vertex_normals[best_t, best_f, 1],
                      vertex_normals[best_t, best_f, 2])
    sign = 1.0 if r0 * n0 + r1 * n1 + r2 * n2 >= 0.0 else -1.0
    d = np.sqrt(best)
    if d > 1e-12 * (1.0 + abs(x[0]) + abs(x[1]) + abs(x[2])):
        g[0], g[1], g[2] = sign * r0 / d, sign * r1 / d, sign * r2 / d
    else:  # on the surface: the face's normal
        g[0], g[1], g[2] = face_normals[best_t, 0], face_normals[best_t, 1], face_normals[best_t, 2]
    return sign * d, True


__all__ = ["FAR_INSIDE", "FAR_OUTSIDE", "MeshBand", "band_distance", "band_lists", "closest_on_triangle",
           "mesh_band", "pseudo_normals"]
