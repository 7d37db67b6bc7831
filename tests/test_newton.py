"""The coupled trust-region Newton-CG solver (hairfield.charged.newton) and its fixed-tree energy."""

import numpy as np
import pytest

from hairfield.charged.equilibrium import solve_charged
from hairfield.charged.newton import BlockPreconditioner, CoupledEnergy, solve_newton, steihaug
from hairfield.charged.tracers import tracer_map_for_system
from hairfield.coulomb.engine import evaluate
from hairfield.coulomb.treecode import FixedTree, tree_raw
from hairfield.pipeline.layouts import system_for_scene
from hairfield.rod.material import from_scene
from hairfield.scene import load_scene

LAMBDA = -2.568e-11  # the paper's -7.7e-4 statC/cm in C/m


def _fibers(count=8, segments=30, multiple=30.0, curl=False):
    hair = {"layout": "tress", "count": count, "length": "12 cm", "segments": segments,
            "cross_section": ["4 mm", "3 mm"]}
    if curl:
        hair["curl"] = {"radius": "4 mm", "pitch": "2 cm"}
    sc = load_scene({"hair": hair})
    s = system_for_scene(sc, from_scene(0.65, sc.material))[1]
    return s, tracer_map_for_system(s, line_density=LAMBDA * multiple, tracer_density=330)


