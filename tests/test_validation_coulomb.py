"""The Coulomb validation scripts at their coarsest setting, with a number pinned from each."""

import pytest

from .conftest import load_validation as _load


@pytest.mark.slow
def test_fig3_fmm_accuracy_coarse():
    r = _load("fig3_fmm_accuracy").run("coarse")
    assert r["tracers"] == 29_700
    rows = {(x["method"], x["tolerance"], x["threads"]): x for x in r["rows"]}
    # the mixed engine is within 1e-6 of the float64 sum; the FMM meets its eps
    assert rows[("mixed", None, 2)]["max_over_rms"] < 1e-6
    assert rows[("mixed", None, 2)]["l2"] < 1e-7
    for eps in (1e-2, 1e-3, 1e-6):
        assert rows[("fmm", eps, 1)]["max_over_rms"] < eps
    for eps in (1e-2, 1e-3):
        assert rows[("tree", eps, 2)]["max_over_rms"] < eps
    # the paper's measures: direction deviation well below 1e-2 rad at eps 1e-2
    assert rows[("fmm", 1e-2, 1)]["direction_rad"] < 1e-2
    reg = r["regularisation"]
    # the ball kernel brings the largest field to ~16x the mean (bare: ~10,000x)
    assert 5 < reg["max_over_mean"] < 30 < reg["bare_max_over_mean"]
    assert 20e3 < reg["mean_field"] < 40e3  # V/m at the tracers
    assert r["auto_1e6"] == "mixed"


@pytest.mark.slow
def test_bench_coulomb_coarse():
    r = _load("bench_coulomb").run("coarse")
    fmm = [x for x in r["rows"] if x["engine"] == "fmm"]
    assert all(x["max_over_rms"] <= x["tol"] for x in fmm)
    mixed = [x for x in r["rows"] if x["engine"] == "mixed"]
    assert all(x["max_over_rms"] < 1e-6 for x in mixed)
    tree = [x for x in r["rows"] if x["engine"] == "tree"]
    assert tree and all(x["max_over_rms"] <= x["tol"] for x in tree)
    assert max(x["N"] for x in r["rows"]) >= 29_000
