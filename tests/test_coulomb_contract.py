"""The Coulomb tolerance contract, engine by engine (issue 21).

`hairfield.coulomb.evaluate` promises that the largest pointwise field error, relative to
the RMS field, stays below the tolerance. Checked on clustered sources (six tight
clusters, like tresses) with separate scattered targets, against a long-double direct
sum: FMM3D handed the tolerance unchanged kept it only in the L2 sense (1.24x at 1e-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from hairfield.constants import K_COULOMB
from hairfield.coulomb import evaluate


def clustered(seed: int, n: int = 3000, m: int = 1500):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.1, 0.1, (6, 3))
    x = centres[rng.integers(0, 6, n)] + rng.normal(scale=0.004, size=(n, 3))
    q = rng.uniform(0.5, 1.5, n) * 1e-12
    y = rng.uniform(-0.15, 0.15, (m, 3))
    return x, q, y


def reference_field(x, q, y, exclude_self=False):
    """Direct sum in long double (compensates the float64 sum's rounding), V/m."""
    xs, qs = x.astype(np.longdouble), q.astype(np.longdouble)
    e = np.zeros((len(y), 3), np.longdouble)
    for i in range(0, len(y), 250):
        d = y[i:i + 250, None, :].astype(np.longdouble) - xs[None]
        r = np.sqrt((d * d).sum(-1))
        if exclude_self:
            r[r == 0] = np.inf
        e[i:i + 250] = (qs[None, :, None] * d / r[..., None] ** 3).sum(1)
    return (e * K_COULOMB).astype(np.float64)


def pointwise_error(e, ref):
    return float(np.abs(e - ref).max() / np.sqrt((ref**2).sum(1).mean()))


@pytest.mark.parametrize("method", ["direct", "tree", "fmm"])
@pytest.mark.parametrize("tolerance", [1e-3, 1e-6])
def test_every_engine_keeps_the_pointwise_contract_at_separate_targets(method, tolerance):
    if method == "fmm":
        pytest.importorskip("fmm3dpy")
    for seed in (0, 1):
        x, q, y = clustered(seed)
        _, e = evaluate(x, q, y, method=method, tolerance=tolerance, regularisation=0.0)
        assert pointwise_error(e, reference_field(x, q, y)) <= tolerance, (method, seed)


@pytest.mark.parametrize("method", ["direct", "tree", "fmm", "mixed"])
def test_every_engine_keeps_the_pointwise_contract_at_the_sources(method):
    if method == "fmm":
        pytest.importorskip("fmm3dpy")
    tolerance = 1e-3 if method == "mixed" else 1e-6  # mixed is offered from 1e-3 up
    x, q, _ = clustered(2, n=2500)
    _, e = evaluate(x, q, method=method, tolerance=tolerance, regularisation=0.0)
    assert pointwise_error(e, reference_field(x, q, x, exclude_self=True)) <= tolerance


@pytest.fixture(scope="module")
def hair_layer():
    """512 fibers of 40 segments lying over the parametric head, uncharged: (tracers (M, 3), charges, a, reference)."""
    from hairfield.charged.equilibrium import uncharged_start
    from hairfield.charged.tracers import tracer_map_for_system
    from hairfield.head.model import from_scene as head_from_scene
    from hairfield.pipeline.head_stage import head_potentials
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene as material_from_scene
    from hairfield.scene import load_scene

    sc = load_scene({
        "hair": {"layout": "scalp", "region": "half", "count": 512, "length": "30 cm", "segments": 40,
                 "comb_direction": [0, -1, -1], "comb_angle": "60 deg", "seed": 0},
        "head": {"shape": "parametric", "sdf_resolution": 128, "contact_layer": "5 mm"},
        "charge": {"line_density": "-7.7e-4 statC/cm", "tracer_density": "330 /m"},
    })
    head = head_from_scene(sc.head)
    _, system = system_for_scene(sc, material_from_scene(sc.environment.humidity, sc.material), head=head)
    tm = tracer_map_for_system(system, line_density=sc.charge.line_density, tracer_density=sc.charge.tracer_density)
    eq = uncharged_start(system, head_potentials(sc, system, head), tolerance=1e-7, max_iterations=2000)
    x = tm.positions(eq.nodes)
    q = np.asarray(tm.charges)
    a = sc.coulomb.regularisation
    return x, q, a, evaluate(x, q, method="direct", regularisation=a)[1]  # float64: rounding ~1e-13


def test_tree_keeps_the_contract_at_1e6_at_targets_around_a_half_scalps_hair_layer(hair_layer):
    # "auto" offers the tree at separate targets from 1e-6 (TREE_TARGETS_MIN_TOLERANCE):
    # targets among and around the hair, against the float64 direct sum
    from hairfield.coulomb.engine import TREE_TARGETS_MIN_TOLERANCE, choose_method

    x, q, a, _ = hair_layer
    rng = np.random.default_rng(7)
    y = np.concatenate([x[rng.choice(len(x), 2000, replace=False)] + rng.normal(scale=2e-3, size=(2000, 3)),
                        rng.uniform(x.min(0) - 0.05, x.max(0) + 0.05, (3000, 3))])
    ref = evaluate(x, q, y, method="direct", regularisation=a)[1]
    _, e = evaluate(x, q, y, method="tree", tolerance=TREE_TARGETS_MIN_TOLERANCE, regularisation=a)
    assert pointwise_error(e, ref) <= TREE_TARGETS_MIN_TOLERANCE
    # and auto takes it for a field map of the tress's size, not for the charges themselves
    assert choose_method(29_700, 110_592, 1e-6, targets=True) == "tree"
    assert choose_method(29_700, 29_700, 1e-6) != "tree"


@pytest.mark.parametrize("tolerance", [1e-3, 1e-4])
def test_tree_keeps_the_pointwise_contract_on_a_half_scalps_hair_layer(hair_layer, tolerance):
    # the cloud the calibration sets missed (50,688 tracers): a margin of 2 gave 1.5x and 2.5x the tolerance
    x, q, a, ref = hair_layer
    _, e = evaluate(x, q, method="tree", tolerance=tolerance, regularisation=a)
    assert pointwise_error(e, ref) <= tolerance
