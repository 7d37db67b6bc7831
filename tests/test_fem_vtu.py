"""The FEM fields as ``fem/fields.vtu`` (issue 22 §3): vtk/pyvista read what the XDMF holds.

A unit cube with a known quadratic potential (P2, exact), so the P1 potential and the
field at the nodes (P1) or per cell (DG0) are known exactly; no gmsh, no solve.
"""

from __future__ import annotations

import numpy as np
import pytest

from hairfield.io.vtk import read_vtu, write_vtu

pv = pytest.importorskip("pyvista")


def _phi(x: np.ndarray) -> np.ndarray:
    return 3.0 * x[0] ** 2 - 2.0 * x[1] * x[2] + x[2]  # V


def _minus_grad(x: np.ndarray) -> np.ndarray:
    return np.stack([-6.0 * x[0], 2.0 * x[2], 2.0 * x[1] - 1.0])  # V/m


def test_write_vtu_round_trips_and_pyvista_reads_it(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(6, 3))
    cells = np.array([[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5]])
    pd = {"potential": rng.normal(size=6), "field": rng.normal(size=(6, 3))}
    cd = {"region": np.arange(3, dtype=np.int32)}
    write_vtu(tmp_path / "m.vtu", pts, cells, point_data=pd, cell_data=cd)
    d = read_vtu(tmp_path / "m.vtu")
    np.testing.assert_array_equal(d["points"], pts)
    np.testing.assert_array_equal(d["cells"], cells)
    assert d["types"].tolist() == [10, 10, 10]
    np.testing.assert_array_equal(d["point_data"]["field"], pd["field"])
    m = pv.read(tmp_path / "m.vtu")
    assert m.n_points == 6 and m.n_cells == 3 and set(m.celltypes) == {pv.CellType.TETRA}
    np.testing.assert_array_equal(m.point_data["potential"], pd["potential"])
    assert m.cell_data["region"].dtype == np.int32
    with pytest.raises(ValueError, match="rows"):
        write_vtu(tmp_path / "x.vtu", pts, cells, point_data={"bad": np.zeros(5)})
    with pytest.raises(ValueError, match="outside"):
        write_vtu(tmp_path / "x.vtu", pts, cells + 3)


@pytest.mark.fem
@pytest.mark.parametrize("space", ["P1", "DG0"])
def test_fem_files_include_a_vtu_that_pyvista_reads_with_the_xdmf_values(tmp_path, space):
    from hairfield.optional import import_dolfinx

    dolfinx = import_dolfinx()
    from mpi4py import MPI

    from hairfield.fem.io import read_xdmf, write_fem_files

    msh = dolfinx.mesh.create_unit_cube(MPI.COMM_WORLD, 3, 3, 3)
    V = dolfinx.fem.functionspace(msh, ("Lagrange", 2))
    phi = dolfinx.fem.Function(V)
    phi.interpolate(_phi)
    files = write_fem_files(tmp_path, phi, field_space=space, vtx=False)
    assert files["vtu"] == tmp_path / "fields.vtu"
    m = pv.read(tmp_path / "fields.vtu")  # the vtk reader of tests/test_vtk_readers.py
    assert m.n_cells == 6 * 27 and set(m.celltypes) == {pv.CellType.TETRA}
    pts = np.asarray(m.points)
    np.testing.assert_allclose(m.point_data["potential"], _phi(pts.T), atol=1e-12)
    if space == "P1":
        np.testing.assert_allclose(m.point_data["field"], _minus_grad(pts.T).T, atol=1e-10)
    else:  # the gradient of a quadratic at the cell midpoint is the cell's mean gradient
        mid = np.asarray(m.cell_centers().points)
        np.testing.assert_allclose(m.cell_data["field"], _minus_grad(mid.T).T, atol=1e-10)
    # the same values as the XDMF beside it (meshio), point by point
    xp, xpd, _ = read_xdmf(tmp_path / "potential.xdmf")
    order = np.lexsort(np.round(xp, 9).T)
    vorder = np.lexsort(np.round(pts, 9).T)
    np.testing.assert_allclose(pts[vorder], xp[order], atol=1e-14)
    np.testing.assert_allclose(np.asarray(m.point_data["potential"])[vorder], xpd["potential"].reshape(-1)[order],
                               atol=1e-12)


FEM_SCENE = """
[hair]
layout = "tress"
count = 8
length = "6 cm"
segments = 10
[charge]
line_density = "-7.7e-4 statC/cm"
[[probe]]
name = "side"
position = ["0 cm", "6 cm", "-3 cm"]
[fem]
degree = 1
probe_mesh_size = "6 mm"
[output]
png = false
"""


@pytest.mark.fem
def test_a_run_with_fem_writes_the_vtu_and_check_lists_it(tmp_path, monkeypatch):
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))
    (tmp_path / "s.toml").write_text(FEM_SCENE)
    r = run(tmp_path / "s.toml", tmp_path / "out")
    assert r.converged
    files = r.summary["files"]
    assert "fem/fields.vtu" in files
    assert plan(tmp_path / "s.toml").stage("write").reason == ", ".join(files)  # `hairfield check` lists them
    m = pv.read(tmp_path / "out" / "fem" / "fields.vtu")
    assert m.n_cells == r.summary["fem"]["cells"]
    # the FEM's own probe value beside the file's P1 field (the gradient's vertex interpolant) at the probe
    pr = r.summary["probes"]["side"]
    e = np.asarray(pv.PolyData(np.array([pr["position"]])).sample(m).point_data["field"])[0]
    ref = np.asarray(pr["fem"]["field"])
    assert np.linalg.norm(e - ref) < 0.1 * np.linalg.norm(ref), (e, ref)
    phi = float(np.asarray(pv.PolyData(np.array([pr["position"]])).sample(m).point_data["potential"])[0])
    assert phi == pytest.approx(pr["fem"]["potential"], rel=1e-2)
