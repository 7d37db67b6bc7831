"""Benchmark of the charged equilibrium: time against the accuracy of the final shape.

The charged curly tress at the paper's parameters (-7.7e-4 statC/cm, 330 tracers/m,
65 % RH), end to end through `hairfield.run`, and the deviation of the tip positions
from a tight reference as a function of
- the Coulomb engine and tolerance (reference: direct sum, solver tolerance 1e-9),
- the segment count (reference: the finest count of the sweep),
- the tracer density (reference: the highest density of the sweep),
which measures the paper's remark that more than two expansion terms make no visual
difference. Goal: the 300-fiber tress converged in under 30 s with the tips within
0.1 mm of the tight reference.

Usage: python validation/bench_charged.py [--resolution coarse|medium|full]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

import hairfield  # noqa: E402
from hairfield.scene import builtin_scene_path, load_scene  # noqa: E402

COUNTS = {"coarse": 30, "medium": 100, "full": 300}


def _scene(count: int, **over: Any) -> Any:
    sc = load_scene(builtin_scene_path("tress_charged"))
    hair = sc.hair.__class__(**{**sc.hair.__dict__, "count": count, "segments": over.pop("segments", 100)})
    coul = sc.coulomb.__class__(**{**sc.coulomb.__dict__, **{k: over.pop(k) for k in ("method", "tolerance") if k in over}})
    charge = sc.charge.__class__(**{**sc.charge.__dict__, **({"tracer_density": over.pop("tracer_density")}
                                                             if "tracer_density" in over else {})})
    solver = sc.solver.__class__(**{**sc.solver.__dict__, **({"tolerance": over.pop("solver_tolerance")}
                                                             if "solver_tolerance" in over else {})})
    assert not over, over
    return sc.replace(hair=hair, coulomb=coul, charge=charge, solver=solver, probes=())


def _tips(r: Any) -> np.ndarray:
    return r.nodes[:, -1]


def run(resolution: str = "coarse") -> dict[str, Any]:
    warnings.simplefilter("ignore")
    n = COUNTS[resolution]
    out: dict[str, Any] = {"fibers": n}
    t = time.perf_counter()
    default = hairfield.run(_scene(n))
    out["default"] = {"seconds": time.perf_counter() - t, "converged": default.converged,
                      "evaluations": default.summary["solver"]["coulomb_evaluations"],
                      "coupling_criterion": default.summary["solver"]["criterion"],
                      "mean_field": default.summary.get("mean_field_at_tracers"),
                      "electric_to_gravity": default.summary.get("electric_to_gravity")}
    t = time.perf_counter()
    ref = hairfield.run(_scene(n, method="direct", solver_tolerance=1e-9))
    out["reference"] = {"seconds": time.perf_counter() - t, "converged": ref.converged}
    rows = []
    engines = [("mixed", 1e-6), ("fmm", 1e-2), ("fmm", 1e-3), ("fmm", 1e-6)]
    for method, tol in engines:
        t = time.perf_counter()
        r = hairfield.run(_scene(n, method=method, tolerance=tol))
        rows.append({"method": method, "tolerance": tol, "seconds": time.perf_counter() - t, "converged": r.converged,
                     "tip_deviation_mm": float(np.abs(_tips(r) - _tips(ref)).max() * 1e3),
                     "evaluations": r.summary["solver"]["coulomb_evaluations"]})
    out["engines"] = rows
    out["default"]["tip_deviation_mm"] = float(np.abs(_tips(default) - _tips(ref)).max() * 1e3)
    segs = [50, 100, 200] if resolution != "coarse" else [50, 100]
    runs = {s: hairfield.run(_scene(n, segments=s)) for s in segs}
    out["segments"] = [{"segments": s, "converged": r.converged,
                        "tip_deviation_mm": float(np.abs(_tips(r) - _tips(runs[segs[-1]])).max() * 1e3)}
                       for s, r in runs.items()]
    dens = [100, 330, 1000] if resolution != "coarse" else [100, 330]
    druns = {d: hairfield.run(_scene(n, tracer_density=d)) for d in dens}
    out["tracer_density"] = [{"tracer_density": d, "converged": r.converged,
                              "tip_deviation_mm": float(np.abs(_tips(r) - _tips(druns[dens[-1]])).max() * 1e3)}
                             for d, r in druns.items()]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="full", choices=list(COUNTS))
    a = ap.parse_args(argv)
    r = run(a.resolution)
    d = output_dir("bench_charged")
    df = r["default"]
    lines = [f"# Charged tress benchmark ({r['fibers']} fibers, 100 segments, paper's charge)", "",
             f"Default scene (`hairfield/scenes/tress_charged.toml`, coupling auto, engine auto): "
             f"{df['seconds']:.1f} s end to end, converged {df['converged']}, {df['evaluations']} Coulomb evaluations "
             f"({df['coupling_criterion']}); tips within {df['tip_deviation_mm']:.3g} mm of the tight reference "
             f"(direct sum, solver tolerance 1e-9, {r['reference']['seconds']:.1f} s). Mean |E| at the tracers "
             f"{(df['mean_field'] or 0) / 1e3:.2f} kV/m; electric / gravitational force {df['electric_to_gravity']:.4f}.",
             "", "## Coulomb engine and tolerance", "",
             md_table(["method", "tolerance", "time (s)", "Coulomb evals", "max tip deviation (mm)", "converged"],
                      [[x["method"], x["tolerance"], x["seconds"], x["evaluations"], x["tip_deviation_mm"],
                        x["converged"]] for x in r["engines"]]),
             "", "## Segment count (against the finest)", "",
             md_table(["segments", "max tip deviation (mm)", "converged"],
                      [[x["segments"], x["tip_deviation_mm"], x["converged"]] for x in r["segments"]]),
             "", "## Tracer density (against the highest)", "",
             md_table(["tracers / m", "max tip deviation (mm)", "converged"],
                      [[x["tracer_density"], x["tip_deviation_mm"], x["converged"]] for x in r["tracer_density"]])]
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5), constrained_layout=True)
    for x in r["engines"]:
        ax.loglog(x["seconds"], max(x["tip_deviation_mm"], 1e-6), "o")
        ax.annotate(f"{x['method']} {x['tolerance']:g}", (x["seconds"], max(x["tip_deviation_mm"], 1e-6)), fontsize=7)
    ax.axhline(0.1, color="k", ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("max tip deviation (mm)")
    fig.savefig(d / "bench_charged.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
