"""docs/outputs.md is the output contract: every file, array (shape, dtype) and summary.json key of a run."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from hairfield.io.vtk import read_polydata, read_vti

DOC = Path(__file__).resolve().parent.parent / "docs" / "outputs.md"

SCENE = """
[hair]
layout = "tress"
count = 10
length = "8 cm"
segments = 16
curl = { radius = "4 mm", pitch = "2 cm" }
[environment]
humidity = "65 %"
[charge]
line_density = "-7.7e-4 statC/cm"
tracer_density = "330 /m"
[[probe]]
name = "fieldmeter"
from_surface = "12 cm"
along = [0, 1, 0]
[output]
grid = { resolution = 10, padding = "2 cm" }
"""
try:  # the USD file too where usd-core is installed (make venv installs it)
    import pxr  # noqa: F401

    SCENE += "usd = true\n"
    HAS_USD = True
except ImportError:
    HAS_USD = False


def _usd_arrays(path: Path) -> dict[tuple[str, str], np.ndarray]:
    """The arrays of ``fibers.usd`` as stored (dtype of the USD attribute)."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    c = UsdGeom.BasisCurves(stage.GetPrimAtPath("/hair"))
    out = {(path.name, "points"): np.asarray(c.GetPointsAttr().Get()),
           (path.name, "curveVertexCounts"): np.asarray(c.GetCurveVertexCountsAttr().Get()),
           (path.name, "widths"): np.asarray(c.GetWidthsAttr().Get())}
    for pv in UsdGeom.PrimvarsAPI(c.GetPrim()).GetPrimvarsWithValues():
        if pv.GetPrimvarName() != "widths":
            out[(path.name, f"primvars:{pv.GetPrimvarName()}")] = np.asarray(pv.Get())
    return out


def _tables() -> tuple[set[str], dict[tuple[str, str], tuple[str, str]], set[str]]:
    """(documented files, {(file, array): (shape, dtype)}, documented summary keys)."""
    files, arrays, keys = set(), {}, set()
    section = ""
    for line in DOC.read_text().splitlines():
        if line.startswith("## "):
            section = line[3:].strip()
        if not line.startswith("| `"):
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if section == "Files":
            files |= set(re.findall(r"`([^`]+)`", cells[0]))
        elif section == "Arrays":
            name = re.sub(r"`", "", cells[1])
            arrays[(cells[0].strip("`"), name)] = (cells[2], cells[3])
        elif section == "summary.json":
            keys.add(cells[0].strip("`"))
    return files, arrays, keys


def _shape_ok(doc_shape: str, shape: tuple[int, ...]) -> bool:
    return doc_shape.count(",") + (0 if doc_shape.endswith(",)") else 1) == len(shape)


@pytest.fixture(scope="module")
def charged_run(tmp_path_factory):
    from hairfield.pipeline.runner import run

    d = tmp_path_factory.mktemp("contract")
    (d / "s.toml").write_text(SCENE)
    res = run(d / "s.toml", d / "out")
    assert res.converged
    return res, d / "out", d / "s.toml"


def test_the_doc_parses_into_files_arrays_and_keys():
    files, arrays, keys = _tables()
    assert {"summary.json", "fibers.npz", "fibers.vtp", "field.vti", "fem/field.xdmf"} <= files
    assert arrays[("fibers.npz", "node_counts")] == ("(F,)", "int64")
    assert {"schema_version", "units", "files", "comparison"} <= keys


def test_every_file_of_a_charged_run_is_documented_and_planned(charged_run):
    from hairfield.pipeline.planning import plan

    res, out, scene = charged_run
    files, _, _ = _tables()
    written = res.summary["files"]
    assert sorted(p.name for p in out.iterdir()) == sorted(written)  # the summary lists the folder
    assert set(written) <= files, set(written) - files
    write = plan(scene).stage("write")
    assert write.reason == ", ".join(written)  # `hairfield check` lists exactly these files


def test_every_array_is_documented_with_its_shape_and_dtype(charged_run):
    _, out, _ = charged_run
    _, arrays, _ = _tables()
    found: dict[tuple[str, str], np.ndarray] = {}
    for name in ("fibers.npz", "tracers.npz"):
        with np.load(out / name) as z:
            found |= {(name, k): z[k] for k in z.files}
    d = read_polydata(out / "fibers.vtp")
    found |= {("fibers.vtp", f"{k} (point)"): v for k, v in d["point_data"].items()}
    found |= {("fibers.vtp", f"{k} (cell)"): v for k, v in d["cell_data"].items()}
    found |= {("tracers.vtp", k): v for k, v in read_polydata(out / "tracers.vtp")["point_data"].items()}
    found |= {("field.vti", k): v for k, v in read_vti(out / "field.vti")["point_data"].items()}
    if HAS_USD:
        found |= _usd_arrays(out / "fibers.usd")
        assert (("fibers.usd", "primvars:E_magnitude")) in found
    missing = [k for k in found if k not in arrays]
    assert not missing, f"arrays not in docs/outputs.md: {missing}"
    for key, a in found.items():
        shape, dtype = arrays[key]
        assert str(a.dtype) == dtype, (key, a.dtype, dtype)
        assert _shape_ok(shape, a.shape), (key, a.shape, shape)
    # rest_nodes is documented for charged runs and present
    assert ("fibers.npz", "rest_nodes") in found


def test_every_summary_key_is_documented_with_schema_and_units(charged_run):
    res, out, _ = charged_run
    _, _, keys = _tables()
    s = json.loads((out / "summary.json").read_text())
    assert set(s) <= keys, set(s) - keys
    assert s["schema_version"] == 2
    assert s["units"]["field"] == "V/m" and s["units"]["length"] == "m"
    c = s["comparison"]
    assert c["paper_mean_field_at_tracers"] == 13e3
    e = np.linalg.norm(s["probes"]["fieldmeter"]["field"])
    np.testing.assert_allclose(c["charge_factor"], [20e3 / e, 120e3 / e])


def test_fibers_npz_documents_its_padding(charged_run):
    res, out, _ = charged_run
    with np.load(out / "fibers.npz") as z:
        counts, nodes = z["node_counts"], z["nodes"]
    assert counts.tolist() == [17] * 10
    assert np.isfinite(nodes).all()
    np.testing.assert_array_equal(nodes, res.nodes)
