"""Hair grown from a scalp: blue-noise roots by area, regions, combing, the scalp layout in
the scene and the pipeline, and the head barrier keeping fibers out of the head."""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hairfield.errors import SceneError
from hairfield.head import model as hd
from hairfield.head import scalp
from hairfield.loads import barrier as barrier_mod
from hairfield.pipeline import head_stage
from hairfield.pipeline.layouts import build_system, generate
from hairfield.rod.material import from_scene
from hairfield.rod.statics import solve_equilibrium
from hairfield.scene import Material, load_scene


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    return hd.load(resolution=48, cache_dir=tmp_path_factory.mktemp("sdf"))


def nn_distances(p):
    d, _ = cKDTree(p).query(p, k=2)
    return d[:, 1]


def test_roots_are_blue_noise_on_the_half_scalp(head):
    r = scalp.scalp_roots(head, 5000, region="half", seed=1)
    assert r.position.shape == (5000, 3) and r.direction.shape == (5000, 3)
    # on the surface
    d, _ = head.signed_distance(r.position)
    assert np.abs(d).max() < 1e-3
    # in the region: one side, above the hairline
    assert np.all(scalp.region_mask(r.position, head, "half"))
    lo, hi = head.bounds
    assert r.position[:, 0].min() >= 0.5 * (lo[0] + hi[0]) - 1e-12
    # blue noise: nearest-neighbour distances much more regular than random points
    nn = nn_distances(r.position)
    rnd, _, _ = scalp.sample_surface(
        head,
        5000,
        np.random.default_rng(0),
        np.flatnonzero(scalp.region_mask(head.vertices, head, "half")[head.faces].all(axis=1)),
    )
    nn_r = nn_distances(rnd)
    assert nn.std() / nn.mean() < 0.2 < nn_r.std() / nn_r.mean()
    assert nn.min() > 0.4 * nn.mean()
    # mean spacing of a Poisson-disk set: about sqrt(A / N)
    assert 0.7 < nn.mean() / math.sqrt(r.area / 5000) < 1.3


def test_full_scalp_is_uniform_by_area_and_symmetric(head):
    r = scalp.scalp_roots(head, 4000, region="full", seed=2)
    lo, hi = head.bounds
    cx = 0.5 * (lo[0] + hi[0])
    left = np.mean(r.position[:, 0] < cx)
    assert left == pytest.approx(0.5, abs=0.03)
    half = scalp.scalp_roots(head, 2000, region="half", seed=2)
    assert half.area == pytest.approx(0.5 * r.area, rel=0.05)
    # plausible adult scalp: a few hundred cm^2
    assert 400e-4 < r.area < 800e-4
    # no roots on the face or the neck
    assert r.position[:, 2].min() > -0.07 and r.position[r.position[:, 1] > 0.08, 2].min() > 0.02


def test_combing_tilts_roots_from_the_normal(head):
    n = scalp.scalp_roots(head, 500, region="full", seed=3)
    assert np.allclose(n.direction, n.normal)
    c = scalp.scalp_roots(head, 500, region="full", comb_direction=(0, -1, -1), comb_angle=math.radians(40), seed=3)
    cosang = np.sum(c.direction * c.normal, axis=1)
    moved = cosang < 0.9999
    assert moved.mean() > 0.95
    assert np.allclose(cosang[moved], math.cos(math.radians(40)), atol=1e-9)
    assert np.allclose(np.linalg.norm(c.direction, axis=1), 1.0)
    # the tilt leans towards the comb direction
    assert np.all((c.direction - cosang[:, None] * c.normal)[moved] @ np.array([0, -1, -1.0]) > 0)


def test_unknown_region_is_rejected(head):
    with pytest.raises(ValueError, match="region"):
        scalp.scalp_roots(head, 10, region="beard")


def test_scalp_layout_from_a_scene(head):
    sc = load_scene(
        {
            "hair": {
                "layout": "scalp",
                "count": 300,
                "segments": 10,
                "region": "full",
                "curl": {"radius": "5 mm", "pitch": "2 cm"},
            },
            "head": {},
        }
    )
    lay = generate(sc.hair, head=head)
    assert lay.n_fibers == 300 and lay.rest_u.shape == (3000, 3)
    fr = lay.root_frame
    assert np.allclose(np.einsum("fij,fik->fjk", fr, fr), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(fr), 1.0)
    # curly: the helix axis is the root direction, so the tangent is tilted from the normal
    d, g = head.signed_distance(lay.root_position)
    n = g / np.linalg.norm(g, axis=1, keepdims=True)
    assert 0.3 < np.mean(np.sum(fr[:, :, 2] * n, axis=1)) < 0.99


