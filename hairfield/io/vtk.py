"""VTK XML files, the one writer of the package: PolyData (``.vtp``) and ImageData (``.vti``).

ParaView, pyvista (vtk) and meshio open these files. Every data array is binary, in one
raw appended block (``<AppendedData encoding="raw">``, ``header_type="UInt64"``): a
65,000-fiber ``fibers.vtp`` is written array by array straight from the arrays the run
already holds (`write_polydata` takes a list of chunks per array and never joins them),
so writing does not set the run's peak memory. Integer arrays (``fiber``, connectivity)
are written as integers.

- `write_vtp` / `read_vtp`: fibers, one POLYLINE cell per fiber (meshio would split a
  polyline into two-node line cells; one cell keeps a fiber one object in ParaView).
- `write_points_vtp` / `read_points_vtp`: points (tracers) as VERTS cells.
- `write_surface_vtp`: a triangle surface (the head).
- `write_vtu` / `read_vtu`: a linear cell mesh (the FEM's tetrahedra with the potential
  and the field), which vtk and pyvista read (their XDMF reader fails on DOLFINx's files).
- `write_vti` / `read_vti`: a regular grid (the field map), arrays in C order
  (x slowest), transposed to VTK's x-fastest order here.

The readers read what the writers write (round-trip tests), and also inline
``format="binary"`` (base64) and ``format="ascii"`` arrays, as older hairfield files hold.
This module sees plain arrays only (no head, no field map object), so every layer above
may use it.
"""

from __future__ import annotations

import base64
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
#: an array to write: one array, a list of chunks written back to back (never joined), or a
#: `range` (0, 1, ... connectivity), written as int64 in blocks, never held whole
Chunks = NDArray[Any] | Sequence[NDArray[Any]] | range
_BLOCK = 1 << 16

_VTK_TYPES: dict[np.dtype[Any], str] = {
    np.dtype("<f8"): "Float64", np.dtype("<f4"): "Float32", np.dtype("<i8"): "Int64",
    np.dtype("<i4"): "Int32", np.dtype("<u1"): "UInt8", np.dtype("<u8"): "UInt64",
}
_NUMPY_TYPES: dict[str, np.dtype[Any]] = {v: k for k, v in _VTK_TYPES.items()}


def _chunks(a: NDArray[Any] | Sequence[NDArray[Any]]) -> list[NDArray[Any]]:
    if isinstance(a, np.ndarray):
        return [a]
    return list(a)


def _as_written(c: NDArray[Any]) -> NDArray[Any]:
    """`c` in a dtype VTK names (little endian; bool and other ints as Int32/Int64)."""
    c = np.asarray(c)
    if c.dtype == np.bool_:
        c = c.astype(np.uint8)
    elif c.dtype == np.uint8:  # VTK cell types
        pass
    elif np.issubdtype(c.dtype, np.integer):
        c = c.astype("<i4" if c.dtype.itemsize <= 4 and c.dtype != np.uint32 else "<i8", copy=False)
    else:
        c = c.astype("<f4" if c.dtype == np.float32 else "<f8", copy=False)
    return c


class _Appended:
    """Collects DataArray elements and the chunks of their raw appended data."""

    def __init__(self) -> None:
        self.blocks: list[list[NDArray[Any]] | range] = []
        self.offset = 0

    def add(self, parent: ET.Element, a: Chunks, *, name: str | None = None, ncomp: int | None = None) -> None:
        if isinstance(a, range):
            attrs = {"type": "Int64", "NumberOfComponents": "1", "format": "appended", "offset": str(self.offset)}
            ET.SubElement(parent, "DataArray", {"Name": name, **attrs} if name else attrs)
            self.blocks.append(a)
            self.offset += 8 + 8 * len(a)
            return
        chunks = [_as_written(c) for c in _chunks(a)]
        dtypes = {c.dtype for c in chunks}
        if len(dtypes) > 1:  # mixed chunks: the widest
            dt = np.result_type(*dtypes)
            chunks = [c.astype(dt) for c in chunks]
        dt = chunks[0].dtype if chunks else np.dtype("<f8")
        if ncomp is None:
            ncomp = 1 if not chunks or chunks[0].ndim == 1 else int(np.prod(chunks[0].shape[1:]))
        attrs = {"type": _VTK_TYPES[dt], "NumberOfComponents": str(ncomp), "format": "appended",
                 "offset": str(self.offset)}
        if name is not None:
            attrs = {"Name": name, **attrs}
        ET.SubElement(parent, "DataArray", attrs)
        self.blocks.append(chunks)
        self.offset += 8 + sum(c.nbytes for c in chunks)

    def write(self, path: Path, root: ET.Element) -> None:
        """Write the XML with an empty AppendedData element, then the raw blocks into it."""
        ET.SubElement(root, "AppendedData", encoding="raw").text = "@@APPENDED@@"
        text = ET.tostring(root, encoding="unicode")
        head, tail = text.split("@@APPENDED@@")
        with open(path, "wb") as f:
            f.write(b'<?xml version="1.0" encoding="utf-8"?>\n')
            f.write(head.encode("utf-8") + b"_")
            for chunks in self.blocks:
                if isinstance(chunks, range):
                    f.write(np.uint64(8 * len(chunks)).tobytes())
                    for lo in range(chunks.start, chunks.stop, _BLOCK * chunks.step):
                        f.write(memoryview(np.arange(lo, min(lo + _BLOCK * chunks.step, chunks.stop), chunks.step,
                                                     dtype="<i8")).cast("B"))
                    continue
                f.write(np.uint64(sum(c.nbytes for c in chunks)).tobytes())
                for c in chunks:
                    f.write(memoryview(np.ascontiguousarray(c)).cast("B"))
            f.write(tail.encode("utf-8"))


