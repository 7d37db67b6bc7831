"""Caches heal (issue 23): every kind of cache entry corrupted, then discarded and recomputed."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hairfield.head.model as hd
from hairfield.io.cache import read_arrays, read_json, write_arrays, write_json


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


# --- the entries themselves --------------------------------------------------------------


@pytest.mark.parametrize("damage", ["truncate", "empty", "garbage", "flip_a_value", "old_version"])
def test_a_bad_array_entry_is_discarded_with_a_warning(tmp_path, caplog, damage):
    p = tmp_path / "e.npz"
    a = np.random.default_rng(0).normal(size=(30, 30))
    assert write_arrays(p, {"values": a}, version="v1")
    got = read_arrays(p, version="v1")
    assert got is not None and np.array_equal(got["values"], a)
    if damage == "truncate":
        _truncate(p)
    elif damage == "empty":
        p.write_bytes(b"")
    elif damage == "garbage":
        p.write_bytes(b"PK\x03\x04" + bytes(200))
    elif damage == "flip_a_value":  # a valid .npz with the old checksum: the content changed
        with np.load(p) as z:
            d = {k: z[k] for k in z.files}
        d["values"] = d["values"].copy()
        d["values"][3, 4] += 1.0
        np.savez(p, **d)
    else:
        assert write_arrays(p, {"values": a}, version="v0")
    with caplog.at_level(logging.WARNING):
        assert read_arrays(p, version="v1") is None
    assert not p.exists()
    assert "discarding cache entry" in caplog.text


@pytest.mark.parametrize("damage", ["truncate", "not_an_object", "edited", "binary"])
def test_a_bad_json_entry_is_discarded(tmp_path, caplog, damage):
    p = tmp_path / "m.json"
    assert write_json(p, {"cells": 10, "key": "abc"}, version="v1")
    assert read_json(p, version="v1") == {"cells": 10, "key": "abc"}
    if damage == "truncate":
        _truncate(p)
    elif damage == "not_an_object":
        p.write_text("[1, 2]")
    elif damage == "edited":
        d = json.loads(p.read_text())
        d["cells"] = 11
        p.write_text(json.dumps(d))
    else:
        p.write_bytes(b"\xff\xfe\x00garbage")
    with caplog.at_level(logging.WARNING):
        assert read_json(p, version="v1") is None
    assert not p.exists() and "discarding cache entry" in caplog.text


def test_entries_are_written_atomically_and_killed_writers_cleaned_up(tmp_path):
    dead = _dead_pid()
    legacy = tmp_path / f"abc.{dead}.tmp.npz"  # the previous code's temporary name
    current = tmp_path / f".abc.npz.tmp-{dead}-x1y2z3.npz"
    legacy.write_bytes(b"half")
    current.write_bytes(b"half")
    assert write_arrays(tmp_path / "abc.npz", {"values": np.zeros(3)}, version="v1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["abc.npz"]


# --- the distance field cache (head/model.py) -------------------------------------------


@pytest.mark.parametrize("damage", ["truncate", "empty", "wrong_shape"])
def test_a_corrupt_distance_field_cache_is_recomputed(tmp_path, caplog, damage):
    v, f = hd.ellipsoid_mesh((0.08, 0.08, 0.08), subdivisions=2)
    a = hd.build_field(v, f, resolution=12, cache_dir=tmp_path)
    assert a.cache_file is not None and a.seconds > 0
    if damage == "truncate":
        _truncate(a.cache_file)
    elif damage == "empty":
        a.cache_file.write_bytes(b"")
    else:  # a valid entry of the right version, but not this grid
        write_arrays(a.cache_file, {"values": np.zeros((3, 3, 3))}, version=f"sdf-v{hd.CACHE_VERSION}")
    with caplog.at_level(logging.WARNING):
        b = hd.build_field(v, f, resolution=12, cache_dir=tmp_path)  # before: BadZipFile / EOFError
    assert b.seconds > 0  # recomputed
    assert "discarding cache entry" in caplog.text
    np.testing.assert_array_equal(b.values, a.values)
    c = hd.build_field(v, f, resolution=12, cache_dir=tmp_path)  # the healed entry is used again
    assert c.seconds == 0.0
    np.testing.assert_array_equal(c.values, a.values)


def test_an_ellipsoid_grid_is_cached_like_a_mesh_grid(tmp_path, caplog):
    """Issue 21: the exact ellipsoid grid was tabulated on every run (~6 s at 128^3 under load)."""
    kw = {"semi_axes": (0.07, 0.09, 0.1), "center": (0.0, 0.01, 0.0), "resolution": 24, "cache_dir": tmp_path}
    a = hd.load("ellipsoid", **kw).field
    assert a.seconds > 0 and a.cache_file is not None and a.cache_file.parent == tmp_path / "sdf"
    b = hd.load("ellipsoid", **kw).field  # the second build is a cache hit, with the same values
    assert b.seconds == 0.0 and b.cache_file == a.cache_file
    np.testing.assert_array_equal(b.values, a.values)
    np.testing.assert_array_equal(b.origin, a.origin)
    np.testing.assert_array_equal(b.spacing, a.spacing)
    # another ellipsoid, centre or grid is another entry
    for other in ({"semi_axes": (0.07, 0.09, 0.11)}, {"center": (0.0, 0.0, 0.0)}, {"resolution": 25}):
        c = hd.load("ellipsoid", **{**kw, **other}).field
        assert c.seconds > 0 and c.cache_file != a.cache_file
    assert hd.load("ellipsoid", **kw, use_cache=False).field.cache_file is None
    _truncate(a.cache_file)  # a damaged entry heals as the mesh grids' do
    with caplog.at_level(logging.WARNING):
        d = hd.load("ellipsoid", **kw).field
    assert d.seconds > 0 and "discarding cache entry" in caplog.text
    np.testing.assert_array_equal(d.values, a.values)
    assert hd.load("ellipsoid", **kw).field.seconds == 0.0


# --- the FEM mesh cache (fem/mesh.py) ---------------------------------------------------


@pytest.mark.parametrize("damage", ["truncate_msh", "truncate_json", "no_json", "no_msh", "foreign_msh"])
def test_a_corrupt_mesh_cache_entry_is_remeshed(tmp_path, caplog, damage):
    pytest.importorskip("gmsh")
    from hairfield.fem.mesh import MeshSpec, build_mesh

    def spec(r: float = 0.2) -> MeshSpec:
        return MeshSpec(center=(0.0, 0.0, 0.0), outer_radius=r, charge_points=np.zeros((1, 3)),
                        mesh_size=0.03, probe_points=np.zeros((0, 3)), probe_mesh_size=0.03,
                        grading=0.5, outer_size=r / 3)

    first = build_mesh(spec(), cache_dir=tmp_path)
    assert not first.cached and first.path.is_file()
    meta = first.path.with_suffix(".json")
    assert build_mesh(spec(), cache_dir=tmp_path).cached
    if damage == "truncate_msh":
        _truncate(first.path, 0.7)
    elif damage == "truncate_json":
        _truncate(meta)
    elif damage == "no_json":
        meta.unlink()
    elif damage == "no_msh":
        first.path.unlink()
    else:  # another mesh under this name: a complete .msh whose checksum differs
        other = build_mesh(spec(0.25), cache_dir=tmp_path)
        first.path.write_bytes(other.path.read_bytes())
    with caplog.at_level(logging.WARNING):
        again = build_mesh(spec(), cache_dir=tmp_path)
    assert not again.cached and again.cells == first.cells
    if damage != "no_msh":
        assert "discarding cache entry" in caplog.text
    assert build_mesh(spec(), cache_dir=tmp_path).cached
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]