def test_scalp_layout_needs_a_head():
    with pytest.raises(SceneError, match="head"):
        load_scene({"hair": {"layout": "scalp"}})
    with pytest.raises(SceneError, match="head"):
        load_scene({"hair": {"layout": "scalp"}, "head": {"shape": "none"}})
    with pytest.raises(ValueError, match="head"):
        generate(load_scene({"hair": {"layout": "scalp"}, "head": {}}).hair)


def test_barrier_keeps_a_hanging_fiber_out_of_the_head(tmp_path):
    """A fiber rooted on top of a sphere and combed sideways: gravity alone pulls it
    through the sphere; with the barrier it drapes over it."""
    radius = 0.09
    h = hd.load("ellipsoid", semi_axes=(radius, radius, radius), resolution=40, cache_dir=tmp_path)
    from hairfield.pipeline.layouts import Layout

    tilt = math.radians(80)  # combed sideways from the top of the sphere
    d3 = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    frame = np.column_stack([np.array([0.0, 1.0, 0.0]), np.cross(d3, [0.0, 1.0, 0.0]), d3])
    lay = Layout(
        np.array([[0.0, 0.0, radius]]),
        frame[None],
        np.zeros((40, 3)),
        np.array([0.2]),
        np.array([40], dtype=np.int64),
    )
    mat = from_scene(0.65, Material())
    system = build_system(lay, mat, np.array([0.0, 0.0, -9.81]))
    free = np.ones(system.n_nodes, dtype=bool)
    free[system.node_offsets[:-1]] = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bare = solve_equilibrium(system)
    d_bare = h.signed_distance(bare.nodes[free])[0]
    k = barrier_mod.barrier_stiffness(mat.linear_mass, 0.2, 9.81, 0.005, thickness=5e-3, radius=radius)
    t0 = time.perf_counter()
    res = solve_equilibrium(system, potentials=[barrier_mod.HeadBarrier(h, k, thickness=5e-3)], max_iterations=3000)
    d = h.signed_distance(res.nodes[free])[0]
    assert d_bare.min() < -0.02  # straight through without the barrier
    assert res.success and d.min() > -1e-4
    assert np.mean(d < 5e-3) > 0.1  # and it does touch: some nodes rest in the layer
    assert res.nit < 1500 and time.perf_counter() - t0 < 30


def test_scalp_scene_runs_end_to_end(tmp_path, monkeypatch):
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    monkeypatch.setenv("HAIRFIELD_CACHE", str(tmp_path / "cache"))
    scene = {
        "hair": {
            "layout": "scalp",
            "count": 12,
            "segments": 20,
            "length": "15 cm",
            "comb_direction": [0, -1, -1],
        },
        "head": {"sdf_resolution": 40},
        "output": {"png": False},
    }
    p = plan(scene)
    assert p.stage("head").runs and "40^3" in p.stage("head").reason
    assert p.sizes["distance grid points"] == 40**3
    r = run(scene, out=tmp_path / "out")
    assert r.converged
    assert (tmp_path / "out" / "head.vtp").is_file() and (tmp_path / "out" / "fibers.vtp").is_file()
    hsum = r.summary["head"]
    assert hsum["nodes_inside"] == 0 and hsum["closed"] and hsum["sdf_grid"] == [40, 40, 40]
    # a second run reads the distance field from the cache
    r2 = run(scene)
    assert r2.summary["head"]["sdf_cached"] and np.allclose(r2.nodes, r.nodes)


def test_no_head_section_skips_the_stage():
    from hairfield.pipeline.planning import plan

    p = plan({"hair": {"layout": "tress", "count": 3, "segments": 5}})
    assert not p.stage("head").runs
    p2 = plan({"hair": {"layout": "tress", "count": 3, "segments": 5}, "head": {"shape": "none"}})
    assert not p2.stage("head").runs


