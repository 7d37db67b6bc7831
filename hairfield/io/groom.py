"""Hair strand files: read grooms, resample them, and turn their shape into rest curvature.

Formats (all binary little-endian unless said):

- Cem Yuksel's ``.hair`` (http://www.cemyuksel.com/research/hairmodels/): a 128-byte
  header ("HAIR", uint32 strand count, uint32 point count, uint32 flags with bit 0
  segments / 1 points / 2 thickness / 3 transparency / 4 colour arrays, uint32 default
  segment count, float32 default thickness, float32 default transparency, 3 float32
  default colour, 88 bytes of text), then the arrays present in flag order: uint16
  segments per strand, float32 xyz points, float32 thickness, float32 transparency,
  float32 rgb colour.
- USC-HairSalon ``.data`` (Hu et al. 2015): int32 strand count, then per strand an
  int32 point count and that many float32 xyz. Strands of 0 or 1 point mark bald
  spots and are skipped.
- PLY polylines: a ``vertex`` element (x, y, z) and either an ``edge`` element
  (vertex1, vertex2) chaining the points of each strand, or a per-vertex strand index
  property (``strand``, ``strand_id``, ``curve`` or ``hair_id``); ASCII or binary.

Strands are held as `Strands` (points back to back, CSR offsets) in metres after the
`units` scale. `to_layout` resamples each strand to equal chords near a node spacing
(a chord walk, so corners are kept and a rod of equal segments passes through the
points) and computes the rest shape of the rod (`hairfield.rod`): discrete frames
by parallel transport along the polyline, root frame = the first segment's, and
per-joint rest rotation theta_k = log(R_{k-1}^T R_k) = angle * (R_{k-1}^T axis), so
``rest_u_k = theta_k / l_k`` with l_k = h (the root hinge, l_0 = h/2, has rest_u = 0:
the clamp frame is the first segment's frame). The first point is the clamped root.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


UNITS: dict[str, float] = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6}
#: the up axes a groom file may have (``[hair] up_axis``); hairfield is z up
UP_AXES = ("z", "y")
#: strand formats read and written (USD: BasisCurves, needs usd-core; Alembic users go through USD)
FORMATS = (".hair", ".data", ".ply", ".usd", ".usda", ".usdc")
USD_SUFFIXES = (".usd", ".usda", ".usdc")


class HairFileError(ValueError):
    """A strand file that cannot be read (bad header, truncated, unknown layout)."""


@dataclass(frozen=True)
class Strands:
    """Polyline strands, points back to back.

    Attributes
    ----------
    points : (P, 3) float64
        m.
    offsets : (S + 1,) int64
        Strand s owns ``points[offsets[s]:offsets[s+1]]``; point 0 is its root.
    """

    points: FloatArray
    offsets: IntArray

    @property
    def n_strands(self) -> int:
        """Number of strands S."""
        return int(len(self.offsets) - 1)

    @property
    def counts(self) -> IntArray:
        """(S,) points per strand."""
        return np.diff(self.offsets)

    def strand(self, s: int) -> FloatArray:
        """(n_s, 3) points of strand s."""
        return self.points[self.offsets[s] : self.offsets[s + 1]]

    def lengths(self) -> FloatArray:
        """(S,) arc length of each strand, m."""
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        same = np.ones(len(seg), dtype=bool)
        same[self.offsets[1:-1] - 1] = False  # jumps between strands
        out = np.zeros(self.n_strands)
        sid = np.repeat(np.arange(self.n_strands), self.counts)[:-1]
        np.add.at(out, sid[same], seg[same])
        return out

    @classmethod
    def from_list(cls, strands: list[FloatArray]) -> Strands:
        """From a list of (n_s, 3) arrays."""
        counts = np.array([len(s) for s in strands], dtype=np.int64)
        off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        pts = (
            np.concatenate([np.asarray(s, dtype=np.float64).reshape(-1, 3) for s in strands])
            if strands
            else np.zeros((0, 3))
        )
        return cls(pts, off)

    def to_list(self) -> list[FloatArray]:
        """Return a list of (n_s, 3) arrays."""
        return [self.strand(s) for s in range(self.n_strands)]

    def scaled(self, factor: float) -> Strands:
        """Return the strands with coordinates multiplied by `factor`."""
        return Strands(self.points * factor, self.offsets)

    def cleaned(self) -> Strands:
        """Without strands of fewer than 2 points or zero length, and without repeated points."""
        keep = []
        for s in self.to_list():
            if len(s) >= 2:
                step = np.linalg.norm(np.diff(s, axis=0), axis=1)
                s = s[np.concatenate([[True], step > 1e-12 * max(float(step.max()), 1e-300)])]
            if len(s) >= 2:
                keep.append(s)
        dropped = self.n_strands - len(keep)
        if dropped:
            log.warning("dropped %d strand(s) with fewer than 2 distinct points", dropped)
        return Strands.from_list(keep)


# ----------------------------------------------------------------------------- readers
def read(path: str | Path, *, units: str = "m", up_axis: str = "z", scale: float = 1.0) -> Strands:
    """Read a strand file (``.hair``, ``.data``, ``.ply`` or USD): metres, z up.

    Parameters
    ----------
    path : path
    units : {"m", "cm", "mm", "um"}
        Units of the file's coordinates (real grooms are often in mm or cm). USD files
        carry their own (``metersPerUnit``): for them `units` must stay ``"m"``.
    up_axis : {"z", "y"}
        The file's up axis: ``"y"`` (grooms from y-up tools: Maya, Houdini, most game
        engines) is rotated to z up by `y_up_to_z_up`. USD files carry their own
        (``upAxis``, honoured): for them `up_axis` must stay ``"z"``.
    scale : float
        Multiplies the positions (after `units`), > 0.

    Returns
    -------
    Strands
        Points (P, 3) m, z up.
    """
    if units not in UNITS:
        raise ValueError(f"units = {units!r}: must be one of {', '.join(UNITS)}")
    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis = {up_axis!r}: must be one of {', '.join(map(repr, UP_AXES))}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale = {scale!r}: must be a finite number > 0")
    path = Path(path)
    suffix = path.suffix.lower()
    readers = {".hair": read_hair, ".data": read_data, ".ply": read_ply, **{u: read_usd for u in USD_SUFFIXES}}
    if suffix not in readers:
        raise HairFileError(
            f"{path}: unknown strand format {suffix!r}; known: {', '.join(FORMATS)}"
        )
    if suffix in USD_SUFFIXES and units != "m":
        raise HairFileError(f"{path}: a USD file gives its own units (metersPerUnit); units = {units!r} "
                            "applies to .hair, .data and .ply only")
    if suffix in USD_SUFFIXES and up_axis != "z":
        raise HairFileError(f"{path}: a USD file gives its own up axis (upAxis, honoured); up_axis = {up_axis!r} "
                            "applies to .hair, .data and .ply only")
    try:
        strands = readers[suffix](path)
    except HairFileError:
        raise
    except (OSError, ValueError, IndexError, KeyError, struct.error, UnicodeError, MemoryError,
            RuntimeError) as err:  # RuntimeError: what usd-core raises on a broken layer
        # broken counts, indices, types or properties: one error naming the file (issue 23)
        raise HairFileError(f"{path}: not a readable {suffix} file ({type(err).__name__}: {err})") from err
    strands = check_strands(strands, path).scaled(UNITS[units] * scale)
    return y_up_to_z_up(strands) if up_axis == "y" else strands


def y_up_to_z_up(strands: Strands) -> Strands:
    """Rotate y-up coordinates to z up: +90 deg about x, (x, y, z) -> (x, -z, y).

    The y-up tools' up (+y) becomes +z and their front (+z, where a character faces)
    becomes -y, where hairfield's front view (camera at -y) looks from. A rotation:
    lengths, curvature and handedness are kept.
    """
    p = strands.points
    return Strands(np.column_stack([p[:, 0], -p[:, 2], p[:, 1]]), strands.offsets)


def check_strands(strands: Strands, path: str | Path) -> Strands:
    """Refuse strands that no run can use: none at all, or non-finite coordinates.

    Raises
    ------
    HairFileError
        Naming the file and the problem.
    """
    if strands.n_strands == 0 or len(strands.points) == 0:
        raise HairFileError(f"{path}: the file holds no strands")
    bad = ~np.isfinite(strands.points).all(axis=1)
    if bad.any():
        first = int(np.searchsorted(strands.offsets, np.flatnonzero(bad)[0], side="right") - 1)
        raise HairFileError(f"{path}: {int(bad.sum())} point(s) with NaN or infinite coordinates "
                            f"(the first in strand {first})")
    return strands


def read_hair(path: str | Path) -> Strands:
    """Read Cem Yuksel's ``.hair`` format (coordinates as stored)."""
    path = Path(path)
    buf = path.read_bytes()
    if len(buf) < 128 or buf[:4] != b"HAIR":
        raise HairFileError(f"{path}: not a .hair file (no 'HAIR' signature in a 128-byte header)")
    n_strands, n_points, flags, dseg = struct.unpack_from("<4I", buf, 4)
    pos = 128
    # the counts against the file size before anything is allocated (a 128-byte file may claim 4e9 strands)
    if 12 * n_points > len(buf) - pos or n_strands > n_points:
        raise HairFileError(f"{path}: the header claims {n_strands} strands and {n_points} points, "
                            f"more than the {len(buf)}-byte file holds")
    if flags & 1:
        need = 2 * n_strands
        if len(buf) < pos + need:
            raise HairFileError(f"{path}: truncated segment array")
        seg = np.frombuffer(buf, dtype="<u2", count=n_strands, offset=pos).astype(np.int64)
        pos += need
    else:
        seg = np.full(n_strands, dseg, dtype=np.int64)
    if not flags & 2:
        raise HairFileError(f"{path}: the file has no point array (flags = {flags:#x})")
    if int((seg + 1).sum()) != n_points:
        raise HairFileError(
            f"{path}: segment counts give {int((seg + 1).sum())} points, header says {n_points}"
        )
    need = 12 * n_points
    if len(buf) < pos + need:
        raise HairFileError(f"{path}: truncated point array ({len(buf) - pos} of {need} bytes)")
    pts = (
        np.frombuffer(buf, dtype="<f4", count=3 * n_points, offset=pos)
        .reshape(-1, 3)
        .astype(np.float64)
    )
    off = np.concatenate([[0], np.cumsum(seg + 1)]).astype(np.int64)
    return Strands(pts, off)


