"""Field maps and probes: the Coulomb potential and field on a grid and at given points.

A field map is a regular grid of ``resolution`` points per axis over the bounding box of
the charges grown by ``padding`` on every side (``[output] grid = {resolution, padding}``;
the paper's Fig. 1 is a 128^3 grid around a strand). The spacing may differ per axis
(a tress is 30 cm long and 2 cm across). Values come from `hairfield.coulomb.evaluate`
at the grid points as targets, so the regularisation of close pairs is the same as at
the tracers; farther than its radius from every charge the map is the bare Coulomb field.

Files:

- ``field.vti``: VTK ImageData (binary), written by the package's one VTK writer
  (`hairfield.io.vtk`), opened by ParaView and pyvista; point data ``potential`` (V),
  ``field`` (V/m, 3 components) and ``field_magnitude`` (V/m); `read_vti` reads it back.
- ``field_slice.png``: the field magnitude (log scale) and potential contours on the
  mid-plane spanned by the two longest box axes (matplotlib).
"""

from __future__ import annotations

import logging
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
def write_vti(path: Path, fmap: FieldMap) -> None:
    """Write a field map as VTK ImageData (``.vti``, binary) for ParaView (`hairfield.io.vtk.write_vti`).

    Parameters
    ----------
    path : Path
        File to write.
    fmap : FieldMap
        Point data ``potential`` (V), ``field`` (V/m, 3 components) and ``field_magnitude`` (V/m).
    """
    from hairfield.io.vtk import write_vti as _write

    _write(path, origin=fmap.origin, spacing=fmap.spacing, shape=fmap.shape, scalars="potential", vectors="field",
           point_data={"potential": fmap.potential, "field": fmap.field,
                       "field_magnitude": np.linalg.norm(fmap.field, axis=-1)})


def read_vti(path: Path) -> FieldMap:
    """Read a ``.vti`` written by `write_vti` back into a FieldMap."""
    from hairfield.io.vtk import read_vti as _read

    d = _read(path)
    pd = d["point_data"]
    if "potential" not in pd or "field" not in pd:
        raise ValueError(f"{path}: no potential and field arrays")
    return FieldMap(d["origin"], d["spacing"], tuple(d["shape"]),
                    np.ascontiguousarray(pd["potential"], dtype=np.float64),
                    np.ascontiguousarray(pd["field"], dtype=np.float64))


__all__ = [
    "FieldMap",
    "field_map",
    "grid_box",
    "grid_points",
    "probe_values",
    "read_vti",
    "write_vti",
]