def test_builtin_half_scalp_scene_is_the_papers_case():
    from hairfield.pipeline.planning import plan
    from hairfield.scene import builtin_scene_path

    p = plan(builtin_scene_path("half_scalp"))
    h = p.scene.hair
    assert h.layout == "scalp" and h.region == "half" and 60_000 <= h.count <= 70_000 and h.n_segments == 100
    assert p.stage("head").runs and p.stage("equilibrium").runs


@pytest.mark.slow
def test_hundred_thousand_roots_fast(head):
    t0 = time.perf_counter()
    r = scalp.scalp_roots(head, 100_000, region="half")
    seconds = time.perf_counter() - t0
    assert len(r.position) == 100_000 and seconds < 60
    nn = nn_distances(r.position)
    assert nn.std() / nn.mean() < 0.2


def test_charged_scalp_repels_a_charged_fiber(tmp_path):
    """Eq. (8) in the minimisation: with Q_S and q of the same sign the fiber stands off."""
    from hairfield.pipeline.layouts import Layout

    radius = 0.09
    h = hd.load("ellipsoid", semi_axes=(radius, radius, radius), resolution=40, cache_dir=tmp_path)
    tilt = math.radians(80)
    d3 = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    frame = np.column_stack([np.array([0.0, 1.0, 0.0]), np.cross(d3, [0.0, 1.0, 0.0]), d3])
    lay = Layout(
        np.array([[0.0, 0.0, radius]]), frame[None], np.zeros((30, 3)), np.array([0.15]), np.array([30], dtype=np.int64)
    )
    mat = from_scene(0.65, Material())
    system = build_system(lay, mat, np.array([0.0, 0.0, -9.81]))
    k = barrier_mod.barrier_stiffness(mat.linear_mass, 0.15, 9.81, 0.005, thickness=5e-3, radius=radius)
    bar = barrier_mod.HeadBarrier(h, k, thickness=5e-3)
    q = 4.3e-10 * 0.005  # C per node: the charge that lifts fibers (hair_properties.md)
    rep = barrier_mod.ScalpRepulsion(h, q, 1e-8, min_distance=1e-3)
    plain = solve_equilibrium(system, potentials=[bar], max_iterations=3000)
    charged = solve_equilibrium(system, potentials=[bar, rep], max_iterations=3000)
    assert plain.success and charged.success
    d0 = h.signed_distance(plain.nodes[1:])[0]
    d1 = h.signed_distance(charged.nodes[1:])[0]
    assert d1.mean() > d0.mean() + 0.01  # lifted by more than a centimetre on average
    # the repulsion does work: the tip moved away from the head
    assert np.linalg.norm(charged.nodes[-1]) > np.linalg.norm(plain.nodes[-1])


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    radius = 0.09
    return radius, hd.load("ellipsoid", semi_axes=(radius,) * 3, resolution=40, cache_dir=tmp_path_factory.mktemp("s"))


@pytest.fixture(scope="module")
def parametric(tmp_path_factory):
    return hd.load(resolution=48, cache_dir=tmp_path_factory.mktemp("p"))


