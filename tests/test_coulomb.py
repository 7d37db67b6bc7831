import math

import numpy as np
import pytest

from hairfield.constants import K_COULOMB
from hairfield.coulomb import engine as coulomb
from hairfield.coulomb import mixed as mixed_mod
from hairfield.coulomb import potential as potential_mod
from hairfield.coulomb.engine import evaluate

K = 8.9875517923e9  # 1 / (4 pi eps0), N m^2 / C^2, by hand


def field_error(e, e_ref):
    """Largest pointwise field error over the RMS reference field (the tolerance's measure)."""
    rms = np.sqrt(np.mean(np.sum(e_ref**2, axis=1)))
    return float(np.max(np.linalg.norm(e - e_ref, axis=1)) / rms)


def hair_cloud(n_fibers, per_fiber, seed=0, spacing=3e-3):
    """Charges along wavy vertical fibers in a 1 cm bundle: hair-like, with close pairs."""
    rng = np.random.default_rng(seed)
    roots = rng.normal(scale=3e-3, size=(n_fibers, 2))
    s = spacing * (np.arange(per_fiber) + 0.5)
    phase = rng.uniform(0, 2 * np.pi, n_fibers)
    x = roots[:, :1] + 4e-3 * np.cos(2 * np.pi * s / 0.02 + phase[:, None])
    y = roots[:, 1:] + 4e-3 * np.sin(2 * np.pi * s / 0.02 + phase[:, None])
    z = -np.broadcast_to(s, x.shape)
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def test_constant_is_si():
    assert K_COULOMB == pytest.approx(K, rel=1e-10)
    assert K_COULOMB == pytest.approx(1 / (4 * math.pi * 8.8541878128e-12), rel=1e-12)


@pytest.mark.parametrize("method", ["direct", "mixed", "tree", "fmm"])
def test_two_charges_by_hand(method):
    # +1 nC at the origin, -2 nC 10 cm along x
    x = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    q = np.array([1e-9, -2e-9])
    tol = 1e-6 if method == "mixed" else 1e-10
    pot, e = evaluate(x, q, method=method, tolerance=tol, regularisation=0.0)
    # at charge 0 only charge 1 acts: phi = k q1 / r = -179.75 V, E points to the negative charge
    assert pot[0] == pytest.approx(K * -2e-9 / 0.1, rel=tol)
    assert pot[1] == pytest.approx(K * 1e-9 / 0.1, rel=tol)
    np.testing.assert_allclose(e[0], [K * 2e-9 / 0.01, 0, 0], rtol=tol, atol=1e-9)  # +1797.5 V/m
    np.testing.assert_allclose(e[1], [K * 1e-9 / 0.01, 0, 0], rtol=tol, atol=1e-9)  # away from +q
    assert e[0, 0] == pytest.approx(1797.51, rel=1e-5)
    # targets path: a point at (0, 0.2, 0) sees both charges
    t = np.array([[0.0, 0.2, 0.0]])
    pt, et = evaluate(x, q, t, method=method, tolerance=tol, regularisation=0.0)
    r1 = np.array([-0.1, 0.2, 0.0])
    expect = K * 1e-9 * np.array([0, 0.2, 0]) / 0.2**3 + K * -2e-9 * r1 / np.linalg.norm(r1) ** 3
    assert pt[0] == pytest.approx(K * (1e-9 / 0.2 - 2e-9 / math.sqrt(0.05)), rel=tol)
    np.testing.assert_allclose(et[0], expect, rtol=tol, atol=1e-12)


@pytest.mark.parametrize("method", ["direct", "fmm"])
def test_charged_ring_on_its_axis(method):
    # ring of radius R, total charge Q: phi = k Q / sqrt(R^2 + z^2), Ez = k Q z / (R^2 + z^2)^(3/2)
    r_ring, total, n = 0.05, 3e-9, 4000
    a = 2 * np.pi * np.arange(n) / n
    x = np.stack([r_ring * np.cos(a), r_ring * np.sin(a), np.zeros(n)], axis=1)
    q = np.full(n, total / n)
    z = np.array([0.0, 0.01, 0.05, 0.2])
    t = np.stack([np.zeros(4), np.zeros(4), z], axis=1)
    pot, e = evaluate(x, q, t, method=method, tolerance=1e-9)
    d = r_ring**2 + z**2
    np.testing.assert_allclose(pot, K * total / np.sqrt(d), rtol=1e-8)
    np.testing.assert_allclose(e[:, 2], K * total * z / d**1.5, rtol=1e-7, atol=1e-8 * K * total / r_ring**2)
    np.testing.assert_allclose(e[:, :2], 0.0, atol=1e-6 * K * total / r_ring**2)


