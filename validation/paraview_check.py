"""The real client: ParaView reads the FEM files and renders |E| with the fibers (issue 6, Sec. 6).

Writes the FEM potential and field of the paper's tress (``potential.xdmf``,
``field.xdmf``) and the fibers (``fibers.vtp``), then runs ParaView's ``pvbatch`` under
``xvfb-run``: the Xdmf3 reader opens the field (absolute paths: the reader mis-resolves
relative HDF5 paths when its working folder differs), a Calculator forms |E|, a Slice
through the tress shows it on a log colour scale with the fibers on top, and the PNG is
saved. Debian packages: ``paraview``, ``python3-paraview`` (``paraview.simple`` for
pvbatch), ``xvfb``.

Second check (issue 22, "files for the tools users have"): a small charged tress with a
head, a field grid and the FEM is run through the package's own pipeline
(`hairfield.run`) into a folder, and pvbatch opens every ``.vtp``, ``.vti``, ``.vtu`` and
``.xdmf`` found there (the folder is walked: a new file type is covered without a change
here), reporting per file the reader, the points, the cells and each array's range;
`reference_reading` reads the same files with pyvista (VTK) or meshio (XDMF: pyvista's
XDMF reader crashes on DOLFINx's files) for the comparison. VTX folders (``.bp``) are
tried with ParaView's ADIOS2VTXReader where the ParaView has one.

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
from _common import md_table, output_dir  # noqa: E402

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


def _pvbatch(script: str, args: dict, work: Path, name: str, *, expect: Path) -> float:
    """Run `script` under pvbatch in xvfb-run with `args` (JSON); its seconds (last try).

    Raises RuntimeError when pvbatch fails or `expect` was not written.
    """
    pvbatch, xvfb = tools()
    if pvbatch is None or xvfb is None:
        raise FileNotFoundError("pvbatch and xvfb-run are needed: apt-get install paraview python3-paraview xvfb")
    (work / f"{name}.py").write_text(script)
    xlog = work / f"{name}-xvfb.log"  # the X server's own messages, for the error below
    cmd = [xvfb, "-a", "-e", str(xlog), "-s", "-screen 0 1280x1024x24", pvbatch, str((work / f"{name}.py").resolve()),
           json.dumps(args)]
    for attempt in range(X_ATTEMPTS):
        t = time.perf_counter()  # the time reported is that of the last try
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
    if p.returncode != 0 or not expect.is_file():
        xmsg = xlog.read_text(errors="replace")[-1000:] if xlog.is_file() else ""
        raise RuntimeError(f"pvbatch failed ({p.returncode}): {p.stderr[-2000:]}\nXvfb: {xmsg}")
    return seconds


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
    seconds = _pvbatch(PVSCRIPT, args, work, "render", expect=png)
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


#: the files pvbatch opens: every VTK XML and XDMF file of a run folder
SUFFIXES = (".vtp", ".vti", ".vtu", ".xdmf")
#: folders that are one data set (ADIOS2 VTX), tried with ADIOS2VTXReader
FOLDER_SUFFIXES = (".bp",)

PVOPEN = r"""
import json, os, sys
import paraview.simple as pvs
args = json.loads(sys.argv[1])
out = {}
for rel in args["files"]:
    path = os.path.join(args["folder"], rel)
    try:
        if rel.endswith(".xdmf"):
            r = pvs.Xdmf3ReaderS(FileName=[path])  # absolute paths (see the render check)
        elif rel.endswith(".bp"):
            if not hasattr(pvs, "ADIOS2VTXReader"):
                out[rel] = {"opened": False, "error": "this ParaView has no ADIOS2VTXReader"}
                continue
            r = pvs.ADIOS2VTXReader(FileName=path)
        else:
            r = pvs.OpenDataFile(path)
        if r is None:
            out[rel] = {"opened": False, "error": "OpenDataFile found no reader"}
            continue
        ts = r.TimestepValues if hasattr(r, "TimestepValues") else []
        ts = list(ts) if hasattr(ts, "__len__") else [ts]
        r.UpdatePipeline(ts[0] if ts else 0.0)
        info = r.GetDataInformation()
        arrays = {}
        for assoc, coll in (("point", r.PointData), ("cell", r.CellData)):
            arrays[assoc] = {}
            for name in coll.keys():
                a = coll[name]
                n = a.GetNumberOfComponents()
                arrays[assoc][name] = {"components": n, "range": [list(a.GetRange(c)) for c in range(n)]}
        out[rel] = {"opened": True, "reader": r.GetXMLName(), "vtk_class": r.SMProxy.GetVTKClassName(),
                    "data_type": info.GetDataSetTypeAsString(), "points": int(info.GetNumberOfPoints()),
                    "cells": int(info.GetNumberOfCells()), "arrays": arrays}
    except Exception as e:
        out[rel] = {"opened": False, "error": repr(e)}
