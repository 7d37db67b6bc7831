"""Strand files: readers on the real samples, round trips of every writer, resampling and
the rest curvature taken from the file's shape (reconstructed by the rod)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from hairfield.io import groom as hairio
from hairfield.pipeline import layouts as layouts_mod
from hairfield.pipeline.layouts import build_system
from hairfield.rod.material import from_scene
from hairfield.scene import Material, load_scene

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
HAIR = DATA / "Bangs_100.hair"
USC = DATA / "Bangs_100.data"
needs_data = pytest.mark.skipif(
    not (HAIR.is_file() and USC.is_file()),
    reason=f"real groom samples not found in {DATA.resolve()} (../shared/data)",
)


def rest_nodes(layout):
    mat = from_scene(0.65, Material())
    system = build_system(layout, mat, np.zeros(3))
    nodes, _ = system.positions(system.rest_theta)
    return system, nodes


def helix(n=200, radius=0.01, pitch=0.03, turns=3.0):
    t = np.linspace(0.0, 2 * math.pi * turns, n)
    return np.column_stack([radius * np.cos(t), radius * np.sin(t), -pitch * t / (2 * math.pi)])


def some_strands(rng):
    return hairio.Strands.from_list(
        [
            np.cumsum(rng.normal(size=(int(m), 3)), axis=0) * 1e-3
            for m in rng.integers(2, 30, size=17)
        ]
    )


# ----------------------------------------------------------------------------- real files
@needs_data
def test_real_samples_hair_and_data_agree():
    a = hairio.read(HAIR, units="mm")
    b = hairio.read(USC, units="mm")
    assert a.n_strands == b.n_strands == 100
    assert len(a.points) == len(b.points) == 1165
    assert np.array_equal(a.points, b.points) and np.array_equal(a.offsets, b.offsets)
    # millimetres: a bangs groom spans some centimetres, strands up to ~25 cm
    assert 0.05 < np.ptp(a.points, axis=0).max() < 0.5
    assert 0.005 < a.lengths().max() < 0.3
    raw = hairio.read_hair(HAIR)
    assert np.allclose(raw.points * 1e-3, a.points)


@needs_data
def test_real_groom_becomes_a_rest_shape(tmp_path):
    strands = hairio.read(HAIR, units="mm")
    lay = layouts_mod.to_layout(strands, 3e-3)
    assert lay.n_fibers == 100 and lay.segments.sum() == lay.rest_u.shape[0]
    assert np.allclose(lay.root_position, [s[0] for s in strands.to_list()])
    system, nodes = rest_nodes(lay)
    res, _, _ = hairio.resample_strands(strands.cleaned(), 3e-3)
    # the rod's rest shape passes through the resampled strands (equal chords) ...
    assert np.abs(nodes - res.points).max() < 1e-9
    # ... which end where the strands end
    ends = np.array([s[-1] for s in strands.to_list()])
    assert np.abs(res.points[res.offsets[1:] - 1] - ends).max() < 1e-6
    # and as a scene: layout = "file"
    sc = load_scene(
        {"hair": {"layout": "file", "path": str(HAIR), "units": "mm", "node_spacing": "5 mm"}}
    )
    from hairfield.pipeline.planning import plan

    p = plan(sc)
    assert p.sizes["fibers"] == 100
    assert "100 fiber(s)" in p.stage("layout").reason


# ----------------------------------------------------------------------------- writers
@pytest.mark.parametrize("suffix", [".hair", ".data", ".ply"])
def test_writers_round_trip(tmp_path, suffix):
    s = some_strands(np.random.default_rng(0))
    path = hairio.write(tmp_path / f"groom{suffix}", s, units="mm")
    back = hairio.read(path, units="mm")
    assert back.n_strands == s.n_strands
    assert np.array_equal(back.counts, s.counts)
    assert np.allclose(back.points, s.points, rtol=1e-6, atol=1e-9)  # float32 in the file


def test_usd_round_trip(tmp_path):
    pytest.importorskip(
        "pxr", reason="USD output is optional: pip install 'hairfield[usd]' (usd-core)"
    )
    s = some_strands(np.random.default_rng(1))
    hairio.write(tmp_path / "groom.usda", s)
    back = hairio.read_usd(tmp_path / "groom.usda")
    assert np.array_equal(back.counts, s.counts) and np.allclose(back.points, s.points, atol=1e-9)


def test_ascii_ply_with_a_strand_index(tmp_path):
    pts = [(0, 0, 0, 1), (0, 0, 1, 1), (5, 0, 0, 0), (5, 0, 1, 0), (5, 0, 2, 0)]
    text = (
        "ply\nformat ascii 1.0\nelement vertex 5\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property int strand\nend_header\n"
        + "\n".join(" ".join(str(v) for v in p) for p in pts)
        + "\n"
    )
    (tmp_path / "s.ply").write_text(text)
    s = hairio.read(tmp_path / "s.ply", units="cm")
    assert s.n_strands == 2 and list(s.counts) == [3, 2]
    assert np.allclose(s.strand(0)[:, 2], [0.0, 0.01, 0.02]) and np.allclose(s.strand(1)[:, 0], 0.0)


def test_bad_files_are_reported(tmp_path):
    (tmp_path / "x.hair").write_bytes(b"NOPE" + bytes(200))
    with pytest.raises(hairio.HairFileError, match="HAIR"):
        hairio.read(tmp_path / "x.hair")
    s = some_strands(np.random.default_rng(2))
    hairio.write_hair(tmp_path / "t.hair", s)
    (tmp_path / "t2.hair").write_bytes((tmp_path / "t.hair").read_bytes()[:-7])
    with pytest.raises(hairio.HairFileError, match="truncated"):
        hairio.read(tmp_path / "t2.hair")
    (tmp_path / "t.data").write_bytes(struct.pack("<ii", 3, 5) + bytes(12))
    with pytest.raises(hairio.HairFileError, match="point count|truncated"):
        hairio.read(tmp_path / "t.data")
    with pytest.raises(hairio.HairFileError, match="unknown strand format"):
        hairio.read(tmp_path / "t.obj")
    with pytest.raises(ValueError, match="units"):
        hairio.read(tmp_path / "t.hair", units="ft")


# ----------------------------------------------------------------------------- rest shape
def test_resample_is_equal_arc_length():
    p = helix()
    q = hairio.resample(p, 50)
    assert np.allclose(q[0], p[0]) and np.allclose(q[-1], p[-1])
    chords = np.linalg.norm(np.diff(q, axis=0), axis=1)
    assert chords.std() / chords.mean() < 1e-3


def test_rest_curvature_of_an_arc_and_a_helix():
    # circular arc of radius R: |u| = 1/R, no twist in the parallel-transport frame
    R = 0.05
    t = np.linspace(0, 1.5, 61)
    arc = np.column_stack([R * np.sin(t), np.zeros_like(t), R * (1 - np.cos(t))])
    _, u, h = layouts_mod.polyline_rest_shape(arc)
    dphi = t[1] - t[0]  # turning angle between chords; the chord is h = 2 R sin(dphi / 2)
    assert h == pytest.approx(2 * R * np.sin(dphi / 2))
    kappa = dphi / h
    assert kappa == pytest.approx(1 / R, rel=1e-3)
    assert np.allclose(np.linalg.norm(u[1:], axis=1), kappa, rtol=1e-3)
    assert np.allclose(u[0], 0.0) and np.allclose(u[:, 2], 0.0, atol=1e-9)
    # helix: curvature magnitude r / (r^2 + c^2) (bending only in this frame)
    r, pitch = 0.01, 0.03
    c = pitch / (2 * math.pi)
    hx = hairio.resample(helix(2000, r, pitch), 150)
    _, u, _ = layouts_mod.polyline_rest_shape(hx)
    assert np.allclose(np.linalg.norm(u[1:], axis=1), r / (r**2 + c**2), rtol=5e-3)


def test_file_shape_is_reproduced_by_the_rod():
    rng = np.random.default_rng(5)
    strands = hairio.Strands.from_list(
        [
            helix(400, 0.008, 0.025, 2.0) + rng.normal(size=3) * 0.01,
            hairio.resample(np.cumsum(rng.normal(size=(40, 3)), axis=0) * 2e-3, 39),
        ]
    )
    lay = layouts_mod.to_layout(strands, 2e-3)
    assert lay.segments[0] != lay.segments[1]  # variable lengths in one system
    system, nodes = rest_nodes(lay)
    res, _, _ = hairio.resample_strands(strands, 2e-3)
    off = system.node_offsets
    for f in range(2):
        err = np.abs(nodes[off[f] : off[f + 1]] - res.strand(f)).max()
        assert err < 1e-9
    # the first point is the clamped root, the first segment the root tangent
    assert np.allclose(lay.root_position[0], strands.strand(0)[0])
    t0 = res.strand(0)[1] - res.strand(0)[0]
    assert np.allclose(lay.root_frame[0][:, 2], t0 / np.linalg.norm(t0))


def test_degenerate_strands_are_dropped():
    s = hairio.Strands.from_list(
        [np.zeros((1, 3)), np.zeros((3, 3)), np.array([[0, 0, 0], [0, 0, 1e-3]])]
    )
    c = s.cleaned()
    assert c.n_strands == 1
