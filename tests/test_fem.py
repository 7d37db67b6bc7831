"""The FEM field solve: analytic solutions, the Coulomb sum, convergence, files, bad input."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gmsh")

from hairfield.errors import SceneError  # noqa: E402
from hairfield.fem import (
    EPS0,
    HeadShape,
    MeshSpec,
    build_mesh,
    solve,  # noqa: E402
)

pytestmark = pytest.mark.fem
K = 1.0 / (4.0 * np.pi * EPS0)
REPO = Path(__file__).resolve().parents[1]


def direct_sum(pos: np.ndarray, q: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent numpy Coulomb sum: potential (n,) V and field (n, 3) V/m."""
    d = pts[:, None, :] - pos[None, :, :]
    r = np.linalg.norm(d, axis=2)
    return K * (q / r).sum(axis=1), K * (q[None, :, None] * d / r[..., None] ** 3).sum(axis=1)


def rel_max(a: np.ndarray, b: np.ndarray) -> float:
    """Largest error of vectors (or scalars) a relative to the largest |b|."""
    a, b = np.atleast_2d(a.T).T, np.atleast_2d(b.T).T
    return float(np.linalg.norm(a - b, axis=1).max() / np.linalg.norm(b, axis=1).max())


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("femcache")


ORIGIN = np.zeros((1, 3))
Q1 = np.array([1e-12])
PROBES = np.array([[0.06, 0.0, 0.0], [0.0, 0.05, 0.03], [-0.04, -0.04, 0.02]])


def point_charge_mesh(cache: Path, h: float = 0.008, R: float = 0.25, **kw: object):  # type: ignore[no-untyped-def]
    spec = MeshSpec(
        center=(0.0, 0.0, 0.0),
        outer_radius=R,
        charge_points=ORIGIN,
        mesh_size=h,
        probe_points=PROBES,
        probe_mesh_size=h,
        grading=0.3,
        outer_size=R / 6,
        **kw,
    )  # type: ignore[arg-type]
    return build_mesh(spec, cache_dir=cache)


def test_numpy_scalar_sizes_mesh_like_floats(tmp_path: Path) -> None:
    # gmsh reads the size fields from strings, and numpy 2 writes np.float64(0.05) as
    # "np.float64(0.05)": an outer radius from numpy arithmetic made gmsh abort the process.
    # Separate cache folders, so that both meshes are made by gmsh.
    a = point_charge_mesh(tmp_path / "a", h=0.02, R=0.2)
    b = point_charge_mesh(tmp_path / "b", h=np.float64(0.02), R=np.float64(0.2))
    assert a.cells > 0 and b.cells == a.cells


def test_point_charge_matches_coulomb(cache: Path) -> None:
    m = point_charge_mesh(cache)
    s = solve(m, ORIGIN, Q1, degree=2)
    assert s.solver.success and s.solver.nit > 0 and s.solver.residual < 1e-9
    phi, e = s.evaluate(PROBES)
    pe, ee = direct_sum(ORIGIN, Q1, PROBES)
    assert rel_max(phi, pe) < 5e-3
    assert rel_max(e, ee) < 5e-2
    assert s.cells == m.cells and s.dofs > s.cells


def test_charge_cloud_matches_coulomb_engine(cache: Path) -> None:
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.01, 0.01, (200, 3))
    q = rng.uniform(-1e-13, 2e-13, 200)
    pts = np.array([[0.08, 0.0, 0.0], [0.0, -0.07, 0.02], [0.03, 0.05, -0.06]])
    spec = MeshSpec(
        center=tuple(pos.mean(axis=0)),
        outer_radius=0.4,
        charge_points=pos,
        mesh_size=0.006,
        probe_points=pts,
        probe_mesh_size=0.004,
        grading=0.3,
    )
    s = solve(build_mesh(spec, cache_dir=cache), pos, q, degree=2)
    phi, e = s.evaluate(pts)
    pe, ee = direct_sum(pos, q, pts)
    assert rel_max(phi, pe) < 2e-3
    assert rel_max(e, ee) < 1e-2
    from hairfield.coulomb.engine import evaluate

    pc, ec = evaluate(pos, q, pts, method="direct", regularisation=0.0)
    np.testing.assert_allclose(pc, pe, rtol=1e-10)  # the two references agree
    assert rel_max(e, ec) < 1e-2


def test_grounded_sphere_matches_image_charge(cache: Path) -> None:
    a, d = 0.05, 0.08
    xq = np.array([[d, 0.0, 0.0]])
    qi, xi = -Q1 * a / d, np.array([[a * a / d, 0.0, 0.0]])
    pts = np.array([[0.12, 0.0, 0.0], [0.0, 0.09, 0.0], [0.06, 0.0, 0.06], [-0.09, 0.0, 0.0]])
    spec = MeshSpec(
        center=tuple(xq[0]),
        outer_radius=0.6,
        charge_points=xq,
        mesh_size=0.007,
        probe_points=pts,
        probe_mesh_size=0.007,
        head=HeadShape.ellipsoid((0, 0, 0), (a, a, a)),
        head_mesh_size=0.005,
        grading=0.3,
        outer_size=0.075,
    )
    m = build_mesh(spec, cache_dir=cache)
    s = solve(m, xq, Q1, degree=2, head="grounded")
    phi, e = s.evaluate(pts)
    pe, ee = direct_sum(np.vstack([xq, xi]), np.concatenate([Q1, qi]), pts)
    assert rel_max(phi, pe) < 1e-2
    assert rel_max(e, ee) < 0.1  # 7 mm cells 4 cm from the charge: (h/r)^2 ~ 3 %
    assert s.head_charge == pytest.approx(qi[0], rel=1e-2)  # induced charge = image charge
    assert s.head_potential == 0.0
    # the same conductor isolated and uncharged floats at K (-qi) / a (a neutral pair at the centre)
    f = solve(m, xq, Q1, degree=2, head="floating", head_charge=0.0)
    assert f.head_potential == pytest.approx(K * (-qi[0]) / a, rel=1e-2)
    # at a given potential the head charge is the grounded one plus C V with C = 4 pi eps0 a
    v = 50.0
    p = solve(m, xq, Q1, degree=2, head="potential", head_potential=v)
    assert p.head_charge == pytest.approx(qi[0] + v * a / K, rel=1e-2)
    phi_p, _ = p.evaluate(np.array([[a * 1.0001, 0.0, 0.0], [0.0, 0.0, -a * 1.0001]]))
    np.testing.assert_allclose(phi_p, v, rtol=2e-3)