def _vtkfile(kind: str) -> ET.Element:
    return ET.Element("VTKFile", type=kind, version="1.0", byte_order="LittleEndian", header_type="UInt64")


def write_polydata(
    path: Path | str,
    points: Chunks,
    *,
    lines: IntArray | None = None,
    verts: bool = False,
    polys: IntArray | None = None,
    point_data: Mapping[str, Chunks] | None = None,
    cell_data: Mapping[str, Chunks] | None = None,
) -> Path:
    """Write VTK PolyData with binary appended data.

    Parameters
    ----------
    path : Path
        ``.vtp`` file to write.
    points : (N, 3) float64, or a list of (n_i, 3) chunks
        Point positions, m.
    lines : (L,) int64, optional
        Points per POLYLINE cell, consecutive points (one cell per fiber).
    verts : bool
        One VERTS cell per point (a point cloud).
    polys : (T, 3) int64, optional
        Triangles, indices into `points`.
    point_data, cell_data : mapping name -> array or list of chunks
        Per point (first axis N) or per cell fields; integer arrays stay integers.

    Returns
    -------
    Path
    """
    path = Path(path)
    pts = _chunks(points) if not isinstance(points, range) else []
    n = sum(len(c) for c in pts)
    n_lines = 0 if lines is None else len(lines)
    n_polys = 0 if polys is None else len(polys)
    root = _vtkfile("PolyData")
    piece = ET.SubElement(ET.SubElement(root, "PolyData"), "Piece", NumberOfPoints=str(n),
                          NumberOfVerts=str(n if verts else 0), NumberOfLines=str(n_lines),
                          NumberOfStrips="0", NumberOfPolys=str(n_polys))
    app = _Appended()
    pd = ET.SubElement(piece, "PointData")
    for name, a in (point_data or {}).items():
        app.add(pd, a, name=name)
    cd = ET.SubElement(piece, "CellData")
    for name, a in (cell_data or {}).items():
        app.add(cd, a, name=name)
    app.add(ET.SubElement(piece, "Points"), [np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in pts], ncomp=3)
    if verts:
        v = ET.SubElement(piece, "Verts")
        app.add(v, range(n), name="connectivity")
        app.add(v, range(1, n + 1), name="offsets")
    if lines is not None:
        ln = ET.SubElement(piece, "Lines")
        counts = np.asarray(lines, dtype=np.int64)
        app.add(ln, range(int(counts.sum())), name="connectivity")
        app.add(ln, np.cumsum(counts), name="offsets")
    if polys is not None:
        pl = ET.SubElement(piece, "Polys")
        tri = np.asarray(polys, dtype=np.int64).reshape(-1, 3)
        app.add(pl, tri.ravel(), name="connectivity")
        app.add(pl, 3 * np.arange(1, len(tri) + 1, dtype=np.int64), name="offsets")
    app.write(path, root)
    return path


def write_vtp(
    path: Path | str,
    fibers: Sequence[FloatArray],
    point_data: Mapping[str, Chunks] | None = None,
    cell_data: Mapping[str, Chunks] | None = None,
) -> Path:
    """Write fibers as VTK PolyData, one POLYLINE per fiber (binary, appended raw).

    Parameters
    ----------
    path : Path
        ``.vtp`` file to write.
    fibers : list of (n_i, 3) float64
        Node positions of every fiber, m (views into the run's arrays are fine).
    point_data : mapping name -> list of (n_i,) or (n_i, k) arrays, or one concatenated array
        Per-node fields.
    cell_data : mapping name -> (F,) or (F, k) array, optional
        Per-fiber fields.
    """
    counts = np.array([len(f) for f in fibers], dtype=np.int64)
    return write_polydata(path, list(fibers), lines=counts, point_data=point_data, cell_data=cell_data)


