import json
from pathlib import Path

import numpy as np
import pytest

from hairfield.io.output import staged_directory, write_fibers_npz, write_summary
from hairfield.io.vtk import read_vtp, write_vtp


def test_vtp_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    fibers = [rng.normal(size=(n, 3)) for n in (5, 9, 2)]
    data = {"fiber": [np.full(len(f), float(i)) for i, f in enumerate(fibers)],
            "force": [rng.normal(size=(len(f), 3)) for f in fibers]}
    p = tmp_path / "f.vtp"
    write_vtp(p, fibers, data)
    back, bdata = read_vtp(p)
    assert len(back) == 3
    for a, b in zip(fibers, back, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(bdata["force"], np.concatenate(data["force"]))
    np.testing.assert_array_equal(bdata["fiber"], np.concatenate(data["fiber"]))


def test_npz_and_summary_round_trip(tmp_path):
    nodes = np.random.default_rng(1).normal(size=(4, 11, 3))
    write_fibers_npz(tmp_path / "fibers.npz", nodes)
    np.testing.assert_array_equal(np.load(tmp_path / "fibers.npz")["nodes"], nodes)
    write_summary(tmp_path / "summary.json",
                  {"converged": True, "x": np.float64(2.5), "bad": float("nan"), "a": np.arange(3)})
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s == {"converged": True, "x": 2.5, "bad": None, "a": [0, 1, 2]}
    with pytest.raises(ValueError, match="nodes"):
        write_fibers_npz(tmp_path / "x.npz", np.zeros((3, 3)))


def test_staged_directory_leaves_nothing_half_written(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with staged_directory(out) as tmp:
            (tmp / "summary.json").write_text("{}")
            raise RuntimeError("stage failed")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
    with staged_directory(out) as tmp:
        (tmp / "a.txt").write_text("a")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.txt").write_text("b")
    assert (out / "a.txt").read_text() == "a" and (out / "sub" / "b.txt").read_text() == "b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_points_vtp_round_trip(tmp_path):
    from hairfield.io.vtk import read_points_vtp, write_points_vtp

    rng = np.random.default_rng(2)
    pts = rng.normal(size=(17, 3))
    data = {"charge": rng.normal(size=17), "field": rng.normal(size=(17, 3))}
    write_points_vtp(tmp_path / "t.vtp", pts, data)
    p, d = read_points_vtp(tmp_path / "t.vtp")
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(d["charge"], data["charge"])
    np.testing.assert_array_equal(d["field"], data["field"])


# --- one output folder holds exactly one run (issue 23) ---------------------------------


def test_a_second_run_replaces_the_folder_as_a_whole(tmp_path):
    out = tmp_path / "out"
    with staged_directory(out) as tmp:
        (tmp / "summary.json").write_text('{"run": 1}')
        (tmp / "tracers.vtp").write_text("first run only")
        (tmp / "fem").mkdir()
        (tmp / "fem" / "potential.h5").write_text("first run only")
    with staged_directory(out) as tmp:
        (tmp / "summary.json").write_text('{"run": 2}')
        (tmp / "fibers.npz").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == ["fibers.npz", "summary.json"]
    assert json.loads((out / "summary.json").read_text()) == {"run": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_failed_swap_keeps_the_previous_run_whole(tmp_path, monkeypatch):
    import hairfield.io.atomic as atomic

    out = tmp_path / "out"
    with staged_directory(out) as tmp:
        (tmp / "summary.json").write_text("old")
        (tmp / "fibers.npz").write_text("old")
    real = atomic.os.replace

    def failing(src, dst):
        if ".partial-" in str(src):
            raise PermissionError(13, "Permission denied", str(dst))
        return real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", failing)
    with pytest.raises(PermissionError):
        with staged_directory(out) as tmp:
            (tmp / "summary.json").write_text("new")
            (tmp / "tracers.vtp").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["fibers.npz", "summary.json"]
    assert (out / "summary.json").read_text() == "old" and (out / "fibers.npz").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_interrupted_run_leaves_the_previous_folder(tmp_path):
    out = tmp_path / "out"
    with staged_directory(out) as tmp:
        (tmp / "summary.json").write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with staged_directory(out) as tmp:
            (tmp / "summary.json").write_text("new")
            raise KeyboardInterrupt
    assert (out / "summary.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def _dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_leftovers_of_killed_runs_are_cleaned_up_at_the_next_run(tmp_path):
    import os

    dead = _dead_pid()
    out = tmp_path / "out"
    stale = tmp_path / f".out.partial-{dead}-abc123"
    stale.mkdir()
    (stale / "fibers.npz").write_text("half")
    alive = tmp_path / f".out.partial-{os.getppid()}-def456"  # a live process: never touched
    alive.mkdir()
    other = tmp_path / f".other.partial-{dead}-xyz789"  # another output folder's: not ours to clean
    other.mkdir()
    with staged_directory(out) as tmp:
        (tmp / "summary.json").write_text("{}")
    assert not stale.exists()
    assert alive.is_dir() and other.is_dir()


def test_a_swap_killed_halfway_is_undone_at_the_next_run(tmp_path):
    from hairfield.io.atomic import remove_stale

    dead = _dead_pid()
    old = tmp_path / f".out.old-{dead}-abc123"  # killed between its two renames: no out/
    old.mkdir()
    (old / "summary.json").write_text("previous")
    assert remove_stale(tmp_path, "out") == [old]
    assert (tmp_path / "out" / "summary.json").read_text() == "previous"


@pytest.mark.parametrize("case", ["file", "file_parent", "foreign_folder", "read_only_fs"])
def test_unusable_output_locations_are_refused_before_any_work(tmp_path, case):
    from hairfield.errors import SceneError
    from hairfield.io.atomic import check_output_folder

    (tmp_path / "a_file").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    out, fragment = {
        "file": (tmp_path / "a_file", "not a folder"),
        "file_parent": (tmp_path / "a_file" / "sub" / "out", "is a file"),
        "foreign_folder": (tmp_path / "mine", "not a hairfield output folder"),
        "read_only_fs": (Path("/proc/hairfield-test/out"), "cannot write"),
    }[case]
    with pytest.raises(SceneError, match=fragment) as e:
        check_output_folder(out)
    assert e.value.key == "output.directory"
    with pytest.raises(SceneError):
        with staged_directory(out):
            raise AssertionError("the body must not run")
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"


def test_usable_output_locations_pass(tmp_path):
    from hairfield.io.atomic import check_output_folder

    assert check_output_folder(tmp_path / "new" / "deep" / "out") == tmp_path / "new" / "deep" / "out"
    (tmp_path / "empty").mkdir()
    check_output_folder(tmp_path / "empty")
    (tmp_path / "prev").mkdir()
    (tmp_path / "prev" / "summary.json").write_text("{}")
    check_output_folder(tmp_path / "prev")
    assert not (tmp_path / "new").exists()  # checking makes nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "prev"]


def test_atomic_write_leaves_the_old_file_when_the_writer_fails(tmp_path):
    from hairfield.io.atomic import atomic_write

    p = tmp_path / "entry.npz"
    p.write_bytes(b"old")

    def half(tmp):
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path
        tmp.write_bytes(b"ha")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(p, half)
    assert p.read_bytes() == b"old"
    assert [x.name for x in tmp_path.iterdir()] == ["entry.npz"]
    atomic_write(p, lambda tmp: tmp.write_bytes(b"new"))
    assert p.read_bytes() == b"new" and [x.name for x in tmp_path.iterdir()] == ["entry.npz"]


# --- the one VTK writer: binary, integers kept, no joined copy (issue 22) ---------------


def test_vtp_is_binary_and_keeps_integer_arrays(tmp_path):
    from hairfield.io.vtk import read_polydata

    rng = np.random.default_rng(3)
    fibers = [rng.normal(size=(n, 3)) for n in (4, 7)]
    p = write_vtp(tmp_path / "f.vtp", fibers, {"fiber": np.repeat(np.arange(2, dtype=np.int32), [4, 7]),
                                                "arc_length": [np.arange(4.0), np.arange(7.0)]},
                  cell_data={"fiber": np.arange(2, dtype=np.int32)})
    raw = p.read_bytes()
    assert b'format="ascii"' not in raw and b'<AppendedData encoding="raw">_' in raw
    assert b'Name="fiber" type="Int32"' in raw
    d = read_polydata(p)
    assert d["point_data"]["fiber"].dtype == np.int32
    np.testing.assert_array_equal(d["point_data"]["fiber"], [0] * 4 + [1] * 7)
    np.testing.assert_array_equal(d["cell_data"]["fiber"], [0, 1])
    conn, offsets = d["lines"]
    np.testing.assert_array_equal(offsets, [4, 11])
    np.testing.assert_array_equal(d["points"], np.concatenate(fibers))


def test_vtp_reader_reads_the_old_ascii_files(tmp_path):
    p = tmp_path / "old.vtp"
    p.write_text('<?xml version="1.0"?><VTKFile type="PolyData" version="1.0" byte_order="LittleEndian"><PolyData>'
                 '<Piece NumberOfPoints="2" NumberOfLines="1"><PointData><DataArray type="Float64" Name="fiber" '
                 'format="ascii">0 0</DataArray></PointData><Points><DataArray type="Float64" NumberOfComponents="3"'
                 ' format="ascii">0 0 0 1 2 3</DataArray></Points><Lines><DataArray type="Int64" Name="connectivity"'
                 ' format="ascii">0 1</DataArray><DataArray type="Int64" Name="offsets" format="ascii">2</DataArray>'
                 '</Lines></Piece></PolyData></VTKFile>')
    fibers, data = read_vtp(p)
    np.testing.assert_array_equal(fibers[0], [[0, 0, 0], [1, 2, 3]])
    np.testing.assert_array_equal(data["fiber"], [0, 0])


def test_writing_many_fibers_makes_no_joined_copy_of_the_nodes(tmp_path):
    import tracemalloc

    nodes = np.random.default_rng(4).normal(size=(2000, 201, 3))
    fibers = [nodes[f] for f in range(len(nodes))]  # views, as the run hands them over
    fiber = np.repeat(np.arange(2000, dtype=np.int32), 201)
    tracemalloc.start()
    write_vtp(tmp_path / "big.vtp", fibers, {"fiber": fiber})
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # measured 0.11 of the points (connectivity in 0.5 MB blocks, per-fiber views); a joined
    # copy of the points alone would be 1.0, an int64 connectivity array 0.33
    assert peak < 0.25 * nodes.nbytes, (peak, nodes.nbytes)
    back, _ = read_vtp(tmp_path / "big.vtp")
    np.testing.assert_array_equal(back[1234], nodes[1234])


def test_npz_has_node_counts_and_documents_its_nan_padding(tmp_path):
    nodes = np.full((2, 5, 3), np.nan)
    nodes[0] = 1.0
    nodes[1, :3] = 2.0
    write_fibers_npz(tmp_path / "f.npz", nodes)
    with np.load(tmp_path / "f.npz") as z:
        assert z["node_counts"].tolist() == [5, 3] and z["node_counts"].dtype == np.int64
    with pytest.raises(ValueError, match="node_counts"):
        write_fibers_npz(tmp_path / "g.npz", nodes, node_counts=np.array([6, 3]))


def test_surface_and_image_round_trip(tmp_path):
    from hairfield.io.vtk import read_polydata, read_vti, write_surface_vtp, write_vti

    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    d = read_polydata(write_surface_vtp(tmp_path / "s.vtp", v, f))
    np.testing.assert_array_equal(d["points"], v)
    np.testing.assert_array_equal(d["polys"][0].reshape(-1, 3), f)
    a = np.random.default_rng(5).normal(size=(3, 4, 5, 3))
    r = read_vti(write_vti(tmp_path / "g.vti", origin=(1, 2, 3), spacing=(0.1, 0.2, 0.3), shape=(3, 4, 5),
                           point_data={"e": a, "m": np.linalg.norm(a, axis=-1)}))
    np.testing.assert_array_equal(r["point_data"]["e"], a)
    np.testing.assert_array_equal(r["spacing"], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="expected"):
        write_vti(tmp_path / "h.vti", origin=(0, 0, 0), spacing=(1, 1, 1), shape=(3, 4, 4), point_data={"e": a})
