import logging

import numpy as np
import pytest

from hairfield.charged.closepairs import (
    CloseList,
    Springs,
    fiber_adjacency,
    fiber_colouring,
    pair_distance,
    partner_lists,
    self_forces,
    solve_sweeps,
)
from hairfield.charged.equilibrium import total_residual
from hairfield.charged.nearfield import NearField
from hairfield.charged.tracers import tracer_map_for_system
from hairfield.constants import K_COULOMB
from hairfield.coulomb.engine import DEFAULT_REGULARISATION, evaluate
from hairfield.pipeline.layouts import system_for_scene
from hairfield.rod.material import from_scene
from hairfield.rod.statics import reference_torque, solve_equilibrium
from hairfield.scene import load_scene

LAMBDA = -2.568e-11  # the paper's -7.7e-4 statC/cm in C/m
A = DEFAULT_REGULARISATION


def _tress(count, segments=20, curl=True):
    hair = {"layout": "tress", "count": count, "length": "10 cm", "segments": segments,
            "cross_section": ["3 mm", "2 mm"]}
    if curl:
        hair["curl"] = {"radius": "3 mm", "pitch": "1.5 cm"}
    sc = load_scene({"hair": hair})
    return system_for_scene(sc, from_scene(0.65, sc.material))[1]


def _all_pairs_of_own_fibers(tm):
    out = []
    for f in range(len(tm.offsets) - 1):
        idx = np.arange(tm.offsets[f], tm.offsets[f + 1])
        i, j = np.triu_indices(len(idx), 1)
        out.append(np.stack([idx[i], idx[j]], axis=1))
    return np.concatenate(out)


@pytest.mark.parametrize(("curl", "clump", "spring"),
                         [(False, False, False), (True, False, False), (False, True, False), (False, False, True),
                          (False, True, True)])
