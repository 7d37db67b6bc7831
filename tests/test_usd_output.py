"""``[output] usd = true``: the run's fibers as USD BasisCurves, read back by ``layout = "file"``;
``[hair] up_axis`` and ``scale`` for grooms from y-up tools (issue 22 §3)."""

from __future__ import annotations

import numpy as np
import pytest

from hairfield.errors import SceneError
from hairfield.io import groom
from hairfield.io.vtk import read_vtp

pxr = pytest.importorskip("pxr", reason="make venv installs usd-core (the usd extra)")

SCENE = {
    "hair": {"layout": "tress", "count": 6, "length": "6 cm", "segments": 12,
             "curl": {"radius": "4 mm", "pitch": "2 cm"}},
    "charge": {"line_density": "-7.7e-4 statC/cm"},
    "output": {"png": False, "usd": True},
}


@pytest.fixture(scope="module")
def usd_run(tmp_path_factory):
    from hairfield.pipeline.runner import run

    out = tmp_path_factory.mktemp("usd") / "out"
    res = run(SCENE, out)
    assert res.converged
    return res, out


def test_the_run_writes_basis_curves_with_widths_arc_length_and_field(usd_run):
    res, out = usd_run
    assert "fibers.usd" in res.summary["files"]
    c = groom.read_usd_curves(out / "fibers.usd")
    assert c.up_axis == "z"
    np.testing.assert_array_equal(c.strands.counts, [13] * 6)
    np.testing.assert_allclose(c.strands.points, res.nodes.reshape(-1, 3), atol=1e-8)  # float32 at ~0.1 m
    np.testing.assert_allclose(c.widths, [res.summary["material"]["diameter"]], rtol=1e-6)
    fibers, data = read_vtp(out / "fibers.vtp")
    np.testing.assert_allclose(c.primvars["arc_length"], data["arc_length"], rtol=1e-6)
    np.testing.assert_allclose(c.primvars["E_magnitude"], data["E_magnitude"], rtol=1e-6)
    assert c.primvars["E_magnitude"].min() > 0


def test_layout_file_reads_the_runs_usd_back(usd_run):
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.pipeline.planning import plan

    res, out = usd_run
    p = plan({"hair": {"layout": "file", "path": str(out / "fibers.usd"), "segments": 12}, "output": {"png": False}})
    assert p.sizes["fibers"] == 6 and p.sizes["segments per fiber"] == 12
    _, system = system_for_scene(p.scene, p.material)
    nodes, _ = system.positions(system.rest_theta)
    # the settled fibers are the file's rest shape (equal chords: resampled onto themselves)
    np.testing.assert_allclose(system.nodes_by_fiber(nodes), res.nodes, atol=1e-6)


def test_write_usd_checks_its_arrays(tmp_path):
    s = groom.Strands(np.zeros((4, 3)) + np.arange(4)[:, None] * [0, 0, 0.01], np.array([0, 4]))
    with pytest.raises(ValueError, match="primvars"):
        groom.write_usd(tmp_path / "a.usda", s, primvars={"x": np.zeros(3)})
    groom.write_usd(tmp_path / "b.usda", s, width=np.full(4, 7e-5), primvars={"x": np.arange(4.0)})
    c = groom.read_usd_curves(tmp_path / "b.usda")
    np.testing.assert_allclose(c.widths, 7e-5, rtol=1e-6)
    np.testing.assert_array_equal(c.primvars["x"], np.arange(4.0))


def _strands() -> groom.Strands:
    rng = np.random.default_rng(3)
    counts = np.array([5, 8])
    pts = np.cumsum(rng.normal(scale=0.004, size=(13, 3)), axis=0) + [0.01, 0.02, 0.1]
    return groom.Strands(pts, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))


