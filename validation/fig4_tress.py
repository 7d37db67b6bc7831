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

Pictures as the run's own fibers.png (`hairfield.io.render.render_fibers`): coloured by
|E| at the fibers (log scale, kV/m), the uncharged rest state beside the charged tress,
front, side and from below, the four scenes from one camera and on one |E| scale, titles with the charge,
humidity and mean |E|. ``--no-curve`` runs the four scenes alone (their table and
pictures; at full resolution about 2-3 min on 2 cores), without the charge curve and the
steps test (which take longer: seven or more charged runs up to 100x the charge).

Usage: python validation/fig4_tress.py [--resolution coarse|medium|full] [--workers N] [--no-curve]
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
from _common import draw_run, md_table, output_dir, run_picture_data, value_limits  # noqa: E402

import hairfield  # noqa: E402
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


def _charge_curve(resolution: str, multiples: list[int], out: Path, *, workers: int = 0,
                  picture: Path | None = None) -> tuple[list, np.ndarray]:
    """The spread against the charge as a sweep (hairfield.pipeline.sweep) over charge.line_density.

    Each point is a run folder under ``out/points/``; its numbers come from its
    summary.json and fibers.npz. Returns the curve (one dict per multiple, in order) and
    the nodes of the strongest charge. ``workers=0`` runs the points one after another
    in this process; more runs them on a Dask LocalCluster of that many workers.
    `picture`: the strongest charge drawn there (`draw_run`).
    """
    base = _scene(resolution, multiple=multiples[0])
    base["output"] = {"vtp": True, "png": False}  # fibers.npz, summary.json; fibers.vtp's |E| for the picture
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
    if picture is not None and curve:
        draw_run(picture, out / "points" / sw.points[-1].key,
                 name=f"curly tress ({SIZES[resolution][0]} fibers) at {multiples[-1]}x the paper's charge")
    return curve, nodes


