"""Pictures of a run (PNG, matplotlib): the fibers coloured by |E|, and the field slice.

`render_fibers` draws fixed orthographic views, so runs compare at a glance as the paper's
Fig. 4: front (x-z, camera at -y), side (y-z, camera at +x) and from below (x-y, camera
at -z looking up at the tips, so x runs right to left), each cropped to the hair (and the
head, drawn as a grey silhouette, where there is one), line segments drawn far to near
(in `DEPTH_SLABS` slabs of depth).
A charged run colours every segment by |E| (log colour scale, kV/m) and, when the run
has it, draws the uncharged rest state in the first panel. `render_slice` draws |E| (log
scale) and potential contours on a plane of the field map, with the tracers near it and
the probes. matplotlib is imported only here.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hairfield.optional import require

if TYPE_CHECKING:
    from hairfield.coulomb.fieldmap import FieldMap

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

#: (u axis, v axis, depth axis, depth sign: +1 when the camera is on the + side, title)
VIEWS = {
    "front": (0, 2, 1, -1, "front (x-z)"),
    "side": (1, 2, 0, +1, "side (y-z)"),
    "below": (0, 1, 2, -1, "from below (x-y), tips"),
}
HAIR_COLOUR = "#7a4a24"
REST_COLOUR = "0.55"
#: the fibers' segments are drawn far to near in this many slabs of depth
DEPTH_SLABS = 64


def _segments(nodes: FloatArray, values: FloatArray | None) -> tuple[FloatArray, FloatArray | None]:
    """Line segments (S, 2, 3) of the fibers (F, n+1, 3), NaN padding dropped, and a value per segment."""
    a, b = nodes[:, :-1], nodes[:, 1:]
    ok = np.isfinite(a).all(axis=2) & np.isfinite(b).all(axis=2)
    seg = np.stack([a[ok], b[ok]], axis=1)
    val = None
    if values is not None:
        v = 0.5 * (values[:, :-1] + values[:, 1:])
        val = v[ok]
    return seg, val


def _lut_keys(values: FloatArray, norm: Any, n: int) -> NDArray[np.int64]:
    """The colour map's level (0..n-1; -1 under, n over, -2 not finite) of each value, as matplotlib picks it."""
    x = np.ma.filled(np.ma.asarray(norm(values), dtype=float), np.nan)
    with np.errstate(invalid="ignore"):
        k = np.floor(x * n)
    k = np.where(k == n, n - 1, k)
    k = np.clip(k, -1, n)
    return np.where(np.isfinite(x), k, -2).astype(np.int64)


def _grouped_lines(seg2: FloatArray, depth: FloatArray, keys: NDArray[np.int64],
                   slabs: int) -> tuple[list[FloatArray], NDArray[np.int64]]:
    """Segments (S, 2, 2) grouped into polylines broken by NaN rows: one per depth slab and key.

    The groups come far to near (`depth` ascending, cut into `slabs` equal slabs), and
    within a slab by key. Returns the polylines ((3 m, 2): start, end, NaN per segment)
    and the index of one member segment of each (for its value). matplotlib draws a NaN
    as a break in the line, so the picture holds the same segments in the same colours,
    only their order within one slab changes; its cost is per path (the default tress:
    90,000 one-segment paths took 1.2 s of a 12 s run).
    """
    s = len(seg2)
    if s == 0:
        return [], np.zeros(0, np.int64)
    lo, hi = float(depth.min()), float(depth.max())
    slab = np.minimum((slabs * (depth - lo) / ((hi - lo) or 1.0)).astype(np.int64), slabs - 1)
    key = slab * (int(keys.max()) + 3) + keys + 2
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    pts = np.full((s, 3, 2), np.nan)
    pts[:, :2] = seg2[order]
    lines = np.split(pts.reshape(3 * s, 2), 3 * starts[1:])
    return lines, order[starts]


