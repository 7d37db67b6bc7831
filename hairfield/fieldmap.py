"""Field maps and probes: the Coulomb potential and field on a grid and at given points.

A field map is a regular grid of ``resolution`` points per axis over the bounding box of
the charges grown by ``padding`` on every side (``[output] grid = {resolution, padding}``;
the paper's Fig. 1 is a 128^3 grid around a strand). The spacing may differ per axis
(a tress is 30 cm long and 2 cm across). Values come from `hairfield.coulomb.evaluate`
at the grid points as targets, so the regularisation of close pairs is the same as at
the tracers; farther than its radius from every charge the map is the bare Coulomb field.

Files:

- ``field.vti``: VTK ImageData (XML, base64-encoded binary data arrays), opened by
  ParaView; point data ``potential`` (V), ``field`` (V/m, 3 components) and
  ``field_magnitude`` (V/m). We write it ourselves (a few lines of XML) rather than
  pull in a VTK dependency; `read_vti` reads it back for the round-trip test.
- ``field_slice.png``: the field magnitude (log scale) and potential contours on the
  mid-plane spanned by the two longest box axes (matplotlib).
"""

from __future__ import annotations

import base64
import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._optional import require

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FieldMap:
    """Potential and field on a regular grid.

    Attributes
    ----------
    origin : (3,) float64
        Position of grid point (0, 0, 0), m.
    spacing : (3,) float64
        Grid spacing per axis, m.
    shape : (3,) int
        Points per axis (nx, ny, nz).
    potential : (nx, ny, nz) float64
        V.
    field : (nx, ny, nz, 3) float64
        V/m.
    method : str
        Coulomb engine that computed it.
    """

    origin: FloatArray
    spacing: FloatArray
    shape: tuple[int, int, int]
    potential: FloatArray
    field: FloatArray
    method: str = ""

    def axes(self) -> list[FloatArray]:
        """Grid coordinates along x, y, z, m."""
        return [self.origin[i] + self.spacing[i] * np.arange(self.shape[i]) for i in range(3)]

    def points(self) -> FloatArray:
        """(nx ny nz, 3) grid points, x index slowest (C order of `potential`)."""
        return grid_points(self.origin, self.spacing, self.shape)