def read_data(path: str | Path) -> Strands:
    """Read the USC-HairSalon ``.data`` format (strands of 0 or 1 point are skipped)."""
    path = Path(path)
    buf = path.read_bytes()
    if len(buf) < 4:
        raise HairFileError(f"{path}: too short for a .data file")
    (n,) = struct.unpack_from("<i", buf, 0)
    if n < 0:
        raise HairFileError(f"{path}: negative strand count {n}")
    if 4 * n > len(buf) - 4:
        raise HairFileError(f"{path}: the header claims {n} strands, more than the {len(buf)}-byte file holds")
    pos = 4
    strands = []
    for s in range(n):
        if pos + 4 > len(buf):
            raise HairFileError(f"{path}: truncated at strand {s} of {n}")
        (m,) = struct.unpack_from("<i", buf, pos)
        pos += 4
        if m < 0 or pos + 12 * m > len(buf):
            raise HairFileError(f"{path}: bad point count {m} at strand {s}")
        p = (
            np.frombuffer(buf, dtype="<f4", count=3 * m, offset=pos)
            .reshape(-1, 3)
            .astype(np.float64)
        )
        pos += 12 * m
        if m >= 2:
            strands.append(p)
    return Strands.from_list(strands)


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_STRAND_PROPS = ("strand", "strand_id", "curve", "hair_id", "strand_index")


