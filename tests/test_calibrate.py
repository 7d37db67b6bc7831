"""hairfield.pipeline.calibrate: the charge whose charged equilibrium gives a probe reading."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import hairfield
from hairfield.cli import main
from hairfield.errors import SceneError
from hairfield.pipeline import calibrate as cal
from hairfield.pipeline.runner import resolve_probes

STATC_PER_CM = cal.STATC_PER_CM


def tiny(line_density: str = "-2e-2 statC/cm", **extra: object) -> dict:
    """Six 10-cm fibers, 20 segments, direct Coulomb, a fieldmeter 12 cm from the surface."""
    raw: dict = {"hair": {"layout": "tress", "count": 6, "length": "10 cm", "segments": 20},
                 "charge": {"line_density": line_density}, "coulomb": {"method": "direct"},
                 "probe": [{"name": "fieldmeter", "from_surface": "12 cm", "along": [0, 1, 0]}],
                 "output": {"vtp": False}}
    raw.update(extra)
    return raw


# ------------------------------------------------------------------ the root find on its own
def test_root_find_linear_response_in_one_evaluation():
    r = cal.find_root(lambda s: s / 3.7, 1.0)  # the linear estimate of a wrong guess would be 3.7
    assert r.nfev == 2 and r.success
    assert r.x == pytest.approx(3.7, rel=1e-12)


def test_root_find_nonlinear_response_is_bracketed_and_refined():
    calls: list[float] = []

    def f(s: float) -> float:  # a stiffening response: 2.5 s^1.6 crosses 1 at 0.5640...
        calls.append(s)
        return 2.5 * s**1.6

    r = cal.find_root(f, 0.4, rtol=1e-9)
    assert r.success and r.status == cal.CONVERGED
    assert r.x == pytest.approx(2.5 ** (-1 / 1.6), rel=1e-9)
    assert r.nfev <= 6  # a power law is a straight line in (ln s, ln ratio): the secant is exact after two
    assert r.history[0][0] == 0.4 and len(calls) == r.nfev


def test_root_find_bracket_with_a_kink_uses_illinois():
    # linear up to 1, flat-ish above (slope 0.2): regula falsi alone would stall on one end
    def f(s: float) -> float:
        return 0.5 * s if s < 1 else 0.5 * s**0.2

    r = cal.find_root(f, 0.5, rtol=1e-10, max_evaluations=40)
    assert r.success
    assert r.x == pytest.approx(2.0**5, rel=1e-8)
    assert r.nfev < 25


def test_root_find_saturation_is_unreachable_with_the_reason():
    r = cal.find_root(lambda s: 0.8 * math.tanh(s), 1.0, max_evaluations=20)
    assert not r.success and r.status == cal.UNREACHABLE
    assert "saturates" in r.message
    assert r.ratio < 0.8


def test_root_find_turn_over_is_unreachable():
    r = cal.find_root(lambda s: 0.9 * s * math.exp(1 - s), 0.5, max_evaluations=20)  # peaks at 0.9
    assert r.status == cal.UNREACHABLE and "turns over" in r.message
    assert r.ratio == pytest.approx(0.9, rel=0.1)


def test_root_find_stops_at_a_failed_evaluation_and_at_the_charge_limit():
    r = cal.find_root(lambda s: None if s > 2 else s / 4, 1.0)
    assert r.status == cal.NOT_CONVERGED and r.history[-1][1] is None
    assert r.x == pytest.approx(1.0)
    r = cal.find_root(lambda s: s / 10, 1.0, x_max=3.0)
    assert r.status == cal.UNREACHABLE and "largest charge allowed" in r.message
    assert max(s for s, _ in r.history) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="x0"):
        cal.find_root(lambda s: s, 0.0)


# -------------------------------------------------------------------------- the inputs
def test_targets_parsed_at_the_boundary():
    assert cal.parse_target("45 kV/m") == pytest.approx(45e3)
    assert cal.parse_target("-3 kV", "potential") == pytest.approx(-3e3)
    for bad, q in (("45 kV", "field"), ("lots", "field"), ("-2 kV/m", "field"), ("45 kV/m", "potential")):
        with pytest.raises(SceneError, match="--target"):
            cal.parse_target(bad, q)
    with pytest.raises(SceneError, match="--quantity"):
        cal.parse_target("1 V", "charge")


def test_bad_inputs_exit_2_before_any_work(tmp_path, monkeypatch, capsys):
    import hairfield.pipeline.runner as runner

    def no_work(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(runner, "run", no_work)
    scene = tmp_path / "s.toml"
    scene.write_text('[hair]\nlayout = "tress"\ncount = 2\nlength = "5 cm"\nsegments = 5\n'
                     '[charge]\nline_density = "-1e-2 statC/cm"\n'
                     '[[probe]]\nname = "fieldmeter"\nfrom_surface = "12 cm"\n'
                     '[[probe]]\nname = "fixed"\nposition = [0, 0.2, 0]\n')
    plain = tmp_path / "plain.toml"
    plain.write_text('[hair]\nlayout = "tress"\ncount = 2\nlength = "5 cm"\nsegments = 5\n'
                     '[[probe]]\nname = "fieldmeter"\nposition = [0, 0.2, 0]\n')
    cases = [
        ([str(scene), "--probe", "nope", "--target", "45 kV/m"], "--probe"),
        ([str(scene), "--probe", "fieldmeter", "--target", "45 kV"], "--target"),
        ([str(scene), "--probe", "fieldmeter", "--target", "forty"], "--target"),
        ([str(scene), "--probe", "fieldmeter", "--target", "3 kV", "--quantity", "potential"], "--target"),
        ([str(scene), "--probe", "fixed", "--target", "1 kV/m", "--probe-mode", "from_surface"], "--probe-mode"),
        ([str(scene), "--probe", "fieldmeter", "--target", "1 kV/m", "--max-line-density", "3 cm"],
         "--max-line-density"),
        ([str(plain), "--probe", "fieldmeter", "--target", "45 kV/m"], "charge.line_density"),
    ]
    for argv, key in cases:
        assert main(["calibrate", *argv, "-o", str(tmp_path / "o")]) == 2, argv
        assert key in capsys.readouterr().err
    (tmp_path / "notours").mkdir()
    (tmp_path / "notours" / "x.txt").write_text("keep")
    assert main(["calibrate", str(scene), "--probe", "fieldmeter", "--target", "1 kV/m",
                 "-o", str(tmp_path / "notours")]) == 2
    assert "--out" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------- with equilibria
def test_run_warm_start_theta0():
    raw = tiny("-0.3 statC/cm")
    cold = hairfield.run(raw)
    warm = hairfield.run(raw, theta0=cold.theta)
    assert cold.converged and warm.converged
    assert warm.summary["solver"]["iterations"] < cold.summary["solver"]["iterations"]
    np.testing.assert_allclose(warm.nodes, cold.nodes, atol=2e-5)
    with pytest.raises(ValueError, match="theta0"):
        hairfield.run(raw, theta0=cold.theta[:-1])


def test_secant_start_is_exact_for_rotations_linear_in_the_charge():
    from types import SimpleNamespace

    a, b = np.full((4, 3), 0.1), np.linspace(-1, 1, 12).reshape(4, 3)
    theta = lambda s: a + s * b  # noqa: E731
    solved = {k: SimpleNamespace(theta=theta(k)) for k in (0.0, 2.0, 3.0)}
    # between two solved charges (interpolation), beyond them (extrapolation, one interval at most)
    np.testing.assert_allclose(cal.secant_start(solved, 3.0, 2.6), theta(2.6), atol=1e-14)
    np.testing.assert_allclose(cal.secant_start(solved, 3.0, 3.5), theta(3.5), atol=1e-14)
    np.testing.assert_allclose(cal.secant_start(solved, 3.0, 9.0), theta(4.0), atol=1e-14)  # clipped
    # only the uncharged state beside it: the line through it
    only = {k: solved[k] for k in (0.0, 2.0)}
    np.testing.assert_allclose(cal.secant_start(only, 2.0, 1.9), theta(1.9), atol=1e-14)
    # nothing charged solved yet: the uncharged state itself
    np.testing.assert_array_equal(cal.secant_start({0.0: solved[0.0]}, 0.0, 1.0), theta(0.0))


def test_straight_fiber_without_gravity_is_linear():
    """One straight fiber, no gravity: the Coulomb forces are along it, the shape never
    changes, the probe field is linear in the charge, and the answer is the linear one."""
    raw = {"hair": {"layout": "tress", "count": 1, "length": "10 cm", "segments": 20},
           "environment": {"gravity": 0}, "charge": {"line_density": "-1e-2 statC/cm"},
           "coulomb": {"method": "direct"},
           "probe": [{"name": "p", "position": ["5 cm", "5 cm", "-5 cm"]}]}
    r = cal.calibrate(raw, probe="p", target="2 kV/m", rtol=1e-9)
    assert r.success, r.message
    assert r.nfev <= 3
    assert r.line_density == pytest.approx(r.linear_estimate, rel=1e-6)
    assert r.reading == pytest.approx(2e3, rel=1e-6)
    assert r.line_density < 0  # the scene's sign kept
    # the probe's clearance: the nearest node of the straight fiber (a k-d tree here), the same
    # at every point since the shape never changes
    from scipy.spatial import cKDTree

    gap = cKDTree(r.run.nodes.reshape(-1, 3)).query([0.05, 0.05, -0.05])[0]
    assert 0.04 < gap < 0.08
    assert r.probe_clearance == pytest.approx(gap, rel=1e-9)
    assert all(p.probe_clearance == pytest.approx(gap, rel=1e-6) for p in r.points)
    assert "reaches the probe" not in r.message


def test_the_answer_says_when_the_charged_hair_reaches_the_probe(monkeypatch, tmp_path):
    """A fieldmeter 1 cm from the tiny tress: at 20 kV/m the nearest fiber comes to 3.5 mm
    of it (measured); the message says so where that is under CLEARANCE_SHARE of the
    uncharged 1 cm, and calibration.json carries the clearance either way."""
    from matplotlib.figure import Figure

    titles = []
    real = Figure.savefig

    def keep(self, *a, **k):
        if any(ax.get_title().startswith("side view") for ax in self.axes):  # calibration.png
            titles[:] = [ax.get_title() for ax in self.axes]
        return real(self, *a, **k)

    monkeypatch.setattr(Figure, "savefig", keep)
    raw = tiny()
    raw["probe"][0]["from_surface"] = "1 cm"
    res = cal.calibrate(raw, probe="fieldmeter", target="20 kV/m", rtol=1e-2, out=tmp_path / "a")
    # calibration.png says it too, under the side views
    assert f"nearest fiber {res.points[0].probe_clearance * 100:.3g} cm from the probe" in titles[1]
    assert f"nearest fiber {res.probe_clearance * 100:.3g} cm from the probe" in titles[2]
    assert res.success and res.points[0].probe_clearance == pytest.approx(0.01, rel=1e-3)
    assert 0.25 * 0.01 < res.probe_clearance < 0.5 * 0.01
    assert "reaches the probe" not in res.message
    back = json.loads((tmp_path / "a" / "calibration.json").read_text())
    assert back["probe_clearance"] == pytest.approx(res.probe_clearance)
    assert [p["probe_clearance"] for p in back["points"]] == pytest.approx([p.probe_clearance for p in res.points])
    monkeypatch.setattr(cal, "CLEARANCE_SHARE", 0.5)
    res = cal.calibrate(raw, probe="fieldmeter", target="20 kV/m", rtol=1e-2)
    assert res.success and "the hair reaches the probe: the nearest fiber is 0.35 cm" in res.message


def test_round_trip_recovers_a_known_charge(tmp_path):
    """The reading of an independent run at a known charge, at the probe fixed where the
    uncharged tress puts it, calibrates back to that charge."""
    known = -0.35 * STATC_PER_CM
    raw = tiny(f"{known} C/m")
    sc = hairfield.load_scene(raw)
    r0 = hairfield.run(sc.replace(charge=None, probes=()))
    fixed = resolve_probes(sc.probes, r0.nodes.reshape(-1, 3))[0]
    ref = hairfield.run(sc.replace(probes=(fixed.__class__(name="fieldmeter", position=fixed.position),)))
    target = float(np.linalg.norm(ref.summary["probes"]["fieldmeter"]["field"]))
    assert ref.summary["tips"]["spread"][0] > 10 * r0.summary["tips"]["spread"][0]  # the shape changed a lot
    res = cal.calibrate(tiny("-2e-2 statC/cm"), probe="fieldmeter", target=target, rtol=1e-6,
                        out=tmp_path / "cal")
    assert res.success, res.message
    assert res.line_density == pytest.approx(known, rel=1e-4)
    assert abs(res.linear_estimate / known - 1) > 0.05  # the linear answer is measurably wrong here
    assert res.nfev <= 6
    np.testing.assert_allclose(res.probe_position, fixed.position)
    # every equilibrium read the same fixed probe; each but the first warm-started from a charged one
    assert all(p.probe_position == list(fixed.position) for p in res.points[1:])
    assert all(p.warm_start not in (None, 0.0) for p in res.points[2:])
    # calibration.json round trip, and the answer's run folder
    back = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert back["line_density"] == pytest.approx(res.line_density)
    assert back["line_density_statC_per_cm"] == pytest.approx(res.line_density / STATC_PER_CM)
    assert back["evaluations"] == res.nfev == len(back["points"]) - 1
    assert back["probe_field"] == pytest.approx(res.probe_field)
    assert back["target"] == target and back["converged"] is True
    summ = json.loads((tmp_path / "cal" / "equilibrium" / "summary.json").read_text())
    assert summ["scene"]["charge"]["line_density"] == pytest.approx(res.line_density)
    assert np.linalg.norm(summ["probes"]["fieldmeter"]["field"]) == pytest.approx(target, rel=1e-5)
    assert (tmp_path / "cal" / "calibration.png").stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.fem
def test_round_trip_on_a_grounded_head_reads_the_fem(tmp_path):
    """With a conductor head the probe is read by the FEM (the head's induced charge is in
    the reading): calibrating to the FEM reading of a run at a known charge gives that
    charge back, and the free-space Coulomb reading there is measurably different."""
    pytest.importorskip("gmsh")
    head = {"shape": "ellipsoid", "semi_axes": ["5 cm", "5 cm", "5 cm"], "center": ["0 cm", "-7 cm", "-5 cm"]}
    fem = {"head": "grounded", "mesh_size": "2 cm", "probe_mesh_size": "1 cm"}
    known = -0.3 * STATC_PER_CM
    sc = hairfield.load_scene(tiny(f"{known} C/m", head=head, fem=fem))
    r0 = hairfield.run(sc.replace(charge=None, probes=(), fem=None))
    fixed = resolve_probes(sc.probes, r0.nodes.reshape(-1, 3))[0]
    ref = hairfield.run(sc.replace(probes=(fixed.__class__(name="fieldmeter", position=fixed.position),)))
    entry = ref.summary["probes"]["fieldmeter"]
    target = float(np.linalg.norm(entry["fem"]["field"]))
    coulomb = float(np.linalg.norm(entry["field"]))
    assert abs(coulomb / target - 1) > 0.05  # the grounded head changes the reading
    # rtol 1e-3 (the default): the FEM reading is re-meshed around every equilibrium's tracers,
    # and a new mesh moves it by up to 2.1e-4 for tracers 0.2 um apart (two equilibria of
    # -1e-8 C/m within the torque tolerance 1e-7 from different warm starts, measured
    # 2026-12-25; 2.6e-5 on an earlier machine), about the FEM's own accuracy. With rtol 1e-4
    # below that noise the search needed 12 equilibria and converged by chance
    res = cal.calibrate(tiny("-2e-2 statC/cm", head=head, fem=fem), probe="fieldmeter", target=target, rtol=1e-3,
                        out=tmp_path / "cal")
    assert res.success and res.status == cal.CONVERGED, res.message
    assert res.line_density == pytest.approx(known, rel=1e-3)
    # the answer's final run re-meshes around its (warm-started, re-converged) tracers: within
    # rtol and the re-mesh noise
    assert res.reading == pytest.approx(target, rel=1e-3 + 3e-4)
    assert res.fem is not None and np.linalg.norm(res.fem["probe"]["field"]) == pytest.approx(res.reading, rel=1e-12)
    assert res.nfev <= 6


def test_from_surface_probe_follows_the_tress():
    res = cal.calibrate(tiny(), probe="fieldmeter", target="4 kV/m", probe_mode="from_surface", rtol=1e-3)
    assert res.success, res.message
    ys = [p.probe_position[1] for p in res.points]
    assert max(ys) - min(ys) > 0.01  # re-placed as the tress spread towards +y
    assert res.reading == pytest.approx(4e3, rel=1e-3)


def test_unreachable_target_exits_1_with_the_curve(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text('[hair]\nlayout = "tress"\ncount = 6\nlength = "10 cm"\nsegments = 20\n'
                     '[charge]\nline_density = "-2e-2 statC/cm"\n[coulomb]\nmethod = "direct"\n'
                     '[output]\nvtp = false\n'
                     '[[probe]]\nname = "fieldmeter"\nfrom_surface = "12 cm"\nalong = [0, 1, 0]\n')
    out = tmp_path / "cal"
    rc = main(["calibrate", str(scene), "--probe", "fieldmeter", "--target", "40 kV/m",
               "--max-line-density", "0.5 statC/cm", "-o", str(out)])
    assert rc == 1
    text = capsys.readouterr().out
    assert "cannot reach the target" in text and "largest charge allowed" in text
    back = json.loads((out / "calibration.json").read_text())
    assert back["converged"] is False and back["status"] == cal.UNREACHABLE
    curve = [p for p in back["points"] if p["line_density"] != 0]
    assert curve and all(p["reading"] < 40e3 for p in curve)
    assert min(p["line_density_statC_per_cm"] for p in curve) == pytest.approx(-0.5)
    assert not (out / "equilibrium").exists()
    assert (out / "calibration.png").exists()


def test_an_equilibrium_that_stops_converging_ends_the_search_with_its_state():
    raw = tiny("-0.3 statC/cm", solver={"max_iterations": 3, "max_outer": 1})
    with pytest.warns(hairfield.ConvergenceWarning, match="stopped converging"):
        res = cal.calibrate(raw, probe="fieldmeter", target="5 kV/m")
    assert not res.success and res.status == cal.NOT_CONVERGED
    last = res.points[-1]
    assert not last.converged and last.reading is not None and last.reading > 0
    assert "its last state reads |E|" in res.message and "statC/cm" in res.message
    assert res.run is None


def test_validation_calibration_scenes_free_and_grounded():
    """validation/patent_fieldmeter.py's scenes: valid, the grounded one read by the FEM."""
    import importlib
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "validation"))
    mod = importlib.import_module("patent_fieldmeter")
    for setting in ("free", "grounded"):
        for res in ("full", "lite"):
            sc = hairfield.load_scene(mod.calibration_scene(setting, res))
            cal.check_inputs(sc, probe="fieldmeter", target="20 kV/m")  # a calibratable scene
            assert cal.conductor_head(sc) == (setting == "grounded")
            assert sc.hair.segments == (50 if res == "lite" else 100)
            assert sc.probes[0].along[1] == (-1 if setting == "grounded" else 1)
    with pytest.raises(ValueError, match="setting"):
        mod.calibration_scene("floating")