def grid_box(positions: FloatArray, padding: float) -> tuple[FloatArray, FloatArray]:
    """Bounding box of points grown by `padding` on every side: (lower, upper) corners, m."""
    x = np.asarray(positions, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
        raise ValueError(f"positions has shape {x.shape}; expected (n, 3) with n >= 1")
    if padding < 0 or not np.isfinite(padding):
        raise ValueError(f"padding = {padding!r}: must be a length >= 0 in metres")
    lo = x.min(axis=0) - padding
    hi = x.max(axis=0) + padding
    # a degenerate axis (all points in a plane, zero padding) still gets an extent
    flat = hi - lo <= 0
    half = 0.5 * max(float(np.max(hi - lo)), 1e-3)
    lo[flat] -= half
    hi[flat] += half
    return lo, hi


def grid_points(origin: FloatArray, spacing: FloatArray, shape: tuple[int, int, int]) -> FloatArray:
    """(nx ny nz, 3) points of a regular grid in C order (x slowest, z fastest)."""
    ax = [origin[i] + spacing[i] * np.arange(shape[i]) for i in range(3)]
    g = np.meshgrid(*ax, indexing="ij")
    return np.stack([c.ravel() for c in g], axis=1)


def field_map(
    positions: FloatArray,
    charges: FloatArray,
    *,
    resolution: int = 64,
    padding: float = 0.02,
    method: str = "auto",
    tolerance: float = 1e-6,
    **coulomb: Any,
) -> FieldMap:
    """Potential and field of point charges on a grid around them.

    Parameters
    ----------
    positions : (N, 3) float64
        Charge positions, m.
    charges : (N,) float64
        C.
    resolution : int
        Grid points per axis (>= 2).
    padding : float
        Margin around the charges' bounding box, m.
    method, tolerance
        Passed to `hairfield.coulomb.evaluate`.
    **coulomb
        Further keywords of `evaluate` (``regularisation``, ``threads``).

    Returns
    -------
    FieldMap
    """
    from .coulomb import evaluate

    if int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution = {resolution!r}: must be an integer >= 2 (points per axis)")
    lo, hi = grid_box(positions, padding)
    n = int(resolution)
    spacing = (hi - lo) / (n - 1)
    shape = (n, n, n)
    pts = grid_points(lo, spacing, shape)
    info: dict[str, Any] = {}
    pot, e = evaluate(
        positions, charges, pts, method=method, tolerance=tolerance, info=info, **coulomb
    )
    log.info("field map %d^3 by %s in %.2f s", n, info.get("method"), info.get("seconds", 0.0))
    return FieldMap(
        lo,
        spacing,
        shape,
        pot.reshape(shape),
        e.reshape(*shape, 3),
        str(info.get("method", method)),
    )


def probe_values(
    positions: FloatArray,
    charges: FloatArray,
    probes: dict[str, tuple[float, float, float]],
    *,
    method: str = "auto",
    tolerance: float = 1e-6,
    **coulomb: Any,
) -> dict[str, dict[str, Any]]:
    """Potential and field at named points.

    Parameters
    ----------
    positions : (N, 3) float64
        Charge positions, m.
    charges : (N,) float64
        C.
    probes : dict name -> (3,) position
        Probe points, m.
    method, tolerance, **coulomb
        Passed to `hairfield.coulomb.evaluate`.

    Returns
    -------
    dict name -> {"position": [x, y, z] (m), "potential": V,
        "field": [Ex, Ey, Ez] (V/m), "method": str}
    """
    from .coulomb import evaluate

    if not probes:
        return {}
    names = list(probes)
    pts = np.array([probes[k] for k in names], dtype=np.float64).reshape(-1, 3)
    info: dict[str, Any] = {}
    pot, e = evaluate(
        positions, charges, pts, method=method, tolerance=tolerance, info=info, **coulomb
    )
    return {
        k: {
            "position": pts[i].tolist(),
            "potential": float(pot[i]),
            "field": e[i].tolist(),
            "method": info["method"],
        }
        for i, k in enumerate(names)
    }


# ----------------------------------------------------------------------------- VTI
def _b64(a: FloatArray) -> str:
    raw = np.ascontiguousarray(a, dtype="<f8").tobytes()
    return base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")


def write_vti(path: Path, fmap: FieldMap) -> None:
    """Write a field map as VTK ImageData (``.vti``) for ParaView.

    Parameters
    ----------
    path : Path
        File to write.
    fmap : FieldMap
        Point data ``potential``, ``field`` and ``field_magnitude``; VTK orders points
        with x fastest, so the arrays are transposed from our C order (x slowest).
    """
    nx, ny, nz = fmap.shape
    root = ET.Element(
        "VTKFile", type="ImageData", version="1.0", byte_order="LittleEndian", header_type="UInt64"
    )
    extent = f"0 {nx - 1} 0 {ny - 1} 0 {nz - 1}"
    img = ET.SubElement(
        root,
        "ImageData",
        WholeExtent=extent,
        Origin=" ".join(f"{v:.17g}" for v in fmap.origin),
        Spacing=" ".join(f"{v:.17g}" for v in fmap.spacing),
    )
    piece = ET.SubElement(img, "Piece", Extent=extent)
    pd = ET.SubElement(piece, "PointData", Scalars="potential", Vectors="field")
    arrays = {
        "potential": (fmap.potential.transpose(2, 1, 0), 1),
        "field": (fmap.field.transpose(2, 1, 0, 3), 3),
        "field_magnitude": (np.linalg.norm(fmap.field, axis=-1).transpose(2, 1, 0), 1),
    }
    for name, (a, ncomp) in arrays.items():
        da = ET.SubElement(
            pd,
            "DataArray",
            type="Float64",
            Name=name,
            NumberOfComponents=str(ncomp),
            format="binary",
        )
        da.text = _b64(a)
    ET.ElementTree(root).write(path, xml_declaration=True, encoding="utf-8")


def read_vti(path: Path) -> FieldMap:
    """Read a ``.vti`` written by `write_vti` back into a FieldMap."""
    root = ET.parse(path).getroot()
    img = root.find("ImageData")
    piece = root.find("ImageData/Piece")
    if img is None or piece is None or root.get("type") != "ImageData":
        raise ValueError(f"{path}: not a VTK ImageData file")
    ext = [int(v) for v in img.get("WholeExtent", "").split()]
    shape = (ext[1] - ext[0] + 1, ext[3] - ext[2] + 1, ext[5] - ext[4] + 1)
    origin = np.array(img.get("Origin", "0 0 0").split(), dtype=np.float64)
    spacing = np.array(img.get("Spacing", "1 1 1").split(), dtype=np.float64)
    data: dict[str, FloatArray] = {}
    for da in piece.findall("PointData/DataArray"):
        raw = base64.b64decode((da.text or "").strip())
        nbytes = int(np.frombuffer(raw[:8], dtype="<u8")[0])
        flat = np.frombuffer(raw[8 : 8 + nbytes], dtype="<f8")
        ncomp = int(da.get("NumberOfComponents", "1"))
        a = (
            flat.reshape(shape[2], shape[1], shape[0], ncomp)
            if ncomp > 1
            else flat.reshape(shape[2], shape[1], shape[0])
        )
        data[da.get("Name", "")] = a.transpose(2, 1, 0, 3) if ncomp > 1 else a.transpose(2, 1, 0)
    return FieldMap(
        origin,
        spacing,
        shape,
        np.ascontiguousarray(data["potential"]),
        np.ascontiguousarray(data["field"]),
    )


# ----------------------------------------------------------------------------- PNG
def render_slice(
    path: Path, fmap: FieldMap, *, charges_at: FloatArray | None = None, title: str = ""
) -> None:
    """PNG of |E| (log scale) and potential contours on the grid's mid-plane.

    Parameters
    ----------
    path : Path
        PNG file to write.
    fmap : FieldMap
        The map; the plane is spanned by the two longest box axes.
    charges_at : (N, 3) float64, optional
        Charge positions, drawn as dots within half a grid cell of the plane.
    title : str
        Figure title.
    """
    require("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ext = fmap.spacing * (np.array(fmap.shape) - 1)
    normal = int(np.argmin(ext))
    u, v = [i for i in range(3) if i != normal]
    k = fmap.shape[normal] // 2
    mag = np.take(np.linalg.norm(fmap.field, axis=-1), k, axis=normal)
    pot = np.take(fmap.potential, k, axis=normal)
    ax_u, ax_v = fmap.axes()[u], fmap.axes()[v]
    names = "xyz"
    fig, ax = plt.subplots(figsize=(5, 8) if ext[v] > ext[u] else (8, 5), dpi=110)
    im = ax.pcolormesh(
        ax_u * 100, ax_v * 100, np.log10(np.maximum(mag, 1e-30)).T, shading="auto", cmap="magma"
    )
    fig.colorbar(im, ax=ax, label="log10 |E| (V/m)")
    if np.ptp(pot) > 0:
        ax.contour(ax_u * 100, ax_v * 100, pot.T, levels=12, colors="w", linewidths=0.5)
    if charges_at is not None:
        plane = fmap.axes()[normal][k]
        near = np.abs(charges_at[:, normal] - plane) <= 0.5 * fmap.spacing[normal]
        ax.plot(charges_at[near, u] * 100, charges_at[near, v] * 100, ".", color="c", ms=1)
    ax.set_xlabel(f"{names[u]} (cm)")
    ax.set_ylabel(f"{names[v]} (cm)")
    ax.set_aspect("equal")
    ax.set_title(title or f"field map, {names[normal]} = {fmap.axes()[normal][k] * 100:.2f} cm")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------- pipeline stage
@dataclass
class CoulombStage:
    """What the Coulomb stage of a charged run computed (`coulomb_stage`).

    Attributes
    ----------
    positions : (M, 3) float64
        Tracer positions, m.
    charges : (M,) float64
        C.
    potential : (M,) float64
        V, self term excluded.
    field : (M, 3) float64
        V/m at the tracers.
    method : str
        Engine used at the tracers.
    probes : dict
        `probe_values` of the scene's probes.
    fmap : FieldMap or None
        The grid, when ``[output] grid`` asks for one.
    seconds : dict
        Wall time per part, s.
    """

    positions: FloatArray
    charges: FloatArray
    potential: FloatArray
    field: FloatArray
    method: str
    probes: dict[str, dict[str, Any]]
    fmap: FieldMap | None
    seconds: dict[str, float]

    def summary(self) -> dict[str, Any]:
        """Return the figures ``summary.json`` gains for a charged scene."""
        mag = np.linalg.norm(self.field, axis=1)
        return {
            "mean_field_at_tracers": float(mag.mean()),
            "max_field_at_tracers": float(mag.max()),
            "tracers": int(self.charges.shape[0]),
            "total_charge": float(self.charges.sum()),
            "coulomb_method": self.method,
            "probes": self.probes,
        }


def coulomb_stage(scene: Any, system: Any, nodes: FloatArray, *, reuse: dict[str, Any] | None = None) -> CoulombStage:
    """Tracers on the final nodes, the field at the tracers, the probes and the grid.

    Parameters
    ----------
    scene : Scene
        A charged scene (``scene.charged``).
    system : RodSystem
        The fibers.
    nodes : (N, 3) float64
        Node positions, m, back to back.
    reuse : dict, optional
        A Coulomb evaluation already made (`hairfield.charged.ChargedResult.fields`):
        used for the tracers when its positions and charges are exactly those of
        `nodes`, which saves one evaluation (a minute for the half scalp).

    Returns
    -------
    CoulombStage
    """
    import time

    from .coulomb import evaluate
    from .tracers import tracer_map_for_system

    ch = scene.charge
    cl = scene.coulomb
    opts = {"method": cl.method, "tolerance": cl.tolerance, "regularisation": cl.regularisation}
    sec: dict[str, float] = {}
    t = time.perf_counter()
    tm = tracer_map_for_system(
        system, line_density=ch.line_density, tracer_density=ch.tracer_density
    )
    x = tm.positions(nodes)
    info: dict[str, Any] = {}
    if (reuse and reuse.get("positions") is not None and np.array_equal(reuse["positions"], x)
            and np.array_equal(reuse["charges"], tm.charges)):
        pot, e, info["method"] = reuse["potential"], reuse["field"], reuse["method"]
        log.debug("tracer field reused from the equilibrium's last Coulomb evaluation")
    else:
        pot, e = evaluate(x, tm.charges, info=info, **opts)
    sec["tracers"] = time.perf_counter() - t
    t = time.perf_counter()
    probes = probe_values(x, tm.charges, {p.name: p.position for p in scene.probes}, **opts)
    sec["probes"] = time.perf_counter() - t
    fmap = None
    grid = scene.output.grid
    if grid is not None:
        t = time.perf_counter()
        fmap = field_map(x, tm.charges, resolution=grid.resolution, padding=grid.padding, **opts)
        sec["field_map"] = time.perf_counter() - t
    return CoulombStage(x, tm.charges, pot, e, str(info["method"]), probes, fmap, sec)


def write_coulomb_files(out: Path, stage: CoulombStage, *, png: bool = True) -> None:
    """Write ``tracers.npz`` and, with a grid, ``field.vti`` and ``field_slice.png`` into `out`."""
    out = Path(out)
    np.savez_compressed(
        out / "tracers.npz",
        positions=stage.positions,
        charges=stage.charges,
        potential=stage.potential,
        field=stage.field,
    )
    if stage.fmap is not None:
        write_vti(out / "field.vti", stage.fmap)
        if png:
            render_slice(out / "field_slice.png", stage.fmap, charges_at=stage.positions)


__all__ = [
    "CoulombStage",
    "FieldMap",
    "coulomb_stage",
    "field_map",
    "grid_box",
    "grid_points",
    "probe_values",
    "read_vti",
    "render_slice",
    "write_coulomb_files",
    "write_vti",
]
