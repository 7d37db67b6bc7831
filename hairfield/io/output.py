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