@pytest.mark.parametrize("tolerance", [1e-3, 1e-6, 1e-9])
def test_fmm_meets_its_tolerance_against_direct_sources_only(tolerance):
    x = hair_cloud(60, 60, seed=1)
    q = np.random.default_rng(2).uniform(0.5, 1.5, len(x)) * -7.8e-14
    _, e0 = evaluate(x, q, method="direct")
    info = {}
    _, e = evaluate(x, q, method="fmm", tolerance=tolerance, info=info)
    assert info["method"] == "fmm"
    err = field_error(e, e0)
    assert err <= tolerance
    assert err > 0  # it really is a different engine


@pytest.mark.parametrize("method", ["mixed", "fmm"])
def test_fast_engines_meet_1e6_on_hair_with_close_pairs(method):
    x = hair_cloud(100, 60, seed=9)
    rng = np.random.default_rng(10)
    idx = rng.choice(len(x), 40, replace=False)
    # pairs 0.1 to 1.5 mm apart straddle the mixed engine's float32/float64 fade
    x[idx[:20]] = x[idx[20:]] + rng.normal(scale=6e-4, size=(20, 3))
    q = np.full(len(x), -7.8e-14)
    p0, e0 = evaluate(x, q, method="direct")
    p, e = evaluate(x, q, method=method, tolerance=1e-6)
    assert field_error(e, e0) <= 1e-6
    assert np.max(np.abs(p - p0)) <= 1e-6 * np.sqrt(np.mean(p0**2))
    t = rng.uniform(-0.02, 0.02, size=(500, 3)) + x.mean(axis=0)
    t[:10] = x[:10] + 3e-4  # targets near charges
    _, et0 = evaluate(x, q, t, method="direct")
    _, et = evaluate(x, q, t, method=method, tolerance=1e-6)
    # scattered targets make wide target blocks: the mixed engine keeps only ~1e-5 there,
    # which is why "auto" offers it for sources-only evaluations alone
    assert field_error(et, et0) <= (1e-5 if method == "mixed" else 1e-6)
    assert coulomb.choose_method(len(x), len(t), 1e-6, targets=True) != "mixed"


def test_mixed_is_continuous_across_its_near_radius():
    # a pair swept through the float32/float64 hand-over: the field follows 1/r^2 smoothly
    r = mixed_mod.MIXED_NEAR_RADIUS * np.linspace(0.3, 1.7, 141)
    x = np.array([[0.0, 0.0, 0.0]])
    t = np.stack([r, np.zeros_like(r), np.zeros_like(r)], axis=1)
    _, e = evaluate(x, np.array([1e-12]), t, method="mixed", tolerance=1e-6)
    np.testing.assert_allclose(e[:, 0], K * 1e-12 / r**2, rtol=1e-6)


@pytest.mark.parametrize("tolerance", [1e-2, 1e-3, 1e-4])
@pytest.mark.parametrize("signs", ["one", "mixed"])
def test_tree_meets_its_tolerance(tolerance, signs):
    rng = np.random.default_rng(12)
    if signs == "one":
        x = hair_cloud(150, 60, seed=13)
        q = np.full(len(x), -7.8e-14)
    else:
        x = rng.uniform(-0.05, 0.05, size=(9000, 3))
        q = rng.normal(size=9000) * 1e-13
    _, e0 = evaluate(x, q, method="direct")
    info = {}
    _, e = evaluate(x, q, method="tree", tolerance=tolerance, info=info)
    err = field_error(e, e0)
    assert info["method"] == "tree" and 0 < err <= tolerance
    # targets path: a separate target tree
    t = rng.uniform(-0.06, 0.06, size=(3000, 3)) + x.mean(axis=0)
    _, et0 = evaluate(x, q, t, method="direct")
    _, et = evaluate(x, q, t, method="tree", tolerance=tolerance)
    assert field_error(et, et0) <= tolerance