def log_ticks(vmin: float, vmax: float) -> list[float]:
    """Ticks of a log colour scale from `vmin` to `vmax`: 1, 2, 5 per decade, every digit if that gives fewer than 2."""
    if not (vmin > 0 and vmax > vmin):
        return []
    decades = np.arange(np.floor(np.log10(vmin)), np.ceil(np.log10(vmax)) + 1)
    for subs in ((1.0, 2.0, 5.0), tuple(float(k) for k in range(1, 10))):
        t = [float(f"{m * 10.0 ** d:.12g}") for d in decades for m in subs]
        t = [v for v in t if vmin * (1 - 1e-9) <= v <= vmax * (1 + 1e-9)]
        if len(t) >= 2:
            return t
    return [vmin, vmax]


def _plain_log_colorbar(cbar: Any) -> None:
    """Label a log colour bar with plain numbers (2, 5, 10, 20 ...), not 2x10^1, and no minor labels."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter, NullLocator

    ticks = log_ticks(float(cbar.norm.vmin), float(cbar.norm.vmax))
    if not ticks:
        return
    cbar.ax.yaxis.set_major_locator(FixedLocator(ticks))
    cbar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.3g}"))
    cbar.ax.yaxis.set_minor_locator(NullLocator())
    cbar.ax.yaxis.set_minor_formatter(NullFormatter())


#: panel layout, inches: panel height, margin left of a panel (y label), gap after it, below it
#: (x label), above the first row (title), above a later row (its panels' titles); widest
#: view panel, widest view from below, widest row of panels before the next row starts
PANEL_HEIGHT, PANEL_LEFT, PANEL_GAP, PANEL_BOTTOM, FIGURE_TOP, ROW_TOP = 5.0, 0.75, 0.25, 0.6, 0.75, 0.4
PANEL_MAX_WIDTH, BELOW_MAX_WIDTH, ROW_MAX_WIDTH = 6.0, 2.6, 14.0


def panel_layout(boxes: list[tuple[float, float, bool]], *, colour_bar: bool
                 ) -> tuple[tuple[float, float], list[tuple[float, float, float, float]],
                            tuple[float, float, float, float]]:
    """Where `render_fibers` puts its panels: every view at its true aspect, in rows.

    `boxes`: per panel the view box's width and height (any unit) and whether it is the
    view from below. A tall view (a hanging tress) gets the full panel height, a wide one
    (a fly-away tress) at most `PANEL_MAX_WIDTH` inches, the view from below at most
    `BELOW_MAX_WIDTH`; panels fill a row up to `ROW_MAX_WIDTH` inches (always at least
    one), then start the next row, so a wide scene is drawn two rows high (two views each)
    instead of one long strip. Returns the figure size (inches), each panel's rectangle
    and the colour bar's (figure fractions: left, bottom, width, height), right of the
    widest row, centred on the rows, at most 0.8 of a panel height long.
    """
    sizes = []
    for du, dv, below in boxes:
        du, dv = max(float(du), 1e-12), max(float(dv), 1e-12)
        w = min(PANEL_HEIGHT * du / dv, BELOW_MAX_WIDTH if below else PANEL_MAX_WIDTH)
        sizes.append((w, min(w * dv / du, PANEL_HEIGHT)))
    rows: list[list[tuple[float, float]]] = [[]]
    for w, h in sizes:
        used = sum(PANEL_LEFT + a + PANEL_GAP for a, _ in rows[-1])
        if rows[-1] and used + PANEL_LEFT + w + PANEL_GAP > ROW_MAX_WIDTH:
            rows.append([])
        rows[-1].append((w, h))
    row_h = [max(h for _, h in r) for r in rows]
    cbar = 1.3 if colour_bar else 0.2
    row_w = max(sum(PANEL_LEFT + w + PANEL_GAP for w, _ in r) for r in rows)
    width = row_w + cbar
    height = FIGURE_TOP + sum(row_h) + PANEL_BOTTOM * len(rows) + ROW_TOP * (len(rows) - 1)
    rects = []
    top = height - FIGURE_TOP
    for r, hr in zip(rows, row_h, strict=True):
        base = top - hr  # the row's panels centred on its height
        x = 0.0
        for w, h in r:
            x += PANEL_LEFT
            rects.append((x / width, (base + 0.5 * (hr - h)) / height, w / width, h / height))
            x += w + PANEL_GAP
        top = base - PANEL_BOTTOM - ROW_TOP
    span_lo, span_hi = PANEL_BOTTOM, height - FIGURE_TOP
    long = min(0.8 * (span_hi - span_lo), 0.8 * PANEL_HEIGHT)
    cb = ((row_w + 0.1) / width, (0.5 * (span_lo + span_hi) - 0.5 * long) / height, 0.18 / width, long / height)
    return (width, height), rects, cb


def _box(parts: list[FloatArray]) -> tuple[FloatArray, FloatArray]:
    pts = np.concatenate([p.reshape(-1, 3) for p in parts])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.04 * float(np.max(hi - lo) or 1.0)
    return lo - pad, hi + pad


def render_fibers(
    path: Path,
    nodes: FloatArray,
    *,
    title: str = "",
    values: FloatArray | None = None,
    rest_nodes: FloatArray | None = None,
    head: tuple[FloatArray, NDArray[np.int64]] | None = None,
    limits: tuple[FloatArray, FloatArray] | None = None,
    max_fibers: int = 3000,
    max_segments: int = 40000,
    color: FloatArray | None = None,
    value_limits: tuple[float, float] | None = None,
) -> None:
    """Write a PNG of the fibers: front, side and from-below views.

    Parameters
    ----------
    path : Path
        PNG file to write.
    nodes : (F, n+1, 3) float64
        Node positions, m (NaN padding allowed).
    title : str
        Figure title (the run puts the charge, humidity and mean |E| here).
    values : (F, n+1) float64, optional
        |E| per node, V/m: segments coloured on a log scale with a colour bar in kV/m.
        Without it the fibers are drawn in one hair colour.
    rest_nodes : (F, n+1, 3) float64, optional
        The uncharged rest state, drawn (grey) in its own front view before the others.
    head : (vertices (V, 3) m, faces (T, 3)), optional
        The head surface, drawn as a grey silhouette behind the hair.
    limits : ((3,), (3,)), optional
        Fixed lower and upper corners of the view box, m (default: the hair, rest state
        and head, cropped with a 4 % margin).
    max_fibers : int
        At most this many fibers are drawn (evenly subsampled).
    max_segments : int
        At most about this many line segments per view (every k-th node kept).
    color : (F,) float64, optional
        A scalar per fiber instead of `values` (drawn with viridis, no colour bar).
    value_limits : (float, float), optional
        Fixed ends of the |E| colour scale, V/m (default: the 1st and 99.5th percentile of
        the drawn segments' |E|), so that several runs' pictures share one scale.
    """
    mpl = require("matplotlib")
    mpl.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.colors import LogNorm, Normalize

    nodes = np.asarray(nodes, dtype=np.float64)
    nf = nodes.shape[0]
    idx = np.linspace(0, nf - 1, min(nf, max_fibers)).astype(int) if nf else np.zeros(0, int)
    # at most `max_segments` coloured segments per view: every `stride`-th node (and its value)
    stride = max(1, int(np.ceil(len(idx) * max(nodes.shape[1] - 1, 1) / max_segments)))
    keep = np.unique(np.r_[np.arange(0, nodes.shape[1], stride), nodes.shape[1] - 1])
    sub = nodes[idx][:, keep]
    vals = None if values is None else np.asarray(values, dtype=np.float64)[idx][:, keep]
    if color is not None and vals is None:
        vals = np.repeat(np.asarray(color, dtype=float)[idx][:, None], nodes.shape[1], axis=1)
    seg, sval = _segments(sub, vals)
    rest = None if rest_nodes is None else np.asarray(rest_nodes, dtype=np.float64)[idx]
    if limits is None:
        parts = [sub] + ([rest] if rest is not None else [])
        if head is not None:  # the head, cropped to the height of the hair
            hv = np.asarray(head[0])
            parts.append(hv[hv[:, 2] >= np.nanmin(sub[..., 2]) - 0.02])
        lo, hi = _box(parts)
    else:
        lo, hi = (np.asarray(v, dtype=float) for v in limits)
    norm: Any = None
    cmap = "viridis"
    if sval is not None and values is not None:
        pos = sval[np.isfinite(sval) & (sval > 0)] / 1e3
        if value_limits is not None:
            vmin, vmax = (float(v) / 1e3 for v in value_limits)
        else:
            vmin, vmax = (np.percentile(pos, [1, 99.5]) if pos.size else (1.0, 10.0))
        norm = LogNorm(vmin=max(vmin, vmax * 1e-4), vmax=max(vmax, vmin * 1.01))
        cmap = "plasma"
    elif sval is not None:
        norm = Normalize(vmin=float(np.nanmin(sval)), vmax=float(np.nanmax(sval)) or 1.0)

    panels = ([("rest", "front")] if rest is not None else []) + [("run", "front"), ("run", "side"),
                                                                       ("run", "below")]
    sizes = []
    for _, v in panels:
        du, dv = hi[VIEWS[v][0]] - lo[VIEWS[v][0]], hi[VIEWS[v][1]] - lo[VIEWS[v][1]]
        sizes.append((du, dv, v == "below"))
    (width, height), rects, cbar_rect = panel_layout(sizes, colour_bar=values is not None)
    fig = plt.figure(figsize=(width, height))
    axes = [fig.add_axes(r) for r in rects]
    mappable = None
    for ax, (which, view) in zip(axes, panels, strict=True):
        i, j, d, sign, name = VIEWS[view]
        if head is not None:
            hv, hf = np.asarray(head[0]), np.asarray(head[1])
            tri = hv[hf][:, :, [i, j]] * 100
            ax.add_collection(PolyCollection(list(tri), facecolors="0.85", edgecolors="none", zorder=0))
        if which == "rest":
            assert rest is not None  # one grey polyline per fiber
            rest_lines = [f[np.isfinite(f).all(axis=1)][:, [i, j]] * 100 for f in rest]
            lc = LineCollection(rest_lines, colors=REST_COLOUR, linewidths=0.5, alpha=0.8, zorder=1)
        else:
            # far to near in DEPTH_SLABS slabs, one polyline per slab and colour level
            depth = sign * seg[:, :, d].mean(axis=1)
            c = None if sval is None else sval / (1e3 if values is not None else 1.0)
            keys = np.zeros(len(seg), np.int64) if c is None else _lut_keys(c, norm, plt.get_cmap(cmap).N)
            lines, member = _grouped_lines(seg[:, :, [i, j]] * 100, depth, keys, DEPTH_SLABS)
            if c is not None:
                lc = LineCollection(lines, array=c[member], cmap=cmap, norm=norm, linewidths=0.6, zorder=1)
                mappable = lc
            else:
                lc = LineCollection(lines, colors=HAIR_COLOUR, linewidths=0.5, alpha=0.8, zorder=1)
        ax.add_collection(lc)
        ax.set_xlim(lo[i] * 100, hi[i] * 100)
        ax.set_ylim(lo[j] * 100, hi[j] * 100)
        if view == "below":
            ax.invert_xaxis()  # seen from below, +x is to the left
        ax.set_aspect("equal", adjustable="datalim" if view == "below" else "box")
        ax.set_xlabel("xyz"[i] + " (cm)")
        ax.set_ylabel("xyz"[j] + " (cm)")
        ax.set_title(("uncharged rest state, " if which == "rest" else "") + name, fontsize=10)
    if mappable is not None and values is not None:
        cax = fig.add_axes(cbar_rect)
        _plain_log_colorbar(fig.colorbar(mappable, cax=cax, label="|E| at the fibers (kV/m, log scale)"))
    if title:
        fig.suptitle(title, fontsize=10, wrap=True, y=1 - 0.15 / height, va="top")
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- field slice
def slice_plane(fmap: FieldMap, probes: Mapping[str, FloatArray] | None = None) -> tuple[int, int]:
    """The slice's normal axis and grid index.

    Without probes: the mid-plane spanned by the two longest box axes. With probes: the
    plane through the longest box axis and the direction to the first probe (a tress
    along z with a fieldmeter along +y gives the y-z plane), at the probe.
    """
    ext = fmap.spacing * (np.array(fmap.shape) - 1)
    if not probes:
        normal = int(np.argmin(ext))
        return normal, fmap.shape[normal] // 2
    p = np.asarray(next(iter(probes.values())), dtype=float)
    centre = np.asarray(fmap.origin) + 0.5 * ext
    longest = int(np.argmax(ext))
    others = [a for a in range(3) if a != longest]
    off = np.abs(p - centre)
    towards = max(others, key=lambda a: off[a])
    normal = next(a for a in others if a != towards)
    k = int(np.clip(round((p[normal] - fmap.origin[normal]) / fmap.spacing[normal]), 0, fmap.shape[normal] - 1))
    return normal, k


def render_slice(
    path: Path,
    fmap: FieldMap,
    *,
    charges_at: FloatArray | None = None,
    probes: Mapping[str, FloatArray] | None = None,
    title: str = "",
) -> None:
    """PNG of |E| (log scale, kV/m) and potential contours on a plane of the field map.

    Parameters
    ----------
    path : Path
        PNG file to write.
    fmap : FieldMap
        The map; the plane is chosen by `slice_plane`.
    charges_at : (N, 3) float64, optional
        Charge positions, drawn as dots within half a grid cell of the plane.
    probes : mapping name -> (3,) float64, optional
        Probe points, m: drawn and labelled; the plane passes through the first.
    title : str
        Figure title.
    """
    require("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import patheffects
    from matplotlib.colors import LogNorm

    normal, k = slice_plane(fmap, probes)
    u, v = [i for i in range(3) if i != normal]
    ext = fmap.spacing * (np.array(fmap.shape) - 1)
    mag = np.take(np.linalg.norm(fmap.field, axis=-1), k, axis=normal) / 1e3
    pot = np.take(fmap.potential, k, axis=normal)
    ax_u, ax_v = fmap.axes()[u], fmap.axes()[v]
    names = "xyz"
    aspect = ext[u] / ext[v] if ext[v] > 0 else 1.0
    h = 7.0
    fig, ax = plt.subplots(figsize=(min(max(h * aspect + 2.0, 4.5), 14), h), dpi=110, constrained_layout=True)
    pos = mag[mag > 0]
    lo_, hi_ = (np.percentile(pos, [0.5, 99.8]) if pos.size else (1e-3, 1.0))
    im = ax.pcolormesh(ax_u * 100, ax_v * 100, np.maximum(mag, lo_).T, shading="auto", cmap="magma",
                       norm=LogNorm(vmin=lo_, vmax=max(hi_, lo_ * 1.01)))
    _plain_log_colorbar(fig.colorbar(im, ax=ax, label="|E| (kV/m, log scale)", shrink=0.9))
    if np.ptp(pot) > 0:
        cs = ax.contour(ax_u * 100, ax_v * 100, pot.T, levels=10, colors="w", linewidths=0.5, alpha=0.7)
        ax.clabel(cs, fontsize=6, fmt="%.0f V")
    plane = fmap.axes()[normal][k]
    if charges_at is not None:
        near = np.abs(charges_at[:, normal] - plane) <= 0.5 * fmap.spacing[normal]
        ax.plot(charges_at[near, u] * 100, charges_at[near, v] * 100, ".", color="c", ms=0.6, alpha=0.35,
                label="tracers near the plane")
    for name, p in (probes or {}).items():
        p = np.asarray(p, dtype=float)
        ax.plot(p[u] * 100, p[v] * 100, "o", mfc="none", mec="lime", ms=9, mew=1.5)
        ax.annotate(name, (p[u] * 100, p[v] * 100), xytext=(-8, 10), textcoords="offset points", color="lime",
                    fontsize=8, ha="right",  # a dark outline: readable over the bright field near the hair
                    path_effects=[patheffects.withStroke(linewidth=2.5, foreground="black")])
    ax.set_xlabel(f"{names[u]} (cm)")
    ax.set_ylabel(f"{names[v]} (cm)")
    ax.set_aspect("equal")
    ax.set_xlim(ax_u[0] * 100, ax_u[-1] * 100)
    ax.set_ylim(ax_v[0] * 100, ax_v[-1] * 100)
    where = f"Coulomb field on the plane {names[normal]} = {plane * 100:.2f} cm"
    ax.set_title(f"{title}\n{where}" if title else where, fontsize=9)
    fig.savefig(path)
    plt.close(fig)
