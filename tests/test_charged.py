import logging
import math
import re

import numpy as np
import pytest

from hairfield.charged.equilibrium import Anderson, charging_schedule, fiber_groups, solve_charged
from hairfield.charged.nearfield import NearField
from hairfield.charged.tracers import tracer_map_for_system
from hairfield.coulomb.potential import CoulombPotential
from hairfield.errors import ConvergenceWarning
from hairfield.pipeline.layouts import system_for_scene
from hairfield.rod.material import from_scene
from hairfield.rod.statics import solve_equilibrium
from hairfield.scene import load_scene

LAMBDA = -2.568e-11  # the paper's -7.7e-4 statC/cm in C/m


def _tress(count=8, segments=30, length="12 cm", direction=(0, 0, -1)):
    sc = load_scene({"hair": {"layout": "tress", "count": count, "length": length, "segments": segments,
                              "direction": list(direction), "cross_section": ["3 mm", "2 mm"],
                              "curl": {"radius": "4 mm", "pitch": "2 cm"}}})
    return system_for_scene(sc, from_scene(0.65, sc.material))[1]


def test_schedule_is_logarithmic_with_decaying_increments():
    f = charging_schedule(5)
    np.testing.assert_allclose(f, np.log1p((np.e - 1) * np.arange(1, 6) / 5))
    assert f[-1] == 1.0
    assert np.all(np.diff(np.concatenate([[0], f])) > 0)
    assert np.all(np.diff(np.diff(np.concatenate([[0], f]))) < 0)
    np.testing.assert_array_equal(charging_schedule(1), [1.0])
    with pytest.raises(ValueError, match="steps"):
        charging_schedule(0)


def test_coulomb_energy_gradient_matches_finite_differences():
    s = _tress(3, 10)
    tm = tracer_map_for_system(s, line_density=LAMBDA * 300, tracer_density=330)
    pot = CoulombPotential(tm, method="direct")
    rng = np.random.default_rng(0)
    nodes, _ = s.positions(s.rest_theta + rng.normal(size=s.rest_theta.shape) * 0.05)
    e, g = pot(nodes)
    assert e > 0  # like charges
    eps = 1e-7
    for idx in rng.choice(np.arange(1, s.n_nodes), 6, replace=False):
        for c in range(3):
            xp, xm = nodes.copy(), nodes.copy()
            xp[idx, c] += eps
            xm[idx, c] -= eps
            fd = (pot(xp)[0] - pot(xm)[0]) / (2 * eps)
            assert fd == pytest.approx(g[idx, c], rel=1e-4, abs=1e-6 * np.abs(g).max())


def test_near_field_of_all_pairs_is_the_full_coulomb_energy():
    s = _tress(3, 10)
    tm = tracer_map_for_system(s, line_density=LAMBDA * 10, tracer_density=330)
    nodes, _ = s.positions(s.rest_theta)
    pos = tm.positions(nodes)
    m = len(pos)
    pairs = np.array([(i, j) for i in range(m) for j in range(i + 1, m)])
    near = NearField(tm, pairs, tm.charges, 5e-5)
    e_near, f_near = near.tracer_forces(pos)
    pot = CoulombPotential(tm, method="direct")
    e_full, _ = pot(nodes)
    _, _, field = pot.fields(nodes)
    assert e_near == pytest.approx(e_full, rel=1e-10)
    np.testing.assert_allclose(f_near, tm.charges[:, None] * field, rtol=1e-8, atol=1e-12 * np.abs(f_near).max())


def test_zero_charge_is_the_uncharged_equilibrium():
    s = _tress()
    tm = tracer_map_for_system(s, line_density=0.0, tracer_density=330)
    a = solve_equilibrium(s)
    b = solve_charged(s, tm, coupling="monolithic", method="direct")
    assert b.success
    np.testing.assert_allclose(b.equilibrium.nodes, a.nodes, atol=1e-7)


