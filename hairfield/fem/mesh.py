"""The air volume of the FEM solve: a gmsh mesh around the charges (issue 6, Sec. 1).

The domain is a ball of radius ``R`` centred on the charge centroid (measured: the
centre matters more than the radius, because the Robin condition of `hairfield.fem.solve`
is exact for a monopole at the centre), minus the head when the head is a conductor.
Physical groups: volume 1 ``"air"``, surface 2 ``"outer"``, surface 3 ``"head"``.

Mesh size is set by one background field, the minimum of

* ``mesh_size + grading * d_charges``: fine at the charges (distance to a sample of the
  charge positions, gmsh's ``Distance`` field),
* ``probe_mesh_size + grading * d_patch`` for every probe point and field-map patch
  (a grid of sample points over the whole patch, so the whole patch is fine, not only
  its centre),
* ``outer_size`` as a cap.

HXT (``Mesh.Algorithm3D = 10``) builds the tetrahedra. Meshes are cached as ``.msh``
files keyed by a hash of the geometry and size parameters (`MeshSpec.key`); meshing time
is reported separately from the solve (`MeshResult.seconds`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.io.atomic import atomic_write, remove_stale
from hairfield.io.cache import discard, file_digest, read_json, write_json
from hairfield.machine import cache_root
from hairfield.optional import require

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: physical group tags
AIR, OUTER, HEAD = 1, 2, 3
#: default slope of the mesh size away from the fine regions (size grows by this x distance)
DEFAULT_GRADING = 0.3
#: most sample points of the charge cloud handed to gmsh's Distance field
MAX_CHARGE_SAMPLES = 6000


@dataclass(frozen=True)
class Patch:
    """A rectangular field-map patch: ``origin + s * u + t * v`` for s, t in [0, 1].

    Attributes
    ----------
    origin : (3,) float64
        One corner, m.
    u, v : (3,) float64
        Edge vectors, m.
    """

    origin: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]

    def grid(self, n: int) -> FloatArray:
        """(n*n, 3) points on an n x n grid over the patch, corners included."""
        s = np.linspace(0.0, 1.0, n)
        ss, tt = np.meshgrid(s, s, indexing="ij")
        o, u, v = (np.asarray(a, dtype=np.float64) for a in (self.origin, self.u, self.v))
        return o + ss.reshape(-1, 1) * u + tt.reshape(-1, 1) * v

    @staticmethod
    def centred(centre: FloatArray, normal: FloatArray, width: float) -> Patch:
        """A square patch of side `width` centred at `centre`, facing `normal`."""
        c = np.asarray(centre, dtype=np.float64)
        n = np.asarray(normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(n, a)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        o = c - 0.5 * width * (e1 + e2)
        return Patch(tuple(o.tolist()), tuple((width * e1).tolist()), tuple((width * e2).tolist()))


Vec3 = tuple[float, float, float]

#: the parametric head of ``meshes/make_head.py`` (same constants; a test keeps them equal):
#: (centre, semi-axes) of the cranium, face and nose ellipsoids, m
PARAMETRIC_ELLIPSOIDS: tuple[tuple[Vec3, Vec3], ...] = (
    ((0.0, 0.0, 0.0), (0.076, 0.098, 0.095)),
    ((0.0, 0.035, -0.055), (0.060, 0.066, 0.085)),
    ((0.0, 0.097, -0.045), (0.011, 0.020, 0.026)),
)
#: the neck: axis point (x, y), radius, bottom and top z, m
PARAMETRIC_NECK = ((0.0, -0.015), 0.058, -0.25, -0.04)


@dataclass(frozen=True)
class HeadShape:
    """A conductor head as OCC solids fused together: ellipsoids and z-cylinders, m.

    Attributes
    ----------
    ellipsoids : tuple of (centre, semi-axes)
    cylinders : tuple of (base point, axis vector, radius)
    name : str
    """

    ellipsoids: tuple[tuple[Vec3, Vec3], ...]
    cylinders: tuple[tuple[Vec3, Vec3, float], ...] = ()
    name: str = "head"

    @staticmethod
    def ellipsoid(center: Vec3, semi_axes: Vec3) -> HeadShape:
        """An ellipsoid head with `semi_axes` about `center`, m."""
        return HeadShape(((tuple(map(float, center)), tuple(map(float, semi_axes))),), (), "ellipsoid")  # type: ignore[arg-type]

    @staticmethod
    def parametric(center: Vec3 = (0.0, 0.0, 0.0)) -> HeadShape:
        """The parametric adult head of ``meshes/make_head.py``, translated by `center`."""
        c = np.asarray(center, dtype=np.float64)
        ells = tuple((tuple((np.asarray(e) + c).tolist()), ax) for e, ax in PARAMETRIC_ELLIPSOIDS)
        (nx, ny), r, z0, z1 = PARAMETRIC_NECK
        cyl = (
            (float(nx + c[0]), float(ny + c[1]), float(z0 + c[2])),
            (0.0, 0.0, float(z1 - z0)),
            float(r),
        )
        return HeadShape(ells, (cyl,), "parametric")

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box (lo, hi), m."""
        lo, hi = [], []
        for c, ax in self.ellipsoids:
            lo.append(np.subtract(c, ax))
            hi.append(np.add(c, ax))
        for b, a, r in self.cylinders:
            e = np.array([r, r, 0.0])
            ends = np.array([b, np.add(b, a)])
            lo.append(ends.min(axis=0) - e)
            hi.append(ends.max(axis=0) + e)
        return np.min(lo, axis=0), np.max(hi, axis=0)

    def depth(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Depth below the surface (n,) m and the outward unit normal (n, 3) at points (n, 3).

        For points near the surface: the distance to it, positive inside, to second order
        in the depth (exact for a sphere), and the normal of the nearest primitive's
        surface. Each primitive's depth is computed on its own and the largest kept
        (the union's depth away from the seams where primitives meet). Used for the
        boundary value correction of `hairfield.fem.solve` on the flat facets of the mesh.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        best = np.full(len(p), -np.inf)
        normal = np.zeros((len(p), 3))
        for c, ax in self.ellipsoids:
            y = (p - np.asarray(c)) / np.asarray(ax)
            s = np.sqrt((y**2).sum(axis=1))
            grad_f = 2.0 * y / np.asarray(ax)  # f = |y|^2; the level set g = sqrt(f) - 1
            gn = np.linalg.norm(grad_f, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                d = (1.0 - s) * 2.0 * s / gn
                n = grad_f / gn[:, None]
            _keep_deepest(best, normal, np.nan_to_num(d, nan=-np.inf), n)
        for b, a, r in self.cylinders:
            a_ = np.asarray(a, dtype=np.float64)
            length = float(np.linalg.norm(a_))
            e = a_ / length
            rel = p - np.asarray(b)
            t = rel @ e
            radial = rel - t[:, None] * e
            rho = np.linalg.norm(radial, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                n_side = radial / rho[:, None]
            cands = ((r - rho, n_side), (t, np.broadcast_to(-e, p.shape)), (length - t, np.broadcast_to(e, p.shape)))
            d = np.min([c[0] for c in cands], axis=0)  # a point is as deep as its nearest face
            k = np.argmin([c[0] for c in cands], axis=0)
            n = np.choose(k[:, None], [np.nan_to_num(c[1]) for c in cands])
            _keep_deepest(best, normal, d, n)
        return best, normal

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        """Whether points (n, 3) lie inside the solid (exact for these primitives)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inside = np.zeros(len(p), dtype=bool)
        for c, ax in self.ellipsoids:
            inside |= (((p - np.asarray(c)) / np.asarray(ax)) ** 2).sum(axis=1) < 1.0
        for b, a, r in self.cylinders:
            a_ = np.asarray(a)
            t = (p - np.asarray(b)) @ a_ / (a_ @ a_)
            radial = np.linalg.norm(p - np.asarray(b) - t[:, None] * a_, axis=1)
            inside |= (t > 0) & (t < 1) & (radial < r)
        return inside


def _keep_deepest(best: FloatArray, normal: FloatArray, d: FloatArray, n: FloatArray) -> None:
    """Where d > best: best = d and normal = n (in place)."""
    upd = d > best
    best[upd] = d[upd]
    normal[upd] = n[upd]


@dataclass(frozen=True, eq=False)
class HeadSurface:
    """A conductor head given as a closed triangle surface (a head mesh file), m.

    Its triangles become the head boundary of the air mesh as they are (gmsh discrete
    surface; the volume is meshed with gmsh's Delaunay: HXT took 20x longer on discrete
    boundaries here).

    Attributes
    ----------
    vertices : (V, 3) float64
    faces : (T, 3) int64
        Outward-oriented triangles.
    name : str
    """

    vertices: FloatArray
    faces: NDArray[np.int64]
    name: str = "mesh"

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box (lo, hi), m."""
        v = np.asarray(self.vertices, dtype=np.float64)
        return v.min(axis=0), v.max(axis=0)

    def depth(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Zero depth (n,) and zero normals (n, 3): the triangles are the geometry, nothing to correct."""
        n = len(np.asarray(points).reshape(-1, 3))
        return np.zeros(n), np.zeros((n, 3))

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        """Whether points (n, 3) lie inside (signed distance < 0, `hairfield.head.model.compute_sdf`)."""
        from hairfield.head.model import compute_sdf

        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(p):
            return np.zeros(0, dtype=bool)
        return np.asarray(compute_sdf(self.vertices, self.faces, p, workers=1) < 0.0)


@dataclass(frozen=True)
class MeshSpec:
    """Everything that determines the mesh (and its cache key).

    Attributes
    ----------
    center : (3,) float64
        Centre of the outer sphere, m (the charge centroid).
    outer_radius : float
        Radius of the outer sphere, m.
    charge_points : (n, 3) float64
        Sample of the charge positions where the mesh is fine, m.
    mesh_size : float
        Mesh size at the charges, m.
    probe_points : (m, 3) float64
        Probe points and patch sample points where the mesh is ``probe_mesh_size``, m.
    probe_mesh_size : float
        Mesh size at the probes and over the patches, m.
    head : HeadShape or None
        A conductor cut out of the air volume; None for a transparent head or no head.
    head_mesh_size : float
        Mesh size on the head surface, m.
    grading : float
        Growth of the mesh size per metre of distance from the fine regions.
    outer_size : float or None
        Largest mesh size, m (default ``outer_radius / 4``).
    """

    center: tuple[float, float, float]
    outer_radius: float
    charge_points: FloatArray
    mesh_size: float
    probe_points: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    probe_mesh_size: float = 0.005
    head: HeadShape | HeadSurface | None = None
    head_mesh_size: float = 0.01
    grading: float = DEFAULT_GRADING
    outer_size: float | None = None

    def key(self) -> str:
        """Hash of the geometry and size parameters (positions rounded to 1e-5 m)."""
        h = hashlib.sha256()
        meta = {
            "v": 2,
            "center": [round(x, 6) for x in self.center],
            "R": round(self.outer_radius, 6),
            "h": round(self.mesh_size, 7),
            "hp": round(self.probe_mesh_size, 7),
            "hh": round(self.head_mesh_size, 7),
            "g": round(self.grading, 6),
            "hmax": None if self.outer_size is None else round(self.outer_size, 6),
            "head": None
            if self.head is None or isinstance(self.head, HeadSurface)
            else [self.head.ellipsoids, self.head.cylinders],
        }
        h.update(json.dumps(meta, sort_keys=True).encode())
        if isinstance(self.head, HeadSurface):
            h.update(np.round(np.asarray(self.head.vertices) * 1e7).astype(np.int64).tobytes())
            h.update(np.asarray(self.head.faces, dtype=np.int64).tobytes())
        for a in (self.charge_points, self.probe_points):
            h.update(np.round(np.asarray(a, dtype=np.float64) * 1e5).astype(np.int64).tobytes())
        return h.hexdigest()[:20]


@dataclass(frozen=True)
class MeshResult:
    """A meshed air volume.

    Attributes
    ----------
    path : Path
        The ``.msh`` file.
    cells : int
        Number of tetrahedra.
    seconds : float
        Meshing time, s (0 when the mesh came from the cache).
    cached : bool
        Whether the mesh was read from the cache.
    spec : MeshSpec
    """

    path: Path
    cells: int
    seconds: float
    cached: bool
    spec: MeshSpec


def default_cache_dir() -> Path:
    """Folder of cached meshes: ``$HAIRFIELD_CACHE/fem`` or ``~/.cache/hairfield/fem``."""
    return cache_root() / "fem"


def sample_points(points: FloatArray, max_points: int = MAX_CHARGE_SAMPLES) -> FloatArray:
    """A deterministic subsample of at most `max_points` rows of `points` (n, 3)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) <= max_points:
        return p
    idx = np.linspace(0, len(p) - 1, max_points).round().astype(np.int64)
    return p[idx]


def estimate_cells(spec: MeshSpec) -> int:
    """Rough number of tetrahedra of a mesh (about 6 per cube of the local size)."""
    # integrate 6 / h(r)^3 over shells about each fine region, h = h0 + g r
    g = spec.grading

    def shells(h0: float, extent: float) -> float:
        # a fine core of linear size `extent`, then graded outward to R
        core = 6.0 * max(extent, h0) ** 3 / h0**3 if extent > 0 else 0.0
        r = np.linspace(0.0, spec.outer_radius, 400)
        hr = np.minimum(h0 + g * r, spec.outer_size or spec.outer_radius / 4)
        tail = float(np.trapezoid(6.0 * 4 * np.pi * (r + extent / 2) ** 2 / hr**3, r))
        return core + tail

    cp = spec.charge_points
    ext = float(np.cbrt(np.prod(np.ptp(cp, axis=0) + spec.mesh_size))) if len(cp) else 0.0
    n = shells(spec.mesh_size, ext)
    if len(spec.probe_points):
        pp = spec.probe_points
        ext_p = float(np.cbrt(np.prod(np.ptp(pp, axis=0) + spec.probe_mesh_size)))
        n += shells(spec.probe_mesh_size, ext_p) * 0.5
    return int(n)


def build_mesh(
    spec: MeshSpec, *, cache_dir: Path | None = None, use_cache: bool = True, threads: int = 1
) -> MeshResult:
    """Mesh the air volume of `spec` with gmsh (HXT), or reuse the cached mesh.

    Parameters
    ----------
    spec : MeshSpec
    cache_dir : Path, optional
        Folder of cached ``.msh`` files (default `default_cache_dir`).
    use_cache : bool
        Reuse a cached mesh with the same `MeshSpec.key`.
    threads : int
        gmsh threads (0: all cores). Default 1: measured on 2 cores, HXT with 2 threads
        took 2.9-3.1 s for a 25k-cell mesh against 0.75 s with one.

    Returns
    -------
    MeshResult
    """
    _check_spec(spec)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"air-{spec.key()}.msh"
    meta = path.with_suffix(".json")
    if use_cache:
        cached = _read_cached_mesh(path, meta, spec)
        if cached is not None:
            return cached
    gmsh = require("gmsh")
    t0 = time.perf_counter()
    was_init = gmsh.isInitialized()
    if not was_init:
        gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(f"air-{spec.key()}")
        cells = _mesh_model(gmsh, spec, threads)
        gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
        gmsh.option.setNumber("Mesh.SaveAll", 0)
        atomic_write(path, lambda tmp: gmsh.write(str(tmp)))  # gmsh picks the format by the suffix
        gmsh.model.remove()
    finally:
        if not was_init:
            gmsh.finalize()
    seconds = time.perf_counter() - t0
    # the .json is written after the .msh, and holds its checksum: a .msh without a
    # matching .json is never used
    write_json(meta, {"cells": cells, "seconds": seconds, "key": spec.key(), "msh_sha256": file_digest(path),
                      "msh_bytes": path.stat().st_size}, version=MESH_CACHE_VERSION)
    log.info("meshed %d cells in %.2f s -> %s", cells, seconds, path)
    return MeshResult(path, cells, seconds, False, spec)


#: bump when the meshing changes, so old cache entries are not reused
MESH_CACHE_VERSION = "air-mesh-v1"


def _read_cached_mesh(path: Path, meta: Path, spec: MeshSpec) -> MeshResult | None:
    """The cached mesh of `spec`, or None; a bad entry is discarded (with a warning) for remeshing.

    The ``.json`` must read back with its version and checksum, name `spec`'s key, and
    hold the size and SHA-256 of the ``.msh``: a truncated or foreign ``.msh`` is caught
    here, before the equilibrium, not when DOLFINx reads it.
    """
    remove_stale(path.parent)
    if not path.is_file():
        if meta.is_file():
            discard(meta, f"its mesh {path.name} is missing")
        return None
    info = read_json(meta, version=MESH_CACHE_VERSION)
    problem = None
    if info is None:
        problem = f"no valid {meta.name} beside it"
    elif info.get("key") != spec.key() or not isinstance(info.get("cells"), int):
        problem = f"{meta.name} names key {info.get('key')!r}"
    elif path.stat().st_size != info.get("msh_bytes") or file_digest(path) != info.get("msh_sha256"):
        problem = "size or checksum differs from the one recorded when it was written"
    if problem is not None or info is None:
        discard(path, problem or "")
        if meta.is_file():
            discard(meta, "its mesh was discarded")
        return None
    log.info("mesh from cache: %s (%d cells)", path, info["cells"])
    return MeshResult(path, int(info["cells"]), 0.0, True, spec)


def _check_spec(spec: MeshSpec) -> None:
    c = np.asarray(spec.center, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"center = {spec.center!r}: expected 3 finite coordinates (m)")
    for name in ("outer_radius", "mesh_size", "probe_mesh_size", "head_mesh_size", "grading"):
        v = getattr(spec, name)
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} = {v!r}: must be a finite number > 0")
    for name in ("charge_points", "probe_points"):
        a = np.asarray(getattr(spec, name))
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"{name} has shape {a.shape}; expected (n, 3)")
        if len(a):
            r = np.linalg.norm(a - c, axis=1).max()
            if r >= spec.outer_radius:
                raise ValueError(
                    f"outer_radius = {spec.outer_radius:g} m: {name} reach {r:g} m from the centre; "
                    "the outer sphere must enclose every charge and probe"
                )
    if spec.mesh_size >= spec.outer_radius:
        raise ValueError(
            f"mesh_size = {spec.mesh_size:g} m: must be smaller than outer_radius = {spec.outer_radius:g} m"
        )


def _check_head_inside(spec: MeshSpec) -> None:
    assert spec.head is not None
    lo, hi = spec.head.bounds()
    c = np.asarray(spec.center)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    far = float(np.linalg.norm(corners - c, axis=1).max())
    if far >= spec.outer_radius:
        raise ValueError(
            f"outer_radius = {spec.outer_radius:g} m: the head reaches {far:.3g} m from the centre; "
            "the outer sphere must enclose the head"
        )


def _discrete_volume(g: Any, spec: MeshSpec, hmax: float) -> tuple[int, list[int], list[int]]:
    """Air volume between a triangulated outer sphere and a triangle-mesh head (geo kernel)."""
    assert isinstance(spec.head, HeadSurface)
    _check_head_inside(spec)
    model = g.model
    name = model.getCurrent()
    c = spec.center
    # the outer sphere's triangles, from OCC in a scratch model
    model.add("hairfield-outer-sphere")
    model.occ.addSphere(c[0], c[1], c[2], spec.outer_radius)
    model.occ.synchronize()
    g.option.setNumber("Mesh.MeshSizeMin", hmax)
    g.option.setNumber("Mesh.MeshSizeMax", hmax)
    model.mesh.generate(2)
    tags, xyz, _ = model.mesh.getNodes(2, -1, includeBoundary=True)
    _, _, enodes = model.mesh.getElements(2)
    lut = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lut[tags.astype(np.int64)] = np.arange(len(tags))
    sv = xyz.reshape(-1, 3)
    sf = lut[np.concatenate(enodes).astype(np.int64)].reshape(-1, 3)
    model.remove()
    model.setCurrent(name)
    g.option.setNumber("Mesh.MeshSizeMin", 0.0)
    g.option.setNumber("Mesh.MeshSizeMax", 1e22)
    hv = np.asarray(spec.head.vertices, dtype=np.float64)
    hf = np.asarray(spec.head.faces, dtype=np.int64)
    node0, elem0 = 1, 1
    for tag, (v, f) in ((1, (sv, sf)), (2, (hv, hf))):
        model.addDiscreteEntity(2, tag)
        model.mesh.addNodes(2, tag, list(range(node0, node0 + len(v))), v.ravel().tolist())
        model.mesh.addElementsByType(tag, 2, list(range(elem0, elem0 + len(f))), (f + node0).ravel().tolist())
        node0 += len(v)
        elem0 += len(f)
    model.mesh.createTopology()
    loop = model.geo.addSurfaceLoop([1, 2])
    vol = model.geo.addVolume([loop])
    model.geo.synchronize()
    return vol, [1], [2]


def _mesh_model(gmsh: object, spec: MeshSpec, threads: int) -> int:
    g = gmsh  # the gmsh module
    occ = g.model.occ  # type: ignore[attr-defined]
    c = spec.center
    hmax = spec.outer_size if spec.outer_size is not None else spec.outer_radius / 4
    if isinstance(spec.head, HeadSurface):
        return _mesh_discrete(g, spec, threads, hmax)
    ball = occ.addSphere(c[0], c[1], c[2], spec.outer_radius)
    vols = [(3, ball)]
    if spec.head is not None:
        parts = []
        for hc, ax in spec.head.ellipsoids:
            t = occ.addSphere(hc[0], hc[1], hc[2], 1.0)
            occ.dilate([(3, t)], hc[0], hc[1], hc[2], ax[0], ax[1], ax[2])
            parts.append((3, t))
        for b, a, r in spec.head.cylinders:
            parts.append((3, occ.addCylinder(b[0], b[1], b[2], a[0], a[1], a[2], r)))
        if len(parts) > 1:
            parts, _ = occ.fuse(parts[:1], parts[1:])
        _check_head_inside(spec)
        vols, _ = occ.cut([(3, ball)], parts)
        if len(vols) != 1:
            raise ValueError("the head must lie inside the outer sphere")
    occ.synchronize()
    model = g.model  # type: ignore[attr-defined]
    vol = vols[0][1]
    model.addPhysicalGroup(3, [vol], AIR, name="air")
    bnd = model.getBoundary([(3, vol)], oriented=False)
    outer: list[int] = []
    head: list[int] = []
    for dim, tag in bnd:
        com = np.array(occ.getCenterOfMass(dim, tag))
        bb = np.array(model.getBoundingBox(dim, tag))
        span = np.max(bb[3:] - bb[:3])
        (outer if span > 1.5 * spec.outer_radius else head).append(tag)
        del com
    model.addPhysicalGroup(2, outer, OUTER, name="outer")
    if head:
        model.addPhysicalGroup(2, head, HEAD, name="head")
    return _size_and_mesh(g, occ, spec, threads, hmax, head, algorithm3d=10)


def _mesh_discrete(g: Any, spec: MeshSpec, threads: int, hmax: float) -> int:
    vol, outer, head = _discrete_volume(g, spec, hmax)
    model = g.model
    model.addPhysicalGroup(3, [vol], AIR, name="air")
    model.addPhysicalGroup(2, outer, OUTER, name="outer")
    model.addPhysicalGroup(2, head, HEAD, name="head")
    # the head's own triangles set the size at the head; no surface distance field
    return _size_and_mesh(g, model.geo, spec, threads, hmax, [], algorithm3d=1)


def _gmsh_number(x: float) -> str:
    """The literal of x in gmsh's MathEval expressions (round-trip exact).

    Why float() first: numpy 2 writes a scalar as "np.float64(0.05)", which gmsh's parser
    rejects by aborting the whole process (an outer_size from numpy arithmetic did).
    """
    return repr(float(x))


def _size_and_mesh(
    g: Any, kernel: Any, spec: MeshSpec, threads: int, hmax: float, head: list[int], *, algorithm3d: int
) -> int:
    model = g.model
    fields = model.mesh.field
    sizes = []

    def graded(points: FloatArray, h0: float) -> None:
        if not len(points):
            return
        tags = [kernel.addPoint(float(x), float(y), float(z)) for x, y, z in points]
        kernel.synchronize()
        d = fields.add("Distance")
        fields.setNumbers(d, "PointsList", tags)
        m = fields.add("MathEval")
        fields.setString(m, "F", f"{_gmsh_number(h0)}+{_gmsh_number(spec.grading)}*F{d}")
        sizes.append(m)

    graded(sample_points(spec.charge_points), spec.mesh_size)
    graded(np.asarray(spec.probe_points, dtype=np.float64), spec.probe_mesh_size)
    if head:
        # fine on the head surface: distance to the head's boundary surfaces
        d = fields.add("Distance")
        fields.setNumbers(d, "SurfacesList", head)
        fields.setNumber(d, "Sampling", 60)
        m = fields.add("MathEval")
        fields.setString(m, "F", f"{_gmsh_number(spec.head_mesh_size)}+{_gmsh_number(spec.grading)}*F{d}")
        sizes.append(m)
    cap = fields.add("MathEval")
    fields.setString(cap, "F", _gmsh_number(hmax))
    sizes.append(cap)
    mn = fields.add("Min")
    fields.setNumbers(mn, "FieldsList", sizes)
    fields.setAsBackgroundMesh(mn)
    opt = g.option
    opt.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    opt.setNumber("Mesh.MeshSizeFromPoints", 0)
    opt.setNumber("Mesh.MeshSizeFromCurvature", 0)
    opt.setNumber("Mesh.Algorithm", 6)
    opt.setNumber("Mesh.Algorithm3D", algorithm3d)
    opt.setNumber("Mesh.ElementOrder", 1)
    opt.setNumber("General.NumThreads", threads if threads > 0 else (os.cpu_count() or 1))
    model.mesh.generate(3)
    _, tags, _ = model.mesh.getElements(3)
    return int(sum(len(t) for t in tags))
