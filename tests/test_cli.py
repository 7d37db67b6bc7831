import json
import subprocess
import sys

import numpy as np
import pytest

from hairfield import __version__
from hairfield.cli import main
from hairfield.io.vtk import read_vtp

SMALL = """
[hair]
layout = "tress"
count = 12
length = "10 cm"
segments = 20
curl = { radius = "4 mm", pitch = "2 cm" }
[environment]
humidity = "65 %"
[output]
png = false
"""


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_check_prints_the_plan(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    assert main(["check", str(p)]) == 0
    out = capsys.readouterr().out
    assert "[run ] equilibrium" in out
    assert "[skip] coulomb" in out and "no [charge] section" in out
    assert "[skip] fem" in out and "[skip] head" in out
    assert "fibers" in out and "12" in out and "252" in out  # 12 fibers x 21 nodes
    assert not list(tmp_path.glob("out*"))


def test_run_writes_the_contract_files(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    out = tmp_path / "res"
    assert main(["run", str(p), "-o", str(out), "-q"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["converged"] is True and s["status"] == "converged"
    assert {"layout", "equilibrium", "total"} <= set(s["timings"])
    assert s["counts"]["fibers"] == 12
    nodes = np.load(out / "fibers.npz")["nodes"]
    assert nodes.shape == (12, 21, 3)
    np.testing.assert_allclose(np.linalg.norm(np.diff(nodes, axis=1), axis=2), 0.1 / 20, rtol=1e-12)
    fibers, data = read_vtp(out / "fibers.vtp")
    assert len(fibers) == 12 and np.allclose(fibers[3], nodes[3])
    assert "arc_length" in data
    assert s["tips"]["mean"][2] == pytest.approx(nodes[:, -1, 2].mean())


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        ("[hair]\nlength = \"30 kg\"\n", "hair.length"),
        ("[hair]\ncolour = 3\n", "unknown key"),
        ("[fem]\n", "not implemented yet"),
    ],
)
def test_invalid_input_exits_2_and_writes_nothing(tmp_path, capsys, body, fragment):
    from hairfield.scene import NOT_IMPLEMENTED_SECTIONS

    if fragment == "not implemented yet" and "fem" not in NOT_IMPLEMENTED_SECTIONS:
        body = "[fem]\ndegree = 7\n"
        fragment = "fem.degree"
    p = tmp_path / "bad.toml"
    p.write_text(body)
    out = tmp_path / "res"
    assert main(["run", str(p), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "invalid input" in err
    assert not out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.toml"]


def test_missing_scene_file_exits_2(tmp_path, capsys):
    assert main(["check", str(tmp_path / "none.toml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_non_convergence_exits_1_and_says_so(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(SMALL + "[solver]\nmax_iterations = 2\ntolerance = 1e-9\n")
    out = tmp_path / "res"
    assert main(["run", str(p), "-o", str(out), "-q"]) == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["converged"] is False and s["status"] == "not converged"
    assert "not converged" in capsys.readouterr().out


def test_console_script_runs_in_a_subprocess(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    r = subprocess.run([sys.executable, "-m", "hairfield", "check", str(p)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "equilibrium" in r.stdout


def test_package_root_imports_no_heavy_modules():
    code = ("import sys, hairfield; heavy = [m for m in ('numba', 'fmm3dpy', 'igl', 'gmsh', 'dolfinx', 'matplotlib', "
            "'scipy', 'pint') if m in sys.modules]; print(heavy)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
