"""Output files: ``summary.json``, ``fibers.npz`` and the staged output folder.

Every file a run writes, with its arrays (shape, dtype, units), is docs/outputs.md; the
VTK files are `hairfield.io.vtk`'s.

Files are written into a hidden folder next to the output folder, which replaces the
output folder as a whole (by rename) only when every file is complete, so a failed run
leaves nothing half-written and a new run never leaves an old run's files behind.

"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.io.atomic import check_output_folder, commit_folder, discard_folder, staging_folder

FloatArray = NDArray[np.float64]


@contextmanager
def staged_directory(out: Path) -> Iterator[Path]:
    """Yield an empty hidden folder beside `out`; on success it replaces `out` as a whole.

    The previous content of `out` (an earlier run) is kept until the new folder is in
    place, then deleted: `out` never mixes two runs' files. On any exception, including
    KeyboardInterrupt, the hidden folder is deleted and `out` is left as it was. Folders
    left by killed runs are removed first (`hairfield.io.atomic.remove_stale`).
    """
    out = check_output_folder(out)
    tmp = staging_folder(out)
    try:
        yield tmp
        commit_folder(tmp, out)
    except BaseException:
        discard_folder(tmp)
        raise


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


def write_fibers_npz(path: Path, nodes: FloatArray, *, node_counts: NDArray[np.int64] | None = None,
                     **extra: Any) -> None:
    """Write ``fibers.npz``: ``nodes`` (F, n+1, 3) float64 m, node 0 at the root, and ``node_counts``.

    Fibers of different lengths are padded with NaN after their last node:
    ``nodes[f, :node_counts[f]]`` is fiber f. `node_counts` (F,) int64 defaults to the
    rows without NaN. `extra` arrays are stored as given (``fiber_residual``, ``rest_nodes``).
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    if nodes.ndim != 3 or nodes.shape[2] != 3:
        raise ValueError(f"nodes has shape {nodes.shape}; expected (F, n+1, 3)")
    if node_counts is None:
        node_counts = np.isfinite(nodes).all(axis=2).sum(axis=1)
    counts = np.asarray(node_counts, dtype=np.int64)
    if counts.shape != (nodes.shape[0],) or np.any(counts > nodes.shape[1]) or np.any(counts < 0):
        raise ValueError(f"node_counts has shape {counts.shape} or values beyond {nodes.shape[1]}; "
                         f"expected ({nodes.shape[0]},) counts of at most {nodes.shape[1]}")
    np.savez_compressed(path, nodes=nodes, node_counts=counts, **extra)
