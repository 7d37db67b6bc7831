"""The head benchmark at its coarsest setting, with numbers pinned from it."""

import pytest

from .conftest import load_validation as _load


@pytest.mark.slow
def test_bench_head_coarse():
    r = _load("bench_head").run("coarse")
    sdf = {x["grid"]: x for x in r["sdf"]}
    # 64^3 over the parametric head (8 mm cells): rms error near the surface ~0.2 mm
    # trilinear, ~0.12 mm tricubic (measured 0.205 and 0.122)
    assert sdf["64^3"]["rms_err_1_mm"] < 0.3 and sdf["64^3"]["rms_err_3_mm"] < 0.2
    assert sdf["64^3"]["rms_err_3_mm"] < sdf["64^3"]["rms_err_1_mm"] < sdf["32^3"]["rms_err_1_mm"]
    roots = r["roots"][0]
    assert roots["nn_cv"] < 0.2 and 250 < roots["area_cm2"] < 350  # half scalp ~294 cm^2
    hs = r["half_scalp"]
    assert hs["converged"] and hs["inside"] == 0 and hs["bare"]["inside"] > 0
    assert hs["iterations"] < 600
    # per-fiber L-BFGS (measured 66 iterations at most, 34 on average) against the chunked
    # scipy solver on the same fibers (182), same tips (2.5e-4 mm), same bits on one thread
    assert hs["method"] == "fibers" and hs["iterations"] < 0.6 * hs["chunks"]["iterations"]
    assert hs["chunks"]["converged"] and hs["chunks"]["tip_max_mm"] < 0.01
    assert hs["one_thread"]["same"]


@pytest.mark.slow
def test_half_scalp_charged_small_run_and_the_charge_lifts_the_hair():
    # the half-scalp script end to end on 64 fibers x 20 segments (the 128^3 distance field
    # of the head is computed once and cached)
    r = _load("half_scalp_charged").run("coarse", fibers=64, segments=20,
                                        scenes=("uncharged", "charged", "charged_30x"))
    assert all(r[n]["converged"] for n in ("uncharged", "charged", "charged_30x"))
    assert r["uncharged"]["coulomb_evaluations"] == 0 and r["charged"]["coulomb_evaluations"] > 0
    assert r["charged"]["mean_field_kV_m"] > 0
    # 30x the paper's charge: electric over gravitational force about 0.1 (measured 0.101);
    # the hair stands off the head (mean node radius 16.84 cm against 16.59 cm) and its tips
    # spread (3.7 cm against 2.6 cm)
    hi, lo = r["charged_30x"], r["uncharged"]
    assert 0.03 < hi["electric_to_gravity"] < 0.3
    assert hi["mean_node_radius_cm"] > lo["mean_node_radius_cm"] + 0.1
    assert hi["tip_spread_cm"][0] > 1.2 * lo["tip_spread_cm"][0]


def test_lanczos_finds_the_ends_of_a_known_spectrum():
    import numpy as np

    lz = _load("charged_spectrum").lanczos
    eig = np.concatenate([[-0.5, 0.01], np.linspace(0.3, 2.0, 200), [5.0]])
    ritz, resid, steps = lz(lambda x: eig * x, eig.size, 40, seed=1)
    assert steps == 40
    # the isolated ends converge first: the negative one, the small one and the largest
    assert ritz[0] == pytest.approx(-0.5, abs=1e-8) and ritz[1] == pytest.approx(0.01, abs=1e-6)
    assert ritz[-1] == pytest.approx(5.0, abs=1e-8) and resid[0] < 1e-6
    assert np.all((ritz > -0.5 - 1e-9) & (ritz < 5.0 + 1e-9))


@pytest.mark.slow
def test_charged_spectrum_tiny_noise_floor_and_a_positive_preconditioned_spectrum():
    # the stand-in at its tiniest (48 fibers x 16 segments at 4x the paper's charge), measured
    # 2026-12: at FMM 1e-3 the fiber residuals of one state differ by ~1e-7 between two
    # octrees; the block-preconditioned Hessian has no negative Ritz value
    r = _load("charged_spectrum").run("tiny")
    rows = {row["evaluation"].split(" ")[0]: row for row in r["noise"]["rows"]}
    # a higher expansion order is closer to the reference (the comparison is not vacuous)
    assert rows["order"]["largest |diff| vs reference"] < rows["FMM"]["largest |diff| vs reference"]
    # each evaluation's field error meets its engine's contract (relative to the RMS field)
    assert rows["FMM"]["field error / RMS (max)"] < 1e-3 and rows["root"]["field error / RMS (max)"] < 1e-3
    # the noise floor is real: two trees at the same tolerance give different residuals
    assert rows["root"]["largest |diff| vs FMM 1e-3"] > 0
    sp = r["spectrum"]
    assert sp["steps"] == 12 and sp["negative"] == 0 and 0 < min(sp["ritz"]) < max(sp["ritz"]) < 10


@pytest.mark.slow
def test_charged_newton_tiny_with_the_lbfgs_finish(monkeypatch):
    # validation/charged_newton.py --coupling lbfgs on the stand-in at its tiniest (48 x 16 at
    # 4x, scalp charged): after one split outer iteration (too few to converge it alone) the
    # block-preconditioned L-BFGS finishes (measured 2026-12-23: 6 iterations, residual 1.4e-7,
    # polish tip move 1.5e-7 m); its residual percentiles are the final state's
    import hairfield.charged.equilibrium as ce

    monkeypatch.setattr(ce, "NEWTON_SPLIT_OUTER", 1)
    r = _load("charged_newton").run("tiny", coupling="lbfgs")
    assert r["success"] and r["status"] == "torque residual (split, then L-BFGS)"
    assert r["split_outer"] == 1 and r["newton_steps"] >= 1 and r["finish"] == "L-BFGS"
    assert r["residual"] <= 1e-6 and r["percentiles"]["p100"] == pytest.approx(r["residual"])
    assert r["polish_tip_move"] < 1e-4  # the exact-force polish of the worst fibers hardly moves them
