"""Pictures of fibers (PNG, matplotlib): two orthographic views from a fixed camera.

Fixed views (front: x-z, side: y-z, for a z-up scene) make runs comparable at a glance,
as the paper's Fig. 4. matplotlib is imported only here.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from hairfield.optional import require

if TYPE_CHECKING:
    from hairfield.coulomb.fieldmap import FieldMap

FloatArray = NDArray[np.float64]



log = logging.getLogger(__name__)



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