def _cloud(seed=0, n=60, m=80):
    """Hair-like charges: n wavy fibers of m points, 30 cm long (clustered sources)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 0.3, m)
    roots = rng.normal(size=(n, 1, 3)) * 0.02
    ph = rng.uniform(0, 6, size=(n, 1))
    curve = np.stack([0.01 * np.sin(20 * t + ph), 0.01 * np.cos(20 * t + ph), -t + 0 * ph], axis=-1)
    return (roots + curve).reshape(-1, 3), np.full(n * m, 1e-12)


def test_fixed_tree_is_accurate_and_a_smooth_function_of_the_positions():
    x, q = _cloud()
    a = 5e-5
    exact = evaluate(x, q, method="direct", regularisation=a)[1] / 8.9875517923e9
    rms = np.sqrt(np.mean(np.sum(exact**2, axis=1)))
    tree = FixedTree(x, q, 1e-6, a, skin=1e-4)
    assert tree.holds(x)
    v = np.random.default_rng(1).normal(size=x.shape) * 1e-5  # tracers move by <= ~40 um
    # directional derivative of the field: the fixed tree's differences at two steps agree at
    # O(h) with each other and with the direct sum's, the rebuilt tree's do not
    d_exact = (evaluate(x + 1e-3 * v, q, method="direct", regularisation=a)[1] / 8.9875517923e9 - exact) / 1e-3
    f0 = tree.evaluate(x)[1]
    d1 = (tree.evaluate(x + 1e-3 * v)[1] - f0) / 1e-3
    d2 = (tree.evaluate(x + 5e-4 * v)[1] - f0) / 5e-4
    scale = np.abs(d_exact).max()
    assert np.abs(f0 - exact).max() / rms < 1e-6
    assert np.abs(d1 - d_exact).max() / scale < 2e-2
    assert np.abs(d1 - d2).max() / scale < 1e-2
    # a tree rebuilt with another root box: its error pattern differs by about the tolerance,
    # which a difference over a small step turns into a large error
    lo, hi = x.min(axis=0), x.max(axis=0)
    shifted = np.vstack([x + 1e-3 * v, hi + 0.137 * (hi - lo)])
    f_re = tree_raw(shifted, np.concatenate([q, [0.0]]), None, 1e-6, a)[1][: len(x)]
    d_re = (f_re - f0) / 1e-3
    assert np.abs(d_re - d_exact).max() / scale > 10 * np.abs(d1 - d_exact).max() / scale


def test_fixed_tree_refuses_sources_beyond_its_skin_and_names_bad_arguments():
    x, q = _cloud(n=10, m=20)
    tree = FixedTree(x, q, 1e-3, 0.0, skin=1e-4)
    moved = x.copy()
    moved[3, 0] += 2e-4
    assert not tree.holds(moved)
    with pytest.raises(ValueError, match="skin"):
        tree.evaluate(moved)
    with pytest.raises(ValueError, match="skin"):
        FixedTree(x, q, 1e-3, skin=-1.0)
    with pytest.raises(ValueError, match="box"):
        FixedTree(x, q, 1e-3, skin=0.0, box=(x.min(axis=0) + 0.01, 0.1))
    with pytest.raises(ValueError, match="shape"):
        tree.evaluate(x[:-1])


def test_steihaug_solves_inside_and_stops_at_the_edge_on_negative_curvature():
    rng = np.random.default_rng(0)
    n = 30
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    w = np.linspace(0.5, 20.0, n)
    h = (q * w) @ q.T
    g = rng.normal(size=n)
    p_inv = np.diag(1.0 / np.diag(h))  # Jacobi
    exact = -np.linalg.solve(h, g)
    big = steihaug(g, lambda v: h @ v, lambda r: p_inv @ r, radius=1e3, eta=1e-10, max_iterations=200)
    assert big.stop == "forcing"
    np.testing.assert_allclose(big.step, exact, rtol=1e-7, atol=1e-9 * np.abs(exact).max())
    assert big.predicted == pytest.approx(float(g @ exact + 0.5 * exact @ h @ exact), rel=1e-9)
    # the recurrences give the P-norm of the step (P = diag(h)) without applying P
    assert big.norm_p == pytest.approx(float(np.sqrt(exact @ np.diag(np.diag(h)) @ exact)), rel=1e-9)
    small = steihaug(g, lambda v: h @ v, lambda r: p_inv @ r, radius=0.1, eta=1e-10)
    assert small.stop == "trust region"
    assert np.sqrt(small.step @ np.diag(np.diag(h)) @ small.step) == pytest.approx(0.1, rel=1e-9)
    assert small.predicted < 0
    w[0] = -1.0  # one direction of negative curvature
    hn = (q * w) @ q.T
    neg = steihaug(q[:, 0] + 1e-3 * g, lambda v: hn @ v, lambda r: r, radius=2.0, eta=1e-12, max_iterations=200)
    assert neg.stop == "negative curvature"
    assert np.linalg.norm(neg.step) == pytest.approx(2.0, rel=1e-9)
    assert neg.predicted < 0


def test_hessian_vector_products_are_symmetric_and_match_central_differences():
    s, tm = _fibers(4, 12, multiple=30.0, curl=True)
    en = CoupledEnergy(s, tm, method="direct")
    rng = np.random.default_rng(2)
    theta = s.rest_theta + 0.05 * rng.normal(size=s.rest_theta.shape)
    ev = en.gradient(theta)
    u, v = rng.normal(size=theta.shape), rng.normal(size=theta.shape)
    hv = en.hvp(ev, v)
    eps = 1e-5
    central = (en.gradient(theta + eps * v).grad - en.gradient(theta - eps * v).grad) / (2 * eps)
    np.testing.assert_allclose(hv, central, rtol=0, atol=1e-5 * np.abs(central).max())
    # the Hessian of one energy is symmetric
    assert float(np.vdot(u, hv)) == pytest.approx(float(np.vdot(v, en.hvp(ev, u))), rel=1e-4)


def test_block_preconditioner_inverts_the_separable_blocks():
    s, tm = _fibers(3, 10, multiple=0.0)  # no charge: the blocks are the whole Hessian
    en = CoupledEnergy(s, tm, method="direct")
    rng = np.random.default_rng(3)
    ev = en.gradient(s.rest_theta + 0.02 * rng.normal(size=s.rest_theta.shape))
    pre = BlockPreconditioner(en, ev)
    v = rng.normal(size=ev.grad.shape)
    hv = en.hvp(ev, v)
    assert pre.negative == 0  # near the rest state the blocks are positive definite
    # no charge: the blocks are the whole Hessian, so P^-1 H v = v
    np.testing.assert_allclose(pre.apply(hv), v, rtol=0, atol=1e-4 * np.abs(v).max())


def test_soft_modes_of_a_nearly_singular_block_are_raised_to_the_floor_and_nothing_else_moves():
    """Four blocks of a known spectrum, one with two soft modes (1e-4, 2e-4): they go to
    SOFT_FLOOR x the median fiber's smallest eigenvalue (1 here), every other eigenvalue
    and every other block stays as it was."""
    rng = np.random.default_rng(7)
    lam = np.array([[1.0, 2, 3, 4, 5, 6]] * 3 + [[1e-4, 2e-4, 3, 4, 5, 6]])
    q = np.linalg.qr(rng.normal(size=(4, 6, 6)))[0]
    inverse = np.matmul(q / lam[:, None, :], q.transpose(0, 2, 1))
    pre = BlockPreconditioner.__new__(BlockPreconditioner)
    pre.inverse = inverse.copy()
    floor = 0.3 * 1.0  # the median fiber's smallest eigenvalue is a regular block's
    assert pre._floor_soft_modes(0.3) == 2
    np.testing.assert_allclose(pre.inverse[:3], inverse[:3], rtol=0, atol=0)
    got = np.sort(1.0 / np.linalg.eigvalsh(pre.inverse[3]))
    np.testing.assert_allclose(got, [floor, floor, 3, 4, 5, 6], rtol=1e-6)


def test_newton_reaches_the_monolithic_minimum_of_a_strongly_charged_tress():
    # straight fibers at 30x the paper's charge: one minimum, far from the hanging start
    s, tm = _fibers(8, 30, multiple=30.0)
    ref = solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-8)
    assert ref.success
    en = CoupledEnergy(s, tm, method="direct")
    r = solve_newton(en, s.rest_theta, tolerance=1e-9)
    assert r.success and r.status == "converged"
    assert r.residual <= 1e-9
    assert set(r.percentiles) == {"p50", "p99", "p100"} and r.percentiles["p100"] == r.residual
    np.testing.assert_allclose(r.evaluation.nodes, ref.equilibrium.nodes, atol=1e-6)
    assert r.nit <= 40
    # its state is the exact minimum's: polishing the worst fibers with exact forces moves no tip
    assert r.polish is not None and len(r.polish.fibers) == 8
    assert r.polish.largest_tip_move < 1e-7
    # the residual it reports is the total gradient's, recomputed independently
    again = CoupledEnergy(s, tm, method="direct").gradient(r.theta)
    assert again.residual == pytest.approx(r.residual, rel=1e-6)


def test_a_tolerance_below_the_engines_noise_floor_is_not_called_converged():
    s, tm = _fibers(8, 30, multiple=30.0)
    en = CoupledEnergy(s, tm, method="tree", tolerance=1e-1)  # a coarse FMM: its noise floor is high
    r = solve_newton(en, s.rest_theta, tolerance=1e-9, max_iterations=60)
    assert not r.success
    assert np.isfinite(r.noise_floor) and r.noise_floor > 1e-9
    # either it met the tolerance on its trees but not on a fresh one, or its trust region
    # collapsed on the noise; either way the message names the noise floor
    assert r.status in ("below noise floor", "trust region collapsed")
    assert "noise floor" in r.message and "tolerance" in r.message


def test_bad_arguments_are_named():
    s, tm = _fibers(2, 6)
    with pytest.raises(ValueError, match="method"):
        CoupledEnergy(s, tm, method="fmm3d")
    en = CoupledEnergy(s, tm, method="direct")
    with pytest.raises(ValueError, match="tolerance"):
        solve_newton(en, s.rest_theta, tolerance=0.0)
    with pytest.raises(ValueError, match="theta0"):
        solve_newton(en, s.rest_theta[:-1])


def test_newton_coupling_of_solve_charged_reaches_the_monolithic_minimum_and_reports_its_figures(monkeypatch):
    import hairfield.charged.equilibrium as ce

    monkeypatch.setattr(ce, "NEWTON_SPLIT_OUTER", 1)  # one split iteration cannot converge it: Newton finishes
    s, tm = _fibers(8, 30, multiple=30.0)
    ref = solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-8)
    r = solve_charged(s, tm, coupling="newton", method="direct", tolerance=1e-9, max_outer=50)
    assert r.success, r.message
    assert r.residual <= 1e-9
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=1e-6)
    info = r.newton
    assert info["split_outer"] == 1 and info["nit"] >= 1
    assert info["percentiles"]["p100"] == pytest.approx(r.residual)
    assert r.status == "torque residual (split, then Newton-CG)"
    # the field handed to the output stage is the one at the final nodes
    np.testing.assert_allclose(r.fields["positions"], tm.positions(r.equilibrium.nodes))


def test_polish_of_an_unconverged_state_moves_the_tips():
    s, tm = _fibers(8, 30, multiple=30.0)
    en = CoupledEnergy(s, tm, method="direct")
    r = solve_newton(en, s.rest_theta, tolerance=1e-9, max_iterations=1, polish=3)
    assert not r.success and r.status == "max_iterations"
    assert len(r.polish.fibers) == 3
    # the worst fibers first, their residual before the polish measured with the exact field
    np.testing.assert_allclose(r.polish.residual_before[0], r.evaluation.fiber_residual.max(), rtol=1e-6)
    assert r.polish.largest_tip_move > 1e-4  # hanging straight, 30x the charge: far from the spread minimum
