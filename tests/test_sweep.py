"""`hairfield sweep` (hairfield.pipeline.sweep): validation, points, the Dask run, failures, resume."""

import json
import logging
import subprocess
import sys

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import hairfield
from hairfield.cli import main
from hairfield.coulomb.kernels import numba_threads
from hairfield.errors import SceneError
from hairfield.pipeline import sweep as sweep_mod
from hairfield.pipeline.sweep import collect, load_sweep, point_key, read_table, run_sweep
from hairfield.scene import builtin_scene_path

from .conftest import load_validation

# a charged tress of 4 fibers of 10 segments: a point runs in a fraction of a second (once compiled)
TINY_BASE = """
[base.hair]
layout = "tress"
count = 4
length = "10 cm"
segments = 10
curl = { radius = "5 mm", pitch = "2 cm" }
[base.charge]
line_density = "-7.7e-4 statC/cm"
tracer_density = "100 /m"
[[base.probe]]
name = "fieldmeter"
from_surface = "12 cm"
along = [0, 1, 0]
[base.output]
vtp = false
png = false
"""
METRICS = """
[collect]
metrics = ["tips.spread", "mean_field_at_tracers", "probes.fieldmeter.potential", "electric_to_gravity",
           "solver.iterations", "no.such.metric"]
"""
GRID_2X2 = """
[axes]
"charge.line_density" = ["-7.7e-4 statC/cm", "-7.7e-3 statC/cm"]
"environment.humidity" = ["30 %", "100 %"]
"""


