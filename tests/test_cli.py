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


# --- output folders and signals (issue 23) ------------------------------------------------


def test_an_unusable_output_location_exits_2_before_any_work(tmp_path, capsys, monkeypatch):
    import hairfield.rod.statics as statics

    def no_work(*a, **k):
        raise AssertionError("the solve ran before the output location was checked")

    monkeypatch.setattr(statics, "solve_equilibrium", no_work)
    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    (tmp_path / "taken").write_text("a file")
    assert main(["run", str(p), "-o", str(tmp_path / "taken"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "invalid input" in err and "output.directory" in err and "not a folder" in err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.toml", "taken"]


def test_a_second_run_lists_only_its_own_files(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    out = tmp_path / "res"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # a previous run, with files this one does not write
    (out / "tracers.vtp").write_text("old")
    (out / "fem").mkdir()
    assert main(["run", str(p), "-o", str(out), "-q"]) == 0
    assert sorted(x.name for x in out.iterdir()) == ["fibers.npz", "fibers.vtp", "summary.json"]
    line = [s for s in capsys.readouterr().out.splitlines() if "files in" in s][0]
    assert "tracers" not in line and "fem" not in line


@pytest.mark.parametrize(("signame", "code"), [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_ends_the_run_with_its_exit_code_and_keeps_the_previous_folder(tmp_path, capsys, monkeypatch,
                                                                                 signame, code):
    import os
    import signal

    import hairfield.io.output as output

    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    out = tmp_path / "res"
    out.mkdir()
    (out / "summary.json").write_text('{"previous": true}')

    def killed(path, summary):
        os.kill(os.getpid(), getattr(signal, signame))

    monkeypatch.setattr(output, "write_summary", killed)
    before = signal.getsignal(signal.SIGTERM)
    assert main(["run", str(p), "-o", str(out), "-q"]) == code
    assert signal.getsignal(signal.SIGTERM) is before  # handler restored for the caller
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and signame in err and "Traceback" not in err
    assert json.loads((out / "summary.json").read_text()) == {"previous": True}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["res", "s.toml"]


def test_sigint_ends_the_run_even_where_a_library_replaced_its_handler(tmp_path, capsys, monkeypatch):
    # gmsh.initialize() (interruptible, its default) leaves SIGINT at SIG_IGN/SIG_DFL-like C
    # handlers; the command puts Python's back for its duration and restores the caller's
    import os
    import signal

    import hairfield.io.output as output

    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    monkeypatch.setattr(output, "write_summary", lambda path, summary: os.kill(os.getpid(), signal.SIGINT))
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        assert main(["run", str(p), "-o", str(tmp_path / "res"), "-q"]) == 130
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN  # the caller's handler is back
    finally:
        signal.signal(signal.SIGINT, old)
    assert not (tmp_path / "res").exists()


def test_sigterm_to_a_real_process_exits_143_without_a_traceback(tmp_path):
    import signal
    import time

    p = tmp_path / "s.toml"
    p.write_text(SMALL)
    code = ("import time, hairfield.io.output as o\n"
            "o.write_summary = lambda *a: time.sleep(60)\n"
            "from hairfield.cli import main\n"
            f"raise SystemExit(main(['run', {str(p)!r}, '-o', {str(tmp_path / 'res')!r}, '-q']))\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not list(tmp_path.glob(".res.partial-*")) and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "SIGTERM" in err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.toml"]


# --- hostile input refused up front, within 2 s (issue 23 §3) -----------------------------

TRESS = '[hair]\nlayout = "tress"\ncount = 12\nlength = "10 cm"\nsegments = 20\n'
CHARGED = TRESS + '[charge]\nline_density = "-7.7e-4 statC/cm"\n[[probe]]\nname = "p"\nposition = [0, 0.08, -0.05]\n'


def _groom(tmp_path, kind):
    import struct

    p = tmp_path / {"ply_counts": "g.ply", "ply_index": "g.ply", "ply_type": "g.ply", "ply_xyz": "g.ply",
                    "data_trunc": "g.data", "data_claims": "g.data"}.get(kind, "g.hair")
    header = b"HAIR" + struct.pack("<4I", 4_000_000_000, 4_000_000_000, 0b10, 10) + bytes(108)
    pts = np.array([[0, 0, 0], [0, 0, -0.01], [0, 0, -0.02]], dtype="<f4")
    hair = b"HAIR" + struct.pack("<4I", 1, 3, 0b10, 2) + bytes(108)
    body = {
        "hair_claims": header,  # 128 bytes claiming 4e9 strands: before, a 32 GB allocation
        "hair_trunc": (hair + pts.tobytes())[:150],
        "hair_nan": hair + np.array([[0, 0, 0], [np.nan, 0, 0], [0, 0, 1]], dtype="<f4").tobytes(),
        "hair_empty": b"",
        "hair_zero_length": hair + np.zeros((3, 3), dtype="<f4").tobytes(),
        "data_trunc": struct.pack("<ii", 2, 3) + pts.tobytes()[:20],
        "data_claims": struct.pack("<i", 2_000_000_000),
        "ply_counts": b"ply\nformat ascii 1.0\nelement vertex 9\nproperty float x\nproperty float y\n"
                      b"property float z\nend_header\n0 0 0\n",
        "ply_index": b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                     b"property float z\nelement edge 1\nproperty int vertex1\nproperty int vertex2\n"
                     b"end_header\n0 0 0\n0 0 1\n0 7\n",
        "ply_type": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quaternion x\nend_header\n0\n",
        "ply_xyz": b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float strand\n"
                   b"end_header\n0 0\n1 0\n",
    }[kind]
    p.write_bytes(body)
    return f'[hair]\nlayout = "file"\npath = "{p}"\n'


HOSTILE = {
    "power_tower": ('[hair]\nlength = "9**9**9 cm"\n', "hair.length"),
    "tiny_direction": (TRESS + "direction = [1e-200, 1e-200, 0]\n", "hair.direction"),
    "tiny_along": (TRESS.replace("count = 12", "count = 2") + '[charge]\nline_density = "-7.7e-4 statC/cm"\n'
                   '[[probe]]\nname = "p"\nfrom_surface = "1 cm"\nalong = [1e-200, 0, 1e-200]\n', "along"),
    "nm_spacing": ('[hair]\nlayout = "tress"\ncount = 300\nlength = "30 cm"\nnode_spacing = "1 nm"\n', "hair"),
    "huge_counts": ('[hair]\nlayout = "tress"\ncount = 10000000\nsegments = 100000\n', "hair.count"),
    "sdf_1024": ('[hair]\nlayout = "scalp"\nregion = "half"\ncount = 10\nsegments = 10\n'
                 '[head]\nsdf_resolution = 1024\n', "head.sdf_resolution"),
    "fem_10um": (CHARGED + '[fem]\nmesh_size = "10 um"\n', "fem.mesh_size"),
}
GROOMS = ["hair_claims", "hair_trunc", "hair_nan", "hair_empty", "hair_zero_length", "data_trunc", "data_claims",
          "ply_counts", "ply_index", "ply_type", "ply_xyz"]


@pytest.mark.parametrize("case", [*HOSTILE, *GROOMS])
def test_check_refuses_hostile_input_with_exit_2_within_2_s(tmp_path, capsys, case):
    import time

    body, fragment = HOSTILE[case] if case in HOSTILE else (_groom(tmp_path, case), "hair.path")
    p = tmp_path / "s.toml"
    p.write_text(body)
    (tmp_path / "warm.toml").write_text(SMALL)
    main(["check", str(tmp_path / "warm.toml")])  # the imports, once, outside the timing
    capsys.readouterr()
    t0 = time.perf_counter()
    code = main(["check", str(p), "--max-memory", "8GB"])
    seconds = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert code == 2, err
    assert seconds < 2.0
    assert "invalid input" in err and fragment in err and "Traceback" not in err


def test_the_memory_limit_names_the_keys_and_the_estimate(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text('[hair]\nlayout = "tress"\ncount = 3000\nsegments = 1000\n')  # 3e6 nodes, ~3 GB
    assert main(["check", str(p)]) == 0
    assert "memory ~" in capsys.readouterr().out
    assert main(["check", str(p), "--max-memory", "1GB"]) == 2
    err = capsys.readouterr().err
    assert "hair.count" in err and "GB" in err and "--max-memory" in err
    assert main(["check", str(p), "--max-memory", "lots"]) == 2


@pytest.mark.parametrize("argv", [["-v", "-q", "check"], ["check", "-v", "-q"], ["-v", "check", "-q"]])
def test_verbose_and_quiet_before_or_after_the_subcommand(argv):
    from hairfield.cli import _parser

    a = _parser().parse_args(argv)
    assert a.verbose is True and a.quiet is True
    b = _parser().parse_args(["check"])
    assert b.verbose is False and b.quiet is False


def test_help_has_examples_and_exit_codes(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "tress_flyaway.toml" in out and "143 SIGTERM" in out


def test_run_prints_the_field_beside_the_paper_and_the_patent(tmp_path):
    from hairfield.cli import result_lines

    s = {"status": "converged", "message": "torque residual 4e-08", "tracers": 29700,
         "counts": {"fibers": 300, "nodes": 30300}, "solver": {"iterations": 6, "residual": 4e-8},
         "tips": {"mean": [0, 0, -0.18], "spread": [0.007, 0.007]}, "mean_field_at_tracers": 21.3e3,
         "electric_to_gravity": 0.011, "timings": {"total": 41.0},
         "probes": {"fieldmeter": {"potential": -145.1, "field": [0.0, -958.1, -3.6],
                                   "fem": {"potential": -145.06, "field": [0.0, -958.2, -3.7]},
                                   "fem_vs_coulomb": {"potential": 1.3e-4, "field": 1.8e-4}}},
         "comparison": {"patent_fieldmeter_range": [20e3, 120e3], "charge_factor": [20.87, 125.2]},
         "files": ["fibers.png", "field_slice.png", "summary.json"]}
    text = "\n".join(result_lines(s, tmp_path / "out"))
    assert text.startswith("converged: torque residual 4e-08\n")
    assert "mean |E| at the 29,700 tracers 21.3 kV/m (the paper: 13 kV/m)" in text
    assert "0.958 kV/m by the Coulomb sum, 0.958 kV/m by the FEM (they differ by 1.8e-04)" in text
    assert "20-120 kV/m at 12 cm: 21-125x this charge" in text
    assert "pictures: fibers.png, field_slice.png" in text and str(tmp_path / "out") in text


CHARGED = SMALL.replace("[output]", '[charge]\nline_density = "-7.7e-4 statC/cm"\n[output]')


def test_progress_moves_through_every_step_of_a_charged_run(tmp_path):
    from hairfield.pipeline.runner import run

    (tmp_path / "s.toml").write_text(CHARGED)
    calls = []
    r = run(tmp_path / "s.toml", tmp_path / "out", progress=lambda s, d, n: calls.append((s, d, n)))
    assert r.converged
    stages = list(dict.fromkeys(s for s, _, _ in calls))
    assert stages == ["rest state", "charging", "coulomb", "write"]
    charging = [(d, n) for s, d, n in calls if s == "charging"]
    assert charging[0] == (0, 50) and charging[-1] == (50, 50)  # shown from the start, full at the end
    assert [d for d, _ in charging] == sorted(d for d, _ in charging) and len(charging) >= 3
    for s in ("rest state", "coulomb", "write"):
        assert [(d, n) for t, d, n in calls if t == s] == [(0, 1), (1, 1)]


class _Tty:
    """A stand-in stderr that says it is a terminal."""

    def __init__(self):
        import io

        self.buf = io.StringIO()

    def isatty(self):
        return True

    def write(self, s):
        return self.buf.write(s)

    def flush(self):
        pass


@pytest.mark.parametrize("tty", [True, False])
def test_log_lines_go_through_rich_on_a_terminal_and_plain_otherwise(monkeypatch, tty):
    import logging

    from hairfield import cli

    root = logging.getLogger()
    monkeypatch.setattr(root, "handlers", [])
    monkeypatch.setattr(root, "level", root.level)
    stream = _Tty() if tty else __import__("io").StringIO()
    monkeypatch.setattr(sys, "stderr", stream)
    cli._setup_logging(verbose=True)
    (handler,) = root.handlers
    assert root.level == logging.INFO
    if tty:
        from rich.logging import RichHandler

        assert isinstance(handler, RichHandler)
        assert handler.console is cli._console(stderr=True)  # the Console the progress bars draw on
    else:
        assert type(handler) is logging.StreamHandler
    logging.getLogger("hairfield.test").info("charging step %d/%d", 1, 1)
    text = (stream.buf if tty else stream).getvalue()
    assert "INFO" in text and "hairfield.test: charging step 1/1" in text
