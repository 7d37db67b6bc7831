"""The VTK files open in the tools users have: pyvista (vtk) reads every file of `hairfield.io.vtk`.

pyvista is optional for users (the `viz` extra); `make venv` installs it, so the default test
environment runs this test; elsewhere it skips.
"""

import numpy as np
import pytest

from hairfield.io.vtk import write_points_vtp, write_surface_vtp, write_vti, write_vtp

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