def write_points_vtp(path: Path | str, points: FloatArray, point_data: Mapping[str, Chunks] | None = None) -> Path:
    """Write points (tracers) as VTK PolyData vertices with per-point fields.

    Parameters
    ----------
    path : Path
    points : (M, 3) float64
        m.
    point_data : mapping name -> (M,) or (M, k) array, optional
    """
    return write_polydata(path, np.asarray(points, dtype=np.float64).reshape(-1, 3), verts=True,
                          point_data=point_data)


def write_surface_vtp(path: Path | str, vertices: FloatArray, faces: IntArray,
                      point_data: Mapping[str, Chunks] | None = None) -> Path:
    """Write a triangle surface (vertices (V, 3) m, faces (T, 3)) as VTK PolyData."""
    return write_polydata(path, np.asarray(vertices, dtype=np.float64), polys=np.asarray(faces),
                          point_data=point_data)


# ----------------------------------------------------------------------------- reading
def _read(path: Path | str) -> tuple[ET.Element, bytes | None]:
    """The XML tree (appended data cut out) and the raw appended bytes (after ``_``), if any."""
    raw = Path(path).read_bytes()
    i = raw.find(b"<AppendedData")
    appended = None
    if i >= 0:
        start = raw.index(b"_", raw.index(b">", i)) + 1
        end = raw.rindex(b"</AppendedData>")
        appended = raw[start:end]
        raw = raw[:i] + b"<AppendedData/>" + raw[end + len(b"</AppendedData>"):]
    try:
        return ET.fromstring(raw), appended
    except ET.ParseError as err:
        raise ValueError(f"{path}: not a VTK XML file ({err})") from err


def _array(da: ET.Element, appended: bytes | None, header: np.dtype[Any]) -> NDArray[Any]:
    dt = _NUMPY_TYPES[da.get("type", "Float64")]
    fmt = da.get("format", "ascii")
    if fmt == "appended":
        if appended is None:
            raise ValueError("an appended DataArray without AppendedData")
        off = int(da.get("offset", "0"))
        nbytes = int(np.frombuffer(appended[off:off + header.itemsize], dtype=header)[0])
        flat = np.frombuffer(appended[off + header.itemsize:off + header.itemsize + nbytes], dtype=dt).copy()
    elif fmt == "binary":
        b = base64.b64decode((da.text or "").strip())
        nbytes = int(np.frombuffer(b[:header.itemsize], dtype=header)[0])
        flat = np.frombuffer(b[header.itemsize:header.itemsize + nbytes], dtype=dt).copy()
    else:
        flat = np.array((da.text or "").split(), dtype=dt)
    ncomp = int(da.get("NumberOfComponents", "1"))
    out: NDArray[Any] = flat.reshape(-1, ncomp) if ncomp > 1 else flat
    return out


def _fields(parent: ET.Element | None, appended: bytes | None, header: np.dtype[Any]) -> dict[str, NDArray[Any]]:
    if parent is None:
        return {}
    return {da.get("Name", ""): _array(da, appended, header) for da in parent.findall("DataArray")}


def read_polydata(path: Path | str) -> dict[str, Any]:
    """Read a ``.vtp`` into a dict.

    ``points`` (N, 3); ``lines``, ``verts``, ``polys`` as (connectivity, offsets) where
    present; ``point_data`` and ``cell_data`` (name -> array, integers as integers).
    """
    root, appended = _read(path)
    piece = root.find("PolyData/Piece")
    if root.get("type") != "PolyData" or piece is None:
        raise ValueError(f"{path}: not a VTK PolyData file")
    header = np.dtype("<u8") if root.get("header_type", "UInt32") == "UInt64" else np.dtype("<u4")
    pts_el = piece.find("Points/DataArray")
    pts = _array(pts_el, appended, header).reshape(-1, 3) if pts_el is not None else np.zeros((0, 3))
    out: dict[str, Any] = {"points": pts.astype(np.float64, copy=False),
                           "point_data": _fields(piece.find("PointData"), appended, header),
                           "cell_data": _fields(piece.find("CellData"), appended, header)}
    for kind in ("Verts", "Lines", "Polys"):
        cells = _fields(piece.find(kind), appended, header)
        if "offsets" in cells and len(cells["offsets"]):
            out[kind.lower()] = (cells["connectivity"].astype(np.int64), cells["offsets"].astype(np.int64))
    return out


