"""VTK XML writers and readers (PolyData polylines and points) that ParaView and pyvista open."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]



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