@pytest.mark.parametrize("suffix", [".ply", ".data", ".hair"])
def test_up_axis_y_is_rotated_to_z_up_and_scale_multiplies(tmp_path, suffix):
    s = _strands()
    groom.write(tmp_path / f"g{suffix}", s, units="mm")
    back = groom.read(tmp_path / f"g{suffix}", units="mm", up_axis="y", scale=2.0)
    x, y, z = s.points.T
    np.testing.assert_allclose(back.points, 2.0 * np.column_stack([x, -z, y]), rtol=1e-6, atol=1e-9)
    # a rotation: the strands keep their lengths (times the scale)
    np.testing.assert_allclose(back.lengths(), 2.0 * s.lengths(), rtol=1e-5)


def test_a_y_up_usd_stage_is_honoured(tmp_path):
    s = _strands()
    groom.write_usd(tmp_path / "y.usda", s)
    text = (tmp_path / "y.usda").read_text().replace('upAxis = "Z"', 'upAxis = "Y"')
    (tmp_path / "y.usda").write_text(text)
    x, y, z = s.points.T
    np.testing.assert_allclose(groom.read(tmp_path / "y.usda").points, np.column_stack([x, -z, y]), atol=1e-8)
    with pytest.raises(groom.HairFileError, match="upAxis"):
        groom.read(tmp_path / "y.usda", up_axis="y")


def test_a_y_up_groom_runs_as_a_scene(tmp_path):
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.pipeline.planning import plan

    # a strand growing along -y (down in a y-up tool), 5 cm long, written in cm
    pts = np.column_stack([np.zeros(11), -np.linspace(0, 5, 11), np.zeros(11)])
    groom.write_ply(tmp_path / "down.ply", groom.Strands(pts, np.array([0, 11])))
    p = plan({"hair": {"layout": "file", "path": str(tmp_path / "down.ply"), "units": "cm", "up_axis": "y",
                       "scale": 2.0, "segments": 10}, "output": {"png": False}})
    _, system = system_for_scene(p.scene, p.material)
    nodes, _ = system.positions(system.rest_theta)
    np.testing.assert_allclose(nodes[-1], [0, 0, -0.1], atol=1e-9)  # now along -z, 10 cm


@pytest.mark.parametrize(("hair", "key", "fragment"), [
    ({"up_axis": "x"}, "hair.up_axis", "'z', 'y'"),
    ({"up_axis": "Y"}, "hair.up_axis", "'z', 'y'"),
    ({"scale": 0}, "hair.scale", "> 0"),
    ({"scale": "big"}, "hair.scale", "big"),
    ({"layout": "tress", "up_axis": "y"}, "hair.up_axis", 'layout = "file" only'),
    ({"layout": "tress", "scale": 2}, "hair.scale", 'layout = "file" only'),
])
def test_bad_up_axis_and_scale_name_key_value_and_what_is_allowed(tmp_path, hair, key, fragment):
    from hairfield.scene import load_scene

    groom.write_ply(tmp_path / "g.ply", _strands())
    raw = {"layout": "file", "path": str(tmp_path / "g.ply"), **hair}
    with pytest.raises(SceneError) as e:
        load_scene({"hair": raw})
    assert e.value.key == key and fragment in str(e.value), str(e.value)


def test_up_axis_y_with_a_usd_groom_is_refused_up_front(tmp_path):
    from hairfield.scene import load_scene

    groom.write_usd(tmp_path / "g.usda", _strands())
    with pytest.raises(SceneError) as e:
        load_scene({"hair": {"layout": "file", "path": str(tmp_path / "g.usda"), "up_axis": "y"}})
    assert e.value.key == "hair.up_axis" and "upAxis" in str(e.value)


def test_usd_output_without_usd_core_is_refused_before_any_work(tmp_path, monkeypatch):
    import importlib.util

    from hairfield.pipeline.planning import plan

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pxr" else real(name, *a))
    with pytest.raises(SceneError) as e:
        plan({"output": {"usd": True, "png": False}})
    assert e.value.key == "output.usd" and "usd-core" in str(e.value)