def test_sweeps_reach_the_minimum_of_the_coupled_inner_problem(curl, clump, spring, monkeypatch, caplog):
    # 30x the paper's charge on a small tress: close pairs within 3 mm between fibers and every
    # pair inside a fiber exact, a frozen far field as dead loads. The coloured sweeps must end
    # where one L-BFGS problem over all fibers (NearField over the same pairs) ends; with
    # clump, the fibers left after CLUMP_AFTER sweeps are finished as one problem; with
    # spring, proximal springs on the nodes (compiled in the sweeps, `Springs` in the clump
    # and in the reference) pull towards anchors 1 mm aside (straight fibers: curled, the
    # springs give this tress two minima 1.8 mm apart, and the sweeps found the other one).
    import hairfield.charged.closepairs as cp

    monkeypatch.setattr(cp, "CLUMP_MAX", 64 if clump else 0)
    monkeypatch.setattr(cp, "CLUMP_AFTER", 1 if clump else 3)
    monkeypatch.setattr(cp, "CLUMP_SHARE", 1.0)
    s = _tress(10, curl=curl)
    tm = tracer_map_for_system(s, line_density=30 * LAMBDA, tracer_density=330)
    nodes, _ = s.positions(s.rest_theta)
    pos = tm.positions(nodes)
    from scipy.spatial import cKDTree

    close = cKDTree(pos).query_pairs(3e-3, output_type="ndarray")
    cross = close[tm.fiber[close[:, 0]] != tm.fiber[close[:, 1]]]
    exact = NearField(tm, np.concatenate([cross, _all_pairs_of_own_fibers(tm)]), tm.charges, A)
    dead = np.zeros((s.n_nodes, 3))
    dead[:, 0] = 2e-8  # a sideways frozen far field
    springs = None
    pots = [exact]
    if spring:
        k = np.linspace(2e-6, 2e-5, s.n_nodes)
        springs = Springs(k, nodes + np.array([0.0, 1e-3, 0.0]))
        pots.append(springs)
    # the reference at 3e-8: scipy 1.18.1's L-BFGS-B found no lower energy beyond 1.88e-8 on
    # the sprung tress (restarted, `LBFGS_RESTARTS`); at 2e-7 m below, that does not matter
    ref = solve_equilibrium(s, external_forces=dead, tolerance=3e-8, potentials=pots, chunk=None,
                            max_iterations=5000)
    assert ref.success
    t_ref = reference_torque(s, s.gravity_forces() + dead)
    with caplog.at_level(logging.DEBUG, logger="hairfield.charged.closepairs"):
        sw = solve_sweeps(s, tm, s.rest_theta, close, dead_loads=dead, barrier=None, regularisation=A, t_ref=t_ref,
                          tolerance=1e-8, max_iterations=3000, max_sweeps=200, spring=springs)
    assert sw.success, sw.message
    if spring:  # the springs matter: without them the minimum lies elsewhere
        free = solve_equilibrium(s, external_forces=dead, tolerance=1e-8, potentials=[exact], chunk=None,
                                 max_iterations=5000)
        assert np.abs(free.nodes - ref.nodes).max() > 1e-4
    assert ("clump of" in caplog.text) == clump
    assert sw.colours >= 2 and sw.sweeps >= (1 if clump else 2)  # coupled fibers, more than one pass
    np.testing.assert_allclose(sw.nodes, ref.nodes, atol=2e-7)
    # its residual, recomputed independently with NearField's forces
    forces = s.gravity_forces() + dead - sum(p(sw.nodes)[1] for p in pots)
    res, fres = total_residual(s, sw.theta, forces, t_ref)
    assert res <= 1e-8 * 1.01
    # every fiber's residual, though later sweeps refresh only the fibers solved and their partners
    np.testing.assert_allclose(sw.fiber_residual, fres, rtol=1e-6, atol=1e-6 * res)
    np.testing.assert_allclose(sw.positions, tm.positions(sw.nodes), atol=1e-15)
    # one sweep never raises the energy; the final energy is the coupled problem's
    assert np.all(np.diff(sw.history) <= 1e-12 * abs(sw.history[0]))
    assert sw.energy == pytest.approx(ref.energy, rel=1e-9, abs=1e-9 * abs(sw.history[0] - sw.energy))


def test_sweeps_say_when_they_stop_short():
    s = _tress(10)
    tm = tracer_map_for_system(s, line_density=30 * LAMBDA, tracer_density=330)
    nodes, _ = s.positions(s.rest_theta)
    from scipy.spatial import cKDTree

    close = cKDTree(tm.positions(nodes)).query_pairs(3e-3, output_type="ndarray")
    sw = solve_sweeps(s, tm, s.rest_theta, close, dead_loads=np.zeros((s.n_nodes, 3)), barrier=None,
                      regularisation=A, t_ref=reference_torque(s, s.gravity_forces()), tolerance=1e-10,
                      max_iterations=3, max_sweeps=2)
    assert not sw.success and sw.sweeps == 2
    assert "not converged" in sw.message and "after 2 sweeps" in sw.message


