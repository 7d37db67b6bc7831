"""Pictures of fibers (PNG, matplotlib): two orthographic views from a fixed camera.

Fixed views (front: x-z, side: y-z, for a z-up scene) make runs comparable at a glance,
as the paper's Fig. 4. matplotlib is imported only here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ._optional import require

FloatArray = NDArray[np.float64]


def render_fibers(
    path: Path,
    nodes: FloatArray,
    *,
    title: str = "",
    color: FloatArray | None = None,
    limits: tuple[FloatArray, FloatArray] | None = None,
    max_fibers: int = 3000,
) -> None:
    """Write a PNG with front (x-z) and side (y-z) views of the fibers.

    Parameters
    ----------
    path : Path
        PNG file to write.
    nodes : (F, n+1, 3) float64
        Node positions, m (NaN padding allowed).
    title : str
        Figure title.
    color : (F,) float64, optional
        A scalar per fiber for the colour map (default: the fiber index).
    limits : ((3,), (3,)), optional
        Fixed lower and upper corners of the view box, m.
    max_fibers : int
        At most this many fibers are drawn (evenly subsampled).
    """
    mpl = require("matplotlib")
    mpl.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    nodes = np.asarray(nodes, dtype=np.float64)
    nf = nodes.shape[0]
    idx = np.linspace(0, nf - 1, min(nf, max_fibers)).astype(int) if nf else np.zeros(0, int)
    c = np.asarray(color, dtype=float)[idx] if color is not None else idx.astype(float)
    if limits is None:
        finite = nodes[np.isfinite(nodes).all(axis=2)]
        lo, hi = finite.min(axis=0), finite.max(axis=0)
        pad = 0.05 * float(np.max(hi - lo) or 1.0)
        lo, hi = lo - pad, hi + pad
    else:
        lo, hi = (np.asarray(v, dtype=float) for v in limits)
    fig, axes = plt.subplots(1, 2, figsize=(10, 6), constrained_layout=True)
    for ax, (i, j, name) in zip(axes, [(0, 2, "front (x-z)"), (1, 2, "side (y-z)")], strict=True):
        segs = [nodes[f][:, [i, j]] * 100 for f in idx]
        lc = LineCollection(segs, array=c, cmap="viridis", linewidths=0.6, alpha=0.8)
        ax.add_collection(lc)
        ax.set_xlim(lo[i] * 100, hi[i] * 100)
        ax.set_ylim(lo[j] * 100, hi[j] * 100)
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i] + " (cm)")
        ax.set_ylabel("xyz"[j] + " (cm)")
        ax.set_title(name)
        if nf:
            ax.plot(nodes[idx, 0, i] * 100, nodes[idx, 0, j] * 100, "k.", ms=1.5)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
