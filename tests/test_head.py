"""The head: mesh checks, signed distance field (analytic sphere and ellipsoid, open mesh,
interpolation convergence, cache), and the scalp potentials (continuity, gradients)."""

from __future__ import annotations

import warnings

import meshio
import numpy as np
import pytest
from scipy.optimize import brentq

from hairfield.head import model as hd
from hairfield.loads import barrier as barrier_mod

R = 0.09


def sphere(tmp_path, resolution=48, order=3, subdivisions=5):
    v, f = hd.ellipsoid_mesh((R, R, R), subdivisions=subdivisions)
    v, f, _ = hd.check_mesh(v, f)
    fld = hd.build_field(v, f, resolution=resolution, cache_dir=tmp_path, order=order)
    return v, f, fld


def shell_points(rng, n, r_in, r_out, center=(0.0, 0.0, 0.0)):
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = rng.uniform(r_in, r_out, n)
    return np.asarray(center) + u * r[:, None]


def ellipsoid_distance(p, axes):
    """Exact signed distance to an ellipsoid (closest point by the Lagrange multiplier t)."""
    a = np.asarray(axes)
    out = np.empty(len(p))
    for i, x in enumerate(p):

        def g(t, x=x):
            return np.sum((a * x / (a**2 + t)) ** 2) - 1.0

        lo = -(np.min(a) ** 2) * (1 - 1e-12)
        t = brentq(g, lo + 1e-15, 10.0)
        q = a**2 * x / (a**2 + t)
        s = np.sign(np.sum((x / a) ** 2) - 1.0)
        out[i] = s * np.linalg.norm(x - q)
    return out


# ----------------------------------------------------------------------------- distances
def test_sphere_distance_matches_analytic(tmp_path):
    v, f, fld = sphere(tmp_path, resolution=64)
    rng = np.random.default_rng(0)
    p = shell_points(rng, 4000, 0.5 * R, 1.45 * R)  # inside the grid box (+-1.5 R)
    d, g = fld(p)
    exact = np.linalg.norm(p, axis=1) - R
    # faceting (sagitta ~2e-5 m) plus interpolation on a 4 mm grid
    assert np.abs(d - exact).max() < 2e-4
    # gradient is the radial direction
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    assert np.abs(g - radial).max() < 0.05
    # negative inside, positive outside
    assert np.all(np.sign(d[np.abs(exact) > 1e-3]) == np.sign(exact[np.abs(exact) > 1e-3]))


def test_exact_sdf_of_ellipsoid_matches_analytic(tmp_path):
    axes = (0.075, 0.095, 0.115)
    v, f = hd.ellipsoid_mesh(axes, subdivisions=5)
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.16, 0.16, size=(300, 3))
    exact = ellipsoid_distance(p, axes)
    d = hd.compute_sdf(v, f, p, workers=1)
    # the mesh is inscribed: its faces lie up to the sagitta inside the ellipsoid
    assert np.abs(d - exact).max() < 2e-4
    # through the cached grid and the head object
    h = hd.load("ellipsoid", semi_axes=axes, resolution=64, cache_dir=tmp_path)
    near = np.abs(exact) < 0.03
    di, _ = h.signed_distance(p[near])
    assert np.abs(di - exact[near]).max() < 5e-4


