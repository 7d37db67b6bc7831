import json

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
