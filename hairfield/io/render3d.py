"""The 3D picture of a run, ``fibers_3d.png``: pyvista (vtk) off screen, fibers coloured by |E|.

Optional twice over: pyvista is the ``viz`` extra, and an off-screen OpenGL context (EGL,
OSMesa, or an X server such as Xvfb) must be had. `offscreen_available` finds out once per
process, with a 2 x 2 pixel render (about 0.5 s, measured); where either is missing the
run draws only the matplotlib views (`hairfield.io.render`, ``fibers.png``), says so at
INFO and never fails because of it. pyvista and vtk are imported only here.
"""

from __future__ import annotations

import logging
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

#: the camera looks at the hair from the front (-y), a little from the side (+x) and above
VIEW_DIRECTION = (0.55, -1.0, 0.3)
HAIR_COLOUR = "#7a4a24"
HEAD_COLOUR = "#d9c3b0"


def _quiet_vtk() -> None:
    """VTK's own log to stderr only for errors (its 'bad X server connection' before EGL is a warning)."""
    from vtkmodules.vtkCommonCore import vtkLogger, vtkObject

    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    vtkObject.GlobalWarningDisplayOff()


@lru_cache(maxsize=1)
def offscreen_available() -> tuple[bool, str]:
    """Whether a 3D picture can be drawn here, and why not: pyvista importable and an off-screen render working.

    Returns
    -------
    (bool, str)
        ``(True, window class)`` or ``(False, the reason)``; cached for the process.
    """
    import importlib.util

    if importlib.util.find_spec("pyvista") is None:
        return False, "pyvista is not installed (pip install 'hairfield[viz]')"
    try:
        _quiet_vtk()
        import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL render window)
        from vtkmodules.vtkRenderingCore import vtkRenderer, vtkRenderWindow

        win = vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetSize(2, 2)
        win.AddRenderer(vtkRenderer())
        win.Render()
        ok, name = bool(win.SupportsOpenGL()), str(win.GetClassName())
        win.Finalize()
    except Exception as err:  # a missing GL library, a driver that refuses: no 3D picture, never a failed run
        return False, f"no off-screen OpenGL ({type(err).__name__}: {err})"
    if not ok:
        return False, f"no off-screen OpenGL ({name} does not support OpenGL here)"
    return True, name


def render_fibers_3d(
    path: Path,
    nodes: FloatArray,
    *,
    values: FloatArray | None = None,
    head: tuple[FloatArray, NDArray[np.int64]] | None = None,
    title: str = "",
    window_size: tuple[int, int] | None = None,
    max_fibers: int = 5000,
) -> bool:
    """Write ``fibers_3d.png``: the fibers (coloured by |E|, log scale, kV/m) and the head surface.

    Parameters
    ----------
    path : Path
        PNG file to write.
    nodes : (F, n+1, 3) float64
        Node positions, m (NaN padding allowed).
    values : (F, n+1) float64, optional
        |E| per node, V/m; without it the fibers are drawn in one hair colour.
    head : (vertices (V, 3) m, faces (T, 3)), optional
        The head surface.
    title : str
        Text in the upper left corner.
    window_size : (width, height), optional
        Pixels; default 1000 high and as wide as the hair (and head) need, 700-1400.
    max_fibers : int
        At most this many fibers are drawn (evenly subsampled).

    Returns
    -------
    bool
        Whether the file was written. Never raises for a missing pyvista or OpenGL, or a
        failed render: it logs why at INFO and returns False (the matplotlib views stand).
    """
    ok, why = offscreen_available()
    if not ok:
        log.info("fibers_3d.png not drawn: %s; the matplotlib views (fibers.png) stand", why)
        return False
    try:
        _draw(Path(path), np.asarray(nodes, dtype=np.float64), values, head, title, window_size, max_fibers)
    except Exception as err:  # the picture is optional: the run goes on without it
        Path(path).unlink(missing_ok=True)
        log.info("fibers_3d.png not drawn (%s: %s); the matplotlib views (fibers.png) stand", type(err).__name__, err)
        return False
    return True