def test_interpolation_error_converges():
    """Grid of the exact sphere against |p| - R: O(h^2) trilinear, O(h^3) tricubic, up to the box.

    The shell reaches within 0.05 R of the box (+-1.5 R), into the outermost cells, whose
    stencil takes quadratic ghost points: the old copied end values gave 1e-3 there at 16^3
    and hid the rate (the mesh distance's own kinks set a 2e-5 floor, so no mesh here)."""
    rng = np.random.default_rng(2)
    p = shell_points(rng, 3000, 1.05 * R, 1.45 * R)
    exact = np.linalg.norm(p, axis=1) - R
    hs, e1, e3 = [], [], []
    for n in (16, 24, 32, 48):
        fld = hd.load("ellipsoid", semi_axes=(R, R, R), resolution=n, order=1).field
        hs.append(float(fld.spacing.max()))
        e1.append(np.abs(fld(p)[0] - exact).max())
        e3.append(np.abs(fld.with_order(3)(p)[0] - exact).max())
    rate1 = np.polyfit(np.log(hs), np.log(e1), 1)[0]
    rate3 = np.polyfit(np.log(hs), np.log(e3), 1)[0]
    assert 1.8 < rate1 < 2.3, (rate1, e1)  # measured 2.00
    assert rate3 > 2.9, (rate3, e3)  # measured 3.16
    assert e3[-1] < 2e-6, e3  # measured 9.5e-7 at 48^3


def test_ellipsoid_head_distance_is_exact_everywhere():
    """`HeadModel.signed_distance` of an ellipsoid head is the analytic one (issue 21: the
    5,120-triangle mesh's field was 27-87 um too far and 1.9 deg off radial), inside, outside,
    far beyond the grid and on the plane of the smallest axis (no root there)."""
    axes = (0.075, 0.095, 0.115)
    h = hd.load("ellipsoid", semi_axes=axes, center=(0.01, -0.02, 0.03), resolution=16)
    rng = np.random.default_rng(5)
    p = rng.uniform(-0.6, 0.6, size=(2000, 3))
    d, g = h.signed_distance(p + [0.01, -0.02, 0.03])
    assert np.abs(d - ellipsoid_distance(p, axes)).max() < 1e-9
    assert np.abs(np.linalg.norm(g, axis=1) - 1.0).max() < 1e-12
    # the closest point p - d g lies on the ellipsoid
    y = p - d[:, None] * g
    assert np.abs(np.sum((y / axes) ** 2, axis=1) - 1.0).max() < 1e-9
    # inside on the plane x = 0 of the smallest axis, near the centre: the closest point
    # is on the x axis's ends, distance sqrt(a^2 (1 - r)) ... checked by brute force
    q = np.array([[0.0, 0.01, -0.02], [0.0, 0.0, 0.0]])
    th, ph = np.meshgrid(np.linspace(0, np.pi, 1500), np.linspace(0, 2 * np.pi, 3000))
    surf = np.column_stack([np.sin(th.ravel()) * np.cos(ph.ravel()), np.sin(th.ravel()) * np.sin(ph.ravel()),
                            np.cos(th.ravel())]) * axes
    brute = np.array([np.linalg.norm(surf - x, axis=1).min() for x in q])
    dq = h.signed_distance(q + [0.01, -0.02, 0.03])[0]
    assert np.all(dq < 0) and np.abs(-dq - brute).max() < 2e-5
    assert dq[1] == pytest.approx(-0.075, rel=1e-12)
    # the grid (for the compiled barrier) is tabulated from the same surface
    near = p[:200] * 0.2
    assert np.abs(h.field(near)[0] - h.signed_distance(near)[0]).max() < 2e-3