@pytest.mark.parametrize("method", ["direct", "mixed", "tree", "fmm"])
def test_single_and_coincident_charges_are_finite_everywhere(method):
    # one charge: no field on itself; two coincident: the ball's centre potential 3kq/(2a)
    for x in (np.zeros((1, 3)), np.zeros((2, 3))):
        q = np.full(len(x), 1e-12)
        pot, e = evaluate(x, q, method=method, tolerance=1e-3)
        assert np.all(np.isfinite(pot)) and np.all(np.isfinite(e))
        expect = 0.0 if len(x) == 1 else 1.5 * K * 1e-12 / coulomb.DEFAULT_REGULARISATION
        np.testing.assert_allclose(pot, expect, rtol=1e-6)
        np.testing.assert_allclose(e, 0.0, atol=1e-9)


def test_tree_handles_duplicates_and_degenerate_sets():
    # all charges on a line, and coincident points deeper than the Morton resolution
    x = np.zeros((500, 3))
    x[:, 2] = np.linspace(0, 0.3, 500)
    x[250:260] = x[250]
    q = np.full(500, 1e-13)
    _, e0 = evaluate(x, q, method="direct")
    _, e = evaluate(x, q, method="tree", tolerance=1e-3)
    assert np.all(np.isfinite(e)) and field_error(e, e0) <= 1e-3


@pytest.mark.parametrize("tolerance", [1e-3, 1e-6])
def test_fmm_meets_its_tolerance_at_targets(tolerance):
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.05, 0.05, size=(3000, 3))
    q = rng.normal(size=3000) * 1e-12
    t = rng.uniform(-0.08, 0.08, size=(2000, 3))
    p0, e0 = evaluate(x, q, t, method="direct")
    p, e = evaluate(x, q, t, method="fmm", tolerance=tolerance)
    assert field_error(e, e0) <= tolerance
    assert np.max(np.abs(p - p0)) <= tolerance * np.sqrt(np.mean(p0**2))


def test_self_term_excluded_equals_leave_one_out():
    rng = np.random.default_rng(4)
    x = rng.uniform(-0.01, 0.01, size=(50, 3))
    q = rng.normal(size=50) * 1e-12
    pot, e = evaluate(x, q, method="direct", regularisation=0.0)
    for i in (0, 17, 49):
        mask = np.arange(50) != i
        pi, ei = evaluate(x[mask], q[mask], x[i : i + 1], method="direct", regularisation=0.0)
        assert pot[i] == pytest.approx(pi[0], rel=1e-12)
        np.testing.assert_allclose(e[i], ei[0], rtol=1e-11)


def test_regularisation_is_exactly_coulomb_beyond_its_radius_and_finite_inside():
    a = 5e-5
    x = np.array([[0.0, 0.0, 0.0]])
    q = np.array([1e-12])
    r = np.array([0.0, 1e-6, 2e-5, 4.9e-5, 5.0e-5, 5.1e-5, 1e-3, 0.1])
    t = np.stack([r, np.zeros_like(r), np.zeros_like(r)], axis=1)
    pot, e = evaluate(x, q, t, method="direct", regularisation=a)
    pb, eb = evaluate(x, q, t[1:], method="direct", regularisation=0.0)
    out = r >= a
    # identical (to rounding) to the bare kernel from r = a on
    np.testing.assert_allclose(pot[out], pb[out[1:]], rtol=1e-13)
    np.testing.assert_allclose(e[out], eb[out[1:]], rtol=1e-13)
    # inside: uniformly charged ball, finite, continuous at r = a
    inside = ~out
    np.testing.assert_allclose(pot[inside], K * 1e-12 * (3 * a**2 - r[inside] ** 2) / (2 * a**3), rtol=1e-10)
    np.testing.assert_allclose(e[inside, 0], K * 1e-12 * r[inside] / a**3, rtol=1e-10, atol=1e-12 * K * 1e-12 / a**2)
    assert np.all(np.isfinite(pot)) and np.all(np.isfinite(e))
    assert e[0, 0] == 0.0 and pot[0] == pytest.approx(1.5 * K * 1e-12 / a)
    assert e[3, 0] == pytest.approx(K * 1e-12 / a**2, rel=0.03)  # nearly the surface value
    # the bare field at 1 um would be 2,500 times the ball's surface field
    assert eb[0, 0] > 2000 * e[4, 0]


