"""Benchmark of `hairfield sweep`: the 3x3 charge x humidity sweep of the charged tress.

The same nine points (charges -7.7e-4, -7.7e-3, -2.3e-2 statC/cm; 30, 65, 100 % RH, the
grid of hairfield/scenes/sweep_tress.toml) run twice, into fresh folders:

- on the Dask LocalCluster `hairfield sweep` starts by default: one worker process per
  core, one thread each (numba, BLAS, OpenMP held to one thread);
- one after another in this process (``workers=0``, what `hairfield sweep` does without
  Dask), numba at its default thread count (all cores).

Reported: the wall time of each and their ratio (the issue expects <= 0.6 on 2 cores),
the cluster's start and stop, and the overhead per point: worker-seconds the cluster
spent outside `hairfield.run` per point, (workers x wall - sum of run times) / points,
which holds the cluster's start and stop, each worker's imports, dispatch and the idle
tail when the points do not divide evenly. The metrics of the two must agree.

Usage: python validation/bench_sweep.py [--resolution coarse|medium|full] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

from hairfield.pipeline.sweep import load_sweep, run_sweep  # noqa: E402
from hairfield.scene import builtin_scene_path  # noqa: E402

COUNTS = {"coarse": 20, "medium": 100, "full": 300}
METRICS = ["tips.spread[0]", "mean_field_at_tracers", "probes.fieldmeter.potential", "electric_to_gravity"]


def _sweep(count: int) -> Any:
    grid = tomllib.loads(builtin_scene_path("sweep_tress").read_text())
    base = tomllib.loads(builtin_scene_path("tress_charged").read_text())
    base["hair"]["count"] = count
    # the charged equilibrium and its Coulomb fields only, as measured at 0003ef2: the scene's
    # FEM cross-check and field map (added in 3a97df0) would be timed on every point
    base.pop("fem", None)
    base["output"].pop("grid", None)
    base["output"].update(vtp=False, png=False)
    return load_sweep({"base": base, "axes": grid["axes"], "collect": {"metrics": METRICS}})


def _one(sw: Any, out: Path, workers: int | None) -> dict[str, Any]:
    t = time.perf_counter()
    res = run_sweep(sw, out, workers=workers)
    wall = time.perf_counter() - t
    runs = [r.run_seconds or 0.0 for r in res.points]
    return {"wall": wall, "result": res, "run_sum": sum(runs), "point_sum": sum(r.seconds for r in res.points),
            "timings": res.summary["timings"], "converged": sum(r.status == "converged" for r in res.points)}


def run(resolution: str = "coarse", workers: int | None = None) -> dict[str, Any]:
    """Time the 3x3 sweep on the local cluster and one point after another in one process."""
    count = COUNTS[resolution]
    n = workers or os.cpu_count() or 1
    sw = _sweep(count)
    out = output_dir("bench_sweep") / resolution
    for sub in ("cluster", "serial"):
        subprocess.run(["rm", "-rf", str(out / sub)], check=True)
    cluster = _one(sw, out / "cluster", n)
    serial = _one(sw, out / "serial", 0)
    npts = len(sw.points)
    diff = 0.0
    for a, b in zip(cluster["result"].rows, serial["result"].rows, strict=True):
        for m in METRICS:
            if a.get(m) is not None and b.get(m) is not None:
                diff = max(diff, abs(a[m] - b[m]) / max(abs(b[m]), 1e-300))
    return {
        "resolution": resolution, "fibers": count, "points": npts, "workers": n, "cores": os.cpu_count(),
        "cluster_wall": cluster["wall"], "serial_wall": serial["wall"], "ratio": cluster["wall"] / serial["wall"],
        "cluster_start": cluster["timings"].get("cluster_start", float("nan")),
        "cluster_stop": cluster["timings"].get("cluster_stop", float("nan")),
        "cluster_run_sum": cluster["run_sum"], "serial_run_sum": serial["run_sum"],
        "overhead_per_point": (n * cluster["wall"] - cluster["run_sum"]) / npts,
        "in_worker_overhead_per_point": (cluster["point_sum"] - cluster["run_sum"]) / npts,
        "serial_overhead_per_point": (serial["wall"] - serial["run_sum"]) / npts,
        "converged": (cluster["converged"], serial["converged"]),
        "max_metric_difference": diff,
        "rows": serial["result"].rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="coarse", choices=list(COUNTS))
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    r = run(args.resolution, args.workers)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    table = md_table(["", "wall (s)", "sum of run times (s)", "points converged"], [
        [f"LocalCluster, {r['workers']} workers x 1 thread", r["cluster_wall"], r["cluster_run_sum"],
         r["converged"][0]],
        ["one process, one point after another", r["serial_wall"], r["serial_run_sum"], r["converged"][1]],
    ])
    rows = md_table(["point", "status", "run (s)", *METRICS],
                    [[row["point"], row["status"], row["run_seconds"], *[row.get(m, "") for m in METRICS]]
                     for row in r["rows"]])
    report = "\n".join([
        f"# bench_sweep ({r['resolution']}: {r['fibers']} fibers, {r['points']} points)", "",
        f"`python validation/bench_sweep.py --resolution {r['resolution']}` at {commit}, "
        f"{r['cores']} cores (shared with other jobs while measured)", "",
        table, "",
        f"- cluster / serial wall: **{r['ratio']:.2f}**",
        f"- cluster start {r['cluster_start']:.1f} s, stop {r['cluster_stop']:.1f} s",
        f"- overhead per point on the cluster (workers x wall - sum of runs) / points: "
        f"{r['overhead_per_point']:.1f} s, of which in the worker outside hairfield.run "
        f"(imports, first-call compiles): {r['in_worker_overhead_per_point']:.1f} s",
        f"- overhead per point in one process (wall - sum of runs) / points: {r['serial_overhead_per_point']:.2f} s",
        f"- largest relative difference of a metric between the two: {r['max_metric_difference']:.2g}", "",
        rows, "",
    ])
    out = output_dir("bench_sweep")
    (out / f"report_{r['resolution']}.md").write_text(report)
    print(report)


if __name__ == "__main__":
    main()
