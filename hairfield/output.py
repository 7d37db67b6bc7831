"""Output files: ``summary.json``, ``fibers.npz`` and ``fibers.vtp`` (ParaView).

Files are written into a temporary folder next to the output folder and moved into
place only when every file is complete, so a failed run leaves nothing half-written.

We write VTP (VTK XML PolyData) ourselves: meshio stores polylines as separate
two-node line cells, whereas one POLYLINE cell per fiber keeps a fiber one object in
ParaView (colour by ``fiber``, ``arc_length``, field magnitudes). The format is plain
XML with ASCII data arrays, and `read_vtp` reads it back for the round-trip test.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@contextmanager
def staged_directory(out: Path) -> Iterator[Path]:
    """Yield a temporary folder; on success move its files into `out`, else delete it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    out.mkdir(parents=True, exist_ok=True)
    for item in sorted(tmp.rglob("*")):
        rel = item.relative_to(tmp)
        target = out / rel
        if item.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(item, target)
    shutil.rmtree(tmp, ignore_errors=True)


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def write_summary(path: Path, summary: Mapping[str, Any]) -> None:
    """Write ``summary.json`` (NaN/inf become null)."""
    Path(path).write_text(json.dumps(_jsonable(summary), indent=2, allow_nan=False) + "\n", encoding="utf-8")


def write_fibers_npz(path: Path, nodes: FloatArray, **extra: Any) -> None:
    """Write ``fibers.npz`` with ``nodes`` (F, n+1, 3) in metres, node 0 at the root."""
    nodes = np.asarray(nodes, dtype=np.float64)
    if nodes.ndim != 3 or nodes.shape[2] != 3:
        raise ValueError(f"nodes has shape {nodes.shape}; expected (F, n+1, 3)")
    np.savez_compressed(path, nodes=nodes, **extra)


def write_vtp(path: Path, fibers: list[FloatArray], point_data: Mapping[str, list[FloatArray]] | None = None) -> None:
    """Write fibers as VTK PolyData, one POLYLINE per fiber.

    Parameters
    ----------
    path : Path
        ``.vtp`` file to write.
    fibers : list of (n_i, 3) float64
        Node positions of every fiber, m.
    point_data : mapping name -> list of (n_i,) or (n_i, 3) arrays, optional
        Per-node fields, one array per fiber.
    """
    point_data = dict(point_data or {})
    pts = np.concatenate(fibers, axis=0) if fibers else np.zeros((0, 3))
    counts = np.array([len(f) for f in fibers], dtype=np.int64)
    offsets = np.cumsum(counts)
    root = ET.Element("VTKFile", type="PolyData", version="1.0", byte_order="LittleEndian")
    poly = ET.SubElement(root, "PolyData")
    piece = ET.SubElement(poly, "Piece", NumberOfPoints=str(len(pts)), NumberOfVerts="0",
                          NumberOfLines=str(len(fibers)), NumberOfStrips="0", NumberOfPolys="0")
    pd = ET.SubElement(piece, "PointData")
    for name, arrs in point_data.items():
        a = np.concatenate([np.asarray(x, dtype=np.float64) for x in arrs], axis=0)
        ncomp = 1 if a.ndim == 1 else a.shape[1]
        da = ET.SubElement(pd, "DataArray", type="Float64", Name=name, NumberOfComponents=str(ncomp), format="ascii")
        da.text = _fmt(a.ravel())
    pe = ET.SubElement(piece, "Points")
    da = ET.SubElement(pe, "DataArray", type="Float64", NumberOfComponents="3", format="ascii")
    da.text = _fmt(pts.ravel())
    lines = ET.SubElement(piece, "Lines")
    c = ET.SubElement(lines, "DataArray", type="Int64", Name="connectivity", format="ascii")
    c.text = " ".join(map(str, range(len(pts))))
    o = ET.SubElement(lines, "DataArray", type="Int64", Name="offsets", format="ascii")
    o.text = " ".join(map(str, offsets.tolist()))
    ET.ElementTree(root).write(path, xml_declaration=True, encoding="utf-8")