def _straight_tress_and_its_minimum(count):
    """Straight fibers at 30x the paper's charge, their tracers and the monolithic minimum."""
    sc = load_scene({"hair": {"layout": "tress", "count": count, "length": "12 cm", "segments": 30,
                              "cross_section": ["4 mm", "3 mm"]}})
    s = system_for_scene(sc, from_scene(0.65, sc.material))[1]
    tm = tracer_map_for_system(s, line_density=LAMBDA * 30, tracer_density=330)
    return s, tm, solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-8)


@pytest.mark.parametrize("coupling", ["split", "auto"])
def test_couplings_agree_with_the_monolithic_minimum(coupling):
    # straight fibers that do not cross: one minimum (curly fibers that wind around each other
    # have several, and different paths may end in different ones)
    s, tm, ref = _straight_tress_and_its_minimum(8)
    assert ref.success and ref.status == "torque residual"
    r = solve_charged(s, tm, coupling=coupling, method="direct", tolerance=3e-8, max_outer=200)
    assert r.success
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=1e-5)


def test_split_with_sweeps_reaches_the_monolithic_minimum(caplog):
    # the inner problem by coloured fiber-by-fiber sweeps (hairfield.charged.closepairs), each fiber's
    # own field exact: the outer iteration (fresh forces) must end at the same minimum
    s, tm, ref = _straight_tress_and_its_minimum(8)
    with caplog.at_level(logging.DEBUG, logger="hairfield.charged"):
        r = solve_charged(s, tm, coupling="split", method="direct", tolerance=3e-8, max_outer=200, inner="sweeps")
    assert r.success and r.status == "torque residual"
    assert re.search(r"split outer \d+: \d+ colours, \d+ sweeps", caplog.text)
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=1e-5)
    assert r.energy_monotone  # every sweep lowered its inner energy
    with pytest.raises(ValueError, match="inner"):
        solve_charged(s, tm, coupling="split", inner="fast")


def test_split_with_springs_on_every_fiber_reaches_the_monolithic_minimum(caplog, monkeypatch):
    # every fiber taken for a swinging one from the third outer iteration on: all get proximal
    # springs (SPRING_START x the plasma stiffness) towards where the far field was frozen.
    # They vanish at the fixed point, so the split must still end at the same minimum
    import hairfield.charged.equilibrium as ch

    monkeypatch.setattr(ch, "_swinging", lambda step, prev: np.ones(len(step), dtype=bool))
    monkeypatch.setattr(ch, "SPRING_MAX", ch.SPRING_START)
    s, tm, ref = _straight_tress_and_its_minimum(8)
    with caplog.at_level(logging.DEBUG, logger="hairfield.charged"):
        r = solve_charged(s, tm, coupling="split", method="direct", tolerance=3e-8, max_outer=200, inner="sweeps")
    assert r.success and r.status == "torque residual"
    assert "springs on 8 fibers, up to 0.25 x the plasma stiffness" in caplog.text
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=1e-5)


def test_grouped_split_reaches_the_monolithic_minimum(caplog):
    # 12 straight fibers in groups of 3 spatial neighbours: pairs across groups are lagged
    # by one Gauss-Seidel sweep, yet the outer iteration (fresh forces) must end at the same
    # minimum as the one-problem solve
    s, tm, ref = _straight_tress_and_its_minimum(12)
    with caplog.at_level(logging.DEBUG, logger="hairfield.charged"):
        r = solve_charged(s, tm, coupling="split", method="direct", tolerance=3e-8, max_outer=200, group_size=3,
                          near_radius=3e-3, inner="coupled")
    assert ref.success and r.success and r.status == "torque residual"
    cross = [int(m.group(1)) for m in re.finditer(r"group \d+/4: 3 fibers, \d+ intra and (\d+) cross", caplog.text)]
    assert len(cross) >= 4 and max(cross) > 0  # four groups, coupled by lagged pairs
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=1e-5)


