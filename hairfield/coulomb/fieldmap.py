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
    from hairfield.coulomb.engine import evaluate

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
    from hairfield.coulomb.engine import evaluate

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


__all__ = [
    "FieldMap",
    "field_map",
    "grid_box",
    "grid_points",
    "probe_values",
    "read_vti",
    "write_vti",
]
