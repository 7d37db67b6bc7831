"""The real client: ParaView reads the FEM files and renders |E| with the fibers (issue 6, Sec. 6).

Writes the FEM potential and field of the paper's tress (``potential.xdmf``,
``field.xdmf``) and the fibers (``fibers.vtp``), then runs ParaView's ``pvbatch`` under
``xvfb-run``: the Xdmf3 reader opens the field (absolute paths: the reader mis-resolves
relative HDF5 paths when its working folder differs), a Calculator forms |E|, a Slice
through the tress shows it on a log colour scale with the fibers on top, and the PNG is
saved. Debian packages: ``paraview``, ``python3-paraview`` (``paraview.simple`` for
pvbatch), ``xvfb``.

    python validation/paraview_check.py
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import output_dir  # noqa: E402

log = logging.getLogger("paraview_check")
#: tries of pvbatch when its X window cannot be made
X_ATTEMPTS = 3

PVSCRIPT = r"""
import json, sys
from paraview.simple import *
args = json.loads(sys.argv[1])
field = Xdmf3ReaderS(registrationName="field", FileName=[args["field"]])
pot = Xdmf3ReaderS(registrationName="potential", FileName=[args["potential"]])
field.UpdatePipeline(0.0)
pot.UpdatePipeline(0.0)
calc = Calculator(Input=field, ResultArrayName="absE", Function="mag(field)")
slc = Slice(Input=calc)
slc.SliceType = "Plane"
slc.SliceType.Origin = args["center"]
slc.SliceType.Normal = [1.0, 0.0, 0.0]
fibers = XMLPolyDataReader(FileName=[args["fibers"]])
view = CreateView("RenderView")
view.ViewSize = [900, 900]
for k, v in (("UseColorPaletteForBackground", 0), ("BackgroundColorMode", "Single Color")):
    try:
        setattr(view, k, v)
    except Exception:
        pass
view.Background = [1, 1, 1]
try:
    view.OrientationAxesVisibility = 0
except Exception:
    pass
d = Show(slc, view)
ColorBy(d, ("POINTS", "absE"))
lut = GetColorTransferFunction("absE")
lut.UseLogScale = 1
lut.RescaleTransferFunction(args["emin"], args["emax"])
d.SetScalarBarVisibility(view, True)
f = Show(fibers, view)
f.ColorArrayName = ["POINTS", ""]
f.LineWidth = 1.5
f.AmbientColor = [0.1, 0.1, 0.1]
f.DiffuseColor = [0.1, 0.1, 0.1]
Render(view)
c = args["center"]
view.CameraPosition = [c[0] + 0.6, c[1], c[2]]
view.CameraFocalPoint = c
view.CameraViewUp = [0.0, 0.0, 1.0]
view.CameraParallelProjection = 1
view.CameraParallelScale = 0.17
Render(view)
SaveScreenshot(args["png"], view, ImageResolution=[900, 900])
rng = slc.PointData["absE"].GetRange()
fi, pi = field.GetDataInformation(), pot.GetDataInformation()
info = {"field_arrays": list(field.PointData.keys()), "potential_arrays": list(pot.PointData.keys()),
        "points": fi.GetNumberOfPoints(), "cells": fi.GetNumberOfCells(), "potential_cells": pi.GetNumberOfCells(),
        "slice_absE_range": list(rng)}
with open(args["info"], "w") as fh:
    json.dump(info, fh)
"""


def tools() -> tuple[str | None, str | None]:
    """Paths of pvbatch and xvfb-run (None when missing)."""
    return shutil.which("pvbatch"), shutil.which("xvfb-run")


def write_inputs(folder: Path) -> dict:
    """Solve the paper's tress (P2, coarse patch) and write the files ParaView reads."""
    from fem_vs_coulomb import tress_charges

    from hairfield.fem.io import write_fem_files
    from hairfield.fem.mesh import MeshSpec, build_mesh
    from hairfield.fem.solve import solve
    from hairfield.io.vtk import write_vtp
    from hairfield.pipeline.runner import run as run_scene

    pos, q = tress_charges()
    nodes = run_scene(None).nodes
    c = pos.mean(axis=0)
    spec = MeshSpec(
        center=tuple(c),
        outer_radius=0.5,
        charge_points=pos,
        mesh_size=0.006,
        probe_mesh_size=0.01,
        grading=0.25,
        outer_size=0.0625,
    )
    s = solve(build_mesh(spec, cache_dir=folder / "cache"), pos, q, degree=2)
    files = write_fem_files(folder, s.phi, field_space="P1", vtx=False)
    write_vtp(folder / "fibers.vtp", [f[np.isfinite(f).all(axis=1)] for f in nodes])
    e = np.linalg.norm(s.evaluate(c[None] + np.array([[0.0, 0.13, 0.0]]))[1], axis=1)[0]
    return {
        "field": str(files["field"].resolve()),
        "potential": str(files["potential"].resolve()),
        "fibers": str((folder / "fibers.vtp").resolve()),
        "center": c.tolist(),
        "E_13cm": float(e),
        "cells": s.cells,
    }


