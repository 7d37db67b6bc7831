import warnings

import numpy as np
import pytest

from hairfield.errors import ConvergenceWarning
from hairfield.rod.elastica import cantilever_bvp, follower_half_turn_load, follower_quarter_turn_load
from hairfield.rod.material import at_humidity
from hairfield.rod.statics import solve_equilibrium, solve_follower, total_energy
from hairfield.rod.system import make_system

from .conftest import horizontal_frame, vertical_frame

MAT = at_humidity(0.65)
EI = MAT.stiffness[0]


def cantilever(n, length=0.1, linear_mass=None, frame=None):
    lm = MAT.linear_mass if linear_mass is None else linear_mass
    return make_system(segments=[n], segment_length=[length / n], root_position=np.zeros((1, 3)),
                       root_frame=(horizontal_frame() if frame is None else frame)[None],
                       stiffness=MAT.stiffness[None], linear_mass=[lm], gravity=[0, 0, -9.81])


def test_small_deflection_cantilever_matches_beam_theory():
    # w L^4 / 8 EI with a load small enough that the linear theory holds to 1e-5
    L = 0.1
    lm = MAT.linear_mass * 1e-4
    r = solve_equilibrium(cantilever(200, L, lm), tolerance=1e-9)
    assert r.success
    w = lm * 9.81
    assert r.nodes[-1, 2] == pytest.approx(-w * L**4 / (8 * EI), rel=2e-4)


def test_large_deflection_under_self_weight_matches_bvp():
    L = 0.1  # w L^3 / EI = 10.9: the tip drops by most of the length
    ref = cantilever_bvp(L, EI, weight_per_length=MAT.linear_mass * 9.81)
    r = solve_equilibrium(cantilever(100, L), tolerance=1e-9)
    assert r.success
    x, z = ref.tip
    assert z < -0.5 * L  # genuinely large
    assert np.hypot(r.nodes[-1, 0] - x, r.nodes[-1, 2] - z) < 5e-4 * L


def test_large_deflection_under_dead_tip_load_matches_bvp():
    L = 0.1
    p = 5 * EI / L**2
    ref = cantilever_bvp(L, EI, tip_load=p)
    s = cantilever(100, L, linear_mass=0.0)
    ext = np.zeros((s.n_nodes, 3))
    ext[-1, 2] = -p
    r = solve_equilibrium(s, external_forces=ext, tolerance=1e-8)
    assert r.success
    x, z = ref.tip
    assert np.hypot(r.nodes[-1, 0] - x, r.nodes[-1, 2] - z) < 2e-4 * L


def test_tip_converges_at_second_order_in_the_segment_count():
    L = 0.1
    ref = cantilever_bvp(L, EI, weight_per_length=MAT.linear_mass * 9.81)
    ns = np.array([10, 20, 40, 80])
    err = []
    for n in ns:
        r = solve_equilibrium(cantilever(int(n), L), tolerance=1e-9)
        err.append(np.hypot(r.nodes[-1, 0] - ref.tip[0], r.nodes[-1, 2] - ref.tip[1]))
    rate = -np.polyfit(np.log(ns), np.log(err), 1)[0]
    assert rate > 1.8, (rate, err)
    # 3 nodes per cm on a 30 cm fiber is h = 3.3 mm; here h = 1 cm at n = 10 already gives:
    assert err[-1] < 1e-4 * L


def test_unloaded_rest_shape_is_an_equilibrium():
    rng = np.random.default_rng(3)
    s = make_system(segments=[40], segment_length=[0.005], root_position=np.zeros((1, 3)),
                    root_frame=vertical_frame()[None], stiffness=MAT.stiffness[None], linear_mass=[MAT.linear_mass],
                    gravity=[0, 0, 0], rest_u=rng.normal(size=(40, 3)) * 20)
    r = solve_equilibrium(s)
    assert r.success and r.nit == 0
    assert np.allclose(r.theta, s.rest_theta)