def test_fiber_groups_are_a_partition_of_spatial_neighbours():
    s = _tress(count=40, segments=10)
    nodes, _ = s.positions(s.rest_theta)
    groups = fiber_groups(s, nodes, 7)
    assert [len(g) for g in groups] == [7, 7, 7, 7, 6, 6]
    np.testing.assert_array_equal(np.sort(np.concatenate(groups)), np.arange(40))
    # neighbours share a group: the distance of fiber centroids from their group's mean
    # is well below that of random groups of the same sizes
    root = np.add.reduceat(nodes, s.node_offsets[:-1], axis=0)  # centroids (x count)

    def spread(gs):
        return np.mean([np.linalg.norm(root[g] - root[g].mean(axis=0), axis=1).mean() for g in gs])

    rng = np.random.default_rng(0)
    perm = rng.permutation(40)
    rand = np.split(perm, np.cumsum([len(g) for g in groups])[:-1])
    assert spread(groups) < 0.6 * spread(rand)
    with pytest.raises(ValueError, match="size"):
        fiber_groups(s, nodes, 0)


def test_staggered_converges_without_close_pairs_and_agrees():
    # two straight fibers 4 mm apart: no close pairs, the frozen-force iteration contracts
    sc = load_scene({"hair": {"layout": "tress", "count": 2, "length": "10 cm", "segments": 30,
                              "cross_section": ["2 mm", "1 mm"]}})
    s = system_for_scene(sc, from_scene(0.65, sc.material))[1]
    tm = tracer_map_for_system(s, line_density=LAMBDA * 100, tracer_density=330)
    ref = solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-8)
    r = solve_charged(s, tm, coupling="staggered", method="direct", tolerance=1e-8)
    assert ref.success and r.success and r.status == "torque residual"
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=2e-6)
    gap0 = np.linalg.norm(s.root_position[0] - s.root_position[1])
    gap = np.linalg.norm(r.equilibrium.nodes[30] - r.equilibrium.nodes[61])
    assert gap > gap0  # like charges repel


def test_charge_spreads_the_tress_and_steps_reach_the_same_state():
    s = _tress(12, 30)
    tips = s.node_offsets[1:] - 1
    unch = solve_equilibrium(s).nodes[tips]
    tm = tracer_map_for_system(s, line_density=LAMBDA * 100, tracer_density=330)
    one = solve_charged(s, tm, method="direct")
    five = solve_charged(s, tm, method="direct", steps=5)
    assert one.success and five.success
    assert len(five.steps) == 5 and [st["fraction"] for st in five.steps][-1] == 1.0

    def spread(x):
        return np.sqrt(np.mean(np.sum((x[:, :2] - x[:, :2].mean(axis=0)) ** 2, axis=1)))

    assert spread(one.equilibrium.nodes[tips]) > 1.5 * spread(unch)
    # a minimum either way; with this weak charge the same minimum
    np.testing.assert_allclose(five.equilibrium.nodes, one.equilibrium.nodes, atol=1e-4)


def test_non_convergence_is_reported():
    s = _tress()
    tm = tracer_map_for_system(s, line_density=LAMBDA * 100, tracer_density=330)
    with pytest.warns(ConvergenceWarning, match="not converged"):
        r = solve_charged(s, tm, coupling="staggered", method="direct", max_outer=1, tolerance=1e-9)
    assert not r.success and r.status == "max_iterations"
    assert "not converged" in r.message


def test_a_monolithic_stop_before_the_limit_is_not_called_max_iterations():
    # a tolerance far below float precision: L-BFGS-B stops when no step lowers the energy,
    # long before its iteration limit; the status says so instead of "max_iterations"
    s = _tress(4, 20)
    tm = tracer_map_for_system(s, line_density=LAMBDA * 30, tracer_density=330)
    with pytest.warns(ConvergenceWarning, match=r"not converged \(no descent\)"):
        r = solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-15, max_iterations=500)
    assert not r.success and r.status == "no descent"
    assert r.equilibrium.nit < 500 and re.search("ABNORMAL|REDUCTION OF F", r.equilibrium.message.upper())
    with pytest.warns(ConvergenceWarning, match=r"not converged \(max_iterations\)"):
        r = solve_charged(s, tm, coupling="monolithic", method="direct", tolerance=1e-15, max_iterations=3)
    assert r.status == "max_iterations" and r.equilibrium.nit == 3