def test_regularised_engines_agree_on_close_pairs_and_forces_balance():
    x = hair_cloud(80, 40, seed=5)
    rng = np.random.default_rng(6)
    # plant near-coincident pairs (1 to 30 um) and one exact duplicate
    idx = rng.choice(len(x), 20, replace=False)
    x[idx[:10]] = x[idx[10:]] + rng.normal(scale=1e-5, size=(10, 3))
    x[idx[0]] = x[idx[10]]
    q = np.full(len(x), -7.8e-14)
    info = {}
    p0, e0 = evaluate(x, q, method="direct", info=info)
    assert info["close_pairs"] >= 20
    assert np.all(np.isfinite(e0))
    _, e1 = evaluate(x, q, method="fmm", tolerance=1e-6)
    assert field_error(e1, e0) <= 1e-6
    # symmetric kernel: internal forces sum to zero (Newton's third law)
    f = q[:, None] * e0
    assert np.linalg.norm(f.sum(axis=0)) <= 1e-10 * np.abs(f).sum()
    # the bare sum is dominated by the planted pairs
    _, eb = evaluate(x, q, method="direct", regularisation=0.0)
    assert np.linalg.norm(eb, axis=1).max() > 10 * np.linalg.norm(e0, axis=1).max()


def test_regularisation_leaves_the_field_away_from_the_charges_unchanged():
    x = hair_cloud(30, 30, seed=7)
    q = np.full(len(x), -7.8e-14)
    t = np.array([[0.03, 0.0, -0.05], [0.0, 0.12, -0.04], [0.01, 0.01, 0.01]])
    p1, e1 = evaluate(x, q, t, method="direct", regularisation=5e-5)
    p0, e0 = evaluate(x, q, t, method="direct", regularisation=0.0)
    np.testing.assert_array_equal(e1, e0)
    np.testing.assert_array_equal(p1, p0)


def planted_hair(seed=5):
    """hair_cloud(80, 40) with pairs 1-30 um apart (inside a), exact duplicates (r = 0)
    and pairs around the mixed engine's near radius (0.6 mm)."""
    x = hair_cloud(80, 40, seed=seed)
    rng = np.random.default_rng(seed + 100)
    idx = rng.choice(len(x), 40, replace=False)
    x[idx[:10]] = x[idx[10:20]] + rng.normal(scale=1e-5, size=(10, 3))
    x[idx[20:25]] = x[idx[25:30]]
    x[idx[30:35]] = x[idx[35:40]] + rng.normal(scale=6e-4, size=(5, 3))
    return x


@pytest.mark.parametrize("regularisation", [0.0, 5e-5, 3e-3])
def test_symmetric_mixed_matches_direct_with_close_pairs_and_duplicates(regularisation):
    # sources-only "mixed" is the symmetric engine: every pair once, float64 near blocks
    x = planted_hair()
    q = np.full(len(x), -7.8e-14)
    i0, i1 = {}, {}
    p0, e0 = evaluate(x, q, method="direct", regularisation=regularisation, info=i0)
    p, e = evaluate(x, q, method="mixed", regularisation=regularisation, info=i1)
    assert i1["method"] == "mixed"
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(e))
    assert field_error(e, e0) <= 1e-6  # measured 2e-9 to 2e-7
    assert np.max(np.abs(p - p0)) <= 1e-6 * np.sqrt(np.mean(p0**2))
    # the same close pairs (ordered, duplicates included) as the KD-tree correction
    assert i1["close_pairs"] == i0["close_pairs"]
    assert (i0["close_pairs"] >= 30) == (regularisation > 0)
    # Newton's third law holds in the sum itself: internal forces cancel
    f = q[:, None] * e
    assert np.linalg.norm(f.sum(axis=0)) <= 1e-9 * np.abs(f).sum()


