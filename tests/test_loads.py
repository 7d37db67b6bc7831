"""The load protocol (`hairfield.loads.protocol`): what every solver may call on a load."""

import numpy as np
import pytest

from hairfield.loads.protocol import NodeLoad, NodePotential, as_load
from hairfield.rod.statics import solve_equilibrium
from hairfield.rod.system import make_system


class Pull:
    """A user's load: a constant force (0, 0, f) on every node, energy -f sum z (separable)."""

    separable = True

    def __init__(self, f: float) -> None:
        self.f = f

    def __call__(self, nodes):
        grad = np.zeros_like(nodes)
        grad[:, 2] = -self.f
        return -self.f * float(nodes[:, 2].sum()), grad


def test_a_plain_callable_gets_the_protocol_once():
    load = as_load(Pull(1.0))
    assert isinstance(load, NodeLoad) and isinstance(load, NodePotential)
    assert load.separable and load.grid_kernel() is None
    x = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_array_equal(load.restrict(slice(1, 3))(x[1:3])[1], Pull(1.0)(x[1:3])[1])
    assert as_load(load) is load  # ours pass through unchanged


def test_a_coupled_load_refuses_a_subset_and_junk_is_refused():
    class Coupled(NodeLoad):
        def __call__(self, nodes):
            return 0.0, np.zeros_like(nodes)

    with pytest.raises(ValueError, match="couples all fibers"):
        Coupled().restrict(slice(0, 2))
    with pytest.raises(TypeError, match="callable"):
        as_load(3.0)


def test_a_users_load_acts_like_the_same_dead_load():
    # the same force as a load object and as dead external forces: the same equilibrium
    from .conftest import horizontal_frame

    frame = horizontal_frame()
    system = make_system(segments=np.array([10, 10]), segment_length=np.array([0.01, 0.01]),
                         root_position=np.array([[0.0, 0, 0], [0.0, 0.01, 0]]), root_frame=np.stack([frame, frame]),
                         stiffness=np.full((2, 3), 1e-9), linear_mass=np.full(2, 1e-5),
                         gravity=np.array([0.0, 0.0, -9.81]))
    f = 2e-6
    dead = np.zeros((system.n_nodes, 3))
    dead[:, 2] = f
    # tolerance 1e-8: at 1e-9 scipy's L-BFGS-B stops the load's solve on its relative-reduction
    # test at 1.3e-9 on some CPUs (this session's machine; the energy -f sum z is part of its F),
    # a floating-point margin, not a difference of the two loads
    by_load = solve_equilibrium(system, potentials=[Pull(f)], tolerance=1e-8, chunk=1)
    by_dead = solve_equilibrium(system, external_forces=dead, tolerance=1e-8, chunk=1)
    assert by_load.success and by_dead.success
    np.testing.assert_allclose(by_load.nodes, by_dead.nodes, atol=1e-9)


def test_fused_pair_forces_match_the_kernel_pair_by_pair():
    """`pair_forces` (one numba pass) against `regularised_kernel` summed pair by pair,
    with pairs inside the regularisation ball, repeated tracers and held partners."""
    from hairfield.coulomb.kernels import regularised_kernel
    from hairfield.loads.pairs import pair_forces

    rng = np.random.default_rng(4)
    m, a = 40, 5e-4
    pos = rng.normal(scale=2e-3, size=(m, 3))
    pos[1] = pos[0] + [1e-4, 0, 0]  # inside the ball
    pairs = np.array([(i, j) for i in range(m) for j in range(i + 1, m) if rng.random() < 0.3] + [(0, 1)])
    qq = rng.normal(size=len(pairs))
    e, f = pair_forces(pos, pos, pairs[:, 0], pairs[:, 1], qq, a, m, True)
    d = pos[pairs[:, 0]] - pos[pairs[:, 1]]
    big, small = regularised_kernel(np.linalg.norm(d, axis=1), a)
    assert np.min(np.linalg.norm(d, axis=1)) < a
    ref = np.zeros((m, 3))
    for p, (i, j) in enumerate(pairs):
        ref[i] += qq[p] * small[p] * d[p]
        ref[j] -= qq[p] * small[p] * d[p]
    assert e == pytest.approx(float(qq @ big), rel=1e-13)
    np.testing.assert_allclose(f, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    # held partners: only the first tracer of each pair is pushed
    held = rng.normal(scale=2e-3, size=(7, 3))
    ci = rng.integers(0, m, size=7)
    e2, f2 = pair_forces(pos, held, ci, np.arange(7), qq[:7], a, m, False)
    d2 = pos[ci] - held
    big2, small2 = regularised_kernel(np.linalg.norm(d2, axis=1), a)
    ref2 = np.zeros((m, 3))
    np.add.at(ref2, ci, (qq[:7] * small2)[:, None] * d2)
    assert e2 == pytest.approx(float(qq[:7] @ big2), rel=1e-13)
    np.testing.assert_allclose(f2, ref2, rtol=1e-12, atol=1e-12 * np.abs(ref2).max())
