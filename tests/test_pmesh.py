"""The coarse particle-mesh potential against Coulomb's law, its gradient and convexity."""

import numpy as np
import pytest

from hairfield.coulomb import K_COULOMB
from hairfield.pmesh import CoarseField

BOX = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]])  # the grid covers this box


def _errors(cells: int) -> tuple[float, float]:
    """Largest relative errors of the mesh potential and field of a small charge cloud 3-5 cm away."""
    rng = np.random.default_rng(1)
    src = 0.05 + 0.004 * rng.standard_normal((20, 3))
    q = rng.uniform(0.5, 1.5, 20) * 1e-12
    f = CoarseField(BOX, cells=cells, margin=0.0)
    f.deposit(src, q)
    f.solve()
    x = 0.05 + np.array([[0.03, 0.0, 0.0], [0.0, -0.035, 0.01], [-0.02, 0.02, 0.03], [0.03, 0.03, -0.02]])
    phi, grad = f.at(x)
    d = x[:, None, :] - src[None, :, :]
    r = np.linalg.norm(d, axis=2)
    exact_phi = K_COULOMB * np.sum(q[None, :] / r, axis=1)
    e = K_COULOMB * np.sum(q[None, :, None] * d / r[..., None] ** 3, axis=1)
    return (float(np.max(np.abs(phi - exact_phi) / exact_phi)),
            float(np.max(np.linalg.norm(-grad - e, axis=1) / np.linalg.norm(e, axis=1))))


def test_far_field_matches_coulomb_and_converges():
    cells = np.array([16, 32, 64, 128])
    err = np.array([_errors(c) for c in cells])
    assert err[-1, 0] < 1e-3 and err[-1, 1] < 0.03
    rate_phi = -np.polyfit(np.log(cells), np.log(err[:, 0]), 1)[0]
    rate_field = -np.polyfit(np.log(cells), np.log(err[:, 1]), 1)[0]
    # cloud in cell: the potential is second order in h; its trilinear gradient, the
    # force, is first order (constant across a cell along each axis)
    assert rate_phi > 1.7
    assert rate_field > 0.8


def test_force_is_the_gradient_of_the_mesh_energy():
    rng = np.random.default_rng(2)
    x0 = 0.02 + 0.06 * rng.random((30, 3))
    x = x0 + 0.004 * rng.standard_normal((30, 3))
    q = rng.uniform(-1, 1, 30) * 1e-12

    def energy(xx: np.ndarray) -> float:
        f = CoarseField(BOX, cells=24, margin=0.0)
        f.deposit(xx, q)
        f.deposit(x0, q, -1.0)
        f.solve()
        return f.energy()

    f = CoarseField(BOX, cells=24, margin=0.0)
    f.deposit(x, q)
    f.deposit(x0, q, -1.0)
    f.solve()
    _, grad = f.at(x)
    for i in (0, 7, 19):
        for c in range(3):
            step = 1e-7
            xp, xm = x.copy(), x.copy()
            xp[i, c] += step
            xm[i, c] -= step
            fd = (energy(xp) - energy(xm)) / (2 * step)
            assert fd == pytest.approx(q[i] * grad[i, c], rel=1e-5, abs=1e-12 * abs(q[i] * grad[i]).max())


def test_mesh_energy_is_convex():
    f = CoarseField(BOX, cells=20, margin=0.0)
    assert float(f._g_hat.real.min()) > 0.0
    rng = np.random.default_rng(3)
    for _ in range(5):
        f.rho[...] = rng.standard_normal(f.rho.shape)
        f.solve()
        assert f.energy() > 0.0


def test_no_change_no_potential_and_off_grid_is_zero():
    rng = np.random.default_rng(4)
    x = 0.1 * rng.random((50, 3))
    q = rng.uniform(-1, 1, 50) * 1e-12
    f = CoarseField(x, cells=16)
    f.deposit(x, q)
    f.deposit(x, q, -1.0)
    f.solve()
    assert np.abs(f.phi).max() < 1e-12 * np.abs(q).max() * K_COULOMB / f.h
    phi, grad = f.at(np.array([[5.0, 5.0, 5.0]]))
    assert phi[0] == 0.0 and not grad.any()


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="cells"):
        CoarseField(BOX, cells=1)
    with pytest.raises(ValueError, match="pos"):
        CoarseField(np.zeros((0, 3)))