def test_out_of_outer_iterations_returns_the_state_its_figures_describe():
    # the split judges every state with a fresh full evaluation; the state it returns when
    # max_outer runs out is judged too, and its fields are that state's (before, they were
    # those of the state before the last inner solve)
    sc = load_scene({"hair": {"layout": "tress", "count": 6, "length": "12 cm", "segments": 30,
                              "cross_section": ["4 mm", "3 mm"]}})
    s = system_for_scene(sc, from_scene(0.65, sc.material))[1]
    tm = tracer_map_for_system(s, line_density=LAMBDA * 30, tracer_density=330)
    with pytest.warns(ConvergenceWarning, match="max_iterations"):
        r = solve_charged(s, tm, coupling="split", method="direct", tolerance=1e-13, max_outer=3)
    assert not r.success and r.status == "max_iterations"
    np.testing.assert_array_equal(r.fields["positions"], tm.positions(r.equilibrium.nodes))
    assert r.coulomb_evaluations == 4  # three outer iterations and the final judgement


def test_bad_coupling_and_relaxation_are_named():
    s = _tress(2, 10)
    tm = tracer_map_for_system(s, line_density=LAMBDA, tracer_density=330)
    with pytest.raises(ValueError, match="coupling"):
        solve_charged(s, tm, coupling="magic")
    with pytest.raises(ValueError, match="relaxation"):
        solve_charged(s, tm, coupling="staggered", relaxation=0.0)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="eliminate"):
            solve_charged(s, tm, coupling="lbfgs", eliminate=bad)


def test_every_minimisation_decreases_its_energy():
    s = _tress()
    tm = tracer_map_for_system(s, line_density=LAMBDA * 30, tracer_density=330)
    for coupling in ("monolithic", "split"):
        r = solve_charged(s, tm, coupling=coupling, method="direct")
        assert r.success and r.minimisations
        assert r.energy_monotone


def test_charged_run_writes_fields_for_paraview(tmp_path):
    import json

    import hairfield
    from hairfield.io.vtk import read_points_vtp, read_vtp

    raw = {"hair": {"layout": "tress", "count": 6, "length": "10 cm", "segments": 20},
           "charge": {"line_density": "-2e-2 statC/cm"}, "output": {"png": False}}
    r = hairfield.run(raw, out=tmp_path / "o")
    assert r.converged
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["solver"]["coupling"] == "auto" and s["solver"]["coulomb_evaluations"] >= 1
    assert s["electric_to_gravity"] > 0 and s["energies"]["coulomb"] > 0
    _, fd = read_vtp(tmp_path / "o" / "fibers.vtp")
    assert fd["E_magnitude"].shape == (6 * 21,) and np.all(fd["E_magnitude"] > 0)
    pts, td = read_points_vtp(tmp_path / "o" / "tracers.vtp")
    assert len(pts) == s["tracers"] and td["field"].shape == (len(pts), 3)
    # the forces handed to the nodes are the tracer forces (same total)
    np.testing.assert_allclose(fd["coulomb_force"].sum(axis=0), (td["charge"][:, None] * td["field"]).sum(axis=0),
                               rtol=1e-9, atol=1e-20)


def test_anderson_acceleration_solves_a_slow_linear_fixed_point():
    # u -> A u + b with spectral radius 0.95: plain iteration needs ~400 steps to 1e-8,
    # Anderson of depth 3 on a 3-dimensional map is exact after a few secant steps
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a = q @ np.diag([0.95, 0.5, -0.3]) @ q.T
    b = rng.normal(size=3)
    fixed = np.linalg.solve(np.eye(3) - a, b)

    def steps(depth):
        mix, u = Anderson(depth), np.zeros(3)
        for k in range(1, 1000):
            u = mix.next_input(a @ u + b)
            if np.linalg.norm(u - fixed) < 1e-8 * np.linalg.norm(fixed):
                return k
        return 1000

    assert steps(0) > 300
    assert steps(3) <= 8
    with pytest.raises(ValueError, match="anderson depth"):
        Anderson(-1)