def write_points_vtp(path: Path, points: FloatArray, point_data: Mapping[str, FloatArray] | None = None) -> None:
    """Write points (tracers) as VTK PolyData vertices with per-point fields.

    Parameters
    ----------
    path : Path
    points : (M, 3) float64
    point_data : mapping name -> (M,) or (M, 3) array, optional
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    m = len(pts)
    root = ET.Element("VTKFile", type="PolyData", version="1.0", byte_order="LittleEndian")
    piece = ET.SubElement(ET.SubElement(root, "PolyData"), "Piece", NumberOfPoints=str(m), NumberOfVerts=str(m),
                          NumberOfLines="0", NumberOfStrips="0", NumberOfPolys="0")
    pd = ET.SubElement(piece, "PointData")
    for name, arr in (point_data or {}).items():
        a = np.asarray(arr, dtype=np.float64)
        ncomp = 1 if a.ndim == 1 else a.shape[1]
        da = ET.SubElement(pd, "DataArray", type="Float64", Name=name, NumberOfComponents=str(ncomp), format="ascii")
        da.text = _fmt(a.ravel())
    da = ET.SubElement(ET.SubElement(piece, "Points"), "DataArray", type="Float64", NumberOfComponents="3",
                       format="ascii")
    da.text = _fmt(pts.ravel())
    verts = ET.SubElement(piece, "Verts")
    c = ET.SubElement(verts, "DataArray", type="Int64", Name="connectivity", format="ascii")
    c.text = " ".join(map(str, range(m)))
    o = ET.SubElement(verts, "DataArray", type="Int64", Name="offsets", format="ascii")
    o.text = " ".join(map(str, range(1, m + 1)))
    ET.ElementTree(root).write(path, xml_declaration=True, encoding="utf-8")


def read_points_vtp(path: Path) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Read a VTP written by `write_points_vtp`: (points, point_data)."""
    root = ET.parse(path).getroot()
    piece = root.find("PolyData/Piece")
    if piece is None:
        raise ValueError(f"{path}: not a VTK PolyData file")
    pts_el = piece.find("Points/DataArray")
    pts = np.array(((pts_el.text if pts_el is not None else "") or "").split(), dtype=np.float64).reshape(-1, 3)
    data = {}
    for da in piece.findall("PointData/DataArray"):
        a = np.array((da.text or "").split(), dtype=np.float64)
        ncomp = int(da.get("NumberOfComponents", "1"))
        data[da.get("Name", "")] = a.reshape(-1, ncomp) if ncomp > 1 else a
    return pts, data


def _fmt(a: FloatArray) -> str:
    return " ".join(f"{v:.17g}" for v in a.tolist())


def read_vtp(path: Path) -> tuple[list[FloatArray], dict[str, FloatArray]]:
    """Read a VTP written by `write_vtp`: (fibers, point_data concatenated over fibers)."""
    root = ET.parse(path).getroot()
    piece = root.find("PolyData/Piece")
    if piece is None:
        raise ValueError(f"{path}: not a VTK PolyData file")
    pts_el = piece.find("Points/DataArray")
    assert pts_el is not None and pts_el.text is not None
    pts = np.array(pts_el.text.split(), dtype=np.float64).reshape(-1, 3)
    offs_el = piece.find("Lines/DataArray[@Name='offsets']")
    offsets = np.array((offs_el.text or "").split(), dtype=np.int64) if offs_el is not None else np.zeros(0, np.int64)
    conn_el = piece.find("Lines/DataArray[@Name='connectivity']")
    conn = np.array((conn_el.text or "").split(), dtype=np.int64) if conn_el is not None else np.zeros(0, np.int64)
    starts = np.concatenate([[0], offsets[:-1]])
    fibers = [pts[conn[s:e]] for s, e in zip(starts, offsets, strict=True)]
    data = {}
    for da in piece.findall("PointData/DataArray"):
        a = np.array((da.text or "").split(), dtype=np.float64)
        ncomp = int(da.get("NumberOfComponents", "1"))
        data[da.get("Name", "")] = a.reshape(-1, ncomp) if ncomp > 1 else a
    return fibers, data