def read_ply(path: str | Path) -> Strands:
    """Read PLY polylines (edges, or a per-vertex strand index); ASCII or binary."""
    path = Path(path)
    buf = path.read_bytes()
    end = buf.find(b"end_header")
    if not buf.startswith(b"ply") or end < 0:
        raise HairFileError(f"{path}: not a PLY file")
    nl = buf.index(b"\n", end) + 1
    header = buf[:nl].decode("ascii", errors="replace").splitlines()
    fmt = "ascii"
    elements: list[tuple[str, int, list[tuple[str, str, str | None]]]] = []
    for line in header:
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property":
            if w[1] == "list":
                elements[-1][2].append((w[4], _PLY_TYPES[w[3]], _PLY_TYPES[w[2]]))
            else:
                elements[-1][2].append((w[2], _PLY_TYPES[w[1]], None))
    data: dict[str, dict[str, object]] = {}
    if fmt == "ascii":
        tokens = buf[nl:].split()
        t = 0
        for name, count, props in elements:
            if any(p[2] is not None for p in props):
                rows: dict[str, list[object]] = {p[0]: [] for p in props}
                for _ in range(count):
                    for pname, _ptype, ltype in props:
                        if ltype is None:
                            rows[pname].append(float(tokens[t]))
                            t += 1
                        else:
                            k = int(tokens[t])
                            rows[pname].append([float(x) for x in tokens[t + 1 : t + 1 + k]])
                            t += 1 + k
                data[name] = {
                    k: (np.asarray(v) if props[[p[0] for p in props].index(k)][2] is None else v)
                    for k, v in rows.items()
                }
            else:
                arr = np.array(tokens[t : t + count * len(props)], dtype=np.float64).reshape(
                    count, len(props)
                )
                t += count * len(props)
                data[name] = {p[0]: arr[:, i] for i, p in enumerate(props)}
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        bo = "<" if fmt == "binary_little_endian" else ">"
        pos = nl
        for name, count, props in elements:
            if any(p[2] is not None for p in props):
                raise HairFileError(
                    f"{path}: binary PLY with list properties in element {name!r} is not supported"
                )
            dt = np.dtype([(p[0], bo + p[1]) for p in props])
            rec = np.frombuffer(buf, dtype=dt, count=count, offset=pos)  # a structured array
            pos += dt.itemsize * count
            data[name] = {p[0]: rec[p[0]] for p in props}
    else:
        raise HairFileError(f"{path}: unknown PLY format {fmt!r}")
    if "vertex" not in data:
        raise HairFileError(f"{path}: no vertex element")
    vert = data["vertex"]
    pts = np.column_stack([np.asarray(vert[c], dtype=np.float64) for c in ("x", "y", "z")])
    sid_key = next((k for k in _STRAND_PROPS if k in vert), None)
    if sid_key is not None:
        sid = np.asarray(vert[sid_key]).astype(np.int64)
        order = np.argsort(sid, kind="stable")
        _, counts = np.unique(sid[order], return_counts=True)
        off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return Strands(pts[order], off)
    if "edge" in data:
        e = data["edge"]
        a = np.asarray(e["vertex1"]).astype(np.int64)
        b = np.asarray(e["vertex2"]).astype(np.int64)
        return Strands.from_list([pts[c] for c in _chains(len(pts), a, b)])
    raise HairFileError(
        f"{path}: PLY has neither an edge element nor a per-vertex strand index "
        f"({', '.join(_STRAND_PROPS)})"
    )