@pytest.mark.parametrize("which", ["sphere", "parametric"])
def test_compiled_barrier_matches_the_potential(sphere, parametric, which):
    """`barrier_fiber` (the per-fiber solver's kernel) against `HeadBarrier.__call__`."""
    if which == "sphere":
        radius, h = sphere
        rng = np.random.default_rng(0)
        u = rng.normal(size=(400, 3))
        pts = u / np.linalg.norm(u, axis=1, keepdims=True) * (radius + rng.uniform(-0.012, 0.03, 400))[:, None]
        pts[0] = [0.0, 0.0, radius]  # the "root"
    else:
        h = parametric
        pts = layer_points(h, 400, -0.012, 0.03, seed=0)
    bar = barrier_mod.HeadBarrier(h, 3e-4, thickness=5e-3, mesh_distance="exact")
    e, g = bar(pts)
    grid = bar.grid_kernel()
    assert grid is not None and grid.inner_stiffness == pytest.approx(barrier_mod.INNER_FACTOR * 3e-4)
    assert grid.geometry.kind == (barrier_mod.ELLIPSOID if which == "sphere" else barrier_mod.MESH)
    # a mesh head reads the grid unless asked (`HeadBarrier`: the exact distance's kinks at creases)
    plain = barrier_mod.HeadBarrier(h, 3e-4, thickness=5e-3).grid_kernel()
    assert plain.geometry.kind == (barrier_mod.ELLIPSOID if which == "sphere" else barrier_mod.GRID)
    e_grid, g_grid = barrier_mod.HeadBarrier(h, 3e-4, thickness=5e-3)(pts)
    forces = np.zeros_like(pts)
    assert barrier_mod.barrier_fiber(pts, forces, plain.args())[0] == pytest.approx(e_grid, rel=1e-12)
    np.testing.assert_allclose(forces, -g_grid, rtol=1e-12, atol=1e-18)
    forces = np.zeros_like(pts)
    e2, work = barrier_mod.barrier_fiber(pts, forces, grid.args())
    d = h.signed_distance(pts)[0]
    assert (d < 0).sum() > 50 and ((d > 0) & (d < 5e-3)).sum() > 20 and (d > 5e-3).sum() > 100
    assert e2 == pytest.approx(e, rel=1e-12)
    np.testing.assert_allclose(forces, -g, rtol=1e-12, atol=1e-18)
    assert work == pytest.approx(float(np.sum(g * (pts - pts[0]))), rel=1e-12)
    # what the compiled solver cannot take: per-node stiffness, excluded nodes
    assert barrier_mod.HeadBarrier(h, np.full(400, 3e-4)).grid_kernel() is None
    assert barrier_mod.HeadBarrier(h, 3e-4, exclude=np.zeros(400, bool)).grid_kernel() is None


def layer_points(h, n, lo, hi, *, seed):
    """(n, 3) points at signed distances uniform in [lo, hi], m, off random surface points of head h."""
    rng = np.random.default_rng(seed)
    f = rng.choice(len(h.faces), n, p=np.linalg.norm(np.cross(*(h.vertices[h.faces[:, i]] - h.vertices[h.faces[:, 0]]
                                                                 for i in (1, 2))), axis=1) / 2 / h.report.area)
    b = rng.dirichlet(np.ones(3), n)
    on = np.einsum("nj,njk->nk", b, h.vertices[h.faces[f]])
    return on + rng.uniform(lo, hi, n)[:, None] * h.face_normals()[f]


def test_barrier_distance_is_exact_in_its_layer():
    """Issue 21 sec. 2, the compiled contact barrier: its distance and gradient are the exact
    ones (the sphere's root find, libigl's for the parametric mesh head) to 1e-9 m at random
    points in the layer, and no gradient is longer than 1 + 1e-3 at 10^5 points in the band.
    The tricubic 128^3 grid (still the mesh default, `HeadBarrier`): gradients up to 1.21 long
    (37 % of the band's points over 1 + 1e-3 on the parametric head), values off by 0.70 mm."""
    delta = 2e-3
    sph = hd.load("ellipsoid", semi_axes=(0.06, 0.06, 0.06), resolution=24)
    head = hd.load(resolution=64)
    for h, n in ((sph, 20_000), (head, 100_000)):
        geo = barrier_mod.barrier_geometry(h, delta, "exact")
        depth = min(geo.reach, 0.01)  # the mesh band's depth (ellipsoid: exact everywhere)
        p = layer_points(h, n, -depth, delta, seed=3)
        d, g = geo.distance(p, delta)
        de, ge = h.signed_distance(p)
        layer = (de >= -depth) & (de <= delta)
        assert layer.mean() > 0.9
        assert np.abs(d[layer] - de[layer]).max() < 1e-9
        assert np.abs(np.linalg.norm(g[layer], axis=1) - 1.0).max() < 1e-3
        assert np.abs(g[layer] - ge[layer]).max() < 1e-9
        # the barrier cannot act farther out: skipped (inf) or computed >= delta
        out = layer_points(h, 2000, delta, 0.05, seed=4)
        assert np.all(geo.distance(out, delta)[0][h.signed_distance(out)[0] >= delta] >= delta)


