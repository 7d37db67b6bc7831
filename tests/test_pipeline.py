import numpy as np
import pytest

import hairfield
from hairfield.pipeline.planning import plan


def test_the_uncharged_tress_runs_without_files():
    from hairfield.scene import builtin_scene_path

    p = plan(builtin_scene_path("tress"))
    assert p.sizes["fibers"] == 300 and p.sizes["segments per fiber"] == 100
    assert p.stage("equilibrium").runs and not p.stage("coulomb").runs and not p.stage("fem").runs
    r = hairfield.run(builtin_scene_path("tress"))
    assert r.converged and r.out is None
    assert r.nodes.shape == (300, 101, 3)
    assert r.summary["solver"]["residual"] <= 1e-7
    # the tress hangs: every tip below its root, curls stretched by gravity beyond the rest height
    assert np.all(r.nodes[:, -1, 2] < r.nodes[:, 0, 2] - 0.1)
    assert r.rest_nodes is None and r.tracers is None and r.fem is None


def test_the_default_scene_is_the_charged_tress_with_the_fieldmeter_and_its_fem_check():
    p = plan(None)
    assert p.sizes["fibers"] == 300 and p.sizes["tracers"] == 29_700
    for stage in ("coulomb", "probes", "field map", "fem"):
        assert p.stage(stage).runs, stage
    assert p.scene.probes[0].name == "fieldmeter" and p.scene.probes[0].from_surface == pytest.approx(0.12)
    assert p.scene.charge.line_density == pytest.approx(-7.7e-4 * 3.33564e-10 / 1e-2, rel=1e-5)
    files = p.stage("write").reason.split(", ")
    assert {"fibers.png", "field_slice.png", "field.vti", "tracers.vtp", "fem/field.xdmf"} <= set(files)


@pytest.mark.slow
@pytest.mark.fem
def test_the_default_run_shows_static_electricity(tmp_path):
    r = hairfield.run(None, tmp_path / "out")
    s = r.summary
    assert r.converged
    # the paper's 13 kV/m: ours 21 kV/m (docs/validation.md); the fieldmeter ~0.96 kV/m
    assert 10e3 < s["mean_field_at_tracers"] < 40e3
    fm = s["probes"]["fieldmeter"]
    assert fm["fem_vs_coulomb"]["field"] < 1e-2
    c = s["comparison"]
    assert c["charge_factor"][0] == pytest.approx(20e3 / c["fieldmeter_field"])
    assert 5 < c["charge_factor"][0] < 100
    assert r.rest_nodes is not None and r.rest_nodes.shape == r.nodes.shape
    assert r.fem is not None and r.tracers.positions.shape == (29_700, 3)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted({f.split("/")[0] for f in s["files"]})
    assert s["files"] == plan(None).stage("write").reason.split(", ")


def test_humidity_changes_the_shape():
    base = {"hair": {"layout": "tress", "count": 5, "length": "20 cm", "segments": 40, "direction": [1, 0, 0]}}
    dry = hairfield.run({**base, "environment": {"humidity": "0 %"}})
    wet = hairfield.run({**base, "environment": {"humidity": "100 %"}})
    # softer and heavier when wet: a horizontal fiber droops more
    assert wet.nodes[:, -1, 2].mean() < dry.nodes[:, -1, 2].mean() - 1e-3


def test_gravity_off_keeps_the_rest_shape():
    r = hairfield.run({"hair": {"layout": "single", "length": "10 cm", "segments": 30, "direction": [1, 0, 0]},
                       "environment": {"gravity": 0}})
    assert r.converged
    np.testing.assert_allclose(r.nodes[0, :, 0], np.linspace(0, 0.1, 31), atol=1e-12)


def test_temperature_other_than_25_is_noted_in_the_plan():
    p = plan({"environment": {"temperature": "35 degC"}})
    assert any("25 degC" in n for n in p.notes)
    assert "note:" in p.format()


def test_invalid_scene_raises_scene_error_before_work():
    with pytest.raises(hairfield.SceneError, match="hair.count"):
        hairfield.run({"hair": {"count": -1}})


def test_probe_relative_to_the_settled_fibers():
    raw = {"hair": {"layout": "tress", "count": 6, "length": "10 cm", "segments": 20},
           "charge": {"line_density": "-2e-2 statC/cm"},
           "probe": [{"name": "fieldmeter", "from_surface": "12 cm", "along": [0, 1, 0]},
                     {"name": "fixed", "position": ["0 cm", "20 cm", "-5 cm"]}]}
    r = hairfield.run(raw)
    assert r.converged
    nodes = r.nodes.reshape(-1, 3)
    pos = np.array(r.summary["probes"]["fieldmeter"]["position"])
    assert pos[1] == pytest.approx(nodes[:, 1].max() + 0.12)
    np.testing.assert_allclose(pos[[0, 2]], nodes.mean(axis=0)[[0, 2]])
    np.testing.assert_allclose(r.summary["probes"]["fixed"]["position"], [0, 0.2, -0.05])
    e = np.linalg.norm(r.summary["probes"]["fieldmeter"]["field"])
    assert e > 0


def test_probe_needs_exactly_one_placement():
    with pytest.raises(hairfield.SceneError, match="exactly one"):
        hairfield.load_scene({"probe": [{"name": "p", "position": [0, 0, 0], "from_surface": "1 cm"}]})
    with pytest.raises(hairfield.SceneError, match="exactly one"):
        hairfield.load_scene({"probe": [{"name": "p"}]})


def test_result_theta_reproduces_the_nodes_and_restarts_at_equilibrium():
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.statics import solve_equilibrium

    raw = {"hair": {"layout": "tress", "count": 4, "length": "15 cm", "segments": 30, "direction": [1, 0, 0]}}
    r = hairfield.run(raw)
    p = plan(raw)
    _, system = system_for_scene(p.scene, p.material)
    assert r.theta is not None and r.theta.shape == (system.n_joints, 3)
    np.testing.assert_allclose(system.nodes_by_fiber(system.positions(r.theta)[0]), r.nodes, atol=1e-12)
    again = solve_equilibrium(system, theta0=r.theta, tolerance=p.scene.solver.tolerance)
    assert again.success and again.nit == 0