def _chains(n: int, a: IntArray, b: IntArray) -> list[IntArray]:
    """Vertex chains of a set of directed edges a -> b (each vertex in at most one chain)."""
    nxt = np.full(n, -1, dtype=np.int64)
    has_prev = np.zeros(n, dtype=bool)
    nxt[a] = b
    has_prev[b] = True
    starts = np.flatnonzero((nxt >= 0) & ~has_prev)
    out = []
    for s in starts:
        chain = [int(s)]
        while nxt[chain[-1]] >= 0 and len(chain) <= n:
            chain.append(int(nxt[chain[-1]]))
        out.append(np.array(chain, dtype=np.int64))
    return out


# ----------------------------------------------------------------------------- writers
def write(path: str | Path, strands: Strands, *, units: str = "m") -> Path:
    """Write strands (m) in the format of the suffix, coordinates divided by the `units` scale."""
    path = Path(path)
    s = strands.scaled(1.0 / UNITS[units])
    suffix = path.suffix.lower()
    if suffix == ".hair":
        write_hair(path, s)
    elif suffix == ".data":
        write_data(path, s)
    elif suffix == ".ply":
        write_ply(path, s)
    elif suffix in USD_SUFFIXES:
        write_usd(path, s, meters_per_unit=UNITS[units])
    else:
        raise HairFileError(f"{path}: unknown strand format {suffix!r}")
    return path