def test_mesh_head_distance_is_exact_with_unit_gradient_everywhere(tmp_path):
    """Issue 21 sec. 2: no gradient longer than 1 + 1e-3 anywhere. The parametric head's
    grid interpolant reached 1.22 at 64^3 (30 % of the box over 1 + 1e-3; 1.18 at 128^3):
    `signed_distance` of a mesh head is now the triangles' own distance (`MeshDistance`)."""
    h = hd.load(resolution=32, cache_dir=tmp_path)
    assert isinstance(h.exact, hd.MeshDistance)
    lo, hi = h.field.origin, h.field.origin + h.field.spacing * (np.array(h.field.shape) - 1)
    rng = np.random.default_rng(21)
    inside_box = rng.uniform(lo, hi, (4000, 3))
    beyond = rng.uniform(lo - 0.3, hi + 0.3, (1000, 3))  # 30 cm hair reaches beyond the box
    p = np.vstack([inside_box, beyond])
    d, g = h.signed_distance(p)
    assert np.abs(np.linalg.norm(g, axis=1) - 1.0).max() < 1e-9
    np.testing.assert_allclose(d, hd.compute_sdf(h.vertices, h.faces, p, workers=1), rtol=0, atol=1e-12)
    # the grid's interpolant at the same points: why the grid is not used for it
    grid_len = np.linalg.norm(h.field(inside_box)[1], axis=1)
    assert grid_len.max() > 1.01 and (grid_len > 1 + 1e-3).mean() > 0.1
    # the gradient is the derivative of the distance (central differences, off the medial axis)
    eps = 1e-6
    x = p[np.abs(d) > 0.01][:300]
    _, gx = h.signed_distance(x)
    fd = np.column_stack([
        (h.signed_distance(x + eps * e)[0] - h.signed_distance(x - eps * e)[0]) / (2 * eps) for e in np.eye(3)
    ])
    ok = np.linalg.norm(fd - gx, axis=1) < 1e-5
    assert ok.mean() > 0.97, ok.mean()  # the rest lie within eps of a medial axis
    # on the surface: the face normal, outward
    v0 = h.vertices[h.faces[:50]].mean(axis=1)
    d0, g0 = h.signed_distance(v0)
    assert np.abs(d0).max() < 1e-12 and np.all(np.einsum("ij,ij->i", g0, h.face_normals()[:50]) > 0.999)
    import pickle

    back = pickle.loads(pickle.dumps(h.exact))  # sweeps send heads to other processes
    np.testing.assert_array_equal(back(p[:10])[0], d[:10])


def test_point_triangle_distance_and_pseudo_normal_sign():
    """`hairfield.head.band`: Ericson's closest point on a triangle against a dense sampling of
    it, and the sign of (x - c) . n with the closest feature's angle-weighted pseudo-normal
    (Baerentzen & Aanaes 2005) against libigl's winding number on a coarse ellipsoid mesh,
    where points near vertices and edges are common."""
    from hairfield.head import band as bd

    rng = np.random.default_rng(8)
    tris = rng.normal(size=(20, 3, 3))
    uv = rng.dirichlet(np.ones(3), 20_000)
    for t in range(20):
        dense = uv @ tris[t]
        for x in rng.normal(scale=2.0, size=(10, 3)):
            _, *c = bd.closest_on_triangle(x, tris, t)
            brute = np.linalg.norm(dense - x, axis=1).min()
            assert np.linalg.norm(x - np.array(c)) <= brute + 1e-12 and brute - np.linalg.norm(x - c) < 0.05
    v, f = hd.ellipsoid_mesh((0.07, 0.09, 0.11), subdivisions=1)  # 80 triangles
    v, f, _ = hd.check_mesh(v, f)
    fn, en, vn = bd.pseudo_normals(v, f)
    tri = np.ascontiguousarray(v[f])
    p = rng.uniform(-0.13, 0.13, (3000, 3))
    p[:1000] = v[rng.integers(0, len(v), 1000)] + rng.normal(scale=1e-3, size=(1000, 3))  # near vertices
    sign = np.empty(len(p))
    feats = set()
    for i, x in enumerate(p):
        best = (np.inf, 0, 0, None)
        for t in range(len(f)):
            feat, *c = bd.closest_on_triangle(x, tri, t)
            d2 = float(np.sum((x - c) ** 2))
            if d2 < best[0]:
                best = (d2, t, feat, np.array(c))
        _, t, feat, c = best
        feats.add("vertex" if feat < 3 else "face" if feat == bd.FACE else "edge")
        n = fn[t] if feat == bd.FACE else (en[t, feat - 3] if feat >= 3 else vn[t, feat])
        sign[i] = 1.0 if np.dot(x - c, n) >= 0 else -1.0
    exact = np.sign(hd.compute_sdf(v, f, p, workers=1))
    assert feats == {"vertex", "edge", "face"} and np.array_equal(sign, exact)