def _polylines(nodes: FloatArray, values: FloatArray | None, idx: NDArray[np.int64]) -> Any:
    """The fibers `idx` of `nodes` (F, n+1, 3) as pyvista PolyData, one polyline each, |E| in kV/m."""
    import pyvista as pv

    pts, lines, vals = [], [], []
    start = 0
    for f in idx:
        ok = np.isfinite(nodes[f]).all(axis=1)
        p = nodes[f][ok]
        if len(p) < 2:
            continue
        pts.append(p)
        lines.append(np.r_[len(p), start + np.arange(len(p))])
        if values is not None:
            vals.append(np.asarray(values[f], dtype=np.float64)[ok] / 1e3)
        start += len(p)
    mesh = pv.PolyData(np.concatenate(pts), lines=np.concatenate(lines))
    if values is not None:
        mesh.point_data["E_kV_per_m"] = np.concatenate(vals)
    return mesh


def _draw(path: Path, nodes: FloatArray, values: FloatArray | None, head: tuple[FloatArray, NDArray[np.int64]] | None,
          title: str, window_size: tuple[int, int] | None, max_fibers: int) -> None:
    import pyvista as pv

    nf = nodes.shape[0]
    idx = np.unique(np.linspace(0, nf - 1, min(nf, max_fibers)).astype(np.int64))
    hair = _polylines(nodes, values, idx)
    surf = None
    if head is not None:
        faces = np.asarray(head[1], dtype=np.int64)
        surf = pv.PolyData(np.asarray(head[0], dtype=np.float64),
                           faces=np.column_stack([np.full(len(faces), 3), faces]).ravel())
    b = np.asarray(hair.bounds if surf is None else pv.merge([hair, surf]).bounds).reshape(3, 2)
    ext = b[:, 1] - b[:, 0]
    if window_size is None:  # as wide as the view needs: a hanging tress is tall and narrow
        across = float(np.hypot(ext[0], ext[1]))
        window_size = (int(np.clip(1000 * across / max(float(ext[2]), 1e-9) + 350, 700, 1400)), 1000)
    p = pv.Plotter(off_screen=True, window_size=list(window_size))
    try:
        p.set_background("white")
        if surf is not None:
            p.add_mesh(surf, color=HEAD_COLOUR, smooth_shading=True, specular=0.2)
        if values is not None:
            e = hair.point_data["E_kV_per_m"]
            pos = e[np.isfinite(e) & (e > 0)]
            lo, hi = (np.percentile(pos, [1, 99.5]) if pos.size else (1.0, 10.0))
            lo, hi = max(float(lo), float(hi) * 1e-4), max(float(hi), float(lo) * 1.01)
            p.add_mesh(hair, scalars="E_kV_per_m", cmap="plasma", log_scale=True, clim=[lo, hi], line_width=2,
                       render_lines_as_tubes=True,
                       scalar_bar_args={"title": "field at the fibers\n(kV/m, log)", "color": "black",
                                        "vertical": True, "position_x": 0.8, "position_y": 0.15,
                                        "title_font_size": 16, "label_font_size": 14})
        else:
            p.add_mesh(hair, color=HAIR_COLOUR, line_width=2, render_lines_as_tubes=True)
        if title:
            p.add_text(title, position="upper_left", font_size=9, color="black")
        # frame the hair (with the head where there is one), from the front, a little from the side
        p.view_vector(VIEW_DIRECTION, viewup=(0.0, 0.0, 1.0))
        p.reset_camera(bounds=b.ravel().tolist())
        # reset_camera fits the bounding sphere: a tall tress leaves wide margins
        p.camera.zoom(1.25)  # type: ignore[no-untyped-call]
        p.screenshot(str(path))
    finally:
        p.close()