def test_head_correction_is_the_image_field_even_at_the_charge(cache: Path) -> None:
    """psi = phi - phi_0 of a grounded sphere is the image charge's potential, smooth at the charge."""
    a, d = 0.05, 0.08
    xq = np.array([[d, 0.0, 0.0]])
    qi, xi = -Q1 * a / d, np.array([[a * a / d, 0.0, 0.0]])
    pts = np.vstack([xq, [[0.12, 0.0, 0.0], [0.0, 0.09, 0.0], [0.06, 0.0, 0.06]]])  # the charge itself first
    spec = MeshSpec(
        center=tuple(xq[0]),
        outer_radius=0.6,
        charge_points=xq,
        mesh_size=0.01,
        probe_points=pts,
        probe_mesh_size=0.007,
        head=HeadShape.ellipsoid((0, 0, 0), (a, a, a)),
        head_mesh_size=0.005,
        grading=0.3,
        outer_size=0.075,
    )
    m = build_mesh(spec, cache_dir=cache)
    s = solve(m, xq, Q1, degree=2, head="grounded", correction=True)
    psi, e = s.evaluate(pts)
    pe, ee = direct_sum(xi, qi, pts)
    assert rel_max(psi, pe) < 5e-3
    assert rel_max(e, ee) < 4e-2  # 1 cm cells at the charge; measured 1.5-2.3 % (HXT meshes vary run to run)
    assert s.head_charge == pytest.approx(qi[0], rel=1e-2)
    f = solve(m, xq, Q1, degree=2, head="floating", head_charge=0.0, correction=True)
    assert f.head_potential == pytest.approx(K * (-qi[0]) / a, rel=1e-2)
    with pytest.raises(ValueError, match="conductor head"):
        solve(m, xq, Q1, head="transparent", correction=True)


# --------------------------------------------------------------------------- conductor heads (issue 21)
SPHERE_R = 0.06
#: a short fiber (21 charges over 2 cm) 4 cm from a sphere of radius 6 cm centred at the origin
FIBER = np.column_stack([np.full(21, 0.10), np.zeros(21), np.linspace(-0.01, 0.01, 21)])
FIBER_Q = np.full(21, -1e-11 / 21)


def kelvin(pts: np.ndarray, *, potential: float | None = None, charge: float | None = None):  # type: ignore[no-untyped-def]
    """Field (n, 3) V/m, head charge C and head potential V of the fiber beside the sphere, by images.

    q' = -q R/d at R^2/d from the centre (grounded); a sphere at potential V adds
    4 pi eps0 R V at the centre; an isolated sphere of charge Q adds Q - sum q' there.
    """
    d = np.linalg.norm(FIBER, axis=1)
    qi, xi = -FIBER_Q * SPHERE_R / d, FIBER * (SPHERE_R**2 / d**2)[:, None]
    qc = 0.0
    if potential is not None:
        qc = potential * SPHERE_R / K
    elif charge is not None:
        qc = charge - qi.sum()
    src = np.vstack([FIBER, xi, np.zeros((1, 3))])
    _, e = direct_sum(src, np.concatenate([FIBER_Q, qi, [qc]]), pts)
    return e, qi.sum() + qc, K * qc / SPHERE_R


def sphere_probes(radius: float) -> np.ndarray:
    """Probes in 26 directions (cube faces, edges, corners) about the sphere, >= 4 cm from the charges."""
    dirs = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if i or j or k], float)
    pts = radius * dirs / np.linalg.norm(dirs, axis=1)[:, None]
    return pts[np.linalg.norm(pts[:, None] - FIBER[None], axis=2).min(axis=1) >= 0.04]


@pytest.fixture(scope="module")
def kelvin_mesh(cache: Path):  # type: ignore[no-untyped-def]
    """The pipeline's default mesh and outer sphere for the fiber, the sphere and probes at 9 cm."""
    from hairfield.pipeline.fem_stage import settings
    from hairfield.scene import load_scene

    scene = load_scene({
        "hair": {"layout": "single", "length": "2 cm", "segments": 4, "root": ["10 cm", "0 cm", "-1 cm"]},
        "head": {"shape": "ellipsoid", "semi_axes": ["6 cm", "6 cm", "6 cm"], "center": ["0 cm", "0 cm", "0 cm"]},
        "charge": {"line_density": "-5e-10 C/m"},
        "fem": {"head": "grounded"},
    })
    probes = sphere_probes(0.09)
    spec = settings(scene, FIBER, probes).spec
    assert spec.head_mesh_size == 0.01 and spec.probe_mesh_size == 0.0025  # the defaults
    return build_mesh(spec, cache_dir=cache), probes


def rel_pointwise(e: np.ndarray, ee: np.ndarray) -> tuple[float, float]:
    """Worst error of |E| and of the vector E, each relative to |E| at the same probe."""
    ne = np.linalg.norm(ee, axis=1)
    mag = np.abs(np.linalg.norm(e, axis=1) - ne) / ne
    return float(mag.max()), float((np.linalg.norm(e - ee, axis=1) / ne).max())