def test_mesh_band_cells_skip_only_cells_the_barrier_cannot_reach(parametric):
    """The parametric head's band (`hairfield.head.band`): no point within reach of the surface
    is left to the grid, cells without candidates are far outside or far inside by the grid's
    sign, and the lists are cached beside the distance grid."""
    from hairfield.head import band as bd

    h = parametric
    delta = 5e-3
    geo = barrier_mod.barrier_geometry(h, delta, "exact")
    f = h.field
    lo = f.origin
    hi = f.origin + f.spacing * (np.array(f.shape) - 1)
    pts = np.random.default_rng(1).uniform(lo, hi, size=(200_000, 3))
    d = h.signed_distance(pts)[0]
    cell = np.clip(np.floor((pts - lo) / f.spacing).astype(int), 0, np.array(f.shape) - 2)
    code = geo.cells[cell[:, 0], cell[:, 1], cell[:, 2]]
    assert np.all(code[np.abs(d) <= geo.reach] >= 0)
    assert np.all(d[code == bd.FAR_OUTSIDE] > geo.reach) and np.all(d[code == bd.FAR_INSIDE] < -geo.reach)
    assert (geo.cells >= 0).mean() < 0.2
    assert any(p.name.startswith("band-") for p in f.cache_file.parent.iterdir())
    again = bd.mesh_band(h.vertices, h.faces, f.origin, f.spacing, f.values, geo.reach,
                         cache_folder=f.cache_file.parent)
    assert again.seconds == 0.0 and np.array_equal(again.candidates, geo.candidates)


def test_grid_barrier_cells_skip_only_cells_the_barrier_cannot_reach(sphere):
    """The grid's cell bound (`_barrier_cells`), which the barrier reads on open meshes."""
    radius, h = sphere
    delta = 5e-3
    f = h.field
    cells = barrier_mod._barrier_cells(hd.ghost_padded(f.values), delta)
    lo = f.origin
    hi = f.origin + f.spacing * (np.array(f.shape) - 1)
    pts = np.random.default_rng(1).uniform(lo - 0.01, hi + 0.01, size=(200_000, 3))
    d = h.signed_distance(pts)[0]
    cell = np.clip(np.floor((np.clip(pts, lo, hi) - lo) / f.spacing).astype(int), 0, np.array(f.shape) - 2)
    flagged = cells[cell[:, 0], cell[:, 1], cell[:, 2]] == 1
    assert np.all(flagged[d < delta])  # never skips a node the barrier acts on
    # but skips the box away from the head: left are its inside and a shell of a few cells (the
    # bound is loose by up to 5 cells along a diagonal; measured 0.42 of the cells here at 7 mm,
    # 0.13 for the parametric head at 128^3)
    assert cells.mean() < 0.5 and not np.any(flagged[d > delta + 8 * f.spacing.max()])


def test_open_mesh_barrier_reads_the_grid(tmp_path):
    """An open mesh has no pseudo-normal sign at its holes: the barrier keeps the tricubic grid."""
    from hairfield.head.model import check_mesh

    v, fc = hd.ellipsoid_mesh((0.07, 0.08, 0.09), subdivisions=2)
    keep = v[fc].mean(axis=1)[:, 2] > -0.08  # cut a hole at the bottom
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        v, fc, rep = check_mesh(v, fc[keep])
        fld = hd.build_field(v, fc, resolution=24, cache_dir=tmp_path)
    h = hd.HeadModel(v, fc, rep, fld, "open", {}, hd.MeshDistance(v, fc))
    geo = barrier_mod.barrier_geometry(h, 5e-3, "exact")
    assert not rep.closed and geo.kind == barrier_mod.GRID
    p = layer_points(h, 500, -0.004, 0.01, seed=2)
    d, g = geo.distance(p, 5e-3)
    act = np.isfinite(d)
    assert act.sum() > 200
    np.testing.assert_array_equal(d[act], h.field(p[act])[0])
    np.testing.assert_array_equal(g[act], h.field(p[act])[1])


def test_mesh_barrier_gradient_matches_finite_differences(parametric):
    """The barrier's force on the parametric head is minus the derivative of its energy
    (central differences; the exact distance is C^1 off the medial axis)."""
    h = parametric
    p = layer_points(h, 300, -3e-3, 6e-3, seed=5)
    bar = barrier_mod.HeadBarrier(h, 2e-4, thickness=5e-3, mesh_distance="exact")
    e, g = bar(p)
    assert np.abs(g).max() > 0
    eps = 1e-7
    for i in range(0, 300, 23):
        for ax in range(3):
            dp = np.zeros_like(p)
            dp[i, ax] = eps
            fd = (bar(p + dp)[0] - bar(p - dp)[0]) / (2 * eps)
            assert fd == pytest.approx(g[i, ax], rel=1e-5, abs=1e-9 * np.abs(g).max())