@pytest.mark.parametrize("order", [1, 3])
def test_gradient_is_the_derivative_of_the_interpolant(tmp_path, order):
    _, _, fld = sphere(tmp_path, resolution=24, order=order, subdivisions=3)
    rng = np.random.default_rng(3)
    # inside and outside the grid box (the box is +-1.5 R)
    p = np.vstack(
        [shell_points(rng, 300, 0.3 * R, 1.4 * R), shell_points(rng, 100, 2.0 * R, 3.0 * R)]
    )
    _, g = fld(p)
    eps = 1e-7
    fd = np.column_stack(
        [(fld(p + eps * e)[0] - fld(p - eps * e)[0]) / (2 * eps) for e in np.eye(3)]
    )
    assert np.abs(fd - g).max() < 1e-5


def test_distance_continues_outside_the_grid(tmp_path):
    _, _, fld = sphere(tmp_path, resolution=24, subdivisions=3)
    hi = fld.origin + fld.spacing * (np.array(fld.shape) - 1)
    x = np.array([[hi[0] - 1e-9, 0.01, 0.02], [hi[0] + 1e-9, 0.01, 0.02]])
    d, _ = fld(x)
    assert abs(d[1] - d[0]) < 1e-7
    far = np.array([[1.0, 0.0, 0.0]])
    assert fld(far)[0][0] == pytest.approx(1.0 - R, abs=2e-3)


def test_distance_beyond_the_box_is_hopf_lax_with_unit_gradient():
    """Beyond the grid box d(x) = min over the box of d(y) + |x - y| (issue 21: the old
    d(c) + |x - c| was up to 4.5 cm too large 30 cm out, its gradient up to 1.36 long), and
    in the outermost cell the slope is right (the copied end value halved it: 0.498)."""
    fld = hd.load("ellipsoid", semi_axes=(R, R, R), resolution=32).field
    lo = fld.origin
    hi = lo + fld.spacing * (np.array(fld.shape) - 1)
    rng = np.random.default_rng(6)
    p = rng.uniform(lo - 0.3, hi + 0.3, size=(3000, 3))
    out = np.any((p < lo) | (p > hi), axis=1)
    d, g = fld(p)
    exact = np.linalg.norm(p, axis=1) - R
    assert out.sum() > 2500
    assert np.abs(d - exact)[out].max() < 5e-6  # measured 1.9e-6 at 32^3: the face values' own error
    assert np.abs(np.linalg.norm(g[out], axis=1) - 1.0).max() < 1e-12
    # the gradient is the derivative of the value (envelope theorem at the minimiser)
    q, eps = p[out][:100], 1e-7
    fd = np.column_stack([(fld(q + eps * e)[0] - fld(q - eps * e)[0]) / (2 * eps) for e in np.eye(3)])
    assert np.abs(fd - fld(q)[1]).max() < 1e-5
    # continuous across a face, an edge and a corner
    for x in ([hi[0], 0.01, 0.02], [hi[0], hi[1], 0.02], list(hi)):
        pair = np.array([x, x]) + np.array([[-1e-9] * 3, [1e-9] * 3])
        assert abs(np.diff(fld(pair)[0])[0]) < 1e-7
    # the outermost cell keeps the slope: d/dx of |x| - R along the x axis
    xs = np.linspace(hi[0] - 2 * fld.spacing[0], hi[0], 40)
    gx = fld(np.column_stack([xs, 0 * xs, 0 * xs]))[1][:, 0]
    assert np.abs(gx - 1.0).max() < 1e-3


