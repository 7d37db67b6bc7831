"""The paper's Fig. 3 (right): Coulomb field time and error against tolerance, on the tress.

The 300-fiber curly tress of the built-in scene hangs under gravity (its equilibrium);
tracers at 330 per metre (29,700) carry the paper's -7.7e-4 statC/cm. For every engine
(`hairfield.coulomb`: float64 direct sum, mixed-precision direct sum, the fmm3dpy wheel
at several eps) we measure the wall time and the field error against the float64
direct sum, all in one run:

- mean direction deviation (rad), the paper's measure (1e-2 rad with two expansion
  terms down to 1e-9 rad);
- largest and mean relative magnitude error (the paper: largest mean deviation 0.3 %);
- relative L2 error and the largest pointwise error over the RMS field (the
  tolerance's measure in hairfield).

It also reports what the close-pair regularisation does on this geometry.

Usage: python validation/fig3_fmm_accuracy.py [--resolution coarse|full] [--goal-only]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402
from _common import timed as _timed  # noqa: E402

from hairfield import constants
from hairfield.charged.tracers import tracer_map_for_system  # noqa: E402
from hairfield.coulomb import engine as coulomb  # noqa: E402

#: the paper's line charge, -7.7e-4 statC/cm in C/m (hair_properties.md)
LINE_DENSITY = -7.7e-4 * 3.33564e-10 * 100.0


def tress_tracers() -> tuple[np.ndarray, np.ndarray]:
    """Tracer positions (29,700, 3) and charges of the built-in tress at equilibrium."""
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.pipeline.planning import resolve_scene
    from hairfield.rod.statics import solve_equilibrium

    sc = resolve_scene(None)
    from hairfield.rod.material import from_scene

    _, system = system_for_scene(sc, from_scene(sc.environment.humidity, sc.material))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        eq = solve_equilibrium(system, tolerance=sc.solver.tolerance)
    tm = tracer_map_for_system(system, line_density=LINE_DENSITY, tracer_density=330.0)
    return tm.positions(eq.nodes), tm.charges


def plummer_field(x: np.ndarray, q: np.ndarray, a: float) -> np.ndarray:
    """Field with Plummer softening, k q d / (r^2 + a^2)^(3/2) (for comparison only), V/m."""
    import numba

    @numba.njit(parallel=True, fastmath=True, cache=False)
    def kern(x, q, a2, out):
        n = x.shape[0]
        for i in numba.prange(n):
            fx = 0.0
            fy = 0.0
            fz = 0.0
            for j in range(n):
                dx = x[i, 0] - x[j, 0]
                dy = x[i, 1] - x[j, 1]
                dz = x[i, 2] - x[j, 2]
                r2 = dx * dx + dy * dy + dz * dz + a2
                w = q[j] / (r2 * np.sqrt(r2))
                fx += w * dx
                fy += w * dy
                fz += w * dz
            out[i, 0] = fx
            out[i, 1] = fy
            out[i, 2] = fz

    out = np.empty_like(x)
    kern(np.ascontiguousarray(x), q, a * a, out)
    return out * constants.K_COULOMB


def errors(e: np.ndarray, e0: np.ndarray) -> dict[str, float]:
    """Field errors of `e` against the reference `e0`, both (N, 3)."""
    m0 = np.linalg.norm(e0, axis=1)
    m = np.linalg.norm(e, axis=1)
    # angle by atan2(|e x e0|, e . e0): arccos of a rounded cosine floors at 1e-8 rad
    ang = np.arctan2(np.linalg.norm(np.cross(e, e0), axis=1), np.einsum("ij,ij->i", e, e0))
    d = np.linalg.norm(e - e0, axis=1)
    rms = float(np.sqrt(np.mean(m0**2)))
    return {
        "direction_rad": float(np.mean(ang)),
        "magnitude_max": float(np.max(np.abs(m - m0) / m0)),
        "magnitude_mean": float(np.mean(np.abs(m - m0) / m0)),
        "l2": float(np.linalg.norm(e - e0) / np.linalg.norm(e0)),
        "max_over_rms": float(d.max() / rms),
    }


#: issue 3's goal on the tress: the field to 1e-6 in at most this wall time on 2 cores, s
GOAL_SECONDS = 0.2


def goal_1e6(x: np.ndarray, q: np.ndarray, e0: np.ndarray, repeat: int) -> dict:
    """The tress field at 1e-6 on 2 threads: mixed, direct and fmm3dpy timed side by side.

    The engines take turns `repeat` times (fmm3dpy, 3 s a call, in the first three
    turns only), so that a change of the machine's load hits them alike; each reports
    its best wall time. `e0` is the float64 reference.
    """
    calls = {
        "mixed": lambda: coulomb.evaluate(x, q, method="mixed", tolerance=1e-6, threads=2),
        "direct": lambda: coulomb.evaluate(x, q, method="direct", threads=2),
        "fmm": lambda: coulomb.evaluate(x, q, method="fmm", tolerance=1e-6),
    }
    load = [os.getloadavg()[0]]
    best = {m: float("inf") for m in calls}
    err: dict[str, dict[str, float]] = {}
    for turn in range(repeat):
        for m, fn in calls.items():
            if m == "fmm" and turn >= 3:
                continue
            t, (_, e) = _timed(fn, 1)
            best[m] = min(best[m], t)
            err[m] = errors(e, e0)
    load.append(os.getloadavg()[0])
    return {
        "seconds": best,
        "errors": err,
        "repeat": repeat,
        "load": load,
        "goal_seconds": GOAL_SECONDS,
        "met": best["mixed"] <= GOAL_SECONDS and err["mixed"]["max_over_rms"] <= 1e-6,
    }


def _goal_lines(g: dict, n: int) -> list[str]:
    """The markdown section of the 1e-6 goal (`goal_1e6`'s result) for n tracers."""
    return [
        "## Goal: the tress field to 1e-6 in at most 0.2 s on 2 cores",
        "",
        f"{n:,} tracers. Best of {g['repeat']} turns each (fmm3dpy: of {min(3, g['repeat'])}), the engines "
        f"alternating, load average {g['load'][0]:.1f} before and {g['load'][1]:.1f} after: "
        + "; ".join(
            f"{name} {g['seconds'][m]:.3f} s (max err / rms {g['errors'][m]['max_over_rms']:.1e}, "
            f"L2 {g['errors'][m]['l2']:.1e})"
            for m, name in (("mixed", "mixed"), ("direct", "direct float64"), ("fmm", "fmm3dpy eps 1e-6"))
        )
        + f". Goal {'met' if g['met'] else 'not met'}: mixed is "
        f"{g['seconds']['direct'] / g['seconds']['mixed']:.1f}x faster than direct and "
        f"{g['seconds']['fmm'] / g['seconds']['mixed']:.1f}x faster than fmm3dpy at 1e-6.",
    ]


def run(resolution: str = "coarse") -> dict:
    full = resolution != "coarse"
    repeat = 3 if full else 1
    load0 = os.getloadavg()[0]
    x, q = tress_tracers()
    n = len(q)
    # warm the compiled kernels (numba cache) outside the timings
    for m in ("direct", "mixed"):
        coulomb.evaluate(x[:100], q[:100], method=m)
    t_ref, (p0, e0) = _timed(lambda: coulomb.evaluate(x, q, method="direct"), repeat)
    rows = [
        {
            "engine": "direct float64",
            "method": "direct",
            "tolerance": None,
            "threads": 2,
            "seconds": t_ref,
            **errors(e0, e0),
        }
    ]
    t1, (_, e1) = _timed(lambda: coulomb.evaluate(x, q, method="direct", threads=1), 1)
    rows.append(
        {
            "engine": "direct float64",
            "method": "direct",
            "tolerance": None,
            "threads": 1,
            "seconds": t1,
            **errors(e1, e0),
        }
    )
    for th in (2, 1):
        tm, (_, em) = _timed(lambda th=th: coulomb.evaluate(x, q, method="mixed", threads=th), repeat)
        rows.append(
            {
                "engine": "mixed float32/64 (symmetric)",
                "method": "mixed",
                "tolerance": None,
                "threads": th,
                "seconds": tm,
                **errors(em, e0),
            }
        )
    eps_list = [1e-2, 1e-3, 1e-4, 1e-6, 1e-8, 1e-10] if full else [1e-2, 1e-3, 1e-6, 1e-9]
    for eps in eps_list:
        tf, (_, ef) = _timed(lambda eps=eps: coulomb.evaluate(x, q, method="fmm", tolerance=eps), repeat)
        rows.append(
            {
                "engine": "fmm3dpy wheel",
                "method": "fmm",
                "tolerance": eps,
                "threads": 1,
                "seconds": tf,
                **errors(ef, e0),
            }
        )
    coulomb.evaluate(x[:100], q[:100], method="tree", tolerance=1e-3)
    for eps in [1e-2, 1e-3, 1e-4] if full else [1e-2, 1e-3]:
        tt, (_, et) = _timed(lambda eps=eps: coulomb.evaluate(x, q, method="tree", tolerance=eps), repeat)
        rows.append(
            {
                "engine": "hairfield treecode",
                "method": "tree",
                "tolerance": eps,
                "threads": 2,
                "seconds": tt,
                **errors(et, e0),
            }
        )
    goal = goal_1e6(x, q, e0, 10 if full else 2)
    info: dict = {}
    coulomb.evaluate(x, q, method="auto", tolerance=1e-6, info=info)
    # regularisation on this geometry
    _, eb = coulomb.evaluate(x, q, method="direct", regularisation=0.0)
    mag0 = np.linalg.norm(e0, axis=1)
    magb = np.linalg.norm(eb, axis=1)
    changed = np.linalg.norm(e0 - eb, axis=1) / magb
    from scipy.spatial import cKDTree

    t = time.perf_counter()
    npairs = len(cKDTree(x).query_pairs(coulomb.DEFAULT_REGULARISATION))
    t_kd = time.perf_counter() - t
    nn = cKDTree(x).query(x, k=2)[0][:, 1]
    ep = plummer_field(x, q, coulomb.DEFAULT_REGULARISATION)
    changed_plummer = np.linalg.norm(ep - eb, axis=1) / magb
    reg = {
        "plummer_fraction_changed_1pct": float(np.mean(changed_plummer > 0.01)),
        "plummer_max_over_mean": float(np.linalg.norm(ep, axis=1).max() / np.linalg.norm(ep, axis=1).mean()),
        "radius": coulomb.DEFAULT_REGULARISATION,
        "mean_field": float(mag0.mean()),
        "max_over_mean": float(mag0.max() / mag0.mean()),
        "bare_mean_field": float(magb.mean()),
        "bare_max_over_mean": float(magb.max() / magb.mean()),
        "close_pairs": int(npairs),
        "kdtree_seconds": t_kd,
        "fraction_changed_1pct": float(np.mean(changed > 0.01)),
        "closest_pair": float(nn.min()),
        "fraction_with_neighbour_within_radius": float(np.mean(nn < coulomb.DEFAULT_REGULARISATION)),
    }
    return {
        "tracers": n,
        "rows": rows,
        "auto_1e6": info["method"],
        "auto_1e6_seconds": info["seconds"],
        "regularisation": reg,
        "goal": goal,
        "cpus": os.cpu_count(),
        "load": (load0, os.getloadavg()[0]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="full", choices=["coarse", "full"])
    ap.add_argument(
        "--goal-only",
        action="store_true",
        help="time only the 1e-6 goal (mixed, direct, fmm3dpy alternating; 10 turns), a minute",
    )
    a = ap.parse_args(argv)
    d = output_dir("fig3_fmm_accuracy")
    if a.goal_only:
        x, q = tress_tracers()
        for m in ("direct", "mixed"):
            coulomb.evaluate(x[:100], q[:100], method=m)
        _, e0 = coulomb.evaluate(x, q, method="direct")
        text = "\n".join(_goal_lines(goal_1e6(x, q, e0, 10), len(q)))
        (d / "goal.md").write_text(text + "\n")
        print(text)
        return 0
    r = run(a.resolution)
    rows = r["rows"]
    reg = r["regularisation"]
    lines = [
        "# Fig. 3 (right): Coulomb field time and error against tolerance",
        "",
        f"300-fiber tress at its gravity equilibrium, {r['tracers']:,} tracers at 330/m, "
        f"-7.7e-4 statC/cm; errors against the float64 direct sum of the same run. "
        f"{r['cpus']} CPUs, load average {r['load'][0]:.1f} at the start and {r['load'][1]:.1f} at the "
        "end of the run (other jobs shared the machine: wall times are upper bounds, and ratios "
        "between engines of the same run are what to compare).",
        "",
        md_table(
            [
                "engine",
                "eps",
                "threads",
                "time (s)",
                "direction (rad)",
                "max |E| err",
                "mean |E| err",
                "L2 rel",
                "max err / rms",
            ],
            [
                [
                    x["engine"],
                    "" if x["tolerance"] is None else f"{x['tolerance']:.0e}",
                    x["threads"],
                    x["seconds"],
                    x["direction_rad"],
                    x["magnitude_max"],
                    x["magnitude_mean"],
                    x["l2"],
                    x["max_over_rms"],
                ]
                for x in rows
            ],
        ),
        "",
        f'`method="auto"` at tolerance 1e-6 picks `{r["auto_1e6"]}` ({r["auto_1e6_seconds"]:.3f} s).',
        "",
        *_goal_lines(r["goal"], r["tracers"]),
        "",
        "Paper: mean direction deviation 1e-2 rad with two expansion terms down to 1e-9 rad; "
        "largest mean magnitude deviation 0.3 %.",
        "",
        "## Close pairs",
        "",
        f"Ball kernel of radius {reg['radius'] * 1e6:.0f} um: mean field at the tracers "
        f"{reg['mean_field'] / 1e3:.1f} kV/m, largest {reg['max_over_mean']:.1f} x the mean "
        f"(bare 1/r: mean {reg['bare_mean_field'] / 1e3:.1f} kV/m, largest {reg['bare_max_over_mean']:.0f} x "
        f"the mean). Closest pair {reg['closest_pair'] * 1e6:.2f} um; "
        f"{reg['fraction_with_neighbour_within_radius'] * 100:.1f} % of the tracers have a neighbour within "
        f"the radius; {reg['close_pairs']} pairs corrected, found in {reg['kdtree_seconds'] * 1e3:.0f} ms; "
        f"{reg['fraction_changed_1pct'] * 100:.1f} % of the fields change by more than 1 %. Beyond the radius "
        "the kernel is exactly 1/r, so the field away from the fibers is unchanged "
        "(tests/test_coulomb.py). Plummer softening with the same length, "
        "1/sqrt(r^2 + a^2), for comparison: "
        f"{reg['plummer_fraction_changed_1pct'] * 100:.1f} % of the fields change by more than 1 %, "
        f"largest {reg['plummer_max_over_mean']:.1f} x the mean.",
    ]
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    fmm = [x for x in rows if x["method"] == "fmm"]
    tree = [x for x in rows if x["method"] == "tree"]
    floor = 1e-16
    for key, axis, label in (
        ("direction_rad", ax[0], "mean direction deviation (rad)"),
        ("l2", ax[1], "relative L2 field error"),
    ):
        axis.loglog(
            [max(x[key], floor) for x in fmm],
            [x["seconds"] for x in fmm],
            "o-",
            label="fmm3dpy wheel",
        )
        axis.loglog([max(x[key], floor) for x in tree], [x["seconds"] for x in tree], "v-", label="treecode")
        for x in fmm + tree:
            axis.annotate(f"{x['tolerance']:.0e}", (max(x[key], floor), x["seconds"]), fontsize=7)
        for x in rows:
            if x["method"] in ("direct", "mixed") and x["threads"] == 2:
                mk = "s" if x["method"] == "direct" else "^"
                axis.loglog([max(x[key], floor)], [x["seconds"]], mk, label=f"{x['engine']} (2 threads)")
        axis.set_xlabel(label)
        axis.set_ylabel("wall time (s)")
        axis.grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle(f"tress, {r['tracers']:,} tracers: time against error (paper Fig. 3 right)")
    fig.savefig(d / "fig3_fmm_accuracy.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
