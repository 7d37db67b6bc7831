"""The paper's Fig. 4 experiments on the curly tress, and the charge at which it flies apart.

Scenes (paper Sec. 4): the curly tress (300 fibers, 100 segments, 30 cm, elliptic
cross-section) uncharged; charged with the paper's -7.7e-4 statC/cm at 25 degC and
65 % RH; the same at 100 % RH; charged without gravity. For each: a PNG from a fixed
camera and the numbers (tress spread, tip positions, mean field at the tracers, electric
over gravitational force). Then the spread against the charge (multiples of the
paper's density; a sweep over charge.line_density, hairfield.pipeline.sweep), and the
paper's claim on charging in one step against n steps, tested with a symmetry metric:
the ratio of the tip spreads along the two cross-section axes (against the same ratio
uncharged), and the largest tip difference between the two end states.

Usage: python validation/fig4_tress.py [--resolution coarse|medium|full] [--workers N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

import hairfield  # noqa: E402
from hairfield.io.render import render_fibers  # noqa: E402
from hairfield.pipeline.sweep import complete_run, load_sweep, run_sweep  # noqa: E402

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


def _metrics(summary: dict[str, Any], nodes: np.ndarray) -> dict[str, Any]:
    """The numbers of one run from its summary (summary.json) and its nodes (F, n+1, 3) m."""
    s = summary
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


def _charge_curve(resolution: str, multiples: list[int], out: Path, *, workers: int = 0) -> tuple[list, np.ndarray]:
    """The spread against the charge as a sweep (hairfield.pipeline.sweep) over charge.line_density.

    Each point is a run folder under ``out/points/``; its numbers come from its
    summary.json and fibers.npz. Returns the curve (one dict per multiple, in order) and
    the nodes of the strongest charge. ``workers=0`` runs the points one after another
    in this process; more runs them on a Dask LocalCluster of that many workers.
    """
    base = _scene(resolution, multiple=multiples[0])
    base["output"] = {"vtp": False, "png": False}  # fibers.npz and summary.json are all we read
    sw = load_sweep({"base": base, "axes": {"charge.line_density": [PAPER_C_PER_M * m for m in multiples]}})
    res = run_sweep(sw, out, workers=workers)
    curve, nodes = [], np.empty((0, 0, 3))
    for m, p, pr in zip(multiples, sw.points, res.points, strict=True):
        folder = out / "points" / p.key
        summary = complete_run(folder)
        if summary is None:  # a failed point leaves no run folder (a non-converged one does)
            raise RuntimeError(f"charge curve point {m}x the paper's charge failed: {pr.message}")
        with np.load(folder / "fibers.npz") as f:
            nodes = f["nodes"]
        curve.append({"multiple": m, **_metrics(summary, nodes)})
    return curve, nodes


def run(resolution: str = "coarse", curve_resolution: str | None = None, *, workers: int = 0) -> dict[str, Any]:
    """The four scenes at `resolution`; the charge curve (a sweep) and the steps test at `curve_resolution`.

    ``workers`` is the charge curve's: 0 runs its points in this process, N > 0 on a
    Dask LocalCluster of N single-threaded workers.
    """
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
        results[name] = _metrics(r.summary, r.nodes)
        results[name]["wall"] = time.perf_counter() - t
    results["_runs"] = runs
    multiples = {"coarse": [1, 10, 30, 100], "medium": [1, 3, 10, 17, 30, 100],
                 "full": [1, 3, 10, 17, 30, 60, 100]}[curve_resolution]
    with tempfile.TemporaryDirectory(prefix="fig4_curve_") as tmp:
        curve, results["_strong_nodes"] = _charge_curve(curve_resolution, multiples, Path(tmp), workers=workers)
    results["curve"] = curve
    strong = 30
    one = hairfield.run(_scene(curve_resolution, multiple=strong, steps=1))
    many = hairfield.run(_scene(curve_resolution, multiple=strong, steps=5))
    results["steps"] = {"multiple": strong, "one": _metrics(one.summary, one.nodes),
                        "five": _metrics(many.summary, many.nodes),
                        "max_tip_difference_mm": float(np.abs(one.nodes[:, -1] - many.nodes[:, -1]).max() * 1e3)}
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="full", choices=list(SIZES))
    ap.add_argument("--curve-resolution", default="medium", choices=list(SIZES))
    ap.add_argument("--workers", type=int, default=0,
                    help="the charge curve's sweep: 0 in this process (default), N on a Dask LocalCluster")
    a = ap.parse_args(argv)
    r = run(a.resolution, a.curve_resolution, workers=a.workers)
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
    render_fibers(d / "strong.png", r["_strong_nodes"], title=f"{r['curve'][-1]['multiple']}x the paper's charge")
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
