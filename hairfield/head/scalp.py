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

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.head.model import HeadModel

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: candidates per root before sample elimination
OVERSAMPLING = 5
REGIONS = ("full", "half")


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


__all__ = [
    "ScalpRoots",
    "blue_noise",
    "comb",
    "region_mask",
    "sample_surface",
    "scalp_roots",
]