def test_grounded_sphere_beside_a_fiber_matches_kelvin(kelvin_mesh) -> None:  # type: ignore[no-untyped-def]
    m, probes = kelvin_mesh
    s = solve(m, FIBER, FIBER_Q, degree=2, head="grounded")
    ee, qh, _ = kelvin(probes)
    mag, vec = rel_pointwise(s.evaluate(probes)[1], ee)
    # measured 2.3e-2 behind the sphere before issue 21 (first-order Robin condition,
    # flat facets), 2.8e-3 with order 2 (point sources, the probe's cell); now 3.7e-4
    # (split phi = phi_0 + psi, ball recovery)
    assert mag < 1e-3 and vec < 1e-3  # measured 3.7-4.0e-4 / 3.9-4.1e-4
    assert s.head_charge == pytest.approx(qh, rel=1e-3)  # measured -4.5e-3 before, 4e-5 now


def test_sphere_at_a_potential_beside_a_fiber_matches_kelvin(kelvin_mesh) -> None:  # type: ignore[no-untyped-def]
    m, probes = kelvin_mesh
    s = solve(m, FIBER, FIBER_Q, degree=2, head="potential", head_potential=1000.0)
    ee, qh, _ = kelvin(probes, potential=1000.0)
    mag, vec = rel_pointwise(s.evaluate(probes)[1], ee)
    assert mag < 1e-3 and vec < 1e-3  # measured 8.7e-3 before issue 21, 1.7e-3 in the cell, 1.5-1.7e-4 now
    assert s.head_charge == pytest.approx(qh, rel=1e-3)  # measured -5.1e-3 before, 4e-5 now


def test_floating_sphere_beside_a_fiber_matches_kelvin(kelvin_mesh) -> None:  # type: ignore[no-untyped-def]
    m, probes = kelvin_mesh
    s = solve(m, FIBER, FIBER_Q, degree=2, head="floating", head_charge=0.0)
    ee, _, vh = kelvin(probes, charge=0.0)
    mag, vec = rel_pointwise(s.evaluate(probes)[1], ee)
    assert mag < 1e-3 and vec < 1e-3  # measured 7.0e-3 before issue 21, 3.7e-3 in the cell, 3.9-4.5e-4 now
    assert s.head_potential == pytest.approx(vh, rel=1e-3)  # measured -2.6e-4 unsplit, 1e-6 now


def test_the_split_and_the_ball_recovery_each_remove_an_error_above_the_goal(kelvin_mesh) -> None:  # type: ignore[no-untyped-def]
    """The two errors measured on the grounded sphere: the point sources' and the probe's own cell."""
    m, probes = kelvin_mesh
    ee, _, _ = kelvin(probes)
    unsplit = solve(m, FIBER, FIBER_Q, degree=2, head="grounded", split=False)
    split = solve(m, FIBER, FIBER_Q, degree=2, head="grounded")
    assert split.psi is not None and split.free is not None and unsplit.psi is None
    errs = {
        "unsplit, ball": rel_pointwise(unsplit.evaluate(probes)[1], ee)[0],  # measured 1.8e-3
        "split, cell": rel_pointwise(split.evaluate(probes, recover=False)[1], ee)[0],  # measured 2.2e-3
        "split, ball": rel_pointwise(split.evaluate(probes)[1], ee)[0],  # measured 3.7e-4
    }
    assert errs["unsplit, ball"] > 1e-3 and errs["split, cell"] > 1e-3 and errs["split, ball"] < 1e-3, errs
    # the files' potential is psi + phi_0 at the dofs: off the charges as the split's own values
    far = probes[:3]
    np.testing.assert_allclose(
        _fn_values(split.phi, far), _fn_values(split.psi, far) + direct_sum(FIBER, FIBER_Q, far)[0], rtol=1e-5
    )
    with pytest.raises(ValueError, match="split=True"):
        solve(m, FIBER, FIBER_Q, head="grounded", boundary="dirichlet", split=True)