def read_vtp(path: Path | str) -> tuple[list[FloatArray], dict[str, NDArray[Any]]]:
    """Read fibers written by `write_vtp`: (fibers, point data concatenated over fibers)."""
    d = read_polydata(path)
    conn, offsets = d.get("lines", (np.zeros(0, np.int64), np.zeros(0, np.int64)))
    starts = np.concatenate([[0], offsets[:-1]]).astype(np.int64)
    fibers = [d["points"][conn[s:e]] for s, e in zip(starts, offsets, strict=True)]
    return fibers, d["point_data"]


def read_points_vtp(path: Path | str) -> tuple[FloatArray, dict[str, NDArray[Any]]]:
    """Read points written by `write_points_vtp`: (points (M, 3), point data)."""
    d = read_polydata(path)
    return d["points"], d["point_data"]


# ----------------------------------------------------------------------------- unstructured grid
#: VTK cell types of `write_vtu` by nodes per cell (linear cells)
VTK_CELL_TYPES = {2: 3, 3: 5, 4: 10}  # VTK_LINE, VTK_TRIANGLE, VTK_TETRA


def write_vtu(
    path: Path | str,
    points: FloatArray,
    cells: IntArray,
    *,
    point_data: Mapping[str, Chunks] | None = None,
    cell_data: Mapping[str, Chunks] | None = None,
) -> Path:
    """Write a linear cell mesh as VTK UnstructuredGrid (``.vtu``, binary appended).

    Parameters
    ----------
    path : Path
    points : (N, 3) float64
        m.
    cells : (C, k) int64
        Node indices of each cell, k = 4 (tetrahedra), 3 (triangles) or 2 (lines), in
        VTK's node order.
    point_data, cell_data : mapping name -> (N[, m]) / (C[, m]) array, optional

    Returns
    -------
    Path
    """
    path = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(cells, dtype=np.int64)
    if c.ndim != 2 or c.shape[1] not in VTK_CELL_TYPES:
        raise ValueError(f"cells has shape {c.shape}; expected (C, k) with k in {sorted(VTK_CELL_TYPES)}")
    if c.size and (c.min() < 0 or c.max() >= len(pts)):
        raise ValueError(f"cells index points outside 0..{len(pts) - 1}")
    for kind, data, n in (("point_data", point_data, len(pts)), ("cell_data", cell_data, len(c))):
        for name, a in (data or {}).items():
            m = sum(len(x) for x in _chunks(a)) if not isinstance(a, range) else len(a)
            if m != n:
                raise ValueError(f"{kind}[{name!r}] has {m} rows; expected {n}")
    root = _vtkfile("UnstructuredGrid")
    piece = ET.SubElement(ET.SubElement(root, "UnstructuredGrid"), "Piece", NumberOfPoints=str(len(pts)),
                          NumberOfCells=str(len(c)))
    app = _Appended()
    pd = ET.SubElement(piece, "PointData")
    for name, a in (point_data or {}).items():
        app.add(pd, a, name=name)
    cd = ET.SubElement(piece, "CellData")
    for name, a in (cell_data or {}).items():
        app.add(cd, a, name=name)
    app.add(ET.SubElement(piece, "Points"), pts, ncomp=3)
    ce = ET.SubElement(piece, "Cells")
    app.add(ce, c.ravel(), name="connectivity")
    app.add(ce, c.shape[1] * np.arange(1, len(c) + 1, dtype=np.int64), name="offsets")
    app.add(ce, np.full(len(c), VTK_CELL_TYPES[c.shape[1]], dtype=np.uint8), name="types")
    app.write(path, root)
    return path


