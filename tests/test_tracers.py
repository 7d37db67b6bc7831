import numpy as np
import pytest

from hairfield.charged.tracers import tracer_map, tracer_map_for_system, tracers_per_fiber


def _two_fibers():
    """Fiber 0: 10 segments of 1 cm along z; fiber 1: 4 segments of 2.5 cm, a bent polyline."""
    rng = np.random.default_rng(0)
    f0 = np.zeros((11, 3))
    f0[:, 2] = -0.01 * np.arange(11)
    d = rng.normal(size=(4, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    f1 = np.array([0.1, 0.0, 0.0]) + np.concatenate(
        [np.zeros((1, 3)), np.cumsum(0.025 * d, axis=0)]
    )
    nodes = np.concatenate([f0, f1])
    return nodes, np.array([0, 11, 16]), np.array([0.01, 0.025])


def test_counts_spacing_and_charge_per_tracer():
    nodes, off, h = _two_fibers()
    tm = tracer_map(off, h, line_density=-2.5e-11, tracer_density=330.0)
    # 0.1 m fibers at 330/m -> 33 tracers each, charge lambda / rho
    assert tm.offsets.tolist() == [0, 33, 66]
    assert tm.charges == pytest.approx(np.full(66, -2.5e-11 / 330.0), rel=1e-12)
    assert tm.charges.sum() == pytest.approx(-2.5e-11 * 0.2, rel=1e-12)
    x = tm.positions(nodes)
    # straight fiber: tracers at cell centres (j + 1/2) L / n below the root
    np.testing.assert_allclose(x[:33, 2], -(np.arange(33) + 0.5) * 0.1 / 33, atol=1e-15)
    np.testing.assert_allclose(x[:33, :2], 0.0, atol=1e-15)


def test_total_charge_is_kept_when_density_times_length_is_not_an_integer():
    tm = tracer_map(np.array([0, 11]), np.array([0.0123]), line_density=1e-11, tracer_density=100.0)
    assert tm.n_tracers == 12  # round(100 * 0.123)
    assert tm.charges.sum() == pytest.approx(1e-11 * 0.123, rel=1e-12)


def test_positions_lie_on_the_polyline_at_their_arc_length():
    nodes, off, h = _two_fibers()
    tm = tracer_map(off, h, line_density=1e-11, tracer_density=330.0)
    x = tm.positions(nodes)
    f1 = nodes[11:16]
    seg = np.diff(f1, axis=0)
    s_nodes = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    for i in range(33, 66):
        s = tm.arc_length[i]
        k = min(int(s // 0.025), 3)
        expect = f1[k] + (s - s_nodes[k]) / 0.025 * seg[k]
        np.testing.assert_allclose(x[i], expect, atol=1e-15)
    # bijective: arc lengths strictly increase along each fiber, inside (0, L)
    for f in range(2):
        s = tm.arc_length[tm.offsets[f] : tm.offsets[f + 1]]
        assert np.all(np.diff(s) > 0) and s[0] > 0 and s[-1] < 0.1


def test_transpose_does_the_same_virtual_work():
    nodes, off, h = _two_fibers()
    tm = tracer_map(off, h, line_density=1e-11, tracer_density=330.0)
    rng = np.random.default_rng(1)
    f_tr = rng.normal(size=(tm.n_tracers, 3))
    dx = rng.normal(size=nodes.shape)
    work_tracers = np.sum(f_tr * (tm.positions(nodes + dx) - tm.positions(nodes)))
    work_nodes = np.sum(tm.to_nodes(f_tr) * dx)
    assert work_nodes == pytest.approx(work_tracers, rel=1e-12)
    # total force and moment about the origin are preserved too (partition of unity)
    np.testing.assert_allclose(tm.to_nodes(f_tr).sum(axis=0), f_tr.sum(axis=0), rtol=1e-12)
    # forces stay on their own fiber
    assert np.all(tm.to_nodes(np.where(tm.fiber[:, None] == 0, f_tr, 0.0))[11:] == 0.0)


def test_bad_input_is_rejected_with_the_argument_named():
    with pytest.raises(ValueError, match="tracer_density"):
        tracer_map(np.array([0, 3]), np.array([0.1]), line_density=1.0, tracer_density=0.0)
    with pytest.raises(ValueError, match="node_offsets"):
        tracer_map(np.array([0, 3, 5]), np.array([0.1]), line_density=1.0, tracer_density=10.0)
    tm = tracer_map(np.array([0, 3]), np.array([0.1]), line_density=1.0, tracer_density=10.0)
    with pytest.raises(ValueError, match="nodes has shape"):
        tm.positions(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="forces has shape"):
        tm.to_nodes(np.zeros((1, 3)))


def test_tress_has_the_papers_29700_tracers_and_follows_the_rod():
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.pipeline.planning import resolve_scene
    from hairfield.rod.material import from_scene

    sc = resolve_scene(None)
    _, system = system_for_scene(sc, from_scene(sc.environment.humidity, sc.material))
    tm = tracer_map_for_system(system, line_density=-2.57e-11, tracer_density=330.0)
    assert tm.n_tracers == 29_700
    assert tracers_per_fiber(system.lengths, 330.0).tolist() == [99] * 300
    nodes, _ = system.positions(system.rest_theta)
    x = tm.positions(nodes)
    # every tracer is within one segment of its fiber's nodes
    seg_h = system.segment_length[0]
    for f in (0, 150, 299):
        xf = x[tm.offsets[f] : tm.offsets[f + 1]]
        nf = nodes[system.node_offsets[f] : system.node_offsets[f + 1]]
        d = np.linalg.norm(xf[:, None, :] - nf[None, :, :], axis=2).min(axis=1)
        assert d.max() <= 0.5 * seg_h + 1e-12


def test_subset_maps_some_fibers_from_their_own_nodes():
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene
    from hairfield.scene import load_scene

    sc = load_scene({"hair": {"layout": "tress", "count": 6, "length": "10 cm", "segments": 7,
                              "curl": {"radius": "3 mm", "pitch": "2 cm"}}})
    _, system = system_for_scene(sc, from_scene(0.65, sc.material))
    tm = tracer_map_for_system(system, line_density=-2.57e-11, tracer_density=330.0)
    nodes, _ = system.positions(system.rest_theta + 0.1)
    fibers = np.array([4, 1])  # any order
    ns = system.subset(fibers).nodes
    sub, index = tm.subset(fibers, ns)
    expect = np.concatenate([np.arange(tm.offsets[f], tm.offsets[f + 1]) for f in fibers])
    np.testing.assert_array_equal(index, expect)
    np.testing.assert_allclose(sub.positions(nodes[ns]), tm.positions(nodes)[index], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(sub.charges, tm.charges[index])
    assert sub.offsets.tolist() == [0, 33, 66] and sub.fiber.tolist() == [0] * 33 + [1] * 33
    f = np.random.default_rng(0).normal(size=(len(index), 3))
    full = np.zeros((tm.n_tracers, 3))
    full[index] = f
    np.testing.assert_allclose(sub.to_nodes(f), tm.to_nodes(full)[ns], atol=1e-15)