def _fn_values(fn, pts: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    from hairfield.fem.solve import evaluate

    return evaluate(fn, pts)[0]


def test_the_ball_recovery_is_exact_for_harmonic_fields_and_keeps_away_from_charges() -> None:
    """The sphere rule integrates low harmonics exactly; the ball shrinks near charges, the head and R."""
    from hairfield.fem.solve import BallRecovery, sphere_rule

    x, w = sphere_rule()
    assert w.sum() == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(np.einsum("k,ki,kj->ij", w, x, x), np.eye(3) / 3, atol=1e-14)
    # E = -(3/rho) <phi n> for the harmonic phi = 1/|y - x_s| about any centre, off the source
    src, c, rho = np.array([0.3, -0.2, 0.1]), np.array([0.01, 0.02, -0.03]), 0.05
    phi = 1.0 / np.linalg.norm(c + rho * x - src, axis=1)
    d = c - src
    np.testing.assert_allclose(-(3.0 / rho) * (w * phi) @ x, d / np.linalg.norm(d) ** 3, rtol=1e-8)
    rec = BallRecovery(radius=0.01, min_radius=0.0025, center=np.zeros(3), outer_radius=0.5,
                       singular=np.array([[0.1, 0.0, 0.0]]), boundary=np.array([[0.0, 0.06, 0.0]]),
                       boundary_gap=0.005)
    pts = np.array([[0.2, 0.0, 0.0], [0.112, 0.0, 0.0], [0.101, 0.0, 0.0], [0.0, 0.08, 0.0], [0.496, 0.0, 0.0]])
    np.testing.assert_allclose(rec.radii(pts), [0.01, 0.006, 0.0, 0.0075, 0.0], atol=1e-15)


def test_flat_head_facets_shrink_the_conductor_without_the_boundary_value_correction(kelvin_mesh) -> None:  # type: ignore[no-untyped-def]
    m, _ = kelvin_mesh
    flat = solve(m, FIBER, FIBER_Q, degree=2, head="potential", head_potential=1000.0, boundary_correction=0)
    _, qh, _ = kelvin(np.ones((1, 3)), potential=1000.0)
    assert -6e-3 < flat.head_charge / qh - 1 < -2e-3  # measured -3.4e-3: the inscribed polyhedron


def test_head_depth_is_the_distance_below_a_sphere() -> None:
    head = HeadShape.ellipsoid((0.01, 0.0, 0.0), (SPHERE_R, SPHERE_R, SPHERE_R))
    rng = np.random.default_rng(0)
    u = rng.normal(size=(50, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    r = rng.uniform(0.05, 0.07, 50)
    depth, normal = head.depth(np.array([0.01, 0.0, 0.0]) + r[:, None] * u)
    np.testing.assert_allclose(depth, SPHERE_R - r, atol=1e-15)
    np.testing.assert_allclose(normal, u, atol=1e-12)


def test_second_order_outer_condition_is_exact_for_a_dipole(cache: Path) -> None:
    """An off-centre charge has a dipole about the centre: order 1 sees it as a uniform field."""
    xq = np.array([[0.04, 0.0, 0.0]])
    pts = np.array([[-0.06, 0.0, 0.0], [0.0, 0.08, 0.0], [0.0, 0.0, -0.07]])
    spec = MeshSpec(center=(0.0, 0.0, 0.0), outer_radius=0.25, charge_points=xq, mesh_size=0.004,
                    probe_points=pts, probe_mesh_size=0.004, grading=0.3, outer_size=0.04)
    m = build_mesh(spec, cache_dir=cache)
    pe, _ = direct_sum(xq, Q1, pts)
    errs = [rel_max(solve(m, xq, Q1, degree=2, outer_order=k).evaluate(pts)[0], pe) for k in (1, 2)]
    # the potential: order 1 also shifts it by the dipole's reflection; E is dominated by the 4 mm cells
    assert errs[1] < 0.3 * errs[0], errs
    with pytest.raises(ValueError, match="outer_order = 3"):
        solve(m, xq, Q1, outer_order=3)


@pytest.mark.parametrize("degree,min_rate", [(1, 1.5), (2, 1.8)])
def test_potential_converges_in_mesh_size(cache: Path, degree: int, min_rate: float) -> None:
    rng = np.random.default_rng(0)
    u = rng.normal(size=(40, 3))
    pts = 0.06 * u / np.linalg.norm(u, axis=1)[:, None]
    pe, _ = direct_sum(ORIGIN, Q1, pts)
    hs, errs = [], []
    for h in (0.016, 0.011, 0.008, 0.0056):
        # every size scales with h: size(d) = h (1 + d / 5 cm)
        spec = MeshSpec(
            center=(0.0, 0.0, 0.0),
            outer_radius=0.15,
            charge_points=ORIGIN,
            mesh_size=h,
            probe_mesh_size=h,
            grading=h / 0.05,
            outer_size=0.15,
        )
        phi, _ = solve(build_mesh(spec, cache_dir=cache), ORIGIN, Q1, degree=degree).evaluate(pts)
        hs.append(h)
        errs.append(rel_max(phi, pe))
    rate = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert rate > min_rate, (rate, errs)
    assert errs[-1] < errs[0] / 4


def test_robin_beats_dirichlet_which_shifts_the_potential(cache: Path) -> None:
    m = point_charge_mesh(cache)
    pe, _ = direct_sum(ORIGIN, Q1, PROBES)
    rob, _ = solve(m, ORIGIN, Q1, degree=2, boundary="robin").evaluate(PROBES)
    dir_, _ = solve(m, ORIGIN, Q1, degree=2, boundary="dirichlet").evaluate(PROBES)
    assert rel_max(rob, pe) < 0.1 * rel_max(dir_, pe)
    # phi = 0 on the sphere shifts phi by -Q / (4 pi eps0 R)
    np.testing.assert_allclose((dir_ - pe) / (-K * Q1[0] / 0.25), 1.0, atol=0.03)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_point_evaluation_is_exact_for_polynomials(cache: Path, degree: int) -> None:
    """Values and gradients from the tabulated basis reproduce a polynomial of the degree."""
    import dolfinx

    from hairfield.fem.solve import evaluate, load_mesh

    m = point_charge_mesh(cache, h=0.03, R=0.2)
    msh = load_mesh(m).mesh
    V = dolfinx.fem.functionspace(msh, ("Lagrange", degree))
    u = dolfinx.fem.Function(V)
    c = np.array([0.3, -1.2, 2.0])

    def f(x: np.ndarray) -> np.ndarray:
        return 1.0 + c @ x + (x[0] * x[1] if degree > 1 else 0) + (x[2] ** 3 if degree > 2 else 0)

    u.interpolate(f)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.1, 0.1, (50, 3))
    gx, dm = msh.geometry.x, np.asarray(msh.geometry.dofmaps[0])
    pts = np.vstack([pts, gx[dm[:5, 0]], gx[dm[:5, :2]].mean(axis=1)])  # on vertices and edges too
    phi, e = evaluate(u, pts)
    x, y, z = pts.T
    zero = np.zeros_like(x)
    grad = np.column_stack(
        [
            c[0] + (y if degree > 1 else zero),
            c[1] + (x if degree > 1 else zero),
            c[2] + (3 * z**2 if degree > 2 else zero),
        ]
    )
    np.testing.assert_allclose(phi, f(pts.T), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(-e, grad, rtol=1e-8, atol=1e-10)


def _by_coordinates(pts: np.ndarray, fn) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Values of a P1/DG0 DOLFINx function at the file's points, matched by coordinates."""
    from scipy.spatial import cKDTree

    xyz = fn.function_space.tabulate_dof_coordinates()
    d, i = cKDTree(xyz).query(pts)
    assert d.max() < 1e-12
    bs = fn.function_space.dofmap.index_map_bs
    return fn.x.array.reshape(-1, bs)[i]


def test_xdmf_round_trip(cache: Path, tmp_path: Path) -> None:
    from hairfield.fem.io import field_function, potential_p1, read_xdmf, write_fem_files

    m = point_charge_mesh(cache, h=0.02)
    s = solve(m, ORIGIN, Q1, degree=2)
    files = write_fem_files(tmp_path, s.phi, field_space="P1")
    assert files["potential"].is_file() and files["field"].is_file()
    assert files["potential"].with_suffix(".h5").is_file()
    pts, pdata, _ = read_xdmf(files["potential"])
    ((name, vals),) = pdata.items()
    assert name == "potential" and len(pts) == len(vals)
    np.testing.assert_allclose(vals.ravel(), _by_coordinates(pts, potential_p1(s.phi)).ravel(), rtol=1e-12)
    # the P1 potential is the P2 one at the vertices
    far = np.linalg.norm(pts, axis=1) > 0.05
    phi, _ = s.evaluate(pts[far], recover=False)  # the function itself, not the ball means
    np.testing.assert_allclose(vals.ravel()[far], phi, rtol=1e-9)
    pts_e, edata, _ = read_xdmf(files["field"])
    fvals = edata["field"]
    assert fvals.shape == (len(pts_e), 3)
    np.testing.assert_allclose(fvals, _by_coordinates(pts_e, field_function(s.phi, "P1")), rtol=1e-12)
    far_e = np.linalg.norm(pts_e, axis=1) > 0.1
    _, ee = direct_sum(ORIGIN, Q1, pts_e[far_e])
    assert np.median(np.linalg.norm(fvals[far_e] - ee, axis=1) / np.linalg.norm(ee, axis=1)) < 0.05
    dg = write_fem_files(tmp_path / "dg", s.phi, field_space="DG0", vtx=False)
    _, _, cdata = read_xdmf(dg["field"])
    assert cdata["field"].shape == (s.cells, 3)
    assert "potential_vtx" in files and files["potential_vtx"].exists()


def test_bad_input_is_rejected(cache: Path) -> None:
    m = point_charge_mesh(cache, h=0.02)
    with pytest.raises(ValueError, match="positions has shape"):
        solve(m, np.zeros(3), Q1)
    with pytest.raises(ValueError, match="charges has shape"):
        solve(m, ORIGIN, np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="degree = 4"):
        solve(m, ORIGIN, Q1, degree=4)
    with pytest.raises(ValueError, match="boundary = 'neumann'"):
        solve(m, ORIGIN, Q1, boundary="neumann")
    with pytest.raises(ValueError, match="head surface"):
        solve(m, ORIGIN, Q1, head="grounded")
    with pytest.raises(ValueError, match="outside the air volume"):
        solve(m, np.array([[1.0, 0.0, 0.0]]), Q1)
    with pytest.raises(ValueError, match="outer_radius"):
        build_mesh(
            MeshSpec(
                center=(0, 0, 0),
                outer_radius=0.1,
                charge_points=np.array([[0.2, 0, 0]]),
                mesh_size=0.01,
            ),
            cache_dir=cache,
        )
    with pytest.warns(RuntimeWarning, match="outside the FEM mesh"):
        phi, _ = solve(m, ORIGIN, Q1).evaluate(np.array([[2.0, 0.0, 0.0], [0.05, 0.0, 0.0]]))
    assert np.isnan(phi[0]) and np.isfinite(phi[1])


def test_scene_validation_of_fem_keys() -> None:
    from hairfield.pipeline.planning import plan

    base = {
        "hair": {"layout": "single", "length": "10 cm", "segments": 10},
        "charge": {"line_density": "-1e-10 C/m"},
    }
    with pytest.raises(SceneError, match="fem.boundary"):
        plan({**base, "fem": {"boundary": "open"}})
    with pytest.raises(SceneError, match="fem.degree"):
        plan({**base, "fem": {"degree": 4}})
    with pytest.raises(SceneError, match="fem.head"):
        plan({**base, "fem": {"head": "grounded"}})  # a conductor needs [head]
    p = plan({**base, "fem": {}})
    st = p.stage("fem")
    assert st.runs and "cells" in st.reason and st.seconds > 0
    p0 = plan(base)
    assert not p0.stage("fem").runs and "no gmsh" in p0.stage("fem").reason


def test_mesh_cache_is_reused_and_keyed(cache: Path) -> None:
    a = point_charge_mesh(cache, h=0.021)
    b = point_charge_mesh(cache, h=0.021)
    c = point_charge_mesh(cache, h=0.022)
    assert b.cached and b.path == a.path and b.cells == a.cells and b.seconds == 0.0
    assert not c.cached and c.path != a.path


def test_parametric_head_constants_match_make_head() -> None:
    import importlib.util

    from hairfield.fem import mesh as fm

    spec = importlib.util.spec_from_file_location("make_head", REPO / "meshes" / "make_head.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert fm.PARAMETRIC_ELLIPSOIDS == (mod.CRANIUM, mod.FACE, mod.NOSE)
    assert fm.PARAMETRIC_NECK == mod.NECK
    hs = HeadShape.parametric((0.0, 0.0, 0.1))
    assert hs.contains(np.array([[0.0, 0.0, 0.1], [0.0, 0.0, -0.1]])).tolist() == [True, True]
    assert not hs.contains(np.array([[0.0, 0.0, 0.3]]))[0]


def _fem_scene(tmp_path: Path) -> Path:
    p = tmp_path / "fem.toml"
    p.write_text(
        """
[hair]
layout = "tress"
count = 20
length = "10 cm"
segments = 20
[charge]
line_density = "-7.7e-4 statC/cm"
[[probe]]
name = "side"
position = ["0 cm", "8 cm", "-5 cm"]
[fem]
probe_mesh_size = "4 mm"
[output]
png = false
vtp = false
""",
        encoding="utf-8",
    )
    return p


def test_pipeline_fem_stage_summary_and_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from hairfield.pipeline.runner import run

    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))

    r = run(_fem_scene(tmp_path), tmp_path / "out")
    fem = r.summary["fem"]
    for k in ("cells", "dofs", "mesh_seconds", "solve_seconds", "iterations", "converged"):
        assert k in fem
    assert fem["converged"] and fem["cells"] > 1000
    pr = r.summary["probes"]["side"]
    assert set(pr["fem"]) == {"potential", "field"}
    assert pr["fem_vs_coulomb"]["field"] < 1e-2 and pr["fem_vs_coulomb"]["potential"] < 1e-2
    assert (tmp_path / "out" / "fem" / "potential.xdmf").is_file()
    assert (tmp_path / "out" / "fem" / "field.xdmf").is_file()
    saved = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert saved["probes"]["side"]["fem"]["potential"] == pytest.approx(pr["fem"]["potential"])
    assert not fem["mesh_cached"] and fem["mesh_seconds"] > 0
    again = run(_fem_scene(tmp_path))  # the same scene: the mesh comes from the cache
    assert again.summary["fem"]["mesh_cached"] and again.summary["fem"]["mesh_seconds"] == 0.0
    assert again.summary["probes"]["side"]["fem"]["potential"] == pytest.approx(pr["fem"]["potential"], rel=1e-8)


def test_no_fem_section_imports_no_gmsh_or_dolfinx(tmp_path: Path) -> None:
    code = (
        "import sys, hairfield.pipeline as p; "
        "p.run({'hair': {'layout': 'single', 'length': '5 cm', 'segments': 5}, "
        "'charge': {'line_density': '-1e-10 C/m'}}); "
        "print(sorted(m for m in ('gmsh', 'dolfinx', 'petsc4py') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout.strip() == "[]"


def test_mpirun_two_ranks_gives_serial_probe_values(tmp_path: Path) -> None:
    mpirun = Path(sys.executable).parent / "mpirun"
    if not mpirun.exists():
        mpirun = Path(shutil.which("mpirun") or "mpirun")
    scene = _fem_scene(tmp_path)
    env = {
        **os.environ,
        "HAIRFIELD_CACHE": str(tmp_path / "cache"),
        "OMP_NUM_THREADS": "1",
        "NUMBA_NUM_THREADS": "1",
    }
    res = {}
    for n in (1, 2):
        out = tmp_path / f"n{n}"
        cmd = [
            str(mpirun),
            "-n",
            str(n),
            str(Path(sys.executable).parent / "hairfield"),
            "fem",
            str(scene),
            "-o",
            str(out),
        ]
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        res[n] = json.loads((out / "fem" / "summary.json").read_text())
    assert res[2]["fem"]["ranks"] == 2 and res[1]["fem"]["ranks"] == 1
    a, b = res[1]["probes"]["side"]["fem"], res[2]["probes"]["side"]["fem"]
    assert b["potential"] == pytest.approx(a["potential"], rel=1e-7)
    # to solver tolerance (CG rtol 1e-10; serial and parallel GAMG iterate differently)
    np.testing.assert_allclose(b["field"], a["field"], rtol=1e-6, atol=1e-6 * np.linalg.norm(a["field"]))
    assert (tmp_path / "n2" / "fem" / "potential.xdmf").is_file()


# --------------------------------------------------------------------------- validation scripts
def _validation(name: str):  # type: ignore[no-untyped-def]
    import importlib

    sys.path.insert(0, str(REPO / "validation"))
    return importlib.import_module(name)


def test_validation_fem_vs_coulomb_meets_the_goal() -> None:
    r = _validation("fem_vs_coulomb").run("coarse")
    d = r["default"]
    assert d["converged"] and d["degree"] == 2
    # issue 6 goal; measured 5.6-8.7e-4 in the probe's cell, 1.4e-4 from the ball means (issue 21)
    assert d["E_err"] < 5e-4
    assert d["phi_err"] < 5e-4  # measured 1.4e-4
    p3 = r["rows"][1]
    # P3 on 6 mm cells: 2.8e-4 in the cell, 1.8e-4 from the balls (no longer ahead of P2's 1.4e-4)
    assert p3["degree"] == 3 and p3["E_err"] < 5e-4
    assert 900 < r["E_probe_coulomb"] < 1060  # about 0.98 kV/m 12 cm from the tress


@pytest.mark.slow
def test_validation_head_boundary_effect() -> None:
    r = _validation("head_boundary_effect").run("coarse")
    # a grounded head behind the tress lowers |E| at the fieldmeter probe (measured -41 %)
    assert -0.55 < r["grounded_change_fieldmeter"] < -0.25
    rows = r["rows"]
    # the two routes (full point-source solve, Coulomb + correction) agree at the probes
    np.testing.assert_allclose(rows["grounded"]["probes_full"], rows["grounded"]["probes"], rtol=5e-3)
    assert rows["floating"]["head_charge"] == 0.0 and rows["floating"]["head_potential"] < 0  # negative tress
    assert rows["potential"]["head_potential"] == pytest.approx(1000.0)


@pytest.mark.slow
def test_validation_patent_fieldmeter() -> None:
    r = _validation("patent_fieldmeter").run("coarse")
    free = r["cases"]["free (+y)"]
    assert free["E_fem"] == pytest.approx(free["E_coulomb"], rel=2e-3)
    assert 900 < free["E_fem"] < 1060
    # 20 kV/m at 12 cm needs about 20x the paper's density without a head
    assert 15 < free["density_for"]["20 kV/m"] / -7.7e-4 < 25


@pytest.mark.slow
@pytest.mark.paraview
def test_paraview_reads_and_renders_the_fem_files() -> None:
    mod = _validation("paraview_check")
    pv, xvfb = mod.tools()
    if pv is None or xvfb is None:
        pytest.skip("pvbatch/xvfb-run not installed (apt-get install paraview xvfb; .ci/run installs them)")
    r = mod.run("coarse")
    assert r["field_arrays"] == ["field"] and r["potential_arrays"] == ["potential"]
    assert r["cells"] == r["cells_written"]
    assert r["nonwhite_fraction"] > 0.2 and r["colours"] > 20
    assert r["slice_absE_range"][1] > r["slice_absE_range"][0] > 0


def test_head_correction_potential_gradient_and_sign(cache: Path) -> None:
    """The frozen image load: consistent gradient, and it pulls the charges towards the head."""
    from hairfield.charged.tracers import tracer_map
    from hairfield.fem.coupling import HeadCorrectionPotential

    a = 0.05
    nodes = np.column_stack([np.full(11, 0.08), np.zeros(11), np.linspace(-0.05, 0.05, 11)])
    tm = tracer_map(np.array([0, 11]), np.array([0.01]), line_density=-1e-9, tracer_density=300.0)
    pos = tm.positions(nodes)
    spec = MeshSpec(
        center=tuple(pos.mean(axis=0)),
        outer_radius=0.5,
        charge_points=pos,
        mesh_size=0.008,
        head=HeadShape.ellipsoid((0, 0, 0), (a, a, a)),
        head_mesh_size=0.006,
        grading=0.3,
        outer_size=0.06,
    )
    psi = solve(build_mesh(spec, cache_dir=cache), pos, tm.charges, degree=2, head="grounded", correction=True)
    pot = HeadCorrectionPotential(psi, tm)
    e0, g = pot(nodes)
    assert e0 < 0  # charges attract their images
    assert np.all(g[:, 0] > 0)  # energy grows moving away from the head (+x): the force points at it
    rng = np.random.default_rng(0)
    d = rng.normal(size=nodes.shape) * 1e-6
    ep, _ = pot(nodes + d)
    em, _ = pot(nodes - d)
    assert (ep - em) / 2 == pytest.approx(float(np.sum(g * d)), rel=2e-2)
    half = HeadCorrectionPotential(psi, tm, scale=0.5)
    assert half(nodes)[0] == pytest.approx(0.25 * e0)


@pytest.mark.slow
def test_pipeline_scalp_on_a_grounded_head(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """[head] + [fem] head = grounded: the head takes the opposite charge and shields the probe."""
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))

    scene = {
        "hair": {"layout": "scalp", "region": "half", "count": 100, "length": "8 cm", "segments": 16},
        "head": {"shape": "parametric", "sdf_resolution": 48},
        "charge": {"line_density": "-7.7e-4 statC/cm"},
        "probe": [{"name": "behind", "position": ["0 cm", "-25 cm", "0 cm"]}],
        "fem": {"head": "grounded"},
        "output": {"png": False, "vtp": False},
    }
    assert plan(scene).stage("fem").runs
    r = run(scene, tmp_path / "out")
    fem = r.summary["fem"]
    assert fem["converged"] and fem["head"] == "grounded"
    assert fem["head_charge"] > 0  # negative hair, positive induced charge
    pr = r.summary["probes"]["behind"]
    assert np.linalg.norm(pr["fem"]["field"]) < 0.5 * np.linalg.norm(pr["field"])  # the head shields the probe


def test_direct_solver_matches_cg_and_non_convergence_is_reported(cache: Path) -> None:
    from hairfield.errors import ConvergenceWarning

    m = point_charge_mesh(cache, h=0.015)
    cg = solve(m, ORIGIN, Q1, degree=2)
    lu = solve(m, ORIGIN, Q1, degree=2, solver="direct")
    assert lu.solver.success and lu.solver.residual < 1e-10
    np.testing.assert_allclose(lu.evaluate(PROBES)[0], cg.evaluate(PROBES)[0], rtol=1e-8)
    with pytest.warns(ConvergenceWarning, match="did not converge"):
        bad = solve(m, ORIGIN, Q1, degree=2, max_iterations=2)
    assert not bad.solver.success and bad.solver.status < 0 and bad.summary()["converged"] is False


def test_triangle_mesh_head_matches_image_charge(cache: Path) -> None:
    """A head given as a triangle surface (a mesh file) is a conductor boundary too."""
    from hairfield.fem import HeadSurface
    from hairfield.head.model import ellipsoid_mesh

    a, d = 0.05, 0.08
    v, f = ellipsoid_mesh((a, a, a), subdivisions=4)
    xq = np.array([[d, 0.0, 0.0]])
    qi, xi = -Q1 * a / d, np.array([[a * a / d, 0.0, 0.0]])
    pts = np.array([[0.12, 0.0, 0.0], [0.0, 0.09, 0.0], [0.06, 0.0, 0.06]])
    head = HeadSurface(v, f, name="sphere")
    assert head.contains(np.array([[0.0, 0.0, 0.0], [0.07, 0.0, 0.0]])).tolist() == [True, False]
    spec = MeshSpec(
        center=tuple(xq[0]),
        outer_radius=0.6,
        charge_points=xq,
        mesh_size=0.007,
        probe_points=pts,
        probe_mesh_size=0.007,
        head=head,
        grading=0.3,
        outer_size=0.075,
    )
    m = build_mesh(spec, cache_dir=cache)
    s = solve(m, xq, Q1, degree=2, head="grounded")
    phi, _ = s.evaluate(pts)
    pe, _ = direct_sum(np.vstack([xq, xi]), np.concatenate([Q1, qi]), pts)
    assert rel_max(phi, pe) < 2e-2  # the inscribed polyhedron is a slightly smaller sphere
    assert s.head_charge == pytest.approx(qi[0], rel=3e-2)


def test_head_corrected_equilibrium_pulls_a_charged_fiber_towards_a_grounded_head(cache: Path) -> None:
    from hairfield.charged.equilibrium import solve_charged
    from hairfield.charged.tracers import tracer_map_for_system
    from hairfield.fem.coupling import head_corrected_equilibrium
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene
    from hairfield.scene import load_scene

    # one straight fiber hanging 2 cm from a grounded sphere of radius 5 cm centred at x = -7 cm
    sc = load_scene({"hair": {"layout": "single", "length": "10 cm", "segments": 20, "root": ["0 cm", "0 cm", "0 cm"]}})
    system = system_for_scene(sc, from_scene(0.65, sc.material))[1]
    tm = tracer_map_for_system(system, line_density=-2e-9, tracer_density=330.0)  # strongly charged
    head = HeadShape.ellipsoid((-0.07, 0.0, -0.05), (0.05, 0.05, 0.05))

    def eq(potentials):  # type: ignore[no-untyped-def]
        return solve_charged(system, tm, coupling="monolithic", method="direct", potentials=potentials)

    def spec_of(pos: np.ndarray) -> MeshSpec:
        return MeshSpec(
            center=tuple(pos.mean(axis=0)),
            outer_radius=0.5,
            charge_points=pos,
            mesh_size=0.006,
            head=head,
            head_mesh_size=0.006,
            grading=0.3,
            outer_size=0.06,
        )

    free = eq([])
    res, info = head_corrected_equilibrium(eq, tm, spec_of, rounds=2, cache_dir=cache)
    assert res.success and info["head_charge"] > 0
    tip_free, tip = free.equilibrium.nodes[-1], res.equilibrium.nodes[-1]
    assert tip[0] < tip_free[0] - 1e-4  # attracted by its image, towards -x
    assert info["node_shift"][1] < 0.5 * info["node_shift"][0]  # the staggered rounds contract


@pytest.mark.slow
def test_pipeline_correct_equilibrium_on_a_grounded_head(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))
    scene = {
        "hair": {"layout": "scalp", "region": "half", "count": 60, "length": "8 cm", "segments": 16},
        "head": {"shape": "parametric", "sdf_resolution": 48},
        "charge": {"line_density": "-7.7e-4 statC/cm"},
        "fem": {"head": "grounded", "correct_equilibrium": True},
        "output": {"png": False, "vtp": False},
    }
    with pytest.raises(SceneError, match="fem.correct_equilibrium"):
        plan({**scene, "fem": {"correct_equilibrium": True}})  # transparent head: nothing to correct
    r = run(scene)
    assert r.converged
    c = r.summary["fem"]["equilibrium_correction"]
    assert c["rounds"] == 2 and c["head_charge"] > 0
    assert 0 < c["node_shift"][1] < c["node_shift"][0]


def test_fem_command_places_from_surface_probes_at_the_equilibrium(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # `hairfield fem` used the probe's position before it was placed: [0, 0, 0] for from_surface
    from hairfield.pipeline.runner import run, run_scene
    from hairfield.scene import load_scene

    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))
    text = _fem_scene(tmp_path).read_text(encoding="utf-8").replace(
        'position = ["0 cm", "8 cm", "-5 cm"]', 'from_surface = "6 cm"\nalong = [0, 1, 0]')
    path = tmp_path / "from_surface.toml"
    path.write_text(text, encoding="utf-8")
    sc = load_scene(path)
    out = run_scene(sc)
    pr = out["probes"]["side"]
    ref = run(sc).summary["probes"]["side"]
    np.testing.assert_allclose(pr["position"], ref["position"], atol=1e-12)
    assert np.linalg.norm(pr["position"]) > 0.03
    assert pr["fem_vs_coulomb"]["field"] < 1e-2 and pr["fem_vs_coulomb"]["potential"] < 1e-2