def test_tricubic_gradient_is_continuous_across_cells(tmp_path):
    _, _, fld = sphere(tmp_path, resolution=24, subdivisions=3)
    x0 = fld.origin[0] + 12 * fld.spacing[0]  # a grid plane
    p = np.array([[x0 - 1e-9, 0.07, 0.05], [x0 + 1e-9, 0.07, 0.05]])
    g3 = fld(p)[1]
    g1 = fld.with_order(1)(p)[1]
    assert np.abs(g3[1] - g3[0]).max() < 1e-6
    assert np.abs(g1[1] - g1[0]).max() > 1e-4  # trilinear's gradient jumps there


# ----------------------------------------------------------------------------- meshes
def test_parametric_head_is_a_closed_adult_head(tmp_path):
    h = hd.load(resolution=32, cache_dir=tmp_path)
    r = h.report
    assert r.closed and r.holes == 0 and not r.reoriented
    assert 1000 < r.n_faces < 20000
    lo, hi = h.bounds
    assert 0.14 < hi[0] - lo[0] < 0.17  # head breadth
    assert 0.18 < hi[1] - lo[1] < 0.23  # length incl. nose
    assert 0.3 < hi[2] - lo[2] < 0.4  # vertex to the end of the neck
    d, _ = h.signed_distance(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.2], [0.0, 0.0, -0.2]]))
    assert d[0] < -0.06 and d[1] > 0.09 and d[2] < 0  # cranium centre, above, inside the neck


def test_open_mesh_with_a_hole_at_the_neck(tmp_path):
    v, f = hd.read_mesh(hd.PARAMETRIC_MESH)
    zmin = v[:, 2].min()
    cap = np.all(np.abs(v[f][:, :, 2] - zmin) < 1e-6, axis=1)
    assert cap.sum() > 10
    path = tmp_path / "open_head.stl"
    meshio.write(path, meshio.Mesh(v * 1000.0, [("triangle", f[~cap])]))  # STL in mm
    with pytest.warns(hd.HeadMeshWarning, match="open"):
        h = hd.load(mesh=path, units="mm", resolution=40, cache_dir=tmp_path)
    assert h.report.holes == 1 and h.report.boundary_edges > 0 and not h.report.closed
    pts = np.array([[0.0, 0.0, 0.0], [0.0, -0.015, -0.15], [0.0, 0.0, 0.2], [0.0, 0.3, 0.0]])
    d, _ = h.signed_distance(pts)
    assert d[0] < 0 and d[1] < 0  # inside cranium and inside the open neck
    assert d[2] > 0 and d[3] > 0


def test_flipped_and_degenerate_faces_are_repaired():
    v, f = hd.ellipsoid_mesh((R, R, R), subdivisions=2)
    f2 = f.copy()
    f2[::7] = f2[::7, [0, 2, 1]]  # inconsistent
    f2 = np.vstack([f2, [[0, 0, 1]], [[0, 1, 1]]])  # degenerate
    with pytest.warns(hd.HeadMeshWarning, match="orientation"):
        v3, f3, rep = hd.check_mesh(v, f2)
    assert rep.reoriented and rep.degenerate_faces == 2 and rep.closed
    assert rep.volume == pytest.approx(hd._signed_volume(v3, f3)) and rep.volume > 0
    # all inward: flipped silently (logged), volume positive
    _, f4, rep4 = hd.check_mesh(v, f[:, [0, 2, 1]])
    assert rep4.reoriented and rep4.volume > 0
    assert hd._signed_volume(v, f4) > 0


def test_bad_meshes_give_clear_errors(tmp_path):
    with pytest.raises(hd.HeadMeshError, match="empty"):
        hd.check_mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    with pytest.raises(hd.HeadMeshError, match="no triangles"):
        hd.check_mesh(np.eye(3), np.zeros((0, 3), dtype=int))
    quads = tmp_path / "quads.obj"
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    meshio.write(quads, meshio.Mesh(pts, [("quad", np.array([[0, 1, 2, 3]]))]))
    with pytest.raises(hd.HeadMeshError, match="no triangles|non-triangle"):
        hd.read_mesh(quads)
    cloud = tmp_path / "cloud.ply"
    meshio.write(cloud, meshio.Mesh(pts, []))
    with pytest.raises(hd.HeadMeshError):
        hd.read_mesh(cloud)
    with pytest.raises(ValueError, match="units"):
        hd.read_mesh(cloud, units="inch")