def test_batched_fibers_equal_single_solves():
    s1 = cantilever(30)
    r1 = solve_equilibrium(s1, tolerance=1e-9)
    both = make_system(segments=[30, 30], segment_length=[0.1 / 30] * 2, root_position=np.zeros((2, 3)),
                       root_frame=np.stack([horizontal_frame()] * 2), stiffness=np.stack([MAT.stiffness] * 2),
                       linear_mass=[MAT.linear_mass] * 2, gravity=[0, 0, -9.81])
    for chunk in (None, 1):
        r2 = solve_equilibrium(both, tolerance=1e-9, chunk=chunk)
        assert np.allclose(r2.nodes[:31], r1.nodes, atol=1e-8) and np.allclose(r2.nodes[31:], r1.nodes, atol=1e-8)


def test_non_convergence_is_reported_not_silent():
    with pytest.warns(ConvergenceWarning, match="not converged"):
        r = solve_equilibrium(cantilever(50), max_iterations=2, tolerance=1e-12)
    assert not r.success
    assert "not converged" in r.message
    assert r.residual > 1e-12
    assert r.status == "max_iterations"


def test_the_result_says_why_the_minimiser_stopped():
    # scipy's own status, not guessed from the iteration count: a tolerance below float
    # precision ends in "no descent" long before the iteration limit
    assert solve_equilibrium(cantilever(50)).status == "converged"
    with pytest.warns(ConvergenceWarning, match="not converged"):
        r = solve_equilibrium(cantilever(50), tolerance=1e-16, max_iterations=2000)
    assert r.status == "no descent" and r.nit < 2000


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
def test_a_non_finite_potential_is_reported_as_such():
    class Nan:  # a broken external potential: NaN energy and forces everywhere
        separable = True

        def __call__(self, nodes):
            return float("nan"), np.full_like(nodes, np.nan)

    with pytest.warns(ConvergenceWarning, match="not converged"):
        r = solve_equilibrium(cantilever(50), potentials=[Nan()])
    assert not r.success and r.status == "not finite"


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [({"tolerance": 0.0}, "tolerance"), ({"max_iterations": 0}, "max_iterations"),
     ({"external_forces": np.zeros((3, 3))}, "external_forces"),
     ({"external_forces": np.full((51, 3), np.nan)}, "NaN"), ({"theta0": np.zeros((2, 3))}, "theta0")],
)
def test_bad_arguments_are_named(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        solve_equilibrium(cantilever(50), **kwargs)


def test_energy_of_node_potential_is_consistent_with_its_forces():
    # a linear potential -f.x is a dead load f: both must give the same equilibrium
    s = cantilever(40, linear_mass=0.0)
    f = np.array([0.0, 2e-6, -3e-6])

    class Linear:
        separable = True

        def __call__(self, nodes):
            return float(-(nodes[1:] @ f).sum()), np.vstack([np.zeros(3), np.tile(-f, (len(nodes) - 1, 1))])

    ext = np.tile(f, (s.n_nodes, 1))
    ext[0] = 0
    a = solve_equilibrium(s, external_forces=ext, tolerance=1e-9)
    b = solve_equilibrium(s, potentials=[Linear()], tolerance=1e-9)
    assert a.success and b.success
    assert np.allclose(a.nodes, b.nodes, atol=1e-9)
    assert a.energy == pytest.approx(b.energy, rel=1e-9)
    # total_energy: the minimised energy at any state
    assert total_energy(s, a.theta, external_forces=ext) == pytest.approx(a.energy, rel=1e-12)
    assert total_energy(s, b.theta, potentials=[Linear()]) == pytest.approx(b.energy, rel=1e-12)
    rest_nodes, _ = s.positions(s.rest_theta)  # straight at rest: no elastic energy, only the loads' work
    work = float(np.sum(ext * (rest_nodes - s.root_position[s.node_fiber])))
    assert total_energy(s, s.rest_theta, external_forces=ext) == pytest.approx(-work, rel=1e-12)
    assert total_energy(s, s.rest_theta, potentials=[Linear()]) == pytest.approx(-work, rel=1e-12)


def _tip_turn(nodes):
    t0 = np.array([0.0, 0.0, 1.0])
    t1 = nodes[-1] - nodes[-2]
    return np.degrees(np.arccos(np.clip(t1 @ t0 / np.linalg.norm(t1), -1, 1)))


def test_follower_load_turns_the_tip_90_and_180_degrees_as_the_elastica():
    L, n = 0.1, 60
    s = make_system(segments=[n], segment_length=[L / n], root_position=np.zeros((1, 3)),
                    root_frame=vertical_frame()[None], stiffness=MAT.stiffness[None], linear_mass=[0.0],
                    gravity=[0, 0, 0])
    p90, p180 = follower_quarter_turn_load(L, EI), follower_half_turn_load(L, EI)
    loads = np.concatenate([np.linspace(0, p90, 6)[1:], np.linspace(p90, p180, 8)[1:]])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        r = solve_follower(s, [1.0, 0.0, 0.0], loads)
    assert r.success
    assert _tip_turn(r.nodes[4]) == pytest.approx(90.0, abs=0.1)
    assert _tip_turn(r.nodes[-1]) == pytest.approx(180.0, abs=0.2)
    # the U: at a half turn the tip points back down, beside the root
    assert r.nodes[-1][-1, 2] < r.nodes[-1][:, 2].max()


def test_energy_never_increases_during_the_minimisation():
    r = solve_equilibrium(cantilever(60), tolerance=1e-9, chunk=None)
    h = np.array(r.history)
    assert len(h) == r.nit >= 5
    assert np.all(np.diff(h) <= 1e-12 * np.abs(h).max())


def test_subset_of_scattered_fibers_solves_like_the_whole():
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene
    from hairfield.scene import load_scene

    sc = load_scene({"hair": {"layout": "tress", "count": 5, "length": "10 cm", "segments": 20, "direction": [1, 0, 0],
                              "curl": {"radius": "4 mm", "pitch": "2 cm"}}})
    s = system_for_scene(sc, from_scene(0.65, sc.material))[1]
    # 3e-9: the five fibers solved together stop at 1.6e-9 (L-BFGS-B finds no lower energy
    # there: "ABNORMAL" with scipy 1.18.1), which a tolerance of 1e-9 reported as not converged
    whole = solve_equilibrium(s, tolerance=3e-9)
    sub = s.subset(np.array([3, 0]))
    part = solve_equilibrium(sub.system, tolerance=3e-9)
    assert whole.success and part.success
    np.testing.assert_allclose(part.nodes, whole.nodes[sub.nodes], atol=1e-9)
    np.testing.assert_allclose(sub.system.rest_theta, s.rest_theta[sub.joints])
    # a range of fibers comes as slices, and the same fibers either way
    rng = s.subset(slice(1, 4))
    assert isinstance(rng.joints, slice) and rng.fibers.tolist() == [1, 2, 3]
    arr = s.subset(np.array([1, 2, 3]))
    np.testing.assert_array_equal(rng.system.rest_theta, arr.system.rest_theta)
    np.testing.assert_array_equal(rng.system.joint_offsets, arr.system.joint_offsets)
    np.testing.assert_array_equal(s.node_mass[rng.nodes], arr.system.node_mass)


def test_solve_subset_holds_the_rest_and_restricts_the_loads():
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene
    from hairfield.rod.statics import solve_subset
    from hairfield.scene import load_scene

    sc = load_scene({"hair": {"layout": "tress", "count": 4, "length": "8 cm", "segments": 16, "direction": [1, 0, 0]}})
    s = system_for_scene(sc, from_scene(0.65, sc.material))[1]
    pull = np.zeros((s.n_nodes, 3))
    pull[s.node_offsets[1:] - 1, 2] = 1e-6  # a dead load on every tip
    whole = solve_equilibrium(s, external_forces=pull, tolerance=1e-9)
    part = s.subset(np.array([2]))
    for solver in ("lbfgsb", "equilibrium"):
        r = solve_subset(part, theta0=None, external_forces=pull[part.nodes], tolerance=1e-9, max_iterations=2000,
                         solver=solver)
        assert r.success
        np.testing.assert_allclose(r.nodes, whole.nodes[part.nodes], atol=1e-8)
    with pytest.raises(ValueError, match="solver"):
        solve_subset(part, theta0=None, tolerance=1e-9, max_iterations=10, solver="newton")


# ----------------------------------------------------------------------------- per-fiber L-BFGS
@pytest.fixture(scope="module")
def draped(tmp_path_factory):
    """24 fibers grown on half an ellipsoidal head, combed back, with the default head barrier."""
    from hairfield.head.model import from_scene as head_from_scene
    from hairfield.pipeline.head_stage import head_potentials
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene
    from hairfield.scene import load_scene

    sc = load_scene({"hair": {"layout": "scalp", "count": 24, "segments": 20, "length": "15 cm",
                              "comb_direction": [0, -1, -1]},
                     "head": {"shape": "ellipsoid", "semi_axes": ["7 cm", "9 cm", "10 cm"], "sdf_resolution": 40}})
    head = head_from_scene(sc.head, cache_dir=tmp_path_factory.mktemp("sdf"))
    system = system_for_scene(sc, from_scene(0.65, sc.material), head=head)[1]
    return system, head_potentials(sc, system, head), head


def test_per_fiber_solver_agrees_with_the_chunked_one_under_contact(draped):
    system, pots, head = draped
    a = solve_equilibrium(system, potentials=pots, method="chunks", max_iterations=3000)
    b = solve_equilibrium(system, potentials=pots)  # auto: one head barrier -> per fiber
    assert a.success and b.success and b.history == []
    assert b.residual <= 1e-7 and np.all(b.fiber_residual <= 1e-7)
    tips_a = system.nodes_by_fiber(a.nodes)[:, -1]
    tips_b = system.nodes_by_fiber(b.nodes)[:, -1]
    assert np.abs(tips_a - tips_b).max() < 2e-5  # m, of 15 cm fibers
    assert b.energy == pytest.approx(a.energy, rel=1e-8)
    # the fibers do rest on the head, and no node is inside it
    d = head.signed_distance(b.nodes)[0]
    assert np.mean(d < 5e-3) > 0.05 and d.min() > -1e-4
    # one memory per fiber: a fraction of the shared memory's iterations (measured 33 against 92)
    assert b.nit < 0.5 * a.nit


def test_concurrent_per_fiber_solve_equals_the_serial_one(draped, monkeypatch):
    import hairfield.rod.statics as st

    system, pots, _ = draped
    monkeypatch.setattr(st, "PACKET", 3)  # 8 packets for 3 threads
    serial = solve_equilibrium(system, potentials=pots, workers=1)
    threads = solve_equilibrium(system, potentials=pots, workers=3)
    assert serial.success and threads.success
    np.testing.assert_array_equal(serial.theta, threads.theta)
    np.testing.assert_array_equal(serial.nodes, threads.nodes)
    assert serial.nfev == threads.nfev and serial.energy == threads.energy
    # and a fiber's solution does not depend on its neighbours
    sub = system.subset(np.array([17, 4]))
    alone = solve_equilibrium(sub.system, potentials=pots, workers=1)
    np.testing.assert_array_equal(alone.theta, serial.theta[sub.joints])


def test_per_fiber_solver_without_contact_matches_the_elastica():
    L = 0.1
    ref = cantilever_bvp(L, EI, weight_per_length=MAT.linear_mass * 9.81)
    r = solve_equilibrium(cantilever(100, L), tolerance=1e-9, method="fibers")
    assert r.success and r.history == []
    x, z = ref.tip
    assert np.hypot(r.nodes[-1, 0] - x, r.nodes[-1, 2] - z) < 5e-4 * L
    # dead loads as external forces: the same equilibrium as the chunked solver
    s = cantilever(40, linear_mass=0.0)
    ext = np.tile([0.0, 2e-6, -3e-6], (s.n_nodes, 1))
    a = solve_equilibrium(s, external_forces=ext, tolerance=1e-9, method="chunks")
    b = solve_equilibrium(s, external_forces=ext, tolerance=1e-9, method="fibers")
    assert a.success and b.success
    assert np.abs(a.nodes - b.nodes).max() < 1e-7 and b.energy == pytest.approx(a.energy, rel=1e-9)


def test_per_fiber_non_convergence_is_reported_not_silent(draped):
    system, pots, _ = draped
    with pytest.warns(ConvergenceWarning, match="fibers missed the tolerance"):
        r = solve_equilibrium(system, potentials=pots, max_iterations=3)
    assert not r.success and r.residual > 1e-7 and "iteration limit" in r.message
    assert r.status == "max_iterations"
    assert np.all(np.isfinite(r.nodes))


def test_per_fiber_method_is_refused_for_loads_it_cannot_compile(draped):
    system, pots, _ = draped

    class Other:
        separable = True

        def __call__(self, nodes):
            return 0.0, np.zeros_like(nodes)

    with pytest.raises(ValueError, match="HeadBarrier"):
        solve_equilibrium(system, potentials=[Other()], method="fibers")
    with pytest.raises(ValueError, match="HeadBarrier"):
        solve_equilibrium(system, potentials=[*pots, *pots], method="fibers")
    with pytest.raises(ValueError, match="method"):
        solve_equilibrium(system, method="newton")
    with pytest.raises(ValueError, match="workers"):
        solve_equilibrium(system, potentials=pots, workers=0)


def test_lbfgsb_that_stops_short_is_restarted_with_fresh_memory(monkeypatch):
    # scipy's L-BFGS-B stopping short of the tolerance without reaching a limit (its C
    # version does so with ftol = 0 at an iteration that lowers the energy by nothing,
    # scipy issue #23161) is restarted from where it stopped while the gradient falls
    # (`LBFGS_RESTARTS`). Here every call is cut to 2 iterations and reported as such a stop
    import scipy.optimize

    import hairfield.rod.statics as st

    real = scipy.optimize.minimize
    calls = []

    def short(*args, **kwargs):
        kwargs["options"] = dict(kwargs["options"], maxiter=2)
        r = real(*args, **kwargs)
        r.status = 0
        calls.append(int(r.nit))
        return r

    monkeypatch.setattr(scipy.optimize, "minimize", short)
    monkeypatch.setattr(st, "LBFGS_RESTARTS", 200)
    r = solve_equilibrium(cantilever(50), tolerance=1e-8, method="chunks")
    assert r.success and len(calls) > 2 and r.nit == sum(calls)
    ref = solve_equilibrium(cantilever(50), tolerance=1e-10, method="fibers")
    np.testing.assert_allclose(r.nodes, ref.nodes, atol=1e-6 * np.abs(ref.nodes).max())
    calls.clear()
    monkeypatch.setattr(st, "LBFGS_RESTARTS", 0)
    with pytest.warns(ConvergenceWarning, match="not converged"):
        r = solve_equilibrium(cantilever(50), tolerance=1e-8, method="chunks")
    assert calls == [2] and r.status == "no descent"


# --- nothing absurd called converged (issue 23) -------------------------------------------


def test_one_singular_node_cannot_swamp_the_residual_reference():
    from hairfield.rod.statics import LOAD_CAP, reference_torque

    s = cantilever(20)
    weight = s.node_mass[:, None] * np.array([0.0, 0.0, -9.81])
    base = reference_torque(s, weight)
    spiked = weight.copy()
    spiked[7] = [1e20, 0.0, 0.0]  # the pair force of two tracers 1e-12 m apart, bare 1/r
    t = reference_torque(s, spiked)
    typical = float(np.median(np.linalg.norm(weight, axis=1)))
    # at most LOAD_CAP typical nodes more than without the spike (before: 1e20 N x L)
    assert base[0] < t[0] <= base[0] + s.lengths[0] * LOAD_CAP * typical * (1 + 1e-12)
    assert not np.isfinite(reference_torque(s, np.where(np.arange(len(weight))[:, None] == 3, np.inf, weight))[0])


def test_non_finite_residuals_are_never_small():
    from hairfield.rod.statics import fiber_residual

    s = cantilever(5)
    g = np.ones((s.n_joints, 3))
    assert fiber_residual(s, g, np.array([np.inf]))[0] == np.inf  # g / inf = 0 before
    assert fiber_residual(s, np.full_like(g, np.nan), np.array([1.0]))[0] == np.inf
    assert fiber_residual(s, g, np.array([2.0]))[0] == 0.5


def test_an_absurd_load_is_not_called_converged():
    # one node pushed with an absurd force: the reference used to grow with it, so the
    # start's residual looked tiny and 0 iterations were reported as converged
    s = cantilever(20)
    ext = np.zeros((s.n_nodes, 3))
    ext[10] = [0.0, 1e300, 0.0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = solve_equilibrium(s, external_forces=ext, tolerance=1e-7, max_iterations=50)
    assert not r.success
    assert r.status != "converged"