def run(resolution: str = "coarse", curve_resolution: str | None = None, *, workers: int = 0,
        curve: bool = True, pictures: Path | None = None) -> dict[str, Any]:
    """The four scenes at `resolution`; the charge curve (a sweep) and the steps test at `curve_resolution`.

    ``workers`` is the charge curve's: 0 runs its points in this process, N > 0 on a
    Dask LocalCluster of N single-threaded workers. ``curve=False``: the four scenes
    alone. `pictures`: a folder for ``scene{i}.png`` (the four scenes from one camera, one |E| scale)
    and ``strong.png`` (the curve's strongest charge), drawn by `draw_run`.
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
    with tempfile.TemporaryDirectory(prefix="fig4_scenes_") as tmp:
        for i, (name, raw) in enumerate(scenes.items()):
            raw["output"] = {"vtp": True, "png": False}  # the pictures below, from one camera
            t = time.perf_counter()
            r = hairfield.run(raw, Path(tmp) / f"scene{i}")
            runs[name] = r
            results[name] = _metrics(r.summary, r.nodes)
            results[name]["wall"] = time.perf_counter() - t
        results["_runs"] = runs
        if pictures is not None:
            parts = [a for run in runs.values() for a in (run.nodes, run.rest_nodes) if a is not None]
            lo = np.min([np.nanmin(n.reshape(-1, 3), axis=0) for n in parts], axis=0) - 0.01
            hi = np.max([np.nanmax(n.reshape(-1, 3), axis=0) for n in parts], axis=0) + 0.01
            data = [run_picture_data(Path(tmp) / f"scene{i}") for i in range(len(runs))]
            scale = value_limits(data)
            for i, d in enumerate(data):
                draw_run(pictures / f"scene{i}.png", d, name=f"curly tress ({SIZES[resolution][0]} fibers)",
                         limits=(lo, hi), values_range=scale)
    if not curve:
        return results
    multiples = {"coarse": [1, 10, 30, 100], "medium": [1, 3, 10, 17, 30, 100],
                 "full": [1, 3, 10, 17, 30, 60, 100]}[curve_resolution]
    with tempfile.TemporaryDirectory(prefix="fig4_curve_") as tmp:
        curve, results["_strong_nodes"] = _charge_curve(curve_resolution, multiples, Path(tmp), workers=workers,
                                                        picture=None if pictures is None else pictures / "strong.png")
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
    ap.add_argument("--no-curve", action="store_true",
                    help="the four scenes alone (their table and pictures), no charge curve or steps test")
    a = ap.parse_args(argv)
    d = output_dir("fig4_tress")
    r = run(a.resolution, a.curve_resolution, workers=a.workers, curve=not a.no_curve, pictures=d)
    keys = ["converged", "spread_x_cm", "spread_y_cm", "tip_mean_z_cm", "mean_field_kV_m", "electric_to_gravity",
            "coulomb_evaluations", "wall"]
    names = [k for k in r if not k.startswith("_") and isinstance(r[k], dict) and "spread_x_cm" in r[k]]
    count, segments, length = SIZES[a.resolution]
    lines = [f"# Fig. 4 experiments: curly tress ({count} fibers, {segments} segments, {length})", "",
             f"Paper's charge {PAPER_LINE_DENSITY} = {PAPER_C_PER_M:.4g} C/m per fiber, 330 tracers/m.", "",
             md_table(["scene", *keys], [[n, *[r[n][k] for k in keys]] for n in names]), "",
             "Pictures (one camera, one |E| scale): "
             + ", ".join(f"scene{i}.png ({n})" for i, n in enumerate(names)) + ".", ""]
    if "curve" in r:
        cn, cs, cl = SIZES[r["curve_resolution"]]
        lines += [f"## Spread against charge (multiples of the paper's density, 65 % RH; {cn} fibers, {cs} segments, "
                  f"{cl})", "",
                  md_table(["multiple", "spread x (cm)", "spread y (cm)", "tip z (cm)", "mean |E| (kV/m)", "F_el / F_g",
                            "converged", "time (s)"],
                           [[c["multiple"], c["spread_x_cm"], c["spread_y_cm"], c["tip_mean_z_cm"],
                             c["mean_field_kV_m"], c["electric_to_gravity"], c["converged"], c["seconds"]]
                            for c in r["curve"]]), "",
                  f"Pictures: spread_vs_charge.png, strong.png ({r['curve'][-1]['multiple']}x the paper's charge).", ""]
        st = r["steps"]
        lines += [f"## One charging step against five ({st['multiple']}x the paper's charge)", "",
                  md_table(["", "spread x (cm)", "spread y (cm)", "x/y ratio", "converged"],
                           [[k, st[k]["spread_x_cm"], st[k]["spread_y_cm"], st[k]["spread_ratio"], st[k]["converged"]]
                            for k in ("one", "five")]),
                  "", f"Largest tip difference between the two: {st['max_tip_difference_mm']:.3g} mm. "
                  f"Uncharged x/y spread ratio: {r[names[0]]['spread_ratio']:.3f}.", ""]
        _spread_plot(d / "spread_vs_charge.png", r["curve"], title=f"curly tress, {cn} fibers x {cs} segments, "
                     f"{cl}, 65 % RH")
    (d / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def _spread_plot(path: Path, curve: list[dict[str, Any]], *, title: str) -> None:
    """The tip spread and the electric over gravitational force against the charge."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8), constrained_layout=True)
    m = [c["multiple"] for c in curve]
    ax.semilogx(m, [c["spread_x_cm"] for c in curve], "o-", label="tip spread x (RMS)")
    ax.semilogx(m, [c["spread_y_cm"] for c in curve], "s-", label="tip spread y (RMS)")
    ax2 = ax.twinx()
    ax2.semilogx(m, [c["electric_to_gravity"] for c in curve], "k--", label="F_el / F_g (right axis)")
    ax2.axhline(1.0, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel("charge / the paper's charge (-7.7e-4 statC/cm per fiber)")
    ax.set_ylabel("tip spread (cm)")
    ax2.set_ylabel("electric / gravitational force")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