def test_distance_field_is_cached(tmp_path):
    v, f = hd.ellipsoid_mesh((R, R, R), subdivisions=2)
    a = hd.build_field(v, f, resolution=20, cache_dir=tmp_path)
    assert a.seconds > 0 and a.cache_file is not None and a.cache_file.is_file()
    b = hd.build_field(v, f, resolution=20, cache_dir=tmp_path)
    assert b.seconds == 0.0 and b.cache_file == a.cache_file
    assert np.array_equal(a.values, b.values)
    c = hd.build_field(v, f, resolution=21, cache_dir=tmp_path)  # another grid, another key
    assert c.seconds > 0 and c.cache_file != a.cache_file
    d = hd.build_field(v * 1.01, f, resolution=20, cache_dir=tmp_path)  # another mesh
    assert d.cache_file != a.cache_file


def test_head_surface_written_for_paraview(tmp_path):
    h = hd.load("ellipsoid", resolution=16, cache_dir=tmp_path)
    p = h.write(tmp_path / "head.vtp")
    from hairfield.io.vtk import read_polydata

    text = p.read_bytes()
    assert (
        f'NumberOfPolys="{len(h.faces)}"'.encode() in text and f'NumberOfPoints="{len(h.vertices)}"'.encode() in text
    )
    back = read_polydata(p)  # the one VTK writer's round trip
    np.testing.assert_array_equal(back["points"], h.vertices)
    conn, offsets = back["polys"]
    np.testing.assert_array_equal(conn.reshape(-1, 3), h.faces)
    assert offsets[-1] == 3 * len(h.faces)
    q = meshio.read(h.write(tmp_path / "head.ply"))
    assert len(q.cells_dict["triangle"]) == len(h.faces)


# ----------------------------------------------------------------------------- potentials
def test_repulsion_is_eq8_continuous_and_capped(tmp_path):
    r_min = 1e-3
    a = 2.0
    r = np.array([-0.01, -1e-12, 0.0, 1e-12, r_min - 1e-12, r_min, r_min + 1e-12, 0.01, 0.1])
    e, de = barrier_mod.repulsion_law(r, a, r_min)
    # 1/r energy and 1/r^2 force beyond the cap
    assert e[-1] == pytest.approx(a / 0.1) and de[-1] == pytest.approx(-a / 0.01)
    # continuous at the surface and C^1 at r_min
    assert e[1] == pytest.approx(e[3], abs=1e-5) and de[1] == de[3]
    assert e[4] == pytest.approx(e[6], abs=1e-5) and de[4] == pytest.approx(de[6], rel=1e-6)
    # finite and pushing outward inside the head, never above the cap
    assert np.all(np.isfinite(e)) and np.all(de < 0) and np.all(-de <= a / r_min**2 * (1 + 1e-12))
    assert e[0] > e[2]  # deeper inside costs more: the charge is pushed out


def test_repulsion_and_barrier_gradients_match_finite_differences(tmp_path):
    h = hd.load("ellipsoid", semi_axes=(R, R, R), resolution=32, cache_dir=tmp_path)
    rng = np.random.default_rng(4)
    p = shell_points(rng, 200, 0.8 * R, 1.3 * R)
    q_node = 2.6e-11 * 3e-3
    pots = [
        barrier_mod.ScalpRepulsion(h, q_node, 1e-9, min_distance=2e-3),
        barrier_mod.HeadBarrier(h, 2e-4, thickness=5e-3),
    ]
    for pot in pots:
        e, g = pot(p)
        assert np.abs(g).max() > 0
        eps = 1e-7
        for i in (0, 17, 111):
            for ax in range(3):
                dp = np.zeros_like(p)
                dp[i, ax] = eps
                fd = (pot(p + dp)[0] - pot(p - dp)[0]) / (2 * eps)
                assert fd == pytest.approx(g[i, ax], rel=1e-4, abs=1e-9 * np.abs(g).max())
    # repulsion points away from the head: outward force
    f = pots[0].force(p)
    assert np.all(np.sum(f * p, axis=1) > 0)
    # the barrier is zero beyond the layer
    far = shell_points(rng, 50, R + 6e-3, 1.4 * R)
    assert pots[1](far)[0] == 0.0