def test_damped_mixing_settles_a_map_that_plain_iteration_swings_in():
    # u -> -1.5 u + b (one oscillating mode per entry) diverges as a plain iteration; a mixing
    # factor beta = 0.4 makes it 1 - beta (1 + 1.5) = 0 on the damped entries, with or without
    # the secant history
    b = np.array([1.0, 2.0])
    fixed = b / 2.5
    for depth in (0, 3):
        mix, u = Anderson(depth), np.zeros(2)
        for _ in range(30):
            u = mix.next_input(-1.5 * u + b, beta=np.array([0.4, 0.4]))
        np.testing.assert_allclose(u, fixed, rtol=1e-9)
    mix, u = Anderson(0), np.zeros(2)
    for _ in range(30):
        u = mix.next_input(-1.5 * u + b)
    assert np.abs(u - fixed).max() > 1e3


def test_anderson_shift_is_a_change_of_variables():
    # the split moves re-listed pairs between the frozen field and the exact part by adding
    # c to the mixer's inputs; fed g + c from then on, every output is the unshifted one + c
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    a = q @ np.diag([0.9, -0.8, 0.4, 0.1]) @ q.T
    b, c = rng.normal(size=4), rng.normal(size=4)
    for depth in (0, 3):
        plain, shifted = Anderson(depth), Anderson(depth)
        u = v = np.zeros(4)
        for k in range(12):
            u = plain.next_input(a @ u + b, beta=0.7)
            v = shifted.next_input(a @ (v - (c if k > 4 else 0)) + b + (c if k > 4 else 0), beta=0.7)
            if k == 4:
                v = shifted.shift(c)
            np.testing.assert_allclose(v, u + (c if k >= 4 else 0), rtol=1e-12, atol=1e-12)


def test_split_mixing_moves_relisted_pairs_out_of_the_frozen_field():
    # 100x the paper's charge on 8 fibers: the close-pair list changes between outer
    # iterations. A mixed far field that kept (1 - beta) of the old split's field counted
    # every newly listed pair twice; the split then ended at 5.5e-7 after 50 outer
    # iterations (measured before the fix), it now converges
    s = _tress(8, 30)
    tm = tracer_map_for_system(s, line_density=LAMBDA * 100, tracer_density=330)
    r = solve_charged(s, tm, coupling="split", method="direct", max_outer=50)
    assert r.success and r.status == "torque residual" and r.residual <= 1e-7


@pytest.mark.parametrize("coupling", ["split", "staggered"])
def test_progress_counts_the_outer_iterations_of_every_charging_step(coupling):
    # a long charged run shows where it is: a tick per outer iteration, out of a total
    # that stays fixed (steps x max_outer), ending at the total
    s = _tress(4, 20)
    tm = tracer_map_for_system(s, line_density=LAMBDA * 10, tracer_density=330)
    calls = []
    r = solve_charged(s, tm, coupling=coupling, method="direct", steps=2, max_outer=30, relaxation=0.5,
                      progress=lambda d, n: calls.append((d, n)))
    assert r.success
    done, total = zip(*calls, strict=True)
    assert set(total) == {60} and done[-1] == 60 and list(done) == sorted(done)
    per_step = [st["iterations"] for st in r.steps]
    # every outer iteration of the first step ticked before the step's end did
    assert len([d for d in done if 0 < d < 30]) >= per_step[0] - 1 > 0
    assert 30 in done