with open(args["info"], "w") as fh:
    json.dump(out, fh)
"""


def small_scene(*, fem: bool = True) -> dict:
    """A small charged tress that writes every VTK/XDMF file a run can (a few seconds).

    8 curly fibers of 20 segments, the paper's charge, an ellipsoid head beside the tress
    (``head.vtp``), a 16^3 field grid (``field.vti``), tracers (``tracers.vtp``) and with
    `fem` a coarse P2 FEM solve (``fem/*.xdmf``, ``fem/fields.vtu``, ``fem/potential.bp``
    where DOLFINx has ADIOS2). No PNGs: they are not for ParaView.
    """
    scene = {
        "hair": {"layout": "tress", "count": 8, "length": "10 cm", "segments": 20,
                 "curl": {"radius": "4 mm", "pitch": "2 cm"}, "seed": 0},
        "head": {"shape": "ellipsoid", "semi_axes": ["5 cm", "5 cm", "5 cm"], "center": ["-8 cm", "0 cm", "-3 cm"],
                 "sdf_resolution": 16},
        "charge": {"line_density": "-7.7e-4 statC/cm", "tracer_density": "330 /m"},
        "probe": [{"name": "fieldmeter", "from_surface": "12 cm", "along": [0, 1, 0]}],
        "output": {"png": False, "grid": {"resolution": 16, "padding": "2 cm"}},
    }
    if fem:
        scene["fem"] = {"degree": 2, "mesh_size": "2 cm", "probe_mesh_size": "1 cm"}
    return scene


def write_run(folder: Path, *, fem: bool = True):  # type: ignore[no-untyped-def]
    """Run `small_scene` with the package's pipeline into `folder`; the RunResult."""
    import hairfield

    return hairfield.run(small_scene(fem=fem), out=folder)


def vtk_files(folder: Path) -> list[str]:
    """Every VTK XML / XDMF file under `folder` (relative, sorted): the folder walked, no list."""
    return sorted(str(q.relative_to(folder)) for q in folder.rglob("*") if q.is_file() and q.suffix in SUFFIXES)


def vtx_folders(folder: Path) -> list[str]:
    """Every ADIOS2 VTX folder (``*.bp``) under `folder`, relative, sorted."""
    return sorted(str(q.relative_to(folder)) for q in folder.rglob("*") if q.is_dir() and q.suffix in FOLDER_SUFFIXES)


def open_every_file(folder: Path) -> dict:
    """pvbatch opens every `vtk_files` (and `vtx_folders`) entry of `folder`: per file what it read.

    Returns ``{relative path: {"opened", "reader", "vtk_class", "data_type", "points",
    "cells", "arrays": {"point"|"cell": {name: {"components", "range": [[lo, hi], ...]}}}}}``
    (``{"opened": False, "error": ...}`` for a file ParaView could not open), and
    ``"_seconds"``: pvbatch's wall time.
    """
    folder = Path(folder).resolve()
    work = Path(tempfile.mkdtemp(prefix="hairfield-pvopen-"))
    info = work / "open.json"
    args = {"folder": str(folder), "files": vtk_files(folder) + vtx_folders(folder), "info": str(info)}
    seconds = _pvbatch(PVOPEN, args, work, "open", expect=info)
    out = json.loads(info.read_text())
    shutil.rmtree(work, ignore_errors=True)
    return {**out, "_seconds": seconds}


def _ranges(a: np.ndarray) -> dict:
    a = np.asarray(a)
    cols = a.reshape(len(a), -1) if a.ndim > 1 else a[:, None]
    return {"components": int(cols.shape[1]),
            "range": [[float(np.nanmin(c)), float(np.nanmax(c))] for c in cols.T.astype(np.float64)]}


def reference_reading(path: Path) -> dict:
    """What pyvista (VTK files) or meshio (XDMF) reads from `path`, in `open_every_file`'s layout."""
    path = Path(path)
    if path.suffix == ".xdmf":
        import meshio

        with meshio.xdmf.TimeSeriesReader(str(path)) as r:  # DOLFINx's XDMF is a time series
            points, cells = r.read_points_cells()
            _, pd, cd = r.read_data(0)
        return {"reader": "meshio.xdmf.TimeSeriesReader", "points": int(len(points)),
                "cells": int(sum(len(c.data) for c in cells)),
                "arrays": {"point": {k: _ranges(v) for k, v in pd.items()},
                           "cell": {k: _ranges(np.concatenate(v)) for k, v in cd.items()}}}
    import pyvista

    m = pyvista.read(path)
    return {"reader": f"pyvista.read ({type(m).__name__})", "points": int(m.n_points), "cells": int(m.n_cells),
            "arrays": {"point": {k: _ranges(m.point_data[k]) for k in m.point_data.keys()},
                       "cell": {k: _ranges(m.cell_data[k]) for k in m.cell_data.keys()}}}


def agreement(pv: dict, ref: dict, rtol: float = 1e-6) -> list[str]:
    """How ParaView's reading `pv` of a file differs from `ref` (`reference_reading`); [] when they agree.

    Same points, cells, array names and components; each component's range equal to
    `rtol` of the array's largest magnitude.
    """
    if not pv.get("opened"):
        return [f"not opened: {pv.get('error')}"]
    diff = [f"{k}: ParaView {pv[k]}, reference {ref[k]}" for k in ("points", "cells") if pv[k] != ref[k]]
    for assoc in ("point", "cell"):
        a, b = pv["arrays"][assoc], ref["arrays"][assoc]
        if sorted(a) != sorted(b):
            diff.append(f"{assoc} arrays: ParaView {sorted(a)}, reference {sorted(b)}")
            continue
        for name, r in b.items():
            p = a[name]
            if p["components"] != r["components"]:
                diff.append(f"{assoc} {name}: {p['components']} components, reference {r['components']}")
                continue
            x, y = np.array(p["range"]), np.array(r["range"])
            scale = max(float(np.abs(y).max()), np.finfo(float).tiny)
            if np.abs(x - y).max() > rtol * scale:
                diff.append(f"{assoc} {name}: range {x.tolist()}, reference {y.tolist()}")
    return diff


def range_difference(pv: dict, ref: dict) -> float:
    """The largest difference of an array range between `pv` and `ref`, relative to the array's largest magnitude.

    Over the arrays both readings have (NaN when none). ParaView's Xdmf3 reader reads
    DOLFINx's float64 HDF5 arrays as float32 (the XDMF has no ``Precision``, whose
    default is 4 bytes), so the XDMF files differ at the float32 rounding (~1e-8).
    """
    worst = float("nan")
    for assoc in ("point", "cell"):
        for name, r in ref["arrays"][assoc].items():
            p = pv.get("arrays", {}).get(assoc, {}).get(name)
            if p is None or p["components"] != r["components"]:
                continue
            x, y = np.array(p["range"]), np.array(r["range"])
            d = float(np.abs(x - y).max() / max(float(np.abs(y).max()), np.finfo(float).tiny))
            worst = d if np.isnan(worst) or d > worst else worst
    return worst


def every_file(folder: Path | None = None) -> dict:
    """The second check: run `small_scene` into `folder`, open every file with pvbatch, compare."""
    cleanup = folder is None
    base = Path(tempfile.mkdtemp(prefix="hairfield-pvrun-")) if folder is None else Path(folder)
    out = base / "run"
    t = time.perf_counter()
    res = write_run(out)
    run_seconds = time.perf_counter() - t
    seen = open_every_file(out)
    pv_seconds = seen.pop("_seconds")
    rows = []
    for rel in vtk_files(out) + vtx_folders(out):
        p = seen.get(rel, {"opened": False, "error": "not reported by pvbatch"})
        ref = reference_reading(out / rel) if rel.endswith(SUFFIXES) else None
        rows.append({"file": rel, "paraview": p, "reference": ref,
                     "differences": agreement(p, ref) if ref is not None else None,
                     "range_difference": range_difference(p, ref) if ref is not None and p.get("opened") else None})
    files = list(res.summary["files"])
    if cleanup:
        shutil.rmtree(base, ignore_errors=True)
    return {"rows": rows, "files_written": files, "converged": bool(res.converged),
            "mesh_cached": bool(res.summary.get("fem", {}).get("mesh_cached")),
            "run_seconds": run_seconds, "pvbatch_seconds": pv_seconds}


def _arrays(p: dict) -> str:
    names = [f"{n}" for n in p["arrays"]["point"]] + [f"{n} (cell)" for n in p["arrays"]["cell"]]
    return ", ".join(f"`{n}`" for n in names) or "none"


def every_file_table(r: dict) -> str:
    """The per-file table of `every_file`'s result (markdown)."""
    rows = []
    for row in r["rows"]:
        p, ref, d = row["paraview"], row["reference"], row["differences"]
        if p.get("opened"):
            agree = ("yes" if not d else "no: " + "; ".join(d)) if ref is not None else "no reference reader"
            rd = row["range_difference"]
            rows.append([f"`{row['file']}`", p["reader"], f"{p['points']:,}", f"{p['cells']:,}", _arrays(p),
                         "yes", f"{agree} ({ref['reader']})" if ref is not None else agree,
                         "-" if rd is None or rd != rd else (f"{rd:.1e}" if rd else "0 (equal)")])
        else:
            rows.append([f"`{row['file']}`", "-", "-", "-", "-", f"no: {p.get('error')}",
                         ref["reader"] if ref is not None else "-", "-"])
    return md_table(["file", "ParaView reader", "points", "cells", "arrays", "opened by pvbatch",
                     "agrees with pyvista/meshio", "largest range difference"], rows)


def main(resolution: str = "coarse") -> int:
    r = run(resolution)
    e = every_file()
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
        "",
        "## ParaView opens every file a run writes",
        "",
        f"`small_scene()` (8 fibers x 20 segments, head, 16^3 grid, coarse P2 FEM) run through `hairfield.run` in "
        f"{e['run_seconds']:.1f} s (converged: {e['converged']}; FEM mesh from the cache: {e['mesh_cached']}); "
        f"pvbatch opened every `.vtp`, `.vti`, `.vtu`, "
        f"`.xdmf` (and `.bp`) of the folder in {e['pvbatch_seconds']:.1f} s. Reference: pyvista for VTK files, "
        f"meshio for XDMF; ranges to 1e-6 of each array's largest magnitude.",
        "",
        every_file_table(e),
        "",
        f"Files the run wrote: {', '.join(f'`{f}`' for f in e['files_written'])}.",
    ]
    (d / "report.md").write_text("\n".join(rep) + "\n")
    print((d / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "coarse"))
