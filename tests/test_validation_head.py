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