def _write(tmp_path, text, name="sweep.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_point_key_is_readable_and_stable():
    values = {"charge.line_density": "-7.7e-4 statC/cm", "environment.humidity": "30 %"}
    assert point_key(values) == "line_density=-7.7e-4statC_per_cm__humidity=30pct"
    assert point_key(dict(values)) == point_key(values)
    # axes whose last names collide keep their whole keys
    assert point_key({"hair.seed": 1, "fem.plane.resolution": 9, "fem.degree": 2}).startswith("seed=1__resolution=9")
    assert point_key({"head.units": "mm", "hair.units": "cm"}) == "head.units=mm__hair.units=cm"


def test_collect_takes_dotted_paths_expands_lists_and_leaves_absent_metrics_out():
    s = {"tips": {"spread": [0.01, 0.02]}, "probes": {"fm": {"potential": -3.0, "field": [1.0, 2.0, 3.0]}},
         "converged": True}
    got = collect(s, ["tips.spread", "probes.fm.potential", "probes.fm.field[1]", "converged", "nope", "tips.x"])
    assert got == {"tips.spread[0]": 0.01, "tips.spread[1]": 0.02, "probes.fm.potential": -3.0,
                   "probes.fm.field[1]": 2.0, "converged": True}


def test_the_example_sweep_file_is_valid_and_check_prints_points_and_cost(capsys):
    sw = load_sweep(builtin_scene_path("sweep_tress"))
    assert len(sw.points) == 9
    assert {p.si["environment.humidity"] for p in sw.points} == {0.3, 0.65, 1.0}
    # -7.7e-4 statC/cm = -2.568e-11 C/m (1 statC = 3.33564e-10 C)
    assert min(abs(p.si["charge.line_density"]) for p in sw.points) == pytest.approx(7.7e-4 * 3.33564e-10 / 1e-2,
                                                                                    rel=1e-5)
    assert main(["sweep", str(builtin_scene_path("sweep_tress")), "--check"]) == 0
    out = capsys.readouterr().out
    assert "points: 9" in out and "estimated cost" in out and "tracers" in out


@pytest.mark.parametrize("axes, key, words", [
    ('"charge.line_densty" = ["-7.7e-4 statC/cm"]', "axes.charge.line_densty", "not a scene key"),
    ('"environment.humidity" = ["30 %", "130 %"]', "axes.environment.humidity", "out of range"),
    ('"charge.line_density" = ["-7.7e-4 statC/cm", "3 cm"]', "axes.charge.line_density", "statC/cm"),
    ('"hair" = ["x"]', "axes.hair", "whole table"),
    ('"environment.humidity" = []', "axes.environment.humidity", "non-empty list"),
    ('"environment.humidity" = ["30 %", "30 %"]', "axes", "same point folder"),
])
def test_an_invalid_axis_is_refused_before_any_point_runs(tmp_path, capsys, monkeypatch, axes, key, words):
    ran = []
    monkeypatch.setattr(sweep_mod, "run_point", lambda *a, **k: ran.append(a))
    p = _write(tmp_path, TINY_BASE + "[axes]\n" + axes + "\n" + METRICS)
    with pytest.raises(SceneError) as e:
        load_sweep(p)
    assert e.value.key == key
    out = tmp_path / "out"
    assert main(["sweep", str(p), "-o", str(out), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "invalid input" in err and key in err and words in err
    assert not out.exists() and ran == []


def test_a_bad_metrics_list_and_an_unknown_top_level_key_are_refused(tmp_path):
    with pytest.raises(SceneError, match="collect.metrics"):
        load_sweep(_write(tmp_path, TINY_BASE + GRID_2X2 + "[collect]\nmetrics = [1]\n"))
    with pytest.raises(SceneError, match="unknown key of a sweep file"):
        load_sweep(_write(tmp_path, "axis = 1\n" + TINY_BASE + GRID_2X2))


def test_workers_and_scheduler_together_are_refused(tmp_path):
    with pytest.raises(SceneError, match="--workers"):
        run_sweep(_write(tmp_path, TINY_BASE + GRID_2X2), tmp_path / "out", scheduler="tcp://x:1", workers=2)


def test_importing_the_cli_and_the_sweep_imports_no_dask():
    code = ("import sys, hairfield, hairfield.cli, hairfield.pipeline.sweep; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


@pytest.mark.slow  # 25-90 s: a cluster's start and stop and each worker's first-call imports
def test_a_2x2_sweep_on_a_2_worker_local_cluster_equals_four_separate_runs(tmp_path):
    pytest.importorskip("distributed")  # the dist extra; make venv installs it
    sw = load_sweep(_write(tmp_path, TINY_BASE + GRID_2X2 + METRICS))
    res = run_sweep(sw, tmp_path / "out", workers=2)
    assert res.success and res.executor.startswith("dask LocalCluster, 2 worker")
    assert [r.status for r in res.points] == ["converged"] * 4
    # the workers run one thread each: the reference runs do too, so the numbers are the same
    with threadpool_limits(limits=1), numba_threads(1):
        refs = [hairfield.run(p.scene) for p in sw.points]
    rows = {r["point"]: r for r in read_table(tmp_path / "out" / "sweep.csv")}
    for p, ref in zip(sw.points, refs, strict=True):
        want = collect(ref.summary, sw.metrics)
        assert len(want) == 6  # spread x2, field, potential, force ratio, iterations
        got = rows[p.key]
        for m, v in want.items():
            assert float(got[m]) == pytest.approx(float(v), rel=1e-9, abs=1e-15), (p.key, m)
        assert "no.such.metric" not in got  # absent from every point: no column (and a warning)
        assert (tmp_path / "out" / "points" / p.key / "summary.json").is_file()
    # the charge spreads the tress, and a 10x charge gives a 10x field
    by = {(p.values["charge.line_density"], p.values["environment.humidity"]): r
          for p, r in zip(sw.points, res.points, strict=True)}
    for h in ("30 %", "100 %"):
        lo, hi = by["-7.7e-4 statC/cm", h].metrics, by["-7.7e-3 statC/cm", h].metrics
        assert hi["mean_field_at_tracers"] / lo["mean_field_at_tracers"] == pytest.approx(10, rel=0.2)
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["counts"] == {"points": 4, "converged": 4, "not converged": 0, "failed": 0, "resumed": 0}
    assert s["timings"]["cluster_start"] > 0 and len(s["points"]) == 4
    assert (tmp_path / "out" / "sweep.png").stat().st_size > 10_000


def _strands_file(path, n=3):
    from hairfield.io.groom import Strands, write_data

    rng = np.random.default_rng(0)
    z = np.linspace(0, -0.08, 9)
    strands = [np.column_stack([np.full(9, x), 0.002 * np.sin(8 * z + rng.uniform(0, 6)), z])
               for x in (0.0, 0.003, 0.006)[:n]]
    write_data(path, Strands.from_list(strands))


def test_a_failing_point_is_recorded_and_the_others_finish(tmp_path, capsys):
    _strands_file(tmp_path / "good.data")
    (tmp_path / "bad.data").write_bytes(b"\x05\x00\x00\x00garbage")  # 5 strands announced, none there
    text = """
[base.hair]
layout = "file"
path = "good.data"
segments = 8
[base.output]
vtp = false
png = false
[axes]
"hair.path" = ["good.data", "bad.data"]
"solver.max_iterations" = [1, 2000]
[collect]
metrics = ["tips.mean", "solver.iterations"]
"""
    p = _write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "-o", str(out), "--workers", "0"]) == 1
    printed = capsys.readouterr().out
    assert "1 of 4 points converged, 1 not converged, 2 failed" in printed
    rows = {r["point"]: r for r in read_table(out / "sweep.csv")}
    bad = [r for k, r in rows.items() if "bad.data" in k]
    assert [r["status"] for r in bad] == ["failed", "failed"]
    assert all("claims 5 strands" in r["message"] for r in bad)  # the reader's message, found at run time
    assert all(r["tips.mean[0]"] == "" for r in bad)
    good = rows["path=good.data__max_iterations=2000"]
    assert good["status"] == "converged" and float(good["tips.mean[2]"]) < -0.05
    assert rows["path=good.data__max_iterations=1"]["status"] == "not converged"
    assert (out / "points" / "path=good.data__max_iterations=1" / "summary.json").is_file()
    assert not (out / "points" / "path=bad.data__max_iterations=1").exists()


def test_a_rerun_runs_only_the_points_without_a_complete_run(tmp_path, monkeypatch):
    axes = '[axes]\n"environment.humidity" = ["30 %", "50 %", "65 %", "100 %"]\n'
    p = _write(tmp_path, TINY_BASE + axes + METRICS)
    out = tmp_path / "out"
    first = run_sweep(p, out, workers=0)
    assert first.success and not any(r.resumed for r in first.points)
    keys = [r.key for r in first.points]
    # as after a killed sweep: two points never finished (no folder; a summary.json that cannot be read)
    import shutil

    shutil.rmtree(out / "points" / keys[1])
    (out / "points" / keys[3] / "summary.json").write_text('{"converged": tr')
    kept = (out / "points" / keys[0] / "summary.json").stat().st_mtime_ns
    ran = []
    real = sweep_mod.run_point

    def counting(scene, folder, metrics, **kw):
        ran.append(folder.name)
        return real(scene, folder, metrics, **kw)

    monkeypatch.setattr(sweep_mod, "run_point", counting)
    again = run_sweep(p, out, workers=0)
    assert sorted(ran) == sorted([keys[1], keys[3]])
    assert [r.resumed for r in again.points] == [True, False, True, False]
    assert (out / "points" / keys[0] / "summary.json").stat().st_mtime_ns == kept
    assert again.summary["counts"]["resumed"] == 2 and again.success
    for a, b in zip(first.points, again.points, strict=True):
        assert a.metrics == b.metrics  # resumed points read back from their summary.json
    assert len(read_table(out / "sweep.csv")) == 4


def test_without_dask_the_points_run_in_this_process_and_it_says_so(tmp_path, monkeypatch, caplog, capsys):
    import hairfield.optional as optional

    real = optional.require

    def no_dask(name):
        if name.split(".")[0] in ("dask", "distributed"):
            raise ModuleNotFoundError("hairfield: sweeps on a cluster need Dask: pip install 'hairfield[dist]'",
                                      name=name)
        return real(name)

    monkeypatch.setattr(optional, "require", no_dask)
    axes = '[axes]\n"environment.humidity" = ["30 %", "100 %"]\n'
    p = _write(tmp_path, TINY_BASE + axes)
    with caplog.at_level(logging.WARNING, logger="hairfield.pipeline.sweep"):
        assert main(["sweep", str(p), "-o", str(tmp_path / "out")]) == 0
    assert "pip install 'hairfield[dist]'" in caplog.text and "one after another in this process" in caplog.text
    assert "this process, one point after another (Dask not installed)" in capsys.readouterr().out


def test_an_unreachable_scheduler_fails_with_its_address(tmp_path, capsys):
    dask = pytest.importorskip("dask")
    axes = '[axes]\n"environment.humidity" = ["30 %"]\n'
    p = _write(tmp_path, TINY_BASE + axes)
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        assert main(["sweep", str(p), "-o", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9"]) == 1
    assert "cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_sweep_coarse_runs_both_ways_and_agrees():
    pytest.importorskip("distributed")
    r = load_validation("bench_sweep").run("coarse")
    assert r["points"] == 9 and r["converged"] == (9, 9)
    # one thread per worker against numba on every core: the same equilibria to solver tolerance
    assert r["max_metric_difference"] < 1e-2
    assert r["cluster_start"] > 0 and r["overhead_per_point"] > 0
