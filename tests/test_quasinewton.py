"""Block-preconditioned L-BFGS on the coupled charged energy (hairfield.charged.quasinewton)."""

from collections import deque

import numpy as np
import pytest

from hairfield.charged.equilibrium import solve_charged
from hairfield.charged.newton import CoupledEnergy, _solve_alone, relax_fibers
from hairfield.charged.quasinewton import _to_eliminate, exact_change, solve_lbfgs, two_loop

from .test_newton import _fibers


def test_two_loop_meets_the_secant_condition_and_reduces_to_its_initial_hessian():
    rng = np.random.default_rng(0)
    n = 12
    a = rng.normal(size=(n, n))
    hess = a @ a.T + n * np.eye(n)  # SPD
    pairs: deque = deque(maxlen=5)
    for _ in range(5):
        s = rng.normal(size=(n // 3, 3))
        y = (hess @ s.ravel()).reshape(s.shape)
        pairs.append((s, y, 1.0 / float(np.vdot(s, y))))
    d = np.diag(hess)

    def h0(v):
        return (v.ravel() / d).reshape(v.shape)

    s_last, y_last, _ = pairs[-1]
    np.testing.assert_allclose(two_loop(y_last, pairs, h0), s_last, rtol=1e-10, atol=1e-12)  # H y = s (BFGS)
    g = rng.normal(size=(n // 3, 3))
    np.testing.assert_allclose(two_loop(g, deque(), h0), h0(g))
    # the L-BFGS matrix is symmetric positive definite (every pair has s . y > 0)
    basis = np.eye(n).reshape(n, n // 3, 3)
    m = np.stack([two_loop(b, pairs, h0).ravel() for b in basis])
    np.testing.assert_allclose(m, m.T, rtol=1e-9, atol=1e-12)
    assert np.linalg.eigvalsh(0.5 * (m + m.T)).min() > 0


def test_exact_change_is_the_energy_difference_of_the_direct_sum():
    s, tm = _fibers(4, 12, multiple=30.0)
    en = CoupledEnergy(s, tm, method="direct")
    a = en.gradient(s.rest_theta)
    step = 1e-3 * np.random.default_rng(2).normal(size=s.rest_theta.shape)
    b = en.gradient(s.rest_theta + step)
    pred = float(np.vdot(a.grad, step))
    d = exact_change(en, a, b, pred)
    # against the trapezoid of the gradient along the step (O(|s|^3)): they agree closely
    trap = 0.5 * float(np.vdot(a.grad + b.grad, step))
    assert d == pytest.approx(trap, rel=1e-3)
    # and a central difference over the path confirms the energies (Simpson on three gradients)
    m = en.gradient(s.rest_theta + 0.5 * step)
    simpson = float(np.vdot(a.grad + 4 * m.grad + b.grad, step)) / 6.0
    assert d == pytest.approx(simpson, rel=1e-6)


@pytest.fixture(scope="module")
def strong_tress():
    # straight fibers at 30x the paper's charge: far from the hanging start; the reference is
    # scipy's L-BFGS-B on the same energy (an independent minimiser)
    s, tm = _fibers(8, 30, multiple=30.0)
    ref = solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-8)
    assert ref.success
    return s, tm, ref


def test_lbfgs_reaches_the_monolithic_minimum_of_a_strongly_charged_tress(strong_tress):
    s, tm, ref = strong_tress
    en = CoupledEnergy(s, tm, method="direct")
    r = solve_lbfgs(en, s.rest_theta, tolerance=1e-9, polish=8)
    assert r.success and r.status == "converged", r.message
    assert r.residual <= 1e-9
    np.testing.assert_allclose(r.evaluation.nodes, ref.equilibrium.nodes, atol=1e-6)
    # no more Coulomb evaluations than scipy's L-BFGS-B without the blocks (measured 20 against 25)
    assert r.nfev <= ref.coulomb_evaluations
    assert r.polish is not None and r.polish.largest_tip_move < 1e-7
    again = CoupledEnergy(s, tm, method="direct").gradient(r.theta)
    assert again.residual == pytest.approx(r.residual, rel=1e-6)
    assert all(row["kept"] in (True, False) for row in r.history) and len(r.history) == r.nit


def test_a_relaxed_fiber_is_at_the_minimum_of_the_full_energy_with_the_rest_held():
    s, tm = _fibers(8, 30, multiple=30.0)
    en = CoupledEnergy(s, tm, method="direct")
    theta = s.rest_theta
    ev = en.gradient(theta)
    f = int(np.argmax(ev.fiber_residual))
    out = relax_fibers(en, theta, np.array([f]), tolerance=1e-10)
    after = en.gradient(out).fiber_residual
    joints = s.subset(np.array([f])).joints
    held = np.ones(len(theta), dtype=bool)
    held[joints] = False
    np.testing.assert_array_equal(out[held], theta[held])  # the rest held
    assert ev.fiber_residual[f] > 1e-2 and after[f] < 1e-8  # the full energy agrees: the held field follows it
    # the counter-example: the held field frozen as dead loads (the polish's model) ends elsewhere
    dead = _solve_alone(en, theta, ev.nodes, tm.positions(ev.nodes), f, 1e-10)
    moved = theta.copy()
    moved[joints] = dead.theta
    assert en.gradient(moved).fiber_residual[f] > 1e3 * after[f]


def test_fibers_are_taken_out_worst_first_above_the_share_up_to_the_cap():
    r = np.array([1.0, 50.0, 2.0, 40.0, 1.0, 35.0, 1.0])
    np.testing.assert_array_equal(_to_eliminate(r, np.zeros(0, dtype=np.int64), 2, 15.0), [1, 3])
    np.testing.assert_array_equal(_to_eliminate(r, np.array([1]), 3, 15.0), [3, 5])
    assert _to_eliminate(r, np.array([1, 3]), 2, 15.0).size == 0  # the cap reached
    assert _to_eliminate(np.ones(5), np.zeros(0, dtype=np.int64), 4, 30.0).size == 0


def test_lbfgs_with_fibers_taken_out_reaches_the_same_minimum(strong_tress):
    s, tm, ref = strong_tress
    en = CoupledEnergy(s, tm, method="direct")
    r = solve_lbfgs(en, s.rest_theta, tolerance=1e-9, eliminate=2, eliminate_share=1.0, polish=8)
    assert r.success and r.status == "converged", r.message
    assert max(row["eliminated"] for row in r.history) == 2
    np.testing.assert_allclose(r.evaluation.nodes, ref.equilibrium.nodes, atol=1e-6)
    assert r.polish is not None and r.polish.largest_tip_move < 1e-7


def test_a_failed_relaxation_is_refused_not_hidden_by_the_mask(strong_tress, monkeypatch):
    # relaxations that stop far above their tolerance (as a fiber solve stopped in the head's
    # layer did) are no points of the reduced energy, and their rows of the gradient are
    # masked: the line search refuses them (without the check the L-BFGS goes on lowering the
    # rest and runs out of iterations with those fibers stuck)
    import hairfield.charged.quasinewton as qn

    s, tm, _ = strong_tress
    real = qn.relax_fibers

    def loose(energy, theta, fibers, tolerance=1e-9):
        return real(energy, theta, fibers, tolerance=max(tolerance, 5e-2))

    monkeypatch.setattr(qn, "relax_fibers", loose)
    r = qn.solve_lbfgs(CoupledEnergy(s, tm, method="direct"), s.rest_theta, tolerance=1e-9, eliminate=2,
                       eliminate_share=1.0, max_iterations=60, polish=0)
    assert not r.success and r.status == "line search failed", r.status
    monkeypatch.setattr(qn, "RELAX_ACCEPT", 1e30)  # the check off: the same relaxations are accepted
    off = qn.solve_lbfgs(CoupledEnergy(s, tm, method="direct"), s.rest_theta, tolerance=1e-9, eliminate=2,
                         eliminate_share=1.0, max_iterations=60, polish=0)
    assert off.status != "line search failed" and off.nit > r.nit


def test_lbfgs_on_the_fixed_tree_converges_or_names_the_noise_floor():
    s, tm = _fibers(8, 30, multiple=30.0, curl=True)
    fine = solve_lbfgs(CoupledEnergy(s, tm, method="tree", tolerance=1e-8), s.rest_theta, tolerance=1e-7)
    assert fine.success, fine.message
    assert np.isfinite(fine.noise_floor) and fine.noise_floor < 1e-7
    coarse = solve_lbfgs(CoupledEnergy(s, tm, method="tree", tolerance=1e-1), s.rest_theta, tolerance=1e-10,
                         max_iterations=80)
    assert not coarse.success and coarse.status != "converged"
    assert coarse.noise_floor > 1e-10 and "noise floor" in coarse.message


def test_bad_arguments_are_named():
    s, tm = _fibers(2, 6)
    en = CoupledEnergy(s, tm, method="direct")
    for kw, name in (({"tolerance": 0.0}, "tolerance"), ({"memory": 0}, "memory"), ({"max_iterations": 0},
                     "max_iterations"), ({"block_refresh": 1.5}, "block_refresh"), ({"max_rotation": -1.0},
                     "max_rotation"), ({"eliminate": -1}, "eliminate"), ({"eliminate": 1.5}, "eliminate"),
                    ({"eliminate": True}, "eliminate"), ({"eliminate_share": 0.0}, "eliminate_share")):
        with pytest.raises(ValueError, match=name):
            solve_lbfgs(en, s.rest_theta, **kw)
    with pytest.raises(ValueError, match="theta0"):
        solve_lbfgs(en, s.rest_theta[:-1])


def test_lbfgs_coupling_of_solve_charged_reaches_the_monolithic_minimum_and_reports_its_figures(monkeypatch):
    import hairfield.charged.equilibrium as ce

    monkeypatch.setattr(ce, "NEWTON_SPLIT_OUTER", 1)  # one split iteration cannot converge it: L-BFGS finishes
    s, tm = _fibers(8, 30, multiple=30.0)
    ref = solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-8)
    r = solve_charged(s, tm, coupling="lbfgs", method="direct", tolerance=1e-9)
    assert r.success, r.message
    assert r.residual <= 1e-9 and r.status == "torque residual (split, then L-BFGS)"
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=1e-6)
    info = r.newton
    assert info["solver"] == "block-preconditioned L-BFGS" and info["split_outer"] == 1 and info["nit"] >= 1
    assert info["percentiles"]["p100"] == pytest.approx(r.residual)
    assert info["polish_tip_move"] < 1e-4  # the exact-force polish of the worst fibers hardly moves them
    np.testing.assert_allclose(r.fields["positions"], tm.positions(r.equilibrium.nodes))
