"""`hairfield convert`: every strand format to every other, and back, through the CLI."""

import itertools

import numpy as np
import pytest

from hairfield.cli import main
from hairfield.io.groom import Strands, read, write

FORMATS = [".hair", ".data", ".ply", ".usda"]


def _strands() -> Strands:
    rng = np.random.default_rng(0)
    counts = np.array([5, 9, 2, 7])
    pts = np.cumsum(rng.normal(scale=0.004, size=(counts.sum(), 3)), axis=0) + [0.0, 0.0, 0.1]
    return Strands(pts, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))


@pytest.mark.parametrize(("a", "b"), list(itertools.permutations(FORMATS, 2)))
def test_convert_round_trips_every_pair(tmp_path, a, b, capsys):
    pytest.importorskip("pxr", reason="make venv installs usd-core (the usd extra)")
    s = _strands()
    src = write(tmp_path / f"in{a}", s)
    assert main(["convert", str(src), str(tmp_path / f"mid{b}")]) == 0
    assert "4 strands, 23 points" in capsys.readouterr().out
    assert main(["convert", str(tmp_path / f"mid{b}"), str(tmp_path / f"back{a}")]) == 0
    back = read(tmp_path / f"back{a}")
    np.testing.assert_array_equal(back.offsets, s.offsets)
    # .hair and USD store float32 coordinates: 0.1 m in float32 is good to ~4e-9 m
    np.testing.assert_allclose(back.points, s.points, atol=2e-8)
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left


def test_convert_scales_units_and_usd_keeps_its_own(tmp_path):
    pytest.importorskip("pxr", reason="make venv installs usd-core (the usd extra)")
    s = _strands()
    src = write(tmp_path / "in.ply", s)
    assert main(["convert", str(src), str(tmp_path / "mm.data"), "--units-out", "mm"]) == 0
    # .data stores float32 too: about 1e-7 relative
    np.testing.assert_allclose(read(tmp_path / "mm.data", units="mm").points, s.points, atol=2e-8)
    np.testing.assert_allclose(read(tmp_path / "mm.data").points, 1e3 * s.points, rtol=1e-6, atol=1e-6)
    # a USD stage in centimetres: metersPerUnit 0.01, read back in metres
    assert main(["convert", str(tmp_path / "mm.data"), str(tmp_path / "cm.usda"), "--units-in", "mm",
                 "--units-out", "cm"]) == 0
    assert "metersPerUnit = 0.01" in (tmp_path / "cm.usda").read_text()
    np.testing.assert_allclose(read(tmp_path / "cm.usda").points, s.points, atol=2e-8)
    with pytest.raises(ValueError, match="metersPerUnit"):
        read(tmp_path / "cm.usda", units="mm")


def test_convert_refuses_bad_input_before_writing(tmp_path, capsys):
    s = _strands()
    src = write(tmp_path / "in.ply", s)
    assert main(["convert", str(src), str(tmp_path / "out.obj")]) == 2  # unknown output format
    assert "unknown strand format '.obj'" in capsys.readouterr().err
    assert main(["convert", str(src), str(tmp_path / "no" / "out.ply")]) == 2  # no such folder
    (tmp_path / "broken.hair").write_bytes(b"HAIR" + b"\xff" * 20)
    assert main(["convert", str(tmp_path / "broken.hair"), str(tmp_path / "out.ply")]) == 2
    assert "broken.hair" in capsys.readouterr().err
    assert not (tmp_path / "out.ply").exists() and not (tmp_path / "out.obj").exists()


def test_a_usd_groom_is_a_file_layout(tmp_path):
    pytest.importorskip("pxr", reason="make venv installs usd-core (the usd extra)")
    import hairfield

    write(tmp_path / "groom.usda", _strands())
    scene = {"hair": {"layout": "file", "path": str(tmp_path / "groom.usda"), "segments": 6},
             "output": {"png": False}}
    assert main(["check", "-q", str(_toml(tmp_path, scene))]) == 0
    r = hairfield.run(scene)
    assert r.converged and r.nodes.shape == (4, 7, 3)


def _toml(tmp_path, scene):
    lines = ["[hair]"] + [f'{k} = {v!r}' if isinstance(v, str) else f"{k} = {v}" for k, v in scene["hair"].items()]
    lines += ["[output]", "png = false"]
    p = tmp_path / "scene.toml"
    p.write_text("\n".join(lines).replace("'", '"') + "\n")
    return p