def write_hair(path: str | Path, strands: Strands, *, info: str = "hairfield") -> None:
    """Write Cem Yuksel's ``.hair`` (segments and points arrays, float32)."""
    seg = strands.counts - 1
    if np.any(seg < 0) or np.any(seg > 65535):
        raise ValueError("every strand needs 1..65536 points for the .hair format")
    header = b"HAIR" + struct.pack("<4I", strands.n_strands, len(strands.points), 0b11, 0)
    header += struct.pack("<5f", 1.0, 0.0, 1.0, 1.0, 1.0)
    header += info.encode("ascii", errors="replace")[:88].ljust(88, b"\0")
    assert len(header) == 128
    with open(path, "wb") as fh:
        fh.write(header)
        fh.write(seg.astype("<u2").tobytes())
        fh.write(strands.points.astype("<f4").tobytes())


def write_data(path: str | Path, strands: Strands) -> None:
    """Write the USC-HairSalon ``.data`` format."""
    with open(path, "wb") as fh:
        fh.write(struct.pack("<i", strands.n_strands))
        for s in strands.to_list():
            fh.write(struct.pack("<i", len(s)))
            fh.write(s.astype("<f4").tobytes())


def write_ply(path: str | Path, strands: Strands) -> None:
    """Write binary PLY polylines: float vertices and int edges along each strand."""
    pts = strands.points.astype("<f4")
    off = strands.offsets
    a = (
        np.concatenate([np.arange(off[s], off[s + 1] - 1) for s in range(strands.n_strands)])
        if strands.n_strands
        else np.zeros(0, np.int64)
    )
    edges = np.column_stack([a, a + 1]).astype("<i4")
    head = (
        "ply\nformat binary_little_endian 1.0\ncomment hairfield strands\n"
        f"element vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element edge {len(edges)}\nproperty int vertex1\nproperty int vertex2\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(head.encode("ascii"))
        fh.write(pts.tobytes())
        fh.write(edges.tobytes())


def write_usd(
    path: str | Path,
    strands: Strands,
    *,
    width: float | FloatArray = 7e-5,
    meters_per_unit: float = 1.0,
    primvars: Mapping[str, FloatArray] | None = None,
) -> None:
    """Write USD BasisCurves (linear), z up, coordinates as given in units of `meters_per_unit` (needs usd-core).

    Parameters
    ----------
    path : path
        ``.usd`` / ``.usdc`` (binary crate) or ``.usda`` (text).
    strands : Strands
        Points (P, 3) in the stage's units.
    width : float or (P,) float64
        The fibers' width in metres (written in the stage's units): one constant width, or
        one per point (``vertex`` interpolation).
    meters_per_unit : float
        The stage's ``metersPerUnit``.
    primvars : mapping name -> (P,) float64, optional
        Per-point values written as float primvars (``primvars:NAME``, ``vertex``
        interpolation), e.g. ``arc_length`` (m) and ``E_magnitude`` (V/m), as given.
    """
    from hairfield.optional import require

    usd = require("pxr.Usd")
    usdgeom = require("pxr.UsdGeom")
    sdf = require("pxr.Sdf")
    vt = require("pxr.Vt")
    n = len(strands.points)
    stage = usd.Stage.CreateNew(str(path))
    usdgeom.SetStageUpAxis(stage, usdgeom.Tokens.z)
    usdgeom.SetStageMetersPerUnit(stage, meters_per_unit)
    curves = usdgeom.BasisCurves.Define(stage, "/hair")
    curves.CreateTypeAttr(usdgeom.Tokens.linear)
    curves.CreateCurveVertexCountsAttr(vt.IntArray.FromNumpy(np.asarray(strands.counts, dtype=np.int32)))
    curves.CreatePointsAttr(vt.Vec3fArray.FromNumpy(np.ascontiguousarray(strands.points, dtype=np.float32)))
    w = np.atleast_1d(np.asarray(width, dtype=np.float64)) / meters_per_unit
    if w.shape not in ((1,), (n,)):
        raise ValueError(f"width has shape {w.shape}; expected one width or ({n},), one per point")
    curves.CreateWidthsAttr(vt.FloatArray.FromNumpy(w.astype(np.float32)))
    curves.SetWidthsInterpolation(usdgeom.Tokens.constant if w.shape == (1,) else usdgeom.Tokens.vertex)
    api = usdgeom.PrimvarsAPI(curves.GetPrim())
    for name, values in (primvars or {}).items():
        v = np.asarray(values, dtype=np.float32).reshape(-1)
        if v.shape != (n,):
            raise ValueError(f"primvars[{name!r}] has shape {np.shape(values)}; expected ({n},), one per point")
        pv = api.CreatePrimvar(name, sdf.ValueTypeNames.FloatArray, usdgeom.Tokens.vertex)
        pv.Set(vt.FloatArray.FromNumpy(v))
    stage.SetDefaultPrim(curves.GetPrim())
    stage.GetRootLayer().Save()


@dataclass(frozen=True)
class UsdCurves:
    """The first BasisCurves prim of a USD file, in metres, z up.

    Attributes
    ----------
    strands : Strands
        Points (P, 3) m, scaled by the stage's ``metersPerUnit``; a y-up stage is
        rotated to z up (`y_up_to_z_up`).
    widths : (1,) or (P,) float64
        m; empty when the prim has none.
    primvars : dict name -> (P,) or (k,) array
        Every authored primvar as stored (no unit conversion).
    up_axis : {"y", "z"}
        The stage's up axis as written.
    """

    strands: Strands
    widths: FloatArray
    primvars: dict[str, NDArray[Any]]
    up_axis: str


def read_usd_curves(path: str | Path) -> UsdCurves:
    """Read the first BasisCurves prim of a USD file with its widths and primvars (needs usd-core)."""
    from hairfield.optional import require

    usd = require("pxr.Usd")
    usdgeom = require("pxr.UsdGeom")
    stage = usd.Stage.Open(str(path))
    for prim in stage.Traverse():
        if prim.IsA(usdgeom.BasisCurves):
            c = usdgeom.BasisCurves(prim)
            pts = np.asarray(c.GetPointsAttr().Get(), dtype=np.float64).reshape(-1, 3)
            counts = np.asarray(c.GetCurveVertexCountsAttr().Get(), dtype=np.int64)
            scale = float(usdgeom.GetStageMetersPerUnit(stage))
            up = "y" if usdgeom.GetStageUpAxis(stage) == usdgeom.Tokens.y else "z"
            strands = Strands(pts * scale, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
            if up == "y":
                strands = y_up_to_z_up(strands)
            raw_w = c.GetWidthsAttr().Get()
            widths = np.asarray(raw_w if raw_w is not None else [], dtype=np.float64) * scale
            prims = {}
            for pv in usdgeom.PrimvarsAPI(prim).GetPrimvarsWithValues():
                val = pv.Get()
                if val is not None and pv.GetPrimvarName() not in ("widths", "normals"):
                    prims[str(pv.GetPrimvarName())] = np.asarray(val)
            return UsdCurves(strands, widths, prims, up)
    raise HairFileError(f"{path}: no BasisCurves prim")


def read_usd(path: str | Path) -> Strands:
    """Read the first BasisCurves prim of a USD file: points in metres, z up (needs usd-core)."""
    return read_usd_curves(path).strands


# ----------------------------------------------------------------------------- rest shape
def resample(strand: FloatArray, segments: int) -> FloatArray:
    """(segments + 1, 3) points at equal arc length along a polyline (n, 3)."""
    p = np.asarray(strand, dtype=np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], segments + 1)
    return np.column_stack([np.interp(t, s, p[:, i]) for i in range(3)])


@numba.njit(cache=True)
def _chord_walk(p, h, n_seg, out):  # type: ignore[no-untyped-def]
    """Place n_seg + 1 points along polyline p, each exactly h from the previous one.

    Returns the arc-length position of the last point minus the polyline's length
    (negative: the walk ended early; positive: it ran off the end and was continued
    straight along the last segment).
    """
    n = p.shape[0]
    seg_len = np.empty(n - 1)
    total = 0.0
    for i in range(n - 1):
        d = 0.0
        for a in range(3):
            d += (p[i + 1, a] - p[i, a]) ** 2
        seg_len[i] = np.sqrt(d)
        total += seg_len[i]
    for a in range(3):
        out[0, a] = p[0, a]
    i = 0  # current polyline segment
    t = 0.0  # position inside it, 0..1
    s_done = 0.0  # arc length before segment i
    for k in range(1, n_seg + 1):
        found = False
        while i < n - 1:
            # the first t' >= t on segment i with |p_i + t' e - x_{k-1}| = h
            qa = 0.0
            qb = 0.0
            qc = -h * h
            for a in range(3):
                e = p[i + 1, a] - p[i, a]
                dx = p[i, a] - out[k - 1, a]
                qa += e * e
                qb += 2.0 * dx * e
                qc += dx * dx
            disc = qb * qb - 4.0 * qa * qc
            if qa > 0.0 and disc >= 0.0:
                root = (-qb + np.sqrt(disc)) / (2.0 * qa)
                if t <= root <= 1.0:
                    t = root
                    found = True
                    break
            s_done += seg_len[i]
            i += 1
            t = 0.0
        if not found:
            j = n - 2
            for kk in range(k, n_seg + 1):
                for a in range(3):
                    out[kk, a] = out[kk - 1, a] + h * (p[j + 1, a] - p[j, a]) / seg_len[j]
            return (n_seg - k + 1) * h + 1e-300
        for a in range(3):
            out[k, a] = p[i, a] + t * (p[i + 1, a] - p[i, a])
    return s_done + t * seg_len[i] - total if i < n - 1 else 0.0


def resample_chords(strand: FloatArray, segments: int, *, iterations: int = 60) -> FloatArray:
    """Resample a polyline to (segments + 1, 3) points with exactly equal chords, end to end.

    A chord walk (each point at distance h from the previous one, along the polyline),
    with h found by bisection so that the walk ends at the polyline's end. Unlike
    equal arc length this keeps corners: a rod of equal segments through these points
    reproduces the polyline.
    """
    p = np.ascontiguousarray(strand, dtype=np.float64)
    out = np.empty((segments + 1, 3))
    length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    lo, hi = 0.0, length / segments  # chords are never longer than the arc step
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if _chord_walk(p, mid, segments, out) > 0.0:
            hi = mid
        else:
            lo = mid
        if hi - lo <= 1e-13 * hi:
            break
    _chord_walk(p, lo, segments, out)
    out[-1] = p[-1] if np.linalg.norm(out[-1] - p[-1]) < 1e-9 * length else out[-1]
    return out


def resample_strands(
    strands: Strands, spacing: float, *, min_segments: int = 2, segments: int | None = None
) -> tuple[Strands, IntArray, FloatArray]:
    """Resample every strand to equal chords close to `spacing` (`resample_chords`).

    With `segments` given, every strand gets that many segments instead.

    Returns
    -------
    strands : Strands
        Resampled, n_s + 1 points per strand.
    segments : (S,) int64
        n_s = max(min_segments, round(L_s / spacing)).
    lengths : (S,) float64
        Arc lengths L_s of the original polylines, m.
    """
    if not spacing > 0:
        raise ValueError(f"spacing = {spacing!r}: must be > 0")
    lengths = strands.lengths()
    if segments is not None:
        segs = np.full(strands.n_strands, max(int(segments), 1), dtype=np.int64)
    else:
        segs = np.maximum(min_segments, np.round(lengths / spacing)).astype(np.int64)
    out = [resample_chords(strands.strand(s), int(segs[s])) for s in range(strands.n_strands)]
    return Strands.from_list(out), segs, lengths


__all__ = [
    "FORMATS",
    "USD_SUFFIXES",
    "HairFileError",
    "Strands",
    "read",
    "read_data",
    "read_hair",
    "read_ply",
    "read_usd",
    "resample",
    "resample_chords",
    "resample_strands",
    "write",
    "write_data",
    "write_hair",
    "write_ply",
    "write_usd",
]
