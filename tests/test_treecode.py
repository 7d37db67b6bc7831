"""Our Cartesian FMM (`hairfield.coulomb.treecode`, ``method="tree"``): expansions and accuracy."""

import numpy as np
import pytest

from hairfield import constants
from hairfield.coulomb import engine as coulomb
from hairfield.coulomb import treecode
from hairfield.coulomb.engine import evaluate

from .conftest import load_validation


def field_error(e, e_ref):
    """Largest pointwise field error over the RMS reference field (the tolerance's measure)."""
    rms = np.sqrt(np.mean(np.sum(e_ref**2, axis=1)))
    return float(np.max(np.linalg.norm(e - e_ref, axis=1)) / rms)


def direct(sources, charges, targets):
    """Raw sums q/r and q (x - y)/r^3 by numpy, for a few points."""
    d = targets[:, None, :] - sources[None, :, :]
    r = np.linalg.norm(d, axis=2)
    return (charges / r).sum(axis=1), np.einsum("j,ijk->ik", charges, d / r[:, :, None] ** 3)


def cluster(n, radius, centre, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    x *= radius * rng.uniform(0.2, 1.0, size=(n, 1)) / np.linalg.norm(x, axis=1, keepdims=True)
    return x + centre


@pytest.fixture(scope="module")
def hair():
    """About 20,000 hair-like charges (the benchmark's helical fibers) and their direct field."""
    x, q = load_validation("bench_coulomb").hair_like(20_000, seed=3)
    _, e0 = evaluate(x, q, method="direct")
    return x, q, e0


def test_derivatives_of_the_kernel_by_hand():
    # d^2/dx^2 1/r = (3x^2 - r^2)/r^5, d^2/dxdy 1/r = 3xy/r^5, d^3/dxdydz 1/r = -15xyz/r^7
    tab = treecode._tables(4)
    r = np.array([0.3, -0.4, 1.2])
    n = float(np.linalg.norm(r))
    t, d = np.empty(tab.nc), np.empty(tab.nc)
    treecode._derivatives(*r, tab.order, tab.minus1, tab.minus2, tab.fact, t, d)
    index = {tuple(int(v) for v in k): i for i, k in enumerate(treecode._multi_indices(4))}
    x, y, z = r
    assert d[index[(0, 0, 0)]] == pytest.approx(1 / n, rel=1e-14)
    assert d[index[(1, 0, 0)]] == pytest.approx(-x / n**3, rel=1e-14)
    assert d[index[(2, 0, 0)]] == pytest.approx((3 * x * x - n * n) / n**5, rel=1e-13)
    assert d[index[(1, 1, 0)]] == pytest.approx(3 * x * y / n**5, rel=1e-13)
    assert d[index[(1, 1, 1)]] == pytest.approx(-15 * x * y * z / n**7, rel=1e-13)
    # Laplace: the trace of every second derivative vanishes
    for k in treecode._multi_indices(2):
        a, b, c = (int(v) for v in k)
        lap = sum(d[index[(a + 2 * (i == 0), b + 2 * (i == 1), c + 2 * (i == 2))]] for i in range(3))
        assert abs(lap) < 1e-12 * abs(d[index[(a + 2, b, c)]]) + 1e-12


@pytest.mark.parametrize("p", [2, 3, 4, 6])
def test_one_far_box_converges_at_order_p(p):
    # P2M -> M2L -> L2P of one box against the direct sum: the field's relative error
    # falls as (r / d)^p with the distance d between two boxes of radius r
    xs = cluster(60, 1.0, np.zeros(3), seed=1)
    q = np.random.default_rng(2).uniform(0.5, 1.5, 60)
    dist = np.array([6.0, 12.0, 24.0, 48.0])
    err = []
    for d in dist:
        ct = np.array([d, 0.3 * d, -0.2 * d]) / np.sqrt(1.13)
        xt = cluster(40, 1.0, ct, seed=3)
        _, f = treecode._far_field(xs, q, xs.mean(axis=0), xt, ct, p)
        _, f0 = direct(xs, q, xt)
        err.append(np.max(np.linalg.norm(f - f0, axis=1) / np.linalg.norm(f0, axis=1)))
    slope = np.polyfit(np.log(dist), np.log(err), 1)[0]
    assert -p - 0.7 < slope < -p + 0.5
    assert err[0] < 0.5 * (2.0 / 6.0) ** p


def test_shifts_are_exact():
    # M2M: moments shifted from a child's centre equal those taken about the parent's;
    # L2L: a local expansion shifted to a child's centre is the same polynomial
    tab = treecode._tables(5)
    xs = cluster(30, 1.0, np.zeros(3), seed=4)
    q = np.random.default_rng(5).normal(size=30)
    cen = np.array([[0.4, -0.2, 0.1], [0.0, 0.1, -0.3]])  # parent 0, child 1
    mono = np.empty(tab.nc)
    direct_mom = np.zeros((2, tab.nc))
    for b in range(2):
        for y, w in zip(xs, q, strict=True):
            treecode._monomials(*(cen[b] - y), tab.up, tab.updim, tab.upinv, mono)
            direct_mom[b] += w * mono
    mom = np.zeros((2, tab.nc))
    mom[1] = direct_mom[1]
    treecode._m2m(np.array([1, -1]), np.array([1, 0]), cen, tab.up, tab.updim, tab.upinv, tab.shift, mom)
    np.testing.assert_allclose(mom[0], direct_mom[0], rtol=1e-12, atol=1e-12 * np.abs(direct_mom[0]).max())
    # the far field through parent or child centre agrees to the expansion's accuracy
    xt = cluster(20, 1.0, np.array([30.0, 0, 0]), seed=6)
    _, f_parent = treecode._far_field(xs, q, cen[0], xt, xt.mean(axis=0), 5)
    _, f_child = treecode._far_field(xs, q, cen[1], xt, xt.mean(axis=0), 5)
    _, f0 = direct(xs, q, xt)
    assert field_error(f_parent, f0) < 1e-5 and field_error(f_child, f0) < 1e-5


def test_expansion_choice_follows_the_calibration():
    last = np.inf
    for tol in (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        p, theta = treecode.expansion_for_tolerance(tol)
        assert 2 <= p <= 10 and 0.05 <= theta <= 0.7
        e = treecode._calibrated_error(p, theta)
        assert e <= tol / treecode.CALIBRATION_MARGIN and e < last
        last = e
    # the 1e-3 choice lies inside the calibrated range of theta: interpolated, not extrapolated
    p, theta = treecode.expansion_for_tolerance(1e-3)
    assert treecode.CALIBRATION_THETAS[0] <= theta <= treecode.CALIBRATION_THETAS[-1] and p in treecode.CALIBRATION


@pytest.mark.parametrize("tolerance", [1e-2, 1e-3, 1e-4])
def test_hair_like_set_meets_the_tolerance(hair, tolerance):
    x, q, e0 = hair
    info = {}
    _, e = evaluate(x, q, method="tree", tolerance=tolerance, info=info)
    err = field_error(e, e0)
    assert info["method"] == "tree"
    # within the tolerance, but not absurdly far below it (then theta is too timid)
    assert tolerance / 100 < err <= tolerance


def test_error_falls_with_the_order_on_hair(hair):
    x, q, e0 = hair
    errs = []
    for p in (2, 4, 6, 8):
        pot, e, regularised = treecode.tree_raw(x, q, None, 1e-5, coulomb.DEFAULT_REGULARISATION, order=p, theta=0.5)
        assert not regularised
        coulomb.close_pair_correction(x, q, None, coulomb.DEFAULT_REGULARISATION, pot, e)
        errs.append(field_error(e * constants.K_COULOMB, e0))
    assert all(b < 0.5 * a for a, b in zip(errs, errs[1:], strict=False))


def test_task_split_and_threads_do_not_change_the_sum(hair):
    # Newton's third law is used only within a task. With theta so small that every
    # pair is near, any split must give the direct sum to float32 rounding; the same
    # split on 1 or 2 threads gives the same bits
    x, q, _ = hair
    x, q = x[:4000], q[:4000]
    a = coulomb.DEFAULT_REGULARISATION
    _, e0 = evaluate(x, q, method="direct")
    runs = {}
    for threads, per in ((1, 16), (2, 8), (2, 1), (1, 64)):
        stats = {}
        runs[threads, per] = (
            coulomb.with_threads(
                threads,
                lambda per=per, stats=stats: treecode.tree_raw(
                    x, q, None, 1e-3, a, theta=1e-4, tasks_per_thread=per, stats=stats
                ),
            )[1]
            * constants.K_COULOMB
        )
        assert stats["m2l"] < 100 and stats["near_pairs"] < len(q) ** 2  # only point-like boxes are far
        assert field_error(runs[threads, per], e0) < 1e-4  # float32 rounding of the whole sum
    np.testing.assert_array_equal(runs[1, 16], runs[2, 8])


def test_separate_targets_meet_the_tolerance(hair):
    # sparse targets around the set make large target boxes (TARGET_RADIUS_WEIGHT)
    x, q, _ = hair
    rng = np.random.default_rng(7)
    lo, hi = x.min(axis=0), x.max(axis=0)
    t = np.concatenate([rng.uniform(lo - 0.02, hi + 0.02, size=(1500, 3)), x[:500] + 1e-4])
    _, et0 = evaluate(x, q, t, method="direct")
    for tol in (1e-2, 1e-3):
        _, et = evaluate(x, q, t, method="tree", tolerance=tol)
        assert field_error(et, et0) <= tol
