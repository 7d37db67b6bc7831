import json

import numpy as np
import pytest

from hairfield.constants import K_COULOMB as K  # pinned by hand in test_coulomb
from hairfield.coulomb.fieldmap import FieldMap, field_map, grid_box, probe_values, read_vti, write_vti
from hairfield.io.render import render_slice


def test_single_charge_map_matches_coulomb_at_every_grid_point():
    x = np.array([[0.001, -0.002, 0.0005]])
    q = np.array([2e-12])
    fm = field_map(x, q, resolution=9, padding=0.01, method="direct")
    assert fm.shape == (9, 9, 9)
    np.testing.assert_allclose(fm.origin, x[0] - 0.01)
    np.testing.assert_allclose(fm.spacing, np.full(3, 0.02 / 8))
    pts = fm.points().reshape(9, 9, 9, 3)
    d = pts - x[0]
    r = np.linalg.norm(d, axis=-1)
    far = r >= 5e-5
    np.testing.assert_allclose(fm.potential[far], K * 2e-12 / r[far], rtol=1e-12)
    np.testing.assert_allclose(fm.field[far], (K * 2e-12 * d / r[..., None] ** 3)[far], rtol=1e-11)
    # the charge sits exactly on the centre grid point: regularised, finite
    assert np.all(np.isfinite(fm.field))


def test_grid_box_pads_and_handles_flat_sets():
    lo, hi = grid_box(np.array([[0.0, 0.0, 0.0], [0.1, 0.02, 0.0]]), 0.01)
    np.testing.assert_allclose(lo, [-0.01, -0.01, -0.01])
    np.testing.assert_allclose(hi, [0.11, 0.03, 0.01])
    lo, hi = grid_box(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]), 0.0)
    assert np.all(hi > lo)
    with pytest.raises(ValueError, match="padding"):
        grid_box(np.zeros((1, 3)), -1.0)


def test_vti_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    shape = (4, 5, 6)
    fm = FieldMap(
        np.array([0.1, -0.2, 0.3]),
        np.array([0.01, 0.02, 0.005]),
        shape,
        rng.normal(size=shape),
        rng.normal(size=(*shape, 3)),
    )
    p = tmp_path / "f.vti"
    write_vti(p, fm)
    back = read_vti(p)
    assert back.shape == shape
    np.testing.assert_array_equal(back.origin, fm.origin)
    np.testing.assert_array_equal(back.spacing, fm.spacing)
    np.testing.assert_array_equal(back.potential, fm.potential)
    np.testing.assert_array_equal(back.field, fm.field)
    text = p.read_bytes()
    assert (
        b'type="ImageData"' in text
        and b'WholeExtent="0 3 0 4 0 5"' in text
        and b'Name="field_magnitude"' in text
        and b'format="appended"' in text  # binary, one raw block
    )


def test_vti_orders_points_x_fastest_as_vtk_expects(tmp_path):
    import re

    shape = (3, 2, 2)
    pot = np.arange(12, dtype=float).reshape(shape)  # pot[i, j, k] = 4 i + 2 j + k
    fm = FieldMap(np.zeros(3), np.ones(3), shape, pot, np.zeros((*shape, 3)))
    p = tmp_path / "o.vti"
    write_vti(p, fm)
    raw = p.read_bytes()
    # read the raw appended block by hand: '_' then, per array, a UInt64 byte count and the data
    offset = int(re.search(rb'Name="potential"[^>]*offset="(\d+)"', raw).group(1))
    block = raw[raw.index(b'encoding="raw">_') + len(b'encoding="raw">_'):]
    n = int(np.frombuffer(block[offset:offset + 8], dtype="<u8")[0])
    flat = np.frombuffer(block[offset + 8:offset + 8 + n], dtype="<f8")
    assert n == 12 * 8
    assert flat[1] == pot[1, 0, 0] and flat[3] == pot[0, 1, 0] and flat[6] == pot[0, 0, 1]


def test_probes_match_evaluate_and_report_the_method():
    from hairfield.coulomb.engine import evaluate

    rng = np.random.default_rng(1)
    x = rng.uniform(-0.01, 0.01, size=(100, 3))
    q = np.full(100, -7.8e-14)
    probes = {"near": (0.0, 0.0, 0.02), "far": (0.12, 0.0, 0.0)}
    res = probe_values(x, q, probes, method="direct")
    p, e = evaluate(x, q, np.array(list(probes.values())), method="direct")
    assert list(res) == ["near", "far"]
    assert res["far"]["potential"] == pytest.approx(p[1], rel=1e-14)
    np.testing.assert_allclose(res["near"]["field"], e[0], rtol=1e-14)
    assert res["near"]["method"] == "direct" and res["far"]["position"] == [0.12, 0.0, 0.0]
    # far away the cloud looks like a point charge
    assert res["far"]["potential"] == pytest.approx(K * q.sum() / 0.12, rel=0.02)
    assert probe_values(x, q, {}) == {}


