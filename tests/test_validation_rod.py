"""The rod and charged-equilibrium validation scripts run at their coarsest setting, with a number pinned from each."""

import sys
from pathlib import Path

import numpy as np
import pytest

VALIDATION = Path(__file__).resolve().parents[1] / "validation"
sys.path.insert(0, str(VALIDATION))


def test_fig3_follower_reproduces_the_closed_form_turns():
    import fig3_follower

    r = fig3_follower.run("coarse")
    assert r["success"]
    assert r["turn_at_p90"] == pytest.approx(90.0, abs=0.2)
    assert r["turn_at_p180"] == pytest.approx(180.0, abs=0.3)
    # the S: beyond the U the tip turns back (well below 180 degrees at 3.2x the half-turn load)
    assert r["turns"][-1] < 90.0


def test_bench_rod_coarse_converges_at_second_order():
    import bench_rod

    r = bench_rod.run("coarse")
    assert all(x["converged"] for x in r["single"])
    assert all(v["converged"] for v in r["references"].values()), r["references"]
    assert r["rate"] > 1.8
    at100 = next(x for x in r["single"] if x["segments"] == 100)
    # the goal is 5e-4 of the length at 3 nodes/cm; this curly, horizontal 30 cm fiber (the hardest
    # case of the benchmark) measures 7.3e-4, a straight one 2.6e-4 (see bench_rod's report)
    assert at100["tip_error_rel"] < 1e-3
    assert r["straight"]["tip_error_rel"] < 5e-4
    assert r["hanging"]["tip_error_rel"] < 5e-4
    assert r["tress"]["converged"]


def test_stability_sweep_coarse_all_finite_monotone_and_converged():
    import stability

    r = stability.run("coarse")
    assert r["all_finite"] and r["all_monotone"]
    assert r["converged"] == r["runs"]


@pytest.mark.slow
def test_fig4_tress_coarse_charge_spreads_the_tress():
    import fig4_tress

    r = fig4_tress.run("coarse")
    curve = r["curve"]
    spreads = np.array([c["spread_x_cm"] + c["spread_y_cm"] for c in curve])
    assert all(c["converged"] for c in curve)
    assert np.all(np.diff(spreads) > 0)  # more charge, wider tress
    ratios = np.array([c["electric_to_gravity"] for c in curve])
    assert np.all(np.diff(ratios) > 0)
    assert r["charged, 65 % RH"]["mean_field_kV_m"] > 0


def test_bench_charged_coarse_polish_confirms_the_fast_engines():
    import bench_charged

    r = bench_charged.run("coarse")
    assert r["default"]["converged"] and r["default"]["evaluations"] <= 10
    for x in [r["default"], *r["engines"]]:
        # polished with the exact forces, the converged shape moves by far less than the
        # 0.1 mm goal (measured 2-3e-5 mm on 30 fibers, which have one minimum: every engine
        # ends in the reference's, so there is no barrier to look for)
        assert x["converged"] and x["own_minimum_deviation_mm"] < 1e-3
        assert x["minima_apart_mm"] < 1e-3 and x["barrier_J"] is None
        assert x["tip_deviation_mm"] < 1e-3
    assert r["reference"]["polish_moved_mm"] < 1e-3
    # one minimum: the reference hardly moves when the charge changes by 1e-9 or 1e-6
    # relative (on the full 300-fiber tress it jumps by 0.2-0.3 mm, measured)
    assert len(r["conditioning"]) == 4
    assert all(0.0 <= x["tip_deviation_mm"] < 1e-3 for x in r["conditioning"])
    # ... and those reruns did change the charge
    base = bench_charged._scene(30).charge.line_density
    assert bench_charged._scene(30, charge_factor=1 + 1e-6).charge.line_density == base * (1 + 1e-6) != base