def test_close_pair_list_has_hysteresis_and_wide_fibers_get_all_partners():
    from hairfield.charged.equilibrium import hysteresis_pairs, wide_pairs

    pos = np.array([[0.0, 0, 0], [1.5e-3, 0, 0], [0, 2.5e-3, 0], [0, 0, 9e-3]])
    first = hysteresis_pairs(pos, np.zeros((0, 2), dtype=np.int64), 2e-3, 3e-3)
    assert first.tolist() == [[0, 1]]
    # 0-1 moves to 2.6 mm (still listed: below 3 mm), 0-2 stays at 2.5 mm (not listed: it never entered)
    moved = pos.copy()
    moved[1, 0] = 2.6e-3
    assert hysteresis_pairs(moved, first, 2e-3, 3e-3).tolist() == [[0, 1]]
    moved[1, 0] = 3.1e-3
    assert hysteresis_pairs(moved, first, 2e-3, 3e-3).tolist() == []
    # on a random cloud: the same pairs in the same order as the union of numpy's unique
    # (the construction the band cut replaces), each pair once
    from scipy.spatial import cKDTree

    from hairfield.charged.equilibrium import union_pairs

    rng = np.random.default_rng(1)
    cloud = rng.random((400, 3)) * 1e-2
    old = cKDTree(cloud).query_pairs(1.5e-3, output_type="ndarray").astype(np.int64)
    shifted = cloud + rng.normal(scale=2e-4, size=cloud.shape)
    new = cKDTree(shifted).query_pairs(1e-3, output_type="ndarray").astype(np.int64)
    kept = old[np.linalg.norm(shifted[old[:, 0]] - shifted[old[:, 1]], axis=1) < 1.6e-3]
    got = hysteresis_pairs(shifted, old, 1e-3, 1.6e-3)
    want = union_pairs(new, kept, len(cloud))
    assert len(got) > len(new) > 100 and got.tolist() == want.tolist()
    # a wide tracer (3) gets every partner within 1 cm, the list stays unique and ordered i < j
    got = wide_pairs(pos, first, np.array([3]), 1e-2)
    assert sorted(map(tuple, got.tolist())) == [(0, 1), (0, 3), (1, 3), (2, 3)]


def test_auto_on_a_large_scene_finishes_locally_or_stops_loudly(monkeypatch):
    # above AUTO_DIRECT_FINISH_MAX tracers there is no monolithic finish of the whole set:
    # a stalled split hands the fibers above tolerance (and their close neighbours) to a
    # local monolithic finish; if that fails too, the result is "stalled", not converged,
    # with the likely cause in the message, long before max_outer. 100x the paper's charge
    # on 8 fibers stalls the split.
    import hairfield.charged.equilibrium as ch

    s = _tress(8, 30)
    tm = tracer_map_for_system(s, line_density=LAMBDA * 100, tracer_density=330)
    small = solve_charged(s, tm, coupling="auto", method="direct")
    assert small.success and small.status == "torque residual (split, then L-BFGS)"
    assert small.newton["solver"] == "block-preconditioned L-BFGS" and small.newton["nit"] >= 1
    monkeypatch.setattr(ch, "AUTO_DIRECT_FINISH_MAX", 0)
    r = solve_charged(s, tm, coupling="auto", method="direct", max_outer=50)
    assert r.success and r.status == "torque residual (split, then local finish)"
    assert r.residual <= 1e-7 and r.coulomb_evaluations < 25
    # the residual is judged with fresh full forces: recompute it independently
    from hairfield.charged.equilibrium import total_residual
    from hairfield.rod.statics import reference_torque

    pot = CoulombPotential(tm, method="direct")
    _, _, e = pot.fields(r.equilibrium.nodes)
    forces = s.gravity_forces() + tm.to_nodes(tm.charges[:, None] * e)
    res, _ = total_residual(s, r.equilibrium.theta, forces, reference_torque(s, forces))
    assert res < 1e-6
    # more fibers left than a local finish takes: the Newton-CG finishes them
    monkeypatch.setattr(ch, "LOCAL_FINISH_MAX", 0)
    many = solve_charged(s, tm, coupling="auto", method="direct", max_outer=50)
    assert many.success and many.status == "torque residual (split, then Newton-CG)"
    assert many.newton["nit"] >= 1 and many.newton["percentiles"]["p100"] == pytest.approx(many.residual)
    np.testing.assert_allclose(many.equilibrium.nodes, r.equilibrium.nodes, atol=1e-5)
    # where its blocks would not fit in memory: no Newton-CG, and what stalls says so loudly
    monkeypatch.setattr(ch, "NEWTON_AUTO_MEMORY", 0.0)
    with pytest.warns(ConvergenceWarning, match="stopped contracting"):
        many = solve_charged(s, tm, coupling="auto", method="direct", max_outer=50)
    assert not many.success and many.status == "stalled"
    with pytest.warns(ConvergenceWarning, match="stopped contracting"):
        # inner solves cut to 2 iterations: the outer iteration stops contracting (with 3 it
        # converges since the mixer's bookkeeping of re-listed pairs, 33 evaluations)
        bad = solve_charged(s, tm, coupling="auto", method="direct", max_outer=50, max_iterations=2)
    assert not bad.success and bad.status == "stalled"


