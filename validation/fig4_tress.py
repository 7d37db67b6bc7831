"""The paper's Fig. 4 experiments on the curly tress, and the charge at which it flies apart.

Scenes (paper Sec. 4): the curly tress (300 fibers, 100 segments, 30 cm, elliptic
cross-section) uncharged; charged with the paper's -7.7e-4 statC/cm at 25 degC and
65 % RH; the same at 100 % RH; charged without gravity. For each: a PNG from a fixed
camera and the numbers (tress spread, tip positions, mean field at the tracers, electric
over gravitational force). Then the spread against the charge (multiples of the
paper's density), and the paper's claim on charging in one step against n steps,
tested with a symmetry metric: the ratio of the tip spreads along the two
cross-section axes (against the same ratio uncharged), and the largest tip difference
between the two end states.

Usage: python validation/fig4_tress.py [--resolution coarse|medium|full]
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
from hairfield.io.render import render_fibers  # noqa: E402

PAPER_LINE_DENSITY = "-7.7e-4 statC/cm"
PAPER_C_PER_M = -7.7e-4 * 3.3356409519815204e-10 / 0.01

SIZES = {"coarse": (40, 40, "15 cm"), "medium": (100, 100, "30 cm"), "full": (300, 100, "30 cm")}


def _scene(resolution: str, *, multiple: float = 0.0, humidity: str = "65 %", gravity: float = 9.81,
           steps: int = 1) -> dict[str, Any]:
    count, segments, length = SIZES[resolution]
    raw: dict[str, Any] = {
        "hair": {"layout": "tress", "count": count, "length": length, "segments": segments,
                 "direction": [0, 0, -1], "cross_section": ["5 mm", "2.5 mm"],
                 "curl": {"radius": "5 mm", "pitch": "2 cm"}},
        "environment": {"humidity": humidity, "gravity": gravity},
        "coulomb": {"method": "auto", "tolerance": 1e-6},
        "solver": {"tolerance": 1e-7, "max_iterations": 4000},
    }
    if multiple:
        raw["charge"] = {"line_density": PAPER_C_PER_M * multiple, "tracer_density": "330 /m", "steps": steps}
    return raw


def _metrics(res: hairfield.pipeline.RunResult) -> dict[str, Any]:
    s = res.summary
    nodes = res.nodes
    tips = nodes[:, -1]
    out = {
        "converged": s["converged"], "seconds": s["timings"]["total"],
        "spread_x_cm": s["tips"]["spread"][0] * 100, "spread_y_cm": s["tips"]["spread"][1] * 100,
        "tip_mean_z_cm": s["tips"]["mean"][2] * 100,
        "tip_radius_max_cm": float(np.max(np.linalg.norm(tips[:, :2] - tips[:, :2].mean(0), axis=1))) * 100,
        "mean_field_kV_m": s.get("mean_field_at_tracers", 0.0) / 1e3,
        "electric_to_gravity": s.get("electric_to_gravity", 0.0),
        "coulomb_evaluations": s["solver"].get("coulomb_evaluations", 0),
        "iterations": s["solver"]["iterations"],
    }
    out["spread_ratio"] = out["spread_x_cm"] / out["spread_y_cm"]
    return out


def run(resolution: str = "coarse", curve_resolution: str | None = None) -> dict[str, Any]:
    """The four scenes at `resolution`; the charge curve and the steps test at `curve_resolution`."""
    warnings.simplefilter("ignore")
    curve_resolution = curve_resolution or resolution
    results: dict[str, Any] = {"resolution": resolution, "curve_resolution": curve_resolution}
    scenes = {
        "uncharged, 65 % RH": _scene(resolution),
        "charged, 65 % RH": _scene(resolution, multiple=1),
        "charged, 100 % RH": _scene(resolution, multiple=1, humidity="100 %"),
        "charged, no gravity": _scene(resolution, multiple=1, gravity=0.0),
    }
    runs = {}
    for name, raw in scenes.items():
        t = time.perf_counter()
        r = hairfield.run(raw)
        runs[name] = r
        results[name] = _metrics(r)
        results[name]["wall"] = time.perf_counter() - t
    results["_runs"] = runs
    multiples = {"coarse": [1, 10, 30, 100], "medium": [1, 3, 10, 17, 30, 100],
                 "full": [1, 3, 10, 17, 30, 60, 100]}[curve_resolution]
    curve = []
    for m in multiples:
        r = hairfield.run(_scene(curve_resolution, multiple=m))
        met = _metrics(r)
        curve.append({"multiple": m, **{k: v for k, v in met.items() if not k.startswith("_")}})
        if m == max(multiples):
            results["_strong"] = r
    results["curve"] = curve
    strong = 30
    one = hairfield.run(_scene(curve_resolution, multiple=strong, steps=1))
    many = hairfield.run(_scene(curve_resolution, multiple=strong, steps=5))
    results["steps"] = {"multiple": strong, "one": _metrics(one), "five": _metrics(many),
                        "max_tip_difference_mm": float(np.abs(one.nodes[:, -1] - many.nodes[:, -1]).max() * 1e3)}
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="full", choices=list(SIZES))
    ap.add_argument("--curve-resolution", default="medium", choices=list(SIZES))
    a = ap.parse_args(argv)
    r = run(a.resolution, a.curve_resolution)
    d = output_dir("fig4_tress")
    keys = ["converged", "spread_x_cm", "spread_y_cm", "tip_mean_z_cm", "mean_field_kV_m", "electric_to_gravity",
            "coulomb_evaluations", "wall"]
    names = [k for k in r if not k.startswith("_") and isinstance(r[k], dict) and "spread_x_cm" in r[k]]
    count, segments, length = SIZES[a.resolution]
    lines = [f"# Fig. 4 experiments: curly tress ({count} fibers, {segments} segments, {length})", "",
             f"Paper's charge {PAPER_LINE_DENSITY} = {PAPER_C_PER_M:.4g} C/m per fiber, 330 tracers/m.", "",
             md_table(["scene", *keys], [[n, *[r[n][k] for k in keys]] for n in names]), "",
             f"## Spread against charge (multiples of the paper's density, 65 % RH; {SIZES[r['curve_resolution']][0]} "
             f"fibers, {SIZES[r['curve_resolution']][1]} segments, {SIZES[r['curve_resolution']][2]})", "",
             md_table(["multiple", "spread x (cm)", "spread y (cm)", "tip z (cm)", "mean |E| (kV/m)", "F_el / F_g",
                       "converged", "time (s)"],
                      [[c["multiple"], c["spread_x_cm"], c["spread_y_cm"], c["tip_mean_z_cm"], c["mean_field_kV_m"],
                        c["electric_to_gravity"], c["converged"], c["seconds"]] for c in r["curve"]]), ""]
    st = r["steps"]
    lines += [f"## One charging step against five ({st['multiple']}x the paper's charge)", "",
              md_table(["", "spread x (cm)", "spread y (cm)", "x/y ratio", "converged"],
                       [[k, st[k]["spread_x_cm"], st[k]["spread_y_cm"], st[k]["spread_ratio"], st[k]["converged"]]
                        for k in ("one", "five")]),
              "", f"Largest tip difference between the two: {st['max_tip_difference_mm']:.3g} mm. "
              f"Uncharged x/y spread ratio: {r[names[0]]['spread_ratio']:.3f}.", ""]
    (d / "report.md").write_text("\n".join(lines) + "\n")
    # pictures from one fixed camera
    allnodes = [run.nodes for run in r["_runs"].values()]
    lo = np.min([np.nanmin(n.reshape(-1, 3), axis=0) for n in allnodes], axis=0) - 0.01
    hi = np.max([np.nanmax(n.reshape(-1, 3), axis=0) for n in allnodes], axis=0) + 0.01
    for i, (name, res) in enumerate(r["_runs"].items()):
        render_fibers(d / f"scene{i}.png", res.nodes, title=name, limits=(lo, hi))
    render_fibers(d / "strong.png", r["_strong"].nodes, title=f"{r['curve'][-1]['multiple']}x the paper's charge")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5), constrained_layout=True)
    m = [c["multiple"] for c in r["curve"]]
    ax.semilogx(m, [c["spread_x_cm"] for c in r["curve"]], "o-", label="spread x")
    ax.semilogx(m, [c["spread_y_cm"] for c in r["curve"]], "s-", label="spread y")
    ax2 = ax.twinx()
    ax2.semilogx(m, [c["electric_to_gravity"] for c in r["curve"]], "k--", label="F_el/F_g")
    ax.set_xlabel("charge / paper's charge")
    ax.set_ylabel("tip spread (cm)")
    ax2.set_ylabel("electric / gravitational force")
    ax.legend(loc="upper left")
    fig.savefig(d / "spread_vs_charge.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