def test_repulsion_force_magnitude_is_coulomb(tmp_path):
    h = hd.load("ellipsoid", semi_axes=(R, R, R), resolution=48, cache_dir=tmp_path)
    q, qs, r = 1e-12, 1e-9, 0.03
    pot = barrier_mod.ScalpRepulsion(h, q, -qs)  # only |q Q_S| enters
    x = np.array([[0.0, 0.0, R + r]])
    f = pot.force(x)[0]
    k_e = 1 / (4 * np.pi * 8.8541878128e-12)
    d, g = h.signed_distance(x)
    # |q Q_S| / r^2 along the distance gradient (eq. 8), r from the field
    assert np.linalg.norm(f) == pytest.approx(
        k_e * q * qs / d[0] ** 2 * np.linalg.norm(g), rel=1e-9
    )
    # and against the sphere: exact (the analytic distance, not the inscribed mesh's)
    assert f[2] == pytest.approx(k_e * q * qs / r**2, rel=1e-12) and abs(f[0]) < 1e-12 * f[2]


def test_repulsion_is_coulomb_all_round_a_sphere():
    """Issue 21 goal: eq. (8) within 3e-3 of k_e |q Q_S| / r^2 at r >= 5 mm, in every direction
    (measured before: 3.0e-2 at 5 mm, 27 % at 10 cm beyond the grid; now round-off)."""
    h = hd.load("ellipsoid", semi_axes=(0.06,) * 3, resolution=32)
    u = np.random.default_rng(7).normal(size=(5000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    k_e = 1 / (4 * np.pi * 8.8541878128e-12)
    pot = barrier_mod.ScalpRepulsion(h, 1e-12, 1e-9, min_distance=1e-4)
    for r in (5e-3, 2e-2, 0.1, 0.3):
        f = pot.force(u * (0.06 + r))
        assert np.abs(np.linalg.norm(f, axis=1) / (k_e * 1e-21 / r**2) - 1.0).max() < 3e-3
        assert np.abs(f / np.linalg.norm(f, axis=1, keepdims=True) - u).max() < 1e-9


def test_per_node_parameters_must_match_the_nodes(tmp_path):
    h = hd.load("ellipsoid", resolution=16, cache_dir=tmp_path)
    bar = barrier_mod.HeadBarrier(h, np.full(10, 1e-4))
    with pytest.raises(ValueError, match="per-node"):
        bar(np.zeros((4, 3)))
    sub = bar.restrict(slice(0, 4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        e, g = sub(np.zeros((4, 3)))
    assert e > 0 and g.shape == (4, 3)


def test_fem_head_constants_match_the_mesh_script():
    """hairfield.fem builds the same parametric head as OCC solids: keep the numbers in step."""
    import importlib.util
    from pathlib import Path

    fem_mesh = pytest.importorskip("hairfield.fem.mesh")
    spec = importlib.util.spec_from_file_location(
        "make_head", Path(__file__).resolve().parents[1] / "meshes" / "make_head.py"
    )
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    assert tuple(fem_mesh.PARAMETRIC_ELLIPSOIDS) == (mk.CRANIUM, mk.FACE, mk.NOSE)
    assert tuple(fem_mesh.PARAMETRIC_NECK) == mk.NECK