def test_plasma_stiffness_is_q_rho_over_eps0_of_the_binned_charge():
    # a 1 mm lattice of tracers filling a 2 cm cube, charged only where x < 1 cm: every 5 mm
    # cell on that side holds 125 charges q, rho = q / (1 mm)^3, so k = q^2 1e9 / eps0 there
    # and 0 on the uncharged side (the stand-in map puts each tracer on its own node)
    from hairfield.charged.equilibrium import plasma_stiffness
    from hairfield.constants import EPSILON_0

    g = (np.arange(20) + 0.5) * 1e-3  # points off the cell boundaries
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    pos = np.vstack([pos, np.zeros(3)])  # an uncharged tracer at the corner: the grid starts at 0
    q = np.where(pos[:, 0] < 1e-2, -8.6e-14, 0.0)
    q[-1] = 0.0

    class OnePerNode:
        def to_nodes(self, f):
            return f

    k = plasma_stiffness(OnePerNode(), pos, q, cell=5e-3)
    charged = q != 0
    np.testing.assert_allclose(k[charged], (8.6e-14) ** 2 * 1e9 / EPSILON_0, rtol=1e-9)
    assert np.all(k[~charged] == 0)


def test_split_with_far_field_updates_between_sweeps_reaches_the_monolithic_minimum(caplog, monkeypatch):
    # the particle-mesh correction of the frozen far field, given to all fibers at every
    # outer iteration (not only above FAR_MESH_ABOVE): it vanishes at the fixed point, so
    # the same minimum
    import hairfield.charged.equilibrium as ch

    monkeypatch.setattr(ch, "FAR_MESH_ABOVE", 0.0)
    monkeypatch.setattr(ch, "FAR_MESH_CELL", 5e-3)
    monkeypatch.setattr(ch, "FAR_MESH_LAGGING", 0.0)  # all fibers
    s, tm, ref = _straight_tress_and_its_minimum(8)
    with caplog.at_level(logging.DEBUG, logger="hairfield.charged"):
        r = solve_charged(s, tm, coupling="split", method="direct", tolerance=3e-8, max_outer=200, inner="sweeps")
    assert r.success and r.status == "torque residual"
    updates = [int(n) for n in re.findall(r"sweeps, (\d+) far-field updates", caplog.text)]
    assert updates and max(updates) >= 1 and max(updates) <= ch.FAR_MESH_UPDATES
    np.testing.assert_allclose(r.equilibrium.nodes, ref.equilibrium.nodes, atol=1e-5)
    assert r.energy_monotone  # each stretch between updates lowered its energy


def test_far_correction_is_zero_where_frozen_and_follows_the_coulomb_change():
    # q (E_pm(pos) - E_pm(pos0)) at the tracers of a tress 10 cm from a charged cluster
    # that moves 1 cm closer: the change of the Coulomb field there, to the grid's accuracy
    from hairfield.charged.equilibrium import far_correction

    s = _tress(4, segments=10, length="5 cm")
    tm = tracer_map_for_system(s, line_density=LAMBDA, tracer_density=330)
    nodes, _ = s.positions(s.rest_theta)
    rng = np.random.default_rng(3)
    cluster = rng.normal(size=(300, 3)) * 3e-3 + nodes.mean(axis=0) + np.array([0.1, 0.0, 0.0])
    pos0 = np.vstack([tm.positions(nodes), cluster])
    q = np.concatenate([tm.charges, np.full(len(cluster), 50 * tm.charges[0])])

    class Map:  # the tress's tracer map, the cluster's charges on no node
        def to_nodes(self, f):
            return tm.to_nodes(f[: len(tm.charges)])

    update = far_correction(Map(), pos0, q, 5e-3)
    np.testing.assert_array_equal(update(pos0.copy()), 0.0)
    pos = pos0.copy()
    pos[len(tm.charges):, 0] -= 0.01
    m = len(tm.charges)
    change = q[:m, None] * (_direct(pos[m:], q[m:], pos[:m]) - _direct(pos0[m:], q[m:], pos0[:m]))
    np.testing.assert_allclose(update(pos), tm.to_nodes(change), rtol=0.05, atol=0.05 * np.abs(change).max())