def test_colouring_never_joins_a_close_pair_within_one_colour():
    rng = np.random.default_rng(1)
    tracer_fiber = np.repeat(np.arange(50), 20)
    pairs = rng.integers(0, 1000, size=(3000, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    colour = fiber_colouring(pairs, tracer_fiber, 50)
    fi, fj = tracer_fiber[pairs[:, 0]], tracer_fiber[pairs[:, 1]]
    cross = fi != fj
    assert np.all(colour[fi[cross]] != colour[fj[cross]])
    degree = np.array([len(set(fj[cross & (fi == f)]) | set(fi[cross & (fj == f)])) for f in range(50)])
    assert colour.max() + 1 <= degree.max() + 1
    # no pairs: one colour
    assert np.all(fiber_colouring(np.zeros((0, 2), dtype=np.int64), tracer_fiber, 50) == 0)


def test_close_list_touches_the_fibers_and_their_partners():
    # fibers 0-1 and 1-2 share close pairs, 3 is alone: touching 0 reaches 1, not 2 or 3
    tracer_fiber = np.repeat(np.arange(4), 3)
    pairs = np.array([[0, 3], [1, 4], [5, 6]])
    close = CloseList.build(pairs, tracer_fiber, 4)
    assert close.touched(np.array([0])).tolist() == [0, 1]
    assert close.touched(np.array([1])).tolist() == [0, 1, 2]
    assert close.touched(np.array([3])).tolist() == [3]
    assert close.touched(np.array([0, 3])).tolist() == [0, 1, 3]


def test_partner_lists_hold_both_directions():
    pairs = np.array([[0, 3], [1, 3], [2, 0]])
    off, idx = partner_lists(pairs, 4)
    got = {t: sorted(idx[off[t]:off[t + 1]].tolist()) for t in range(4)}
    assert got == {0: [2, 3], 1: [3], 2: [0], 3: [0, 1]}


def test_compiled_lists_match_numpys_sort_of_the_pairs():
    # independent method: the numpy construction (stable argsort, unique of one key per
    # pair) that the compiled counting passes replace, on random pairs of 6 fibers
    rng = np.random.default_rng(3)
    m, nf = 60, 6
    tracer_fiber = np.sort(rng.integers(0, nf, m))
    i, j = rng.integers(0, m, (2, 200))
    keep = i < j
    pairs = np.unique(np.stack([i[keep], j[keep]], axis=1), axis=0)
    pairs = pairs[rng.permutation(len(pairs))[:80]]  # unsorted, as the tree gives them
    src, dst = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
    off, idx = partner_lists(pairs, m)
    assert off.tolist() == [0, *np.cumsum(np.bincount(src, minlength=m)).tolist()]
    assert idx.tolist() == dst[np.argsort(src, kind="stable")].tolist()  # the same order, not just the same sets
    adj_off, adj = fiber_adjacency(pairs, tracer_fiber, nf)
    fi, fj = tracer_fiber[pairs[:, 0]], tracer_fiber[pairs[:, 1]]
    edges = {(int(a), int(b)) for a, b in zip(fi, fj, strict=True) if a != b}
    for f in range(nf):
        want = sorted({b for a, b in edges if a == f} | {a for a, b in edges if b == f})
        assert adj[adj_off[f]:adj_off[f + 1]].tolist() == want


def test_pair_distance_is_the_norm():
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(50, 3))
    pairs = rng.integers(0, 50, (30, 2))
    np.testing.assert_allclose(pair_distance(pos, pairs), np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1),
                               rtol=1e-15)


def _bent_tracers(seed):
    """Four fibers bent at random and their tracers: (system, tracer map, positions (M, 3))."""
    s = _tress(4)
    tm = tracer_map_for_system(s, line_density=LAMBDA, tracer_density=330)
    rng = np.random.default_rng(seed)
    nodes, _ = s.positions(s.rest_theta + rng.normal(size=s.rest_theta.shape) * 0.3)
    return s, tm, tm.positions(nodes)


def test_self_forces_are_the_direct_sum_over_each_fiber():
    s, tm, pos = _bent_tracers(0)
    got = self_forces(np.asarray(tm.offsets), pos, tm.charges, A, K_COULOMB)
    for f in range(s.n_fibers):
        sl = slice(tm.offsets[f], tm.offsets[f + 1])
        _, e = evaluate(pos[sl], tm.charges[sl], method="direct", regularisation=A)
        np.testing.assert_allclose(got[sl], tm.charges[sl, None] * e, rtol=1e-10, atol=1e-12 * np.abs(got).max())


