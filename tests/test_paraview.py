"""ParaView (pvbatch) opens every file a run writes (issue 22): a small real run, its folder walked.

`validation/paraview_check.py` runs a small charged tress with a head, a field grid and the
FEM through `hairfield.run`, and pvbatch opens every ``.vtp``, ``.vti``, ``.vtu`` and
``.xdmf`` it finds there; each reading is compared with pyvista's (VTK) or meshio's (XDMF).
Skips without pvbatch/xvfb-run (``.ci/run`` installs them) or the FEM packages.
"""

from pathlib import Path

import numpy as np
import pytest

from .conftest import load_validation

pytest.importorskip("gmsh")
pytest.importorskip("pyvista")

pytestmark = [pytest.mark.slow, pytest.mark.paraview, pytest.mark.fem]

#: what the small scene must write (head, charge, grid, FEM): the walk finds at least these
EXPECTED = {"fibers.vtp", "tracers.vtp", "head.vtp", "field.vti", "fem/fields.vtu", "fem/field.xdmf",
            "fem/potential.xdmf"}


def test_paraview_opens_every_vtk_and_xdmf_file_a_run_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    mod = load_validation("paraview_check")
    pv, xvfb = mod.tools()
    if pv is None or xvfb is None:
        pytest.skip("pvbatch/xvfb-run not installed (apt-get install paraview xvfb; .ci/run installs them)")
    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    res = mod.write_run(out)
    assert res.converged
    files = mod.vtk_files(out)
    # the walk finds exactly the VTK/XDMF files the run says it wrote, and those include every kind
    assert files == sorted(f for f in res.summary["files"] if f.endswith(mod.SUFFIXES))
    assert EXPECTED <= set(files), EXPECTED - set(files)

    seen = mod.open_every_file(out)
    assert set(files) <= set(seen)
    for f in files:
        p, ref = seen[f], mod.reference_reading(out / f)
        assert p["opened"], (f, p)
        assert p["points"] > 0 and p["cells"] > 0, (f, p)
        assert (p["points"], p["cells"]) == (ref["points"], ref["cells"]), f
        for assoc in ("point", "cell"):
            assert sorted(p["arrays"][assoc]) == sorted(ref["arrays"][assoc]), (f, assoc)
            for name, a in ref["arrays"][assoc].items():
                b = p["arrays"][assoc][name]
                assert b["components"] == a["components"], (f, name)
                # XDMF: ParaView reads the float64 HDF5 as float32 (~6e-8), VTK files exactly
                scale = np.abs(a["range"]).max()
                np.testing.assert_allclose(b["range"], a["range"], rtol=0, atol=1e-6 * scale, err_msg=f"{f} {name}")
        assert mod.agreement(p, ref) == []
    # the arrays a user colours by are there (names from docs/outputs.md)
    assert {"E_magnitude", "arc_length", "fiber"} <= set(seen["fibers.vtp"]["arrays"]["point"])
    assert seen["field.vti"]["arrays"]["point"]["field"]["components"] == 3
    assert set(seen["fem/fields.vtu"]["arrays"]["point"]) == {"potential", "field"}
    # a VTX folder (P2 potential, DOLFINx with ADIOS2) is opened where ParaView has the reader, else says why
    for f in mod.vtx_folders(out):
        assert seen[f]["opened"] and seen[f]["points"] > 0 or "ADIOS2VTXReader" in seen[f]["error"], seen[f]