def test_far_correction_only_on_the_lagging_fibers(monkeypatch):
    # FAR_MESH_LAGGING: the correction on the fibers above that multiple of the median
    # residual only, the others keep their frozen far field (zero correction)
    import hairfield.charged.equilibrium as ch

    s = _tress(4, segments=10, length="5 cm")
    tm = tracer_map_for_system(s, line_density=LAMBDA, tracer_density=330)
    nodes, _ = s.positions(s.rest_theta)
    pos0 = tm.positions(nodes)
    q = tm.charges
    pos = pos0 + np.array([2e-3, 0.0, 0.0]) * (np.asarray(tm.fiber) == 0)[:, None]  # fiber 0 moves
    full = ch.far_correction(tm, pos0, q, 5e-3)(pos)
    assert np.abs(full).max() > 0
    fres = np.array([1e-3, 1e-5, 2e-5, 1e-5])
    monkeypatch.setattr(ch, "FAR_MESH_CELL", 5e-3)
    monkeypatch.setattr(ch, "FAR_MESH_ABOVE", 1e-4)
    monkeypatch.setattr(ch, "FAR_MESH_LAGGING", 10.0)
    part = ch._far_update_for(tm, pos0, q, 1e-3, fres)(pos)
    on = s.node_fiber == 0
    assert np.abs(full[~on]).max() > 0  # fiber 0's move changes the field on the others too
    np.testing.assert_array_equal(part[on], full[on])
    np.testing.assert_array_equal(part[~on], 0.0)
    # none lagging, converged far enough, or the first outer iteration without FAR_MESH_FIRST
    assert ch._far_update_for(tm, pos0, q, 1e-3, np.full(4, 1e-5)) is None
    assert ch._far_update_for(tm, pos0, q, 1e-5, fres) is None
    monkeypatch.setattr(ch, "FAR_MESH_FIRST", False)
    assert ch._far_update_for(tm, pos0, q, math.inf, None) is None
    monkeypatch.setattr(ch, "FAR_MESH_FIRST", True)
    np.testing.assert_array_equal(ch._far_update_for(tm, pos0, q, math.inf, None)(pos), full)
    monkeypatch.setattr(ch, "FAR_MESH_CELL", 0.0)
    assert ch._far_update_for(tm, pos0, q, 1e-3, fres) is None


def _direct(src, q, at):
    """(K, 3) bare Coulomb field of charges q at src, at the points `at` (direct sum)."""
    from hairfield.coulomb.engine import evaluate

    return evaluate(src, q, at, method="direct", regularisation=0.0)[1]


def test_auto_finishes_without_blocks_where_they_would_not_fit(monkeypatch):
    # a small scene whose per-fiber blocks would exceed NEWTON_AUTO_MEMORY of the machine:
    # auto's strong-charge finish is scipy's monolithic L-BFGS-B instead of the
    # block-preconditioned L-BFGS, at the same minimum
    import hairfield.charged.equilibrium as ch

    s = _tress(8, 30)
    tm = tracer_map_for_system(s, line_density=LAMBDA * 100, tracer_density=330)
    blocks = solve_charged(s, tm, coupling="auto", method="direct")
    assert blocks.success and blocks.status == "torque residual (split, then L-BFGS)"
    monkeypatch.setattr(ch, "NEWTON_AUTO_MEMORY", 0.0)
    mono = solve_charged(s, tm, coupling="auto", method="direct")
    assert mono.success and mono.status == "torque residual (split, then monolithic)"
    assert not mono.newton  # no coupled solver ran
    np.testing.assert_allclose(mono.equilibrium.nodes, blocks.equilibrium.nodes, atol=1e-5)
    # the field handed to the output stage is the one at the final nodes
    np.testing.assert_allclose(mono.fields["positions"], tm.positions(mono.equilibrium.nodes))