def test_close_list_forces_are_the_direct_sum_over_the_listed_partners():
    from scipy.spatial import cKDTree

    from hairfield.charged.closepairs import CloseList
    from hairfield.coulomb.engine import regularised_kernel

    s, tm, pos = _bent_tracers(1)
    pairs = cKDTree(pos).query_pairs(3e-3, output_type="ndarray")
    close = CloseList.build(pairs, tm.fiber, s.n_fibers)  # drops the pairs inside one fiber
    assert 0 < len(close.pairs) < len(pairs)
    got = close.tracer_forces(pos, tm.charges, A)
    want = np.zeros_like(pos)
    i, j = close.pairs[:, 0], close.pairs[:, 1]
    d = pos[i] - pos[j]
    _, g = regularised_kernel(np.linalg.norm(d, axis=1), A)
    f = K_COULOMB * (tm.charges[i] * tm.charges[j] * g)[:, None] * d
    np.add.at(want, i, f)
    np.add.at(want, j, -f)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12 * np.abs(want).max())


class _Restoring:
    """Energy 1/2 c sum_i |q_i| |p_i - p0_i|^2 of the tracers (a restoring field), as a node potential."""

    separable = True

    def __init__(self, tm, q, anchor, c):
        self.tm, self.w, self.anchor = tm, c * np.abs(q), anchor

    def tracer_forces(self, pos):
        return -self.w[:, None] * (pos - self.anchor)

    def __call__(self, nodes):
        d = self.tm.positions(nodes) - self.anchor
        return 0.5 * float(self.w @ np.einsum("ij,ij->i", d, d)), -self.tm.to_nodes(self.tracer_forces(
            self.tm.positions(nodes)))


@pytest.mark.parametrize("limit", [None, 2])
def test_far_updates_between_sweeps_reach_the_equilibrium_of_the_field_they_follow(limit):
    # far_update hands the sweeps a position-dependent field (here a restoring one, anchored
    # 2 mm aside) as dead loads refreshed after every sweep: with no limit the sweeps must end
    # where one L-BFGS problem with that field as a potential ends; each stretch between
    # updates is a minimisation of its own (non-increasing); with a limit, it stops updating
    s = _tress(6, curl=False)
    tm = tracer_map_for_system(s, line_density=LAMBDA, tracer_density=330)
    nodes, _ = s.positions(s.rest_theta)
    pos0 = tm.positions(nodes)
    from scipy.spatial import cKDTree

    close = cKDTree(pos0).query_pairs(3e-3, output_type="ndarray")
    cross = close[tm.fiber[close[:, 0]] != tm.fiber[close[:, 1]]]
    exact = NearField(tm, np.concatenate([cross, _all_pairs_of_own_fibers(tm)]), tm.charges, A)
    field = _Restoring(tm, tm.charges, pos0 + np.array([2e-3, 0.0, 0.0]), 1e7)
    calls = []

    def update(pos):
        calls.append(pos.copy())
        return tm.to_nodes(field.tracer_forces(pos))

    t_ref = reference_torque(s, s.gravity_forces())
    sw = solve_sweeps(s, tm, s.rest_theta, close, dead_loads=np.zeros((s.n_nodes, 3)), barrier=None,
                      regularisation=A, t_ref=t_ref, tolerance=1e-8, max_iterations=3000, max_sweeps=300,
                      far_update=update, max_far_updates=limit)
    assert sw.far_updates == len(calls) == len(sw.histories) - 1
    for h in sw.histories:
        assert np.all(np.diff(h) <= 1e-12 * abs(h[0]))
    ref = solve_equilibrium(s, tolerance=1e-9, potentials=[exact, field], chunk=None, max_iterations=5000)
    assert ref.success
    moved = np.abs(ref.nodes - nodes).max()
    assert moved > 3e-4  # the field matters
    if limit is None:
        assert sw.success, sw.message
        np.testing.assert_allclose(sw.nodes, ref.nodes, atol=1e-3 * moved)
    else:
        assert sw.far_updates == limit
        assert np.abs(sw.nodes - ref.nodes).max() > 1e-2 * moved
