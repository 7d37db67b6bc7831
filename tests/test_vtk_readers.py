"""The VTK files open in the tools users have: pyvista (vtk) reads every file of `hairfield.io.vtk`.

pyvista is optional for users (the `viz` extra); `make venv` installs it, so the default test
environment runs this test; elsewhere it skips.
"""

import importlib.util

import numpy as np
import pytest

from hairfield.io.vtk import (
    read_polydata,
    read_vti,
    read_vtu,
    write_points_vtp,
    write_surface_vtp,
    write_vti,
    write_vtp,
)

from .conftest import load_validation

pv = pytest.importorskip("pyvista")


def test_pyvista_reads_fibers_tracers_surface_and_grid(tmp_path):
    rng = np.random.default_rng(0)
    fibers = [rng.normal(size=(n, 3)) for n in (5, 8, 3)]
    write_vtp(tmp_path / "f.vtp", fibers, {"fiber": np.repeat(np.arange(3, dtype=np.int32), [5, 8, 3]),
                                           "force": [rng.normal(size=(len(f), 3)) for f in fibers]},
              cell_data={"fiber": np.arange(3, dtype=np.int32)})
    m = pv.read(tmp_path / "f.vtp")
    assert m.n_points == 16 and m.n_lines == 3
    assert m.point_data["fiber"].dtype == np.int32 and m.point_data["force"].shape == (16, 3)
    np.testing.assert_array_equal(m.points, np.concatenate(fibers))
    np.testing.assert_array_equal(m.cell_data["fiber"], [0, 1, 2])

    pts = rng.normal(size=(7, 3))
    t = pv.read(write_points_vtp(tmp_path / "t.vtp", pts, {"charge": rng.normal(size=7)}))
    assert t.n_verts == 7 and t.point_data["charge"].shape == (7,)

    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    s = pv.read(write_surface_vtp(tmp_path / "s.vtp", v, faces))
    assert s.n_cells == 4 and s.is_all_triangles

    pot = rng.normal(size=(3, 4, 5))  # C order, x slowest
    g = pv.read(write_vti(tmp_path / "g.vti", origin=(0, 0, 0), spacing=(1, 2, 3), shape=(3, 4, 5),
                          point_data={"potential": pot}))
    assert tuple(g.dimensions) == (3, 4, 5)
    # pyvista's point (i, j, k) is VTK's x-fastest index i + 3 (j + 4 k)
    assert g.point_data["potential"][1 + 3 * (2 + 4 * 3)] == pot[1, 2, 3]


def _package_reading(path):
    """(points, cells, point data, cell data) by the package's own reader; VTI data in pyvista's x-fastest order."""
    if path.suffix == ".vti":
        d = read_vti(path)
        n = int(np.prod(d["shape"]))
        pd = {k: v.transpose(2, 1, 0, *range(3, v.ndim)).reshape(n, *v.shape[3:]) for k, v in d["point_data"].items()}
        return None, int(np.prod(np.array(d["shape"]) - 1)), pd, {}
    if path.suffix == ".vtu":
        d = read_vtu(path)
        return d["points"], len(d["cells"]), d["point_data"], d["cell_data"]
    d = read_polydata(path)
    cells = sum(len(d[k][1]) for k in ("verts", "lines", "polys") if k in d)
    return d["points"], cells, d["point_data"], d["cell_data"]


def test_pyvista_opens_every_vtk_file_a_run_writes(tmp_path, monkeypatch):
    """A real run (head, tracers, field grid, FEM where installed): pyvista reads each VTK file as written."""
    mod = load_validation("paraview_check")
    fem = all(importlib.util.find_spec(m) is not None for m in ("gmsh", "dolfinx"))
    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    res = mod.write_run(out, fem=fem)
    assert res.converged
    files = [f for f in mod.vtk_files(out) if not f.endswith(".xdmf")]  # XDMF: meshio and ParaView (test_paraview)
    assert files == sorted(f for f in res.summary["files"] if f.endswith((".vtp", ".vti", ".vtu")))
    expected = {"fibers.vtp", "tracers.vtp", "head.vtp", "field.vti"} | ({"fem/fields.vtu"} if fem else set())
    assert expected <= set(files), expected - set(files)
    for f in files:
        m = pv.read(out / f)
        pts, cells, pd, cd = _package_reading(out / f)
        assert m.n_points > 0 and m.n_cells == cells, f
        if pts is not None:
            np.testing.assert_array_equal(m.points, pts, err_msg=f)
        assert sorted(m.point_data.keys()) == sorted(pd) and sorted(m.cell_data.keys()) == sorted(cd), f
        for name, v in pd.items():
            assert m.point_data[name].dtype == v.dtype, (f, name)
            np.testing.assert_array_equal(m.point_data[name], v, err_msg=f"{f} {name}")
        for name, v in cd.items():
            np.testing.assert_array_equal(m.cell_data[name], v, err_msg=f"{f} {name}")
    grid = pv.read(out / "field.vti")
    d = read_vti(out / "field.vti")
    assert tuple(grid.dimensions) == d["shape"]
    np.testing.assert_array_equal(grid.origin, d["origin"])
    np.testing.assert_array_equal(grid.spacing, d["spacing"])