@pytest.mark.parametrize("n", [2, 63, 64, 65, 300, 5000])
def test_symmetric_mixed_on_generic_clouds_of_any_size(n):
    # clouds of both signs in a 10 cm cube; sizes around the 64-point block and its padding
    rng = np.random.default_rng(n)
    x = rng.uniform(-0.05, 0.05, size=(n, 3))
    q = rng.normal(size=n) * 1e-12
    p0, e0 = evaluate(x, q, method="direct")
    p, e = evaluate(x, q, method="mixed")
    assert field_error(e, e0) <= 1e-6
    assert np.max(np.abs(p - p0)) <= 1e-6 * np.max(np.abs(p0))


def test_symmetric_mixed_across_its_near_radius():
    # two tight clusters of 64 charges swept through the float32/float64 block hand-over
    rng = np.random.default_rng(11)
    c = rng.normal(scale=5e-5, size=(64, 3))
    q = np.full(128, 1e-13)
    for d in mixed_mod.MIXED_NEAR_RADIUS * np.array([0.3, 0.9, 1.0, 1.1, 2.0, 5.0]) + 4e-4:
        x = np.concatenate([c, c[::-1] + [d, 0.0, 0.0]])
        _, e0 = evaluate(x, q, method="direct")
        _, e = evaluate(x, q, method="mixed")
        assert field_error(e, e0) <= 1e-6


def test_mixed_targets_path_is_one_sided_and_matches_direct():
    # probes at sources (r = 0: the ball's centre), inside a, and around the fibers
    x = planted_hair(seed=6)
    q = np.full(len(x), -7.8e-14)
    rng = np.random.default_rng(13)
    t = x[rng.choice(len(x), 300, replace=False)] + rng.normal(scale=2e-4, size=(300, 3))
    t[:20] = x[:20]
    t[20:40] = x[20:40] + 2e-5
    i0, i1 = {}, {}
    p0, e0 = evaluate(x, q, t, method="direct", info=i0)
    p, e = evaluate(x, q, t, method="mixed", info=i1)
    assert i1["method"] == "mixed" and i1["close_pairs"] == i0["close_pairs"] >= 40
    assert field_error(e, e0) <= 1e-6
    assert np.max(np.abs(p - p0)) <= 1e-6 * np.sqrt(np.mean(p0**2))
    # targets equal to the charges: the self ball counts there (it is excluded only when
    # targets is None), identically in both engines
    pt0, et0 = evaluate(x, q, x, method="direct")
    pt, et = evaluate(x, q, x, method="mixed")
    ps, es = evaluate(x, q, method="mixed")
    assert field_error(et, et0) <= 1e-6
    np.testing.assert_allclose(pt - ps, 1.5 * K * q / coulomb.DEFAULT_REGULARISATION, rtol=1e-5)


@pytest.mark.parametrize("method", ["direct", "mixed"])
def test_threads_do_not_change_the_sum(method):
    x = hair_cloud(20, 50, seed=8)
    q = np.full(len(x), 1e-13)
    _, e1 = evaluate(x, q, method=method, threads=1)
    _, e2 = evaluate(x, q, method=method, threads=2)
    np.testing.assert_allclose(e1, e2, rtol=1e-12, atol=1e-12 * np.abs(e1).max())


