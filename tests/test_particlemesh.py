import numpy as np
import pytest

from hairfield.constants import K_COULOMB
from hairfield.coulomb.engine import evaluate
from hairfield.coulomb.particlemesh import ParticleMesh


def _direct_field(src, q, at):
    """(K, 3) bare Coulomb field at `at` by the direct sum (`hairfield.coulomb`, tested there)."""
    return evaluate(src, q, at, method="direct", regularisation=0.0)[1]


def _cloud():
    rng = np.random.default_rng(0)
    src = rng.uniform(0.0, 0.02, (800, 3))
    q = rng.uniform(-1.0, 1.0, len(src)) * 1e-12 + 2e-13
    at = rng.uniform(0.0, 0.1, (400, 3))
    at = at[np.linalg.norm(at - 0.01, axis=1) > 0.04]  # away from the charges (the grid smooths near them)
    return src, q, at


def test_grid_field_converges_to_the_coulomb_sum_at_first_order():
    # far from the charges the grid field is the Coulomb field up to O(h) (cloud-in-cell
    # weights and central differences on a grid that does not follow the charges)
    src, q, at = _cloud()
    hs = np.array([4e-3, 2e-3, 1e-3])
    exact = _direct_field(src, q, at)
    errs = []
    for h in hs:
        pm = ParticleMesh(np.zeros(3), np.full(3, 0.1), h)
        errs.append(np.abs(pm.field(src, q, at=at) - exact).max() / np.abs(exact).max())
    rate = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert errs[-1] < 0.01
    assert rate > 0.8, (errs, rate)


def test_potential_of_one_charge_is_coulombs_away_from_it():
    pm = ParticleMesh(np.zeros(3), np.full(3, 0.05), 1e-3)
    phi = pm.potential_grid(np.array([[0.01, 0.01, 0.01]]), np.array([1e-12]))
    # grid node (40, 10, 10) lies 3 cm away along x
    assert phi[40, 10, 10] == pytest.approx(K_COULOMB * 1e-12 / 0.03, rel=1e-3)
    assert phi.shape == tuple(pm.dims)


def test_field_is_the_same_function_of_the_configuration_wherever_it_is_asked():
    # the split coupling takes differences of two grid fields on one grid: they must vanish
    # exactly for one configuration, and charges outside the box are clamped, not lost
    src, q, at = _cloud()
    pm = ParticleMesh(np.zeros(3), np.full(3, 0.05), 2e-3)
    a = pm.field(src, q)
    np.testing.assert_array_equal(a, pm.field(src.copy(), q.copy()))
    out = np.vstack([src, [[0.5, -0.3, 0.02]]])
    e = pm.field(out, np.append(q, 1e-12))
    assert np.all(np.isfinite(e))
    assert pm.potential_grid(out, np.append(q, 1e-12)).sum() > pm.potential_grid(src, q).sum()


@pytest.mark.parametrize(("lower", "upper", "cell", "match"), [
    ([0, 0, 0], [0.1, 0.0, 0.1], 1e-3, "upper > lower"),
    ([0, 0, np.nan], [0.1, 0.1, 0.1], 1e-3, "finite"),
    ([0, 0, 0], [0.1, 0.1, 0.1], 0.0, "cell = 0.0"),
])
def test_bad_boxes_and_cells_are_refused(lower, upper, cell, match):
    with pytest.raises(ValueError, match=match):
        ParticleMesh(np.array(lower, float), np.array(upper, float), cell)


def test_a_wide_box_gets_a_coarser_cell():
    from hairfield.coulomb.particlemesh import MAX_CELLS

    pm = ParticleMesh(np.zeros(3), np.array([10.0, 0.1, 0.1]), 1e-3)
    assert pm.h == pytest.approx(10.0 / (MAX_CELLS - 1))
    assert pm.dims.max() <= MAX_CELLS + 1