def run(resolution: str = "coarse") -> dict:
    """Write the files, render with pvbatch under xvfb-run, and check the PNG."""
    pvbatch, xvfb = tools()
    if pvbatch is None or xvfb is None:
        raise FileNotFoundError("pvbatch and xvfb-run are needed: apt-get install paraview python3-paraview xvfb")
    work = Path(tempfile.mkdtemp(prefix="hairfield-pv-"))
    args = write_inputs(work)
    out = output_dir("paraview_check")
    png = out / "paraview_slice.png"
    args.update(
        {
            "png": str(png.resolve()),
            "info": str((work / "info.json").resolve()),
            "emin": max(args["E_13cm"] / 10, 1.0),
            "emax": args["E_13cm"] * 100,
        }
    )
    (work / "render.py").write_text(PVSCRIPT)
    xlog = work / "xvfb.log"  # the X server's own messages, for the error below
    cmd = [xvfb, "-a", "-e", str(xlog), "-s", "-screen 0 1280x1024x24", pvbatch, str((work / "render.py").resolve()),
           json.dumps(args)]
    for attempt in range(X_ATTEMPTS):
        t = time.perf_counter()  # the render time reported is that of the last try
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd="/")
        if (p.returncode == 0 or "vtkXOpenGLRenderWindow::CreateAWindow" not in p.stderr
                or attempt + 1 == X_ATTEMPTS):
            break
        # the X window could not be made (SIGABRT in CreateAWindow) before anything was
        # read: seen in 2 of about 10 fresh clones' `make test`, once in both of two
        # tries; every rerun alone passed (6 of 6 measured)
        log.warning("pvbatch could not open an X window (try %d of %d)", attempt + 1, X_ATTEMPTS)
        time.sleep(2.0)
    seconds = time.perf_counter() - t
    if p.returncode != 0 or not png.is_file():
        xmsg = xlog.read_text(errors="replace")[-1000:] if xlog.is_file() else ""
        raise RuntimeError(f"pvbatch failed ({p.returncode}): {p.stderr[-2000:]}\nXvfb: {xmsg}")
    info = json.loads((work / "info.json").read_text())
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    rgb = img[..., :3]
    nonwhite = float((rgb.min(axis=2) < 0.95).mean())
    colours = int(len(np.unique((rgb * 31).astype(np.int32).reshape(-1, 3), axis=0)))
    return {
        "png": str(png),
        "pvbatch_seconds": seconds,
        "nonwhite_fraction": nonwhite,
        "colours": colours,
        "shape": list(img.shape),
        **info,
        "cells_written": args["cells"],
    }


def main(resolution: str = "coarse") -> int:
    r = run(resolution)
    d = output_dir("paraview_check")
    rep = [
        "# ParaView reads the FEM files",
        "",
        f"pvbatch (under xvfb-run) opened `field.xdmf` and `potential.xdmf` with the Xdmf3 reader (absolute paths): "
        f"arrays {r['field_arrays']} and {r['potential_arrays']}, {r['points']:,} points, {r['cells']:,} cells "
        f"(written: {r['cells_written']:,}). "
        f"Slice |E| range {r['slice_absE_range'][0]:.3g}-{r['slice_absE_range'][1]:.3g} V/m. "
        f"Rendered in {r['pvbatch_seconds']:.1f} s: {r['shape'][1]} x {r['shape'][0]} px, "
        f"{100 * r['nonwhite_fraction']:.0f} % non-white, {r['colours']} colours.",
        "",
        "![slice](paraview_slice.png)",
    ]
    (d / "report.md").write_text("\n".join(rep) + "\n")
    print((d / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "coarse"))