def test_barrier_keeps_fibers_rooted_on_the_head_within_a_millimetre(tmp_path):
    """A curly tress rooted on the top of an ellipsoid, roots tangent to it (up to 1.7 mm
    inside): the contact layer alone lets the curl near the clamped roots sink 6.7 mm into
    the head; the stiffer law inside keeps every node within 1 mm (measured 0.94 mm) at
    the same cost for a style resting in the layer (validation/bench_head.py)."""
    from hairfield.head.model import from_scene as head_from_scene
    from hairfield.pipeline.layouts import system_for_scene

    sc = load_scene({"hair": {"layout": "tress", "count": 30, "length": "20 cm", "segments": 40, "root": [0, 0, 0.1],
                              "direction": [1, 0, 0], "cross_section": ["4 mm", "2 mm"],
                              "curl": {"radius": "4 mm", "pitch": "2 cm"}},
                     "head": {"shape": "ellipsoid", "semi_axes": ["7 cm", "9 cm", "10 cm"], "sdf_resolution": 48}})
    h = head_from_scene(sc.head, cache_dir=tmp_path)
    system = system_for_scene(sc, from_scene(0.65, sc.material), head=h)[1]
    bar = head_stage.head_potentials(sc, system, h)[0]
    assert bar.inner_factor == barrier_mod.INNER_FACTOR
    free = np.ones(system.n_nodes, dtype=bool)
    free[system.node_offsets[:-1]] = False
    depth = {}
    for c in (0.0, barrier_mod.INNER_FACTOR):
        b = barrier_mod.HeadBarrier(h, bar.stiffness, thickness=bar.thickness, inner_factor=c)
        r = solve_equilibrium(system, potentials=[b], max_iterations=3000)
        assert r.success
        depth[c] = -h.signed_distance(r.nodes[free])[0].min()
    assert h.signed_distance(system.root_position)[0].min() < -1.5e-3  # roots start inside
    assert depth[0.0] > 5e-3 and depth[barrier_mod.INNER_FACTOR] < 1e-3


def test_bent_fiber_tip_converges_at_second_order_with_the_half_tip_charge():
    """Eq. (8) on the trapezoidal node charges (`head_stage.node_charges`: half at the tip):
    a 6 cm fiber laid tangent on a 6 cm sphere and bent off it by the repulsion; its tip
    height against a 640-segment reference, fitted with np.polyfit. Measured: order 2.43
    with the half tip charge, 1.54 with a full share at every node (issue 21)."""
    from hairfield.pipeline.layouts import Layout

    radius, length, lam, qs = 0.06, 0.06, 4.3e-10, 5e-10
    h = hd.load("ellipsoid", semi_axes=(radius,) * 3, resolution=24)
    mat = from_scene(0.65, Material())
    d3 = np.array([1.0, 0.0, 0.0])
    frame = np.column_stack([np.array([0.0, 1.0, 0.0]), np.cross(d3, [0.0, 1.0, 0.0]), d3])

    def tip_height(n, half):
        lay = Layout(np.array([[0.0, 0.0, radius]]), frame[None], np.zeros((n, 3)), np.array([length]),
                     np.array([n], dtype=np.int64))
        system = build_system(lay, mat, np.zeros(3))
        q = head_stage.node_charges(system, lam) if half else np.r_[0.0, np.full(n, lam * length / n)]
        rep = barrier_mod.ScalpRepulsion(h, q, qs, min_distance=1e-3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = solve_equilibrium(system, potentials=[rep], tolerance=1e-8, max_iterations=20000)
        assert r.success
        return float(r.nodes[-1, 2])

    ref = tip_height(640, True)
    assert ref - radius > 5e-3  # bent off the head by millimetres
    ns = np.array([10, 20, 40, 80])
    rates = {}
    for half in (True, False):
        err = [abs(tip_height(int(n), half) - ref) for n in ns]
        rates[half] = np.polyfit(np.log(1.0 / ns), np.log(err), 1)[0]
    assert rates[True] > 1.8, rates
    assert rates[True] > rates[False] + 0.4, rates