def read_vtu(path: Path | str) -> dict[str, Any]:
    """Read a ``.vtu`` of `write_vtu`: ``points`` (N, 3), ``cells`` (C, k), ``types`` (C,), point and cell data.

    Cells of one size only (as `write_vtu` writes); a mixed mesh raises ValueError.
    """
    root, appended = _read(path)
    piece = root.find("UnstructuredGrid/Piece")
    if root.get("type") != "UnstructuredGrid" or piece is None:
        raise ValueError(f"{path}: not a VTK UnstructuredGrid file")
    header = np.dtype("<u8") if root.get("header_type", "UInt32") == "UInt64" else np.dtype("<u4")
    pts_el = piece.find("Points/DataArray")
    pts = _array(pts_el, appended, header).reshape(-1, 3) if pts_el is not None else np.zeros((0, 3))
    cells = _fields(piece.find("Cells"), appended, header)
    conn, offsets = cells["connectivity"].astype(np.int64), cells["offsets"].astype(np.int64)
    sizes = np.diff(np.concatenate([[0], offsets]))
    if len(sizes) and np.any(sizes != sizes[0]):
        raise ValueError(f"{path}: cells of different sizes; read it with vtk or meshio")
    k = int(sizes[0]) if len(sizes) else 4
    return {"points": pts.astype(np.float64, copy=False), "cells": conn.reshape(-1, k),
            "types": cells["types"].astype(np.int64),
            "point_data": _fields(piece.find("PointData"), appended, header),
            "cell_data": _fields(piece.find("CellData"), appended, header)}


# ----------------------------------------------------------------------------- image data
def write_vti(
    path: Path | str,
    *,
    origin: Sequence[float] | FloatArray,
    spacing: Sequence[float] | FloatArray,
    shape: tuple[int, int, int],
    point_data: Mapping[str, NDArray[Any]],
    scalars: str | None = None,
    vectors: str | None = None,
) -> Path:
    """Write a regular grid as VTK ImageData (``.vti``, binary appended).

    Parameters
    ----------
    path : Path
    origin, spacing : (3,) float
        Grid origin and spacing, m.
    shape : (nx, ny, nz)
        Points per axis.
    point_data : mapping name -> (nx, ny, nz) or (nx, ny, nz, k) array
        In C order (x slowest); written in VTK's order (x fastest).
    scalars, vectors : str, optional
        The arrays ParaView shows first.
    """
    path = Path(path)
    nx, ny, nz = shape
    root = _vtkfile("ImageData")
    extent = f"0 {nx - 1} 0 {ny - 1} 0 {nz - 1}"
    img = ET.SubElement(root, "ImageData", WholeExtent=extent, Origin=" ".join(f"{v:.17g}" for v in origin),
                        Spacing=" ".join(f"{v:.17g}" for v in spacing))
    piece = ET.SubElement(img, "Piece", Extent=extent)
    attrs = {k: v for k, v in (("Scalars", scalars), ("Vectors", vectors)) if v}
    pd = ET.SubElement(piece, "PointData", attrs)
    app = _Appended()
    for name, a in point_data.items():
        a = np.asarray(a)
        if a.shape[:3] != (nx, ny, nz):
            raise ValueError(f"point_data[{name!r}] has shape {a.shape}; expected ({nx}, {ny}, {nz}[, k])")
        vtk_order = a.transpose(2, 1, 0, *range(3, a.ndim))
        app.add(pd, np.ascontiguousarray(vtk_order).reshape(nx * ny * nz, -1).squeeze(-1)
                if a.ndim == 3 else np.ascontiguousarray(vtk_order).reshape(nx * ny * nz, -1), name=name)
    app.write(path, root)
    return path


def read_vti(path: Path | str) -> dict[str, Any]:
    """Read a ``.vti``: ``origin``, ``spacing`` (3,), ``shape`` and ``point_data`` in C order."""
    root, appended = _read(path)
    img = root.find("ImageData")
    piece = root.find("ImageData/Piece")
    if img is None or piece is None or root.get("type") != "ImageData":
        raise ValueError(f"{path}: not a VTK ImageData file")
    header = np.dtype("<u8") if root.get("header_type", "UInt32") == "UInt64" else np.dtype("<u4")
    ext = [int(v) for v in img.get("WholeExtent", "").split()]
    shape = (ext[1] - ext[0] + 1, ext[3] - ext[2] + 1, ext[5] - ext[4] + 1)
    data = {}
    for name, flat in _fields(piece.find("PointData"), appended, header).items():
        ncomp = flat.shape[1] if flat.ndim == 2 else 1
        a = flat.reshape(shape[2], shape[1], shape[0], ncomp)
        a = a.transpose(2, 1, 0, 3)
        data[name] = np.ascontiguousarray(a if ncomp > 1 else a[..., 0])
    return {"origin": np.array(img.get("Origin", "0 0 0").split(), dtype=np.float64),
            "spacing": np.array(img.get("Spacing", "1 1 1").split(), dtype=np.float64),
            "shape": shape, "point_data": data}


__all__ = [
    "read_points_vtp", "read_polydata", "read_vti", "read_vtp", "read_vtu", "write_points_vtp", "write_polydata",
    "write_surface_vtp", "write_vti", "write_vtp", "write_vtu",
]
