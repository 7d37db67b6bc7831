"""The half-scalp scene, uncharged and charged (scalp and fibers both charged): before and after.

The paper's second test case has about 65,000 fibers of 100 segments; charged at 330
tracers per metre that is 6.4 million charges, whose field the fmm3dpy wheel cannot
evaluate within this machine's 24 GB (see the Coulomb benchmark). This script runs the
same scene with fewer fibers (``--fibers``, default 2,000 at 50 segments), uncharged and
then charged with the paper's -7.7e-4 statC/cm (and 30 times that) on the fibers and a scalp charge Q_S of
the same sign (paper eq. 8; Q_S = -1e-12 C, our choice: the paper gives none), and
reports the change: how far the hair stands off the head, the tip spread, the mean
field at the tracers and the electric over gravitational force, with pictures from one
fixed camera.

Usage: python validation/half_scalp_charged.py [--fibers N] [--segments N] [--scenes charged ...]
       [--coulomb-tolerance T] [--max-outer N]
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

SURFACE_CHARGE = "-1e-12 C"


def _scene(fibers: int, segments: int, charged: bool, multiple: float = 1.0) -> dict[str, Any]:
    raw: dict[str, Any] = {
        "hair": {"layout": "scalp", "region": "half", "count": fibers, "length": "30 cm", "segments": segments,
                 "comb_direction": [0, -1, -1], "comb_angle": "60 deg", "seed": 0},
        "head": {"shape": "parametric", "sdf_resolution": 128, "contact_layer": "5 mm"},
        "environment": {"humidity": "65 %", "gravity": 9.81},
        "solver": {"tolerance": 1e-7, "max_iterations": 3000},
        "output": {"png": False},
    }
    if charged:
        raw["charge"] = {"line_density": f"{-7.7e-4 * multiple} statC/cm", "tracer_density": "330 /m"}
        raw["head"]["surface_charge"] = SURFACE_CHARGE
        raw["coulomb"] = {"method": "auto", "tolerance": 1e-4}
    return raw


def _metrics(res: Any, head_center: np.ndarray) -> dict[str, Any]:
    nodes = res.nodes
    r = np.linalg.norm(nodes - head_center, axis=2)
    s = res.summary
    return {"converged": res.converged, "seconds": s["timings"]["total"],
            "mean_node_radius_cm": float(np.nanmean(r) * 100), "max_node_radius_cm": float(np.nanmax(r) * 100),
            "tip_spread_cm": [v * 100 for v in s["tips"]["spread"]],
            "mean_field_kV_m": s.get("mean_field_at_tracers", 0.0) / 1e3,
            "electric_to_gravity": s.get("electric_to_gravity", 0.0),
            "coulomb_evaluations": s["solver"].get("coulomb_evaluations", 0)}


SCENES = {"uncharged": (False, 0.0), "charged": (True, 1.0), "charged_30x": (True, 30.0)}


def run(resolution: str = "coarse", fibers: int | None = None, segments: int | None = None,
        scenes: tuple[str, ...] = tuple(SCENES), coulomb_tolerance: float | None = None,
        max_outer: int | None = None) -> dict[str, Any]:
    warnings.simplefilter("ignore")
    nf = fibers or {"coarse": 300, "medium": 2000, "full": 5000}[resolution]
    ns = segments or {"coarse": 30, "medium": 50, "full": 100}[resolution]
    out: dict[str, Any] = {"fibers": nf, "segments": ns, "scenes": list(scenes)}
    runs = {}
    for name in scenes:
        charged, mult = SCENES[name]
        raw = _scene(nf, ns, charged, mult)
        if charged and coulomb_tolerance is not None:
            raw["coulomb"]["tolerance"] = coulomb_tolerance
        if max_outer is not None:
            raw["solver"]["max_outer"] = max_outer
        t = time.perf_counter()
        runs[name] = hairfield.run(raw)
        out[name] = {"wall": time.perf_counter() - t}
        out[name]["message"] = runs[name].summary["message"]
    center = np.nanmean(next(iter(runs.values())).nodes[:, 0], axis=0)  # the roots: the same in every run
    for name, res in runs.items():
        out[name].update(_metrics(res, center))
    out["_runs"] = runs
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fibers", type=int, default=2000)
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    ap.add_argument("--coulomb-tolerance", type=float, default=None, help="default the scene's 1e-4")
    ap.add_argument("--max-outer", type=int, default=None, help="outer iterations of the split coupling")
    a = ap.parse_args(argv)
    r = run("medium", a.fibers, a.segments, tuple(a.scenes), a.coulomb_tolerance, a.max_outer)
    d = output_dir("half_scalp_charged")
    keys = ["converged", "mean_node_radius_cm", "max_node_radius_cm", "mean_field_kV_m", "electric_to_gravity",
            "coulomb_evaluations", "wall"]
    lines = [f"# Half scalp, uncharged and charged ({r['fibers']:,} fibers, {r['segments']} segments, 30 cm)", "",
             f"Charged: -7.7e-4 statC/cm on the fibers (330 tracers/m), scalp charge Q_S = {SURFACE_CHARGE}. "
             "Radii are distances of the nodes from the centroid of the roots.", "",
             md_table(["scene", *keys], [[n, *[r[n][k] for k in keys]] for n in r["scenes"]]),
             "", "charged_30x: 30 times the paper's density on the fibers, same Q_S.", "",
             *[f"- {n}: {r[n]['message']}" for n in r["scenes"]], "",
             " ".join(f"![{n}]({n}.png)" for n in r["scenes"])]
    (d / "report.md").write_text("\n".join(lines) + "\n")
    allnodes = [x.nodes for x in r["_runs"].values()]
    lo = np.min([np.nanmin(n.reshape(-1, 3), axis=0) for n in allnodes], axis=0) - 0.01
    hi = np.max([np.nanmax(n.reshape(-1, 3), axis=0) for n in allnodes], axis=0) + 0.01
    for name, res in r["_runs"].items():
        render_fibers(d / f"{name}.png", res.nodes, title=f"half scalp, {name}", limits=(lo, hi))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