def test_slice_png_is_written(tmp_path):
    x = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.05]])
    fm = field_map(x, np.array([1e-12, -1e-12]), resolution=12, padding=0.01, method="direct")
    p = tmp_path / "s.png"
    render_slice(p, fm, charges_at=x)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


SCENE = """
[hair]
layout = "tress"
count = 12
length = "6 cm"
segments = 12
cross_section = ["3 mm", "2 mm"]
[charge]
line_density = "-7.7e-4 statC/cm"
[[probe]]
name = "side"
position = ["3 cm", "0 cm", "-3 cm"]
[output]
png = false
grid = { resolution = 10, padding = "1 cm" }
"""


def test_charged_run_writes_the_contract_files(tmp_path):
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    p = tmp_path / "s.toml"
    p.write_text(SCENE)
    pl = plan(p)
    assert pl.stage("coulomb").runs and pl.stage("probes").runs and pl.stage("field map").runs
    assert pl.sizes["tracers"] == 12 * 20 and pl.sizes["grid points"] == 1000
    res = run(p, tmp_path / "out")
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    tr = np.load(tmp_path / "out" / "tracers.npz")
    assert tr["positions"].shape == (240, 3) and tr["charges"].shape == (240,)
    assert tr["potential"].shape == (240,) and tr["field"].shape == (240, 3)
    lam = -7.7e-4 * 3.33564e-10 * 100  # statC/cm -> C/m
    assert tr["charges"].sum() == pytest.approx(lam * 12 * 0.06, rel=1e-4)
    mean = np.linalg.norm(tr["field"], axis=1).mean()
    assert s["mean_field_at_tracers"] == pytest.approx(mean, rel=1e-12) and mean > 0
    probe = s["probes"]["side"]
    assert probe["position"] == pytest.approx([0.03, 0.0, -0.03]) and probe["method"] == "direct"
    assert probe["potential"] < 0  # negative charge
    assert probe["field"][0] < 0  # field points toward the negatively charged tress
    fm = read_vti(tmp_path / "out" / "field.vti")
    assert fm.shape == (10, 10, 10) and np.all(np.isfinite(fm.field))
    assert res.summary["probes"] == s["probes"]


def test_uncharged_scene_has_no_coulomb_stage(tmp_path):
    from hairfield.pipeline.planning import plan

    text = SCENE.replace('line_density = "-7.7e-4 statC/cm"', "line_density = 0")
    p = tmp_path / "s.toml"
    p.write_text(text)
    pl = plan(p)
    assert (
        not pl.stage("coulomb").runs
        and not pl.stage("probes").runs
        and not pl.stage("field map").runs
    )
    assert "tracers" not in pl.sizes


def test_charged_run_reuses_the_equilibrium_field_only_where_it_is_exact(tmp_path, caplog):
    import logging

    from hairfield.coulomb.engine import evaluate
    from hairfield.pipeline.coulomb_stage import coulomb_stage
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene
    from hairfield.scene import load_scene

    p = tmp_path / "s.toml"
    p.write_text(SCENE)
    sc = load_scene(p)
    system = system_for_scene(sc, from_scene(sc.environment.humidity, sc.material))[1]
    nodes, _ = system.positions(system.rest_theta)
    fresh = coulomb_stage(sc, system, nodes)
    x, q = fresh.positions, fresh.charges
    ref_pot, ref_e = evaluate(x, q, method="direct")
    np.testing.assert_allclose(fresh.field, ref_e, rtol=1e-9)
    # exact positions and charges: the given evaluation is taken as it is (marked here by a scaled field)
    marked = {"positions": x.copy(), "charges": q.copy(), "potential": 2 * ref_pot, "field": 2 * ref_e,
              "method": "mixed"}
    with caplog.at_level(logging.DEBUG, logger="hairfield.pipeline.coulomb_stage"):
        st = coulomb_stage(sc, system, nodes, reuse=marked)
    np.testing.assert_array_equal(st.field, 2 * ref_e)
    assert st.method == "mixed" and "reused" in caplog.text
    # positions off by a nanometre, or other charges: evaluated afresh
    moved = {**marked, "positions": x + 1e-9}
    np.testing.assert_allclose(coulomb_stage(sc, system, nodes, reuse=moved).field, ref_e, rtol=1e-9)
    other = {**marked, "charges": 0.5 * q}
    np.testing.assert_allclose(coulomb_stage(sc, system, nodes, reuse=other).field, ref_e, rtol=1e-9)
