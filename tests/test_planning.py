"""The plan refuses hostile heads and bare coincident charges before any work (issue 23 §3, §4)."""

import json
import time

import numpy as np
import pytest

from hairfield.cli import main
from hairfield.errors import SceneError
from hairfield.head.model import ellipsoid_mesh
from hairfield.pipeline.planning import plan

meshio = pytest.importorskip("meshio")


def _tress(**head):
    sc = {
        "hair": {"layout": "tress", "count": 4, "length": "10 cm", "segments": 10, "root": ["0 cm", "0 cm", "12 cm"],
                 "direction": [0, 0, -1]},
        "output": {"png": False, "vtp": False},
    }
    if head:
        sc["head"] = {"sdf_resolution": 16, **head}
    return sc


def _write(path, v, f):
    meshio.write(path, meshio.Mesh(np.asarray(v, dtype=np.float64), [("triangle", np.asarray(f, dtype=np.int32))]))
    return path


@pytest.fixture(scope="module")
def warm():
    """The imports a first plan pays (numba, meshio, scipy) out of the timed calls: ``check`` is a fresh process."""
    plan(_tress(shape="ellipsoid"))
    plan(_charged(2, ["5 mm", "2.5 mm"], 0))


@pytest.fixture
def bad_meshes(tmp_path, warm):
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(b"\x00\x01garbage" * 10)
    line = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3.0]]) * 0.01
    collinear = _write(tmp_path / "collinear.obj", line, [[0, 1, 2], [1, 2, 3]])
    flat = _write(tmp_path / "flat.obj", [[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0], [0.2, 0.2, 0]], [[0, 1, 2], [1, 3, 2]])
    return {"empty": (empty, "empty"), "unreadable": (garbage, "empty|cannot read"),
            "degenerate": (collinear, "degenerate"), "flat": (flat, "no volume")}


@pytest.mark.parametrize("case", ["empty", "unreadable", "degenerate", "flat"])
def test_a_broken_head_mesh_is_refused_by_the_plan_naming_the_key(bad_meshes, case):
    path, why = bad_meshes[case]
    t = time.perf_counter()
    with pytest.raises(SceneError, match=f"head.mesh.*({why})"):
        plan(_tress(mesh=str(path)))
    assert time.perf_counter() - t < 2.0


def test_check_exits_2_on_a_broken_head_mesh(bad_meshes, tmp_path, capsys):
    s = tmp_path / "s.toml"
    s.write_text(f'[hair]\nlayout = "tress"\ncount = 4\n[head]\nmesh = "{bad_meshes["degenerate"][0]}"\n')
    assert main(["check", str(s)]) == 2
    assert "head.mesh" in capsys.readouterr().err


def test_a_head_mesh_at_an_implausible_scale_is_a_warning(tmp_path):
    v, f = ellipsoid_mesh((0.075, 0.095, 0.115), (0.0, 0.0, 0.0))
    mm = _write(tmp_path / "head_mm.ply", v * 1000, f)  # millimetres, read as metres
    p = plan(_tress(mesh=str(mm), units="m", center=["0 m", "0 m", "-200 m"]))
    assert any("230 m across" in w and "units" in w for w in p.warnings)
    assert "warning: head.mesh" in p.format()
    ok = plan(_tress(mesh=str(mm), units="mm"))  # the same file in its own units: no warning
    assert not ok.warnings


def test_the_run_puts_the_warnings_in_the_summary_and_on_the_terminal(tmp_path, capsys):
    v, f = ellipsoid_mesh((0.075, 0.095, 0.115), (0.0, 0.0, 0.0))
    tiny = _write(tmp_path / "head.ply", v, f)  # metres, read as millimetres: 0.23 mm
    s = tmp_path / "s.toml"
    s.write_text(f'[hair]\nlayout = "tress"\ncount = 4\nlength = "10 cm"\nsegments = 10\n'
                 f'[head]\nmesh = "{tiny}"\nunits = "mm"\ncenter = ["1 m", "0 m", "0 m"]\nsdf_resolution = 16\n'
                 '[output]\npng = false\nvtp = false\n')
    assert main(["run", str(s), "--out", str(tmp_path / "out")]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert any("across" in w for w in summary["warnings"])
    assert "hairfield: warning: head.mesh" in capsys.readouterr().err


def test_nodes_inside_the_head_are_a_warning():
    import hairfield

    sc = _tress(shape="ellipsoid", semi_axes=["3 cm", "3 cm", "3 cm"], center=["0 cm", "0 cm", "4 cm"],
                contact_stiffness=1e-12)  # a barrier too weak to hold the hanging fibers out
    r = hairfield.run(sc)
    assert r.summary["head"]["nodes_inside"] > 0
    assert any("inside the head" in w for w in r.summary["warnings"])


def test_a_tress_rooted_inside_a_grounded_head_is_refused_up_front(warm):
    sc = _tress(shape="ellipsoid")
    sc["hair"]["root"] = ["0 cm", "0 cm", "0 cm"]
    sc["charge"] = {"line_density": "-7.7e-4 statC/cm"}
    sc["fem"] = {"head": "grounded"}
    t = time.perf_counter()
    with pytest.raises(SceneError, match="hair.root.*inside the conductor head"):
        plan(sc)
    assert time.perf_counter() - t < 2.0
    sc["hair"]["root"] = ["0 cm", "0 cm", "13 cm"]  # above the crown (11.5 cm): planned
    assert plan(sc).stage("fem").runs


def _charged(count, cross_section, regularisation):
    sc = _tress()
    sc["hair"].update(count=count, cross_section=cross_section)
    sc["charge"] = {"line_density": "-7.7e-4 statC/cm"}
    sc["coulomb"] = {"regularisation": regularisation}
    return sc


def test_coincident_tracers_under_bare_coulomb_are_refused_up_front(warm):
    t = time.perf_counter()
    with pytest.raises(SceneError, match="coulomb.regularisation.*closer than 1e-09 m"):
        plan(_charged(2, ["1e-12 m", "1e-12 m"], 0))
    assert time.perf_counter() - t < 2.0
    # the same fibers with a regularisation, or bare 1/r at ordinary spacing, are planned
    assert plan(_charged(2, ["1e-12 m", "1e-12 m"], "50 um")).stage("coulomb").runs
    assert plan(_charged(12, ["5 mm", "2.5 mm"], 0)).stage("coulomb").runs


def test_newton_coupling_counts_its_hessian_blocks_and_the_charged_half_scalp_is_refused_before_work():
    from hairfield.scene import builtin_scene_path, load_scene

    sc = load_scene(builtin_scene_path("half_scalp_charged"))
    assert sc.charged and sc.solver.coupling == "newton" and sc.hair.count == 65_000
    with pytest.raises(SceneError, match="solver.coupling") as e:
        plan(sc, max_memory=24e9)
    assert "GB" in str(e.value) and "equilibrium" in str(e.value)
    p = plan(sc, max_memory=1e12)
    blocks = 8 * 65_000 * 300**2  # (3 n)^2 float64 per fiber
    assert p.stage("equilibrium").memory >= blocks
    # the same scene with the split coupling holds no blocks
    import tomllib

    raw = tomllib.loads(builtin_scene_path("half_scalp_charged").read_text(encoding="utf-8"))
    raw["solver"]["coupling"] = "split"
    split = plan(load_scene(raw), max_memory=1e12)
    assert split.stage("equilibrium").memory < p.stage("equilibrium").memory - 0.9 * blocks