def test_auto_picks_by_size_and_tolerance():
    assert coulomb.choose_method(10, 10, 1e-6) == "direct"
    assert coulomb.choose_method(29_700, 29_700, 1e-6) == "mixed"
    assert coulomb.choose_method(29_700, 29_700, 1e-8) == "direct"
    assert coulomb.choose_method(1_000_000, 1_000_000, 1e-3) in ("tree", "fmm")
    assert coulomb.choose_method(100_000, 100_000, 1e-3) == "tree"
    assert coulomb.choose_method(1_000_000, 1_000_000, 1e-14) == "direct"
    info = {}
    evaluate(np.zeros((1, 3)), np.ones(1), np.ones((1, 3)), info=info)
    assert info["method"] == "direct"


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        (
            {"positions": np.array([[0.0, np.nan, 0.0]]), "charges": np.ones(1)},
            "positions has a non-finite",
        ),
        ({"positions": np.zeros((0, 3)), "charges": np.zeros(0)}, "positions is empty"),
        ({"positions": np.zeros((2, 3)), "charges": np.ones(3)}, "charges has shape"),
        ({"positions": np.zeros((2, 2)), "charges": np.ones(2)}, "positions has shape"),
        (
            {"positions": np.zeros((2, 3)), "charges": np.ones(2), "targets": np.zeros((0, 3))},
            "targets is empty",
        ),
        (
            {
                "positions": np.zeros((2, 3)),
                "charges": np.ones(2),
                "targets": np.full((1, 3), np.inf),
            },
            "targets has a non-finite",
        ),
        (
            {"positions": np.zeros((2, 3)), "charges": np.ones(2), "tolerance": 0.0},
            "tolerance = 0.0",
        ),
        ({"positions": np.zeros((2, 3)), "charges": np.ones(2), "tolerance": -1e-3}, "tolerance"),
        (
            {"positions": np.zeros((2, 3)), "charges": np.ones(2), "method": "octree"},
            "method = 'octree'",
        ),
        (
            {"positions": np.zeros((2, 3)), "charges": np.ones(2), "regularisation": -1.0},
            "regularisation",
        ),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(")):
        evaluate(**kwargs)


def test_tracer_energy_gradient_is_minus_the_nodal_coulomb_force():
    from hairfield.charged.tracers import tracer_map

    # fiber 1 runs 20 um beside fiber 0 (close pairs inside the ball), fiber 2 crosses them
    rng = np.random.default_rng(11)
    s_ = np.arange(11) * 0.004
    f0 = np.stack([s_, np.zeros(11), np.zeros(11)], axis=1)
    f1 = f0 + [0.0, 2e-5, 0.0]
    f2 = np.stack([np.full(11, 0.02), s_ - 0.02, np.full(11, 0.001)], axis=1)
    nodes = np.concatenate([f0, f1, f2]) + rng.normal(scale=2e-6, size=(33, 3))
    tm = tracer_map(np.array([0, 11, 22, 33]), np.full(3, 0.004), line_density=-2.6e-11, tracer_density=500.0)
    pot = potential_mod.CoulombPotential(tm, method="direct", regularisation=5e-5)
    u0, g = pot(nodes)
    assert pot.last_info["close_pairs"] > 0 and not pot.separable
    dx = rng.normal(size=nodes.shape)
    for h in (1e-6, 1e-7):
        up, _ = pot(nodes + h * dx)
        um, _ = pot(nodes - h * dx)
        fd = (up - um) / (2 * h)
        assert fd == pytest.approx(np.sum(g * dx), rel=1e-5)
    # like charges: the energy is positive and drops when the fibers move apart
    assert u0 > 0
    spread = nodes.copy()
    spread[11:22] += [0.0, 0.01, 0.0]
    assert pot(spread)[0] < u0


@pytest.mark.slow
def test_fmm_on_the_tress_meets_the_tolerance():
    from hairfield.charged.tracers import tracer_map_for_system
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.pipeline.planning import resolve_scene
    from hairfield.rod.material import from_scene

    sc = resolve_scene(None)
    _, system = system_for_scene(sc, from_scene(sc.environment.humidity, sc.material))
    nodes, _ = system.positions(system.rest_theta)
    tm = tracer_map_for_system(system, line_density=-2.57e-11, tracer_density=330.0)
    x = tm.positions(nodes)
    _, e0 = evaluate(x, tm.charges, method="direct")
    for tol in (1e-3, 1e-6):
        _, e = evaluate(x, tm.charges, method="fmm", tolerance=tol)
        assert field_error(e, e0) <= tol
    _, e = evaluate(x, tm.charges, method="mixed")
    assert field_error(e, e0) <= 1e-6
    for tol in (1e-2, 1e-3):
        _, e = evaluate(x, tm.charges, method="tree", tolerance=tol)
        assert field_error(e, e0) <= tol
