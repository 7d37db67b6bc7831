"""``fibers_3d.png`` (issue 22 §2): a pyvista off-screen render of the fibers by |E| with the head;
without pyvista or an off-screen OpenGL the run draws only the matplotlib views, logs it, never fails."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from hairfield.io import render3d

SCENE = {
    "hair": {"layout": "tress", "count": 6, "length": "6 cm", "segments": 12},
    "charge": {"line_density": "-7.7e-4 statC/cm"},
    "output": {"render_3d": True, "vtp": False},
}


def _needs_offscreen() -> None:
    ok, why = render3d.offscreen_available()
    if not ok:
        pytest.skip(f"pyvista cannot make an off-screen plotter here: {why}")


def _tress(nf: int = 40, n: int = 30) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    s = np.linspace(0.0, 0.1, n)
    r = rng.normal(scale=0.004, size=(nf, 2))
    nodes = np.stack([r[:, :1] + 0 * s, r[:, 1:] + 0 * s, 0.1 - s + 0 * r[:, :1]], axis=2)
    return nodes, 1e4 * (1 + 10 * s)[None, :].repeat(nf, 0)


def test_the_3d_picture_shows_the_fibers_by_field_and_the_head(tmp_path):
    _needs_offscreen()
    import pyvista as pv
    from PIL import Image

    nodes, values = _tress()
    nodes[3, 25:] = np.nan  # a shorter fiber (NaN padding)
    head = pv.Sphere(radius=0.08, center=(0, 0, 0.02))
    faces = np.asarray(head.faces).reshape(-1, 4)[:, 1:]
    assert render3d.render_fibers_3d(tmp_path / "f.png", nodes, values=values, head=(np.asarray(head.points), faces),
                                     title="test")
    img = np.asarray(Image.open(tmp_path / "f.png").convert("RGB")).astype(int)
    assert img.shape[0] == 1000 and 700 <= img.shape[1] <= 1400
    skin = np.all(np.abs(img - [0xD9, 0xC3, 0xB0]) < 60, axis=2)
    purple = (img[..., 2] > img[..., 1] + 60) & (img[..., 0] > img[..., 1] + 30)  # plasma's low end
    assert skin.mean() > 0.05 and purple.sum() > 50


def test_a_run_with_render_3d_writes_it_and_check_lists_it(tmp_path):
    _needs_offscreen()
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    r = run(SCENE, tmp_path / "out")
    assert r.converged and "fibers_3d.png" in r.summary["files"]
    assert (tmp_path / "out" / "fibers_3d.png").stat().st_size > 10_000
    assert plan(SCENE).stage("write").reason == ", ".join(r.summary["files"])


def test_without_offscreen_gl_the_run_falls_back_and_logs_it(tmp_path, monkeypatch, caplog):
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    monkeypatch.setattr(render3d, "offscreen_available", lambda: (False, "no off-screen OpenGL (test)"))
    assert "fibers_3d.png" not in plan(SCENE).stage("write").reason
    with caplog.at_level(logging.INFO, logger="hairfield.io.render3d"):
        r = run(SCENE, tmp_path / "out")
    assert r.converged and "fibers.png" in r.summary["files"] and "fibers_3d.png" not in r.summary["files"]
    assert not (tmp_path / "out" / "fibers_3d.png").exists()
    rec = [x for x in caplog.records if x.name == "hairfield.io.render3d"]
    assert rec and rec[0].levelno == logging.INFO and "no off-screen OpenGL (test)" in rec[0].getMessage()


def test_a_failing_render_leaves_no_file_and_raises_nothing(tmp_path, monkeypatch, caplog):
    def broken(*a, **k):
        (tmp_path / "f.png").write_bytes(b"half")
        raise RuntimeError("GL context lost")

    monkeypatch.setattr(render3d, "offscreen_available", lambda: (True, "test"))
    monkeypatch.setattr(render3d, "_draw", broken)
    nodes, values = _tress()
    with caplog.at_level(logging.INFO, logger="hairfield.io.render3d"):
        assert not render3d.render_fibers_3d(tmp_path / "f.png", nodes, values=values)
    assert not (tmp_path / "f.png").exists()
    assert "GL context lost" in caplog.text
