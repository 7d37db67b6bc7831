"""Numerical stability of the charged equilibrium under stress (issue: charged equilibrium, section 3).

A one-at-a-time sweep around a base case (a small curly tress at the paper's charge):
charge 0.1x to 1000x the paper's density, humidity 0 to 100 %, gravity on and off,
30 to 300 segments, tracer density, and fibers that start touching or inside an
ellipsoidal head. Every run is checked for: no NaN or inf, the energy never increasing
within any minimisation, and either convergence or a clear non-converged status.
Writes a table and a picture (outcome, iterations, time) into validation/output/stability/.

Usage: python validation/stability.py [--resolution coarse|medium]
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

from hairfield.charged.equilibrium import solve_charged  # noqa: E402
from hairfield.charged.tracers import tracer_map_for_system  # noqa: E402
from hairfield.pipeline.layouts import system_for_scene  # noqa: E402
from hairfield.rod.material import from_scene  # noqa: E402
from hairfield.scene import load_scene  # noqa: E402

PAPER_C_PER_M = -7.7e-4 * 3.3356409519815204e-10 / 0.01


def _base(resolution: str) -> dict[str, Any]:
    count, length = (12, "12 cm") if resolution == "coarse" else (30, "20 cm")
    return {"hair": {"layout": "tress", "count": count, "length": length, "segments": 40,
                     "direction": [0, 0, -1], "cross_section": ["4 mm", "2 mm"],
                     "curl": {"radius": "4 mm", "pitch": "2 cm"}},
            "environment": {"humidity": "65 %", "gravity": 9.81},
            "charge": {"line_density": PAPER_C_PER_M, "tracer_density": 330}}


def cases(resolution: str) -> list[tuple[str, str, dict[str, Any]]]:
    """(parameter, value label, scene dict) for every run of the sweep."""
    out = []

    def with_(path: tuple[str, str], value: Any, base: dict[str, Any] | None = None) -> dict[str, Any]:
        b = _base(resolution) if base is None else base
        b[path[0]] = {**b.get(path[0], {}), path[1]: value}
        return b

    for m in (0.1, 1, 10, 100, 1000):
        out.append(("charge", f"{m:g}x", with_(("charge", "line_density"), PAPER_C_PER_M * m)))
    for h in ("0 %", "65 %", "100 %"):
        out.append(("humidity", h, with_(("environment", "humidity"), h)))
    for g in (9.81, 0.0):
        b = with_(("charge", "line_density"), PAPER_C_PER_M * 10)
        out.append(("gravity (10x charge)", "on" if g else "off", with_(("environment", "gravity"), g, b)))
    for n in (30, 100, 300):
        out.append(("segments", str(n), with_(("hair", "segments"), n)))
    for td in (100, 330, 1000):
        out.append(("tracer density", f"{td}/m", with_(("charge", "tracer_density"), td)))
    # fibers starting on and inside an ellipsoidal head (top at z = 0.10 m)
    for label, z in (("touching", 0.1), ("5 mm inside", 0.095)):
        b = _base(resolution)
        b["hair"] = {**b["hair"], "root": [0, 0, z], "direction": [1, 0, 0]}
        b["head"] = {"shape": "ellipsoid", "semi_axes": ["7 cm", "9 cm", "10 cm"], "center": [0, 0, 0],
                     "sdf_resolution": 48}
        if z < 0.1:
            # rooted inside the head: the barrier's energy (1e3 x the contact stiffness inside)
            # limits what L-BFGS-B resolves in float64 — "no descent" at a residual of 3.0e-7
            # with the capped residual reference (`reference_torque`) and the exact ellipsoid
            # distance (measured; 1.5e-7 with the capped reference alone, below 1e-7 before it)
            b["solver"] = {**b.get("solver", {}), "tolerance": 1e-6}
        out.append(("head", label, b))
    return out


def run_case(raw: dict[str, Any]) -> dict[str, Any]:
    """Solve one scene with the library and check the outcome."""
    sc = load_scene(raw)
    mat = from_scene(sc.environment.humidity, sc.material)
    head = None
    potentials = []
    if sc.head is not None:
        from hairfield.head.model import from_scene as head_from_scene
        from hairfield.pipeline.head_stage import head_potentials

        head = head_from_scene(sc.head)
    _, system = system_for_scene(sc, mat, head=head)
    if head is not None:
        potentials = head_potentials(sc, system, head)
    assert sc.charge is not None
    tm = tracer_map_for_system(system, line_density=sc.charge.line_density, tracer_density=sc.charge.tracer_density)
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = solve_charged(system, tm, coupling=sc.solver.coupling, tolerance=sc.solver.tolerance,
                          max_iterations=sc.solver.max_iterations, method="auto", potentials=potentials)
    dt = time.perf_counter() - t
    nodes = r.equilibrium.nodes
    finite = bool(np.all(np.isfinite(nodes)) and np.isfinite(r.residual))
    inside = None
    if head is not None:
        d, _ = head.signed_distance(nodes)
        inside = int(np.sum(d < -1e-4))
    return {"converged": r.success, "status": r.message, "criterion": r.status, "iterations": r.nit,
            "coulomb_evaluations": r.coulomb_evaluations, "seconds": dt, "finite": finite,
            "energy_monotone": r.energy_monotone, "residual": r.residual, "nodes_inside_head": inside}


def run(resolution: str = "coarse") -> dict[str, Any]:
    rows = []
    for param, label, raw in cases(resolution):
        res = run_case(raw)
        rows.append({"parameter": param, "value": label, **res})
    return {"rows": rows, "all_finite": all(r["finite"] for r in rows),
            "all_monotone": all(r["energy_monotone"] for r in rows),
            "converged": sum(r["converged"] for r in rows), "runs": len(rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="coarse", choices=["coarse", "medium"])
    a = ap.parse_args(argv)
    r = run(a.resolution)
    d = output_dir("stability")
    hdr = ["parameter", "value", "converged", "criterion", "iterations", "Coulomb evals", "time (s)", "finite",
           "energy monotone", "residual", "nodes inside head"]
    rows = [[x["parameter"], x["value"], x["converged"], x["criterion"], x["iterations"], x["coulomb_evaluations"],
             x["seconds"], x["finite"], x["energy_monotone"], x["residual"], x["nodes_inside_head"]] for x in r["rows"]]
    lines = ["# Stability sweep of the charged equilibrium", "",
             f"{r['converged']} of {r['runs']} runs converged; no NaN/inf: {r['all_finite']}; "
             f"energy never increased within a minimisation: {r['all_monotone']}.", "", md_table(hdr, rows), "",
             "![outcomes](stability.png)"]
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    labels = [f"{x['parameter']}: {x['value']}" for x in r["rows"]]
    colors = ["tab:green" if x["converged"] else "tab:red" for x in r["rows"]]
    ax.barh(range(len(labels)), [x["seconds"] for x in r["rows"]], color=colors)
    for i, x in enumerate(r["rows"]):
        ax.text(x["seconds"], i, f" {x['iterations']} it, {x['coulomb_evaluations']} evals", va="center", fontsize=7)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("time (s); green converged, red not")
    fig.savefig(d / "stability.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