def test_charges_a_few_micrometres_inside_a_conductor_head_are_moved_out_deeper_ones_refused():
    # the soft contact barrier can leave tracers micrometres inside the head (measured: 3
    # tracers 0.012 mm deep at 35x the paper's charge); a conductor cannot hold a charge, so
    # the FEM takes them just outside the surface, and refuses deeper ones naming the depth
    from hairfield.errors import SceneError
    from hairfield.pipeline.fem_stage import CHARGE_CLEARANCE, charges_outside, settings
    from hairfield.scene import load_scene

    sc = load_scene({"hair": {"layout": "tress", "count": 2, "length": "5 cm", "segments": 5},
                     "charge": {"line_density": "-1e-3 statC/cm"},
                     "head": {"shape": "ellipsoid", "semi_axes": ["5 cm", "5 cm", "5 cm"],
                              "center": ["0 cm", "8 cm", "0 cm"]},
                     "fem": {"head": "grounded"}})
    c = np.array([0.0, 0.08, 0.0])
    out = np.array([[0.0, 0.0, 0.0], [0.0, 0.02, -0.01]])
    shallow = c + (0.05 - 1.2e-5) * np.array([0.0, -1.0, 0.0])  # 0.012 mm inside
    pos, moved = charges_outside(sc, np.vstack([out, shallow]))
    np.testing.assert_array_equal(pos[:2], out)  # the others untouched
    assert moved["count"] == 1 and moved["deepest"] == pytest.approx(1.2e-5, rel=1e-6)
    assert np.linalg.norm(pos[2] - c) == pytest.approx(0.05 + CHARGE_CLEARANCE, rel=1e-9)
    settings(sc, pos)  # accepted now
    deep = c + 0.048 * np.array([0.0, -1.0, 0.0])  # 2 mm inside: left, and refused
    pos, moved = charges_outside(sc, np.vstack([out, deep]))
    assert moved["count"] == 0
    with pytest.raises(SceneError, match=r"1 charge\(s\) lie inside the conductor head \(deepest 2 mm"):
        settings(sc, pos)
    # a transparent head holds no charge: nothing is moved
    pos, moved = charges_outside(sc.replace(fem=sc.fem.__class__(head="transparent")), np.vstack([out, shallow]))
    assert moved["count"] == 0 and np.array_equal(pos[2], shallow)
