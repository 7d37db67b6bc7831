"""Benchmark of the rod equilibrium (issue: foundation, section 7).

Reports, on this machine:
- one curly 30 cm fiber, horizontal root, gravity, 65 % RH: time and tip error against
  the segment count, the error measured against a converged reference (1600 segments);
- the 300-fiber tress at 100 segments: batched (one vectorised problem in chunks)
  against the baseline of one scipy minimisation per fiber, measured in the same run;
- 65,000 fibers at 100 segments (``--full`` only).

Usage: python validation/bench_rod.py [--full]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402
from _common import timed as _timed  # noqa: E402

from hairfield.pipeline.layouts import system_for_scene  # noqa: E402
from hairfield.rod.material import from_scene  # noqa: E402
from hairfield.rod.statics import solve_equilibrium  # noqa: E402
from hairfield.scene import load_scene  # noqa: E402


def _system(count: int, segments: int, direction=(1.0, 0.0, 0.0), curl=True):
    raw = {"hair": {"layout": "single" if count == 1 else "tress", "length": "30 cm", "segments": segments,
                    "direction": list(direction)}}
    if count > 1:
        raw["hair"]["count"] = count
    if curl:
        raw["hair"]["curl"] = {"radius": "5 mm", "pitch": "2 cm"}
    sc = load_scene(raw)
    return system_for_scene(sc, from_scene(sc.environment.humidity, sc.material))[1]


def run(resolution: str = "coarse") -> dict:
    full = resolution == "full"
    seg_list = [10, 20, 30, 50, 100, 200, 400] if full or resolution == "medium" else [10, 20, 50, 100]
    # references at 1e-8: at 1e-9 the curly 1,600-segment fiber stops at 3.8e-9 (L-BFGS-B's
    # relative-reduction test, scipy 1.18.1), far below what moves a tip at 100 segments
    tol = 1e-8
    refs = {}
    ref = refs["curly"] = solve_equilibrium(_system(1, 1600), tolerance=tol)
    ref_tip = ref.nodes[-1]
    rows = []
    for n in seg_list:
        s = _system(1, n)
        solve_equilibrium(s, tolerance=1e-7)  # warm (numba cache, imports)
        dt, r = _timed(lambda s=s: solve_equilibrium(s, tolerance=1e-7), repeat=5)
        err = float(np.linalg.norm(r.nodes[-1] - ref_tip)) / 0.30
        rows.append({"segments": n, "nodes_per_cm": (n + 1) / 30, "seconds": dt, "iterations": r.nit,
                     "tip_error_rel": err, "converged": r.success})
    # a straight horizontal fiber at 100 segments against 1600, same measure
    refs["straight"] = solve_equilibrium(_system(1, 1600, curl=False), tolerance=tol)
    sref = refs["straight"].nodes[-1]
    s100 = solve_equilibrium(_system(1, 100, curl=False), tolerance=1e-7).nodes[-1]
    straight = {"segments": 100, "tip_error_rel": float(np.linalg.norm(s100 - sref)) / 0.30}
    # the curly fiber hanging from its root (the paper's tress), same measure
    refs["hanging"] = solve_equilibrium(_system(1, 1600, direction=(0.0, 0.0, -1.0)), tolerance=tol)
    href = refs["hanging"].nodes[-1]
    h100 = solve_equilibrium(_system(1, 100, direction=(0.0, 0.0, -1.0)), tolerance=1e-7).nodes[-1]
    hanging = {"segments": 100, "tip_error_rel": float(np.linalg.norm(h100 - href)) / 0.30}
    ns = np.array([r["segments"] for r in rows], float)
    errs = np.array([r["tip_error_rel"] for r in rows])
    rate = float(-np.polyfit(np.log(ns), np.log(errs), 1)[0])

    tress = _system(300, 100, direction=(0.0, 0.0, -1.0))
    solve_equilibrium(tress)
    t_batched, rb = _timed(lambda: solve_equilibrium(tress), repeat=3)
    t_loop = None
    if resolution != "coarse":
        t_loop, _ = _timed(lambda: solve_equilibrium(tress, chunk=1))
    tress_h = _system(300, 100, direction=(1.0, 0.0, 0.0))
    t_h, rh = _timed(lambda: solve_equilibrium(tress_h), repeat=2)
    out = {"single": rows, "rate": rate, "reference_segments": 1600, "straight": straight, "hanging": hanging,
           "references": {k: {"converged": v.success, "residual": v.residual} for k, v in refs.items()},
           "tress": {"seconds": t_batched, "iterations": rb.nit, "converged": rb.success,
                     "per_fiber_loop_seconds": t_loop,
                     "horizontal_seconds": t_h, "horizontal_iterations": rh.nit, "horizontal_converged": rh.success}}
    if full:
        big = _system(65_000, 100, direction=(0.0, 0.0, -1.0))
        t_big, rbig = _timed(lambda: solve_equilibrium(big))
        out["scalp_size"] = {"fibers": 65_000, "seconds": t_big, "iterations": rbig.nit, "converged": rbig.success}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="include 65,000 fibers and more segment counts")
    ap.add_argument("--resolution", default=None, choices=["coarse", "medium", "full"])
    a = ap.parse_args(argv)
    res = a.resolution or ("full" if a.full else "medium")
    warnings.simplefilter("ignore")
    r = run(res)
    d = output_dir("bench_rod")
    lines = ["# Rod equilibrium benchmark", "",
             "One curly fiber (30 cm, curl radius 5 mm, pitch 2 cm, horizontal root, gravity, 65 % RH); "
             f"tip error against {r['reference_segments']} segments, relative to the length.", "",
             md_table(["segments", "nodes/cm", "time (ms)", "iterations", "tip error / L", "converged"],
                      [[x["segments"], round(x["nodes_per_cm"], 2), x["seconds"] * 1e3, x["iterations"],
                        x["tip_error_rel"], x["converged"]] for x in r["single"]]),
             "", f"Fitted convergence rate of the tip: {r['rate']:.2f}. A straight horizontal fiber at 100 "
             f"segments: tip error / L = {r['straight']['tip_error_rel']:.2g}; the curly fiber hanging from its root "
             f"(the paper's tress): {r['hanging']['tip_error_rel']:.2g}.", ""]
    t = r["tress"]
    lines.append(f"300-fiber tress, 100 segments, hanging: {t['seconds']:.3f} s ({t['iterations']} iterations, "
                 f"converged {t['converged']}); horizontal roots: {t['horizontal_seconds']:.3f} s "
                 f"({t['horizontal_iterations']} iterations).")
    if t["per_fiber_loop_seconds"]:
        lines.append(f"Baseline, one scipy minimisation per fiber, same run: {t['per_fiber_loop_seconds']:.2f} s "
                     f"(batched is {t['per_fiber_loop_seconds'] / t['seconds']:.0f}x faster).")
    if "scalp_size" in r:
        b = r["scalp_size"]
        lines.append(f"\n65,000 fibers, 100 segments: {b['seconds']:.1f} s ({b['iterations']} iterations, "
                     f"converged {b['converged']}).")
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5), constrained_layout=True)
    ns = [x["segments"] for x in r["single"]]
    ax[0].loglog(ns, [x["tip_error_rel"] for x in r["single"]], "o-", label="tip error / L")
    ax[0].loglog(ns, [r["single"][0]["tip_error_rel"] * (ns[0] / n) ** 2 for n in ns], "k--", label="O(h^2)")
    ax[0].set_xlabel("segments")
    ax[0].legend()
    ax[1].loglog(ns, [x["seconds"] * 1e3 for x in r["single"]], "s-")
    ax[1].set_xlabel("segments")
    ax[1].set_ylabel("time (ms)")
    fig.savefig(d / "bench_rod.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
