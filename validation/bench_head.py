"""Benchmark of the head (issue 4, section 6): distance field, scalp roots, half scalp.

Reports, on this machine:
- distance field of the parametric head: build time (exact libigl distance + fast
  winding number, 2 processes) and interpolation error at 64^3, 128^3, 256^3 (256^3
  only with ``--full``), trilinear and tricubic, against the exact mesh distance at
  random points within 2 cm of the surface; query rate;
- scalp roots (blue noise, half scalp): generation time for 65,000 and 100,000 roots;
- the uncharged half scalp under gravity with the contact barrier: a sample of
  fibers solved end to end (iterations, time, penetration), extrapolated to the
  65,000 fibers; ``--scalp N`` solves N fibers (65000 = the whole case).

Baselines measured in the same run: the exact (libigl) distance query rate against the
grid interpolation; the same fibers under gravity without the barrier; the same fibers
with the barrier by the earlier solver (``method="chunks"``: scipy's L-BFGS-B on chunks
of 2,048 fibers, up to 8,192 fibers, ``--no-baseline`` skips it) with the tip
differences, and the per-fiber solver on one thread.

Usage: python validation/bench_head.py [--full] [--scalp N] [--no-baseline]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

from hairfield.head import model as hd  # noqa: E402
from hairfield.head import scalp  # noqa: E402
from hairfield.loads import barrier as barrier_mod
from hairfield.pipeline.layouts import Layout, build_system, fiber_bases
from hairfield.rod.material import from_scene  # noqa: E402
from hairfield.rod.statics import DEFAULT_CHUNK, solve_equilibrium  # noqa: E402
from hairfield.scene import Material  # noqa: E402


def _near_surface_points(
    h: hd.HeadModel, n: int, rng: np.random.Generator, band: float = 0.02
) -> np.ndarray:
    p, face, _ = scalp.sample_surface(h, n, rng)
    return p + h.face_normals()[face] * rng.uniform(-band, band, n)[:, None]


def sdf_rows(resolutions: list[int], cache: Path) -> tuple[list[dict], dict]:
    rng = np.random.default_rng(0)
    v, f = hd.read_mesh(hd.PARAMETRIC_MESH)
    v, f, _ = hd.check_mesh(v, f)
    h0 = hd.load(resolution=16, cache_dir=cache, use_cache=False)
    pts = _near_surface_points(h0, 20_000, rng)
    t = time.perf_counter()
    exact = hd.compute_sdf(v, f, pts, workers=1)
    exact_rate = len(pts) / (time.perf_counter() - t)
    rows = []
    for n in resolutions:
        fld = hd.build_field(v, f, resolution=n, cache_dir=cache, use_cache=False)
        row = {
            "grid": f"{n}^3",
            "points": n**3,
            "build_s": fld.seconds,
            "spacing_mm": float(fld.spacing.max()) * 1e3,
            "bytes": fld.values.nbytes,
        }
        big = np.repeat(pts, 50, axis=0) + rng.normal(scale=1e-4, size=(len(pts) * 50, 3))
        for order in (1, 3):
            ff = fld.with_order(order)
            err = np.abs(ff(pts)[0] - exact)
            ff(big[:1000])
            t = time.perf_counter()
            ff(big)
            row[f"rate_{order}"] = len(big) / (time.perf_counter() - t)
            row[f"max_err_{order}_mm"] = float(err.max()) * 1e3
            row[f"rms_err_{order}_mm"] = float(np.sqrt(np.mean(err**2))) * 1e3
        rows.append(row)
    return rows, {"exact_rate": exact_rate, "n_test_points": len(pts)}


def root_rows(counts: list[int], h: hd.HeadModel) -> list[dict]:
    scalp.scalp_roots(h, 1000, region="half")  # compile
    rows = []
    for n in counts:
        t = time.perf_counter()
        r = scalp.scalp_roots(h, n, region="half", comb_direction=(0, -1, -1))
        dt = time.perf_counter() - t
        from scipy.spatial import cKDTree

        d, _ = cKDTree(r.position).query(r.position, k=2)
        nn = d[:, 1]
        rows.append(
            {
                "roots": n,
                "seconds": dt,
                "area_cm2": r.area * 1e4,
                "density_per_cm2": n / (r.area * 1e4),
                "nn_mean_mm": float(nn.mean()) * 1e3,
                "nn_cv": float(nn.std() / nn.mean()),
            }
        )
    return rows


def half_scalp(
    h: hd.HeadModel,
    fibers: int,
    total: int = 65_000,
    segments: int = 100,
    length: float = 0.30,
    thickness: float = 5e-3,
    baseline: bool = True,
) -> dict:
    """The half scalp under gravity with the barrier, `fibers` of the `total` roots."""
    r = scalp.scalp_roots(h, total, region="half", comb_direction=(0, -1, -1))
    # a random sample of the roots (the order of blue-noise roots is spatially mixed)
    idx = np.sort(np.random.default_rng(1).choice(total, size=min(fibers, total), replace=False))
    e1, e2, a = fiber_bases(r.direction[idx])
    nf = len(idx)
    lay = Layout(
        r.position[idx],
        np.stack([e1, e2, a], axis=2),
        np.zeros((nf * segments, 3)),
        np.full(nf, length),
        np.full(nf, segments, dtype=np.int64),
    )
    mat = from_scene(0.65, Material())
    system = build_system(lay, mat, np.array([0.0, 0.0, -9.81]))
    lo, hi = h.bounds
    k = barrier_mod.barrier_stiffness(
        mat.linear_mass,
        length,
        9.81,
        length / segments,
        thickness=thickness,
        radius=0.25 * float((hi - lo)[:2].sum()),
    )
    free = np.ones(system.n_nodes, dtype=bool)
    free[system.node_offsets[:-1]] = False
    out = {"fibers": nf, "of": total, "segments": segments, "stiffness": k, "thickness": thickness}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        bare = solve_equilibrium(system)
        out["bare"] = {
            "seconds": time.perf_counter() - t,
            "iterations": bare.nit,
            "evaluations": bare.nfev,
            "converged": bare.success,
            "inside": int((h.signed_distance(bare.nodes[free])[0] < 0).sum()),
        }
        barrier = [barrier_mod.HeadBarrier(h, k, thickness=thickness)]
        solve_equilibrium(_first(system, 4), potentials=barrier)  # compile outside the timing
        t = time.perf_counter()
        res = solve_equilibrium(system, potentials=barrier, max_iterations=3000)
        dt = time.perf_counter() - t
        t = time.perf_counter()
        one = solve_equilibrium(system, potentials=barrier, max_iterations=3000, workers=1)
        out["one_thread"] = {"seconds": time.perf_counter() - t, "same": bool(np.array_equal(one.theta, res.theta))}
        if baseline and nf <= 4 * DEFAULT_CHUNK:
            t = time.perf_counter()
            old = solve_equilibrium(system, potentials=barrier, max_iterations=3000, method="chunks")
            tips = np.linalg.norm(
                system.nodes_by_fiber(old.nodes)[:, -1] - system.nodes_by_fiber(res.nodes)[:, -1], axis=1
            )
            out["chunks"] = {
                "seconds": time.perf_counter() - t,
                "iterations": old.nit,
                "evaluations": old.nfev,
                "converged": old.success,
                "residual": old.residual,
                "tip_max_mm": float(tips.max()) * 1e3,
                "tip_mean_mm": float(tips.mean()) * 1e3,
                "tips_over_1mm": int((tips > 1e-3).sum()),
            }
    d = h.signed_distance(res.nodes[free])[0]
    out.update(
        {
            "seconds": dt,
            "iterations": res.nit,
            "iterations_mean": float(res.fiber_iterations.mean()),
            "evaluations": res.nfev,
            "method": res.method,
            "converged": res.success,
            "residual": res.residual,
            "fibers_missing_tolerance": int((res.fiber_residual > 1e-7).sum()),
            "inside": int((d < 0).sum()),
            "min_distance_mm": float(d.min()) * 1e3,
            "in_layer": float(np.mean(d < thickness)),
            "nodes": int(free.sum()),
            "extrapolated_65000_s": dt * total / nf,
        }
    )
    out["nodes_xyz"] = system.nodes_by_fiber(res.nodes)
    return out


def _first(system, n):  # type: ignore[no-untyped-def]

    return system.subset(slice(0, min(n, system.n_fibers))).system


def run(resolution: str = "coarse", scalp_fibers: int | None = None, baseline: bool = True) -> dict:
    cache = Path(tempfile.mkdtemp(prefix="hairfield-bench-"))
    res = {"coarse": [32, 64], "medium": [64, 128], "full": [64, 128, 256]}[resolution]
    rows, base = sdf_rows(res, cache)
    h = hd.load(resolution=128 if resolution != "coarse" else 64, cache_dir=cache)
    counts = [5_000] if resolution == "coarse" else [65_000, 100_000]
    roots = root_rows(counts, h)
    fibers = scalp_fibers if scalp_fibers is not None else (32 if resolution == "coarse" else 2048)
    hs = half_scalp(
        h,
        fibers,
        total=65_000 if resolution != "coarse" else 5_000,
        segments=100 if resolution != "coarse" else 30,
        baseline=baseline,
    )
    return {
        "sdf": rows,
        "baseline": base,
        "roots": roots,
        "half_scalp": hs,
        "cpus": os.cpu_count(),
        "load": os.getloadavg(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="include the 256^3 grid")
    ap.add_argument("--resolution", default=None, choices=["coarse", "medium", "full"])
    ap.add_argument(
        "--scalp", type=int, default=None, help="fibers of the half scalp to solve (default 2048)"
    )
    ap.add_argument("--no-baseline", action="store_true", help="skip the earlier (chunked) solver")
    a = ap.parse_args(argv)
    resolution = a.resolution or ("full" if a.full else "medium")
    r = run(resolution, a.scalp, baseline=not a.no_baseline)
    d = output_dir("bench_head")
    b = r["baseline"]
    lines = [
        "# Head benchmark",
        "",
        f"{r['cpus']} CPUs, load average {r['load'][0]:.1f} at the end "
        "(other jobs share the machine).",
        "",
        "## Signed distance field of the parametric head",
        f"Error against the exact mesh distance at {b['n_test_points']:,} points within 2 cm "
        "of the surface; query rates on 1,000,000 points. Baseline: the exact libigl query, "
        f"{b['exact_rate']:,.0f} points/s (1 process).",
        "",
        md_table(
            [
                "grid",
                "build (s)",
                "spacing (mm)",
                "max err lin (mm)",
                "rms err lin (mm)",
                "max err cubic (mm)",
                "rms err cubic (mm)",
                "lin (pts/s)",
                "cubic (pts/s)",
            ],
            [
                [
                    x["grid"],
                    x["build_s"],
                    x["spacing_mm"],
                    x["max_err_1_mm"],
                    x["rms_err_1_mm"],
                    x["max_err_3_mm"],
                    x["rms_err_3_mm"],
                    f"{x['rate_1']:.3g}",
                    f"{x['rate_3']:.3g}",
                ]
                for x in r["sdf"]
            ],
        ),
        "",
        "## Scalp roots (half scalp, blue noise)",
        "",
        md_table(
            ["roots", "time (s)", "area (cm^2)", "density (1/cm^2)", "nn spacing (mm)", "nn CV"],
            [
                [
                    x["roots"],
                    x["seconds"],
                    x["area_cm2"],
                    x["density_per_cm2"],
                    x["nn_mean_mm"],
                    x["nn_cv"],
                ]
                for x in r["roots"]
            ],
        ),
        "",
    ]
    hs = r["half_scalp"]
    lines += [
        "## Uncharged half scalp under gravity, contact barrier",
        "",
        f"{hs['fibers']:,} of {hs['of']:,} roots (a random sample), {hs['segments']} segments, "
        "30 cm, "
        f"barrier {hs['thickness'] * 1e3:.0f} mm, k = {hs['stiffness']:.3g} N/m per node.",
        "",
        f"- with the barrier ({hs['method']} solver): {hs['seconds']:.1f} s, {hs['iterations']} iterations "
        f"at most (mean {hs['iterations_mean']:.1f} per fiber), "
        f"{hs['evaluations']} evaluations, converged {hs['converged']} "
        f"(residual {hs['residual']:.2e}, {hs['fibers_missing_tolerance']} fibers above 1e-7), "
        f"{hs['inside']} of {hs['nodes']:,} nodes inside the head, closest node "
        f"{hs['min_distance_mm']:.2f} mm, {hs['in_layer'] * 100:.1f} % of nodes in the "
        "contact layer",
        f"- the same on one thread: {hs['one_thread']['seconds']:.1f} s "
        f"(identical result: {hs['one_thread']['same']})",
        f"- baseline, gravity only (no head): {hs['bare']['seconds']:.1f} s, "
        f"{hs['bare']['iterations']} iterations, {hs['bare']['inside']} nodes inside the head",
        f"- extrapolated to all 65,000 fibers: {hs['extrapolated_65000_s'] / 60:.1f} min",
    ]
    if "chunks" in hs:
        c = hs["chunks"]
        lines.append(
            f"- baseline, the earlier solver (scipy L-BFGS-B, chunks of {DEFAULT_CHUNK:,} fibers): "
            f"{c['seconds']:.1f} s, {c['iterations']} iterations, converged {c['converged']} "
            f"(residual {c['residual']:.2e}); tips differ by {c['tip_max_mm']:.3g} mm at most, "
            f"{c['tip_mean_mm']:.2g} mm on average, {c['tips_over_1mm']} by more than 1 mm"
        )
    lines.append("")
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    sp = [x["spacing_mm"] for x in r["sdf"]]
    ax[0].loglog(sp, [x["rms_err_1_mm"] for x in r["sdf"]], "o-", label="trilinear (rms)")
    ax[0].loglog(sp, [x["rms_err_3_mm"] for x in r["sdf"]], "s-", label="tricubic (rms)")
    ax[0].set_xlabel("grid spacing (mm)")
    ax[0].set_ylabel("distance error (mm)")
    ax[0].legend()
    nodes = hs["nodes_xyz"]
    for fnode in nodes[:: max(1, len(nodes) // 400)]:
        ax[1].plot(fnode[:, 1], fnode[:, 2], lw=0.3, color="saddlebrown")
    hh = hd.load(resolution=32, cache_dir=tempfile.mkdtemp())
    sel = np.abs(hh.vertices[:, 0]) < 0.01
    ax[1].plot(hh.vertices[sel, 1], hh.vertices[sel, 2], ".", ms=1, color="k")
    ax[1].set_aspect("equal")
    ax[1].set_title("half scalp, side view (y forward, z up)")
    fig.savefig(d / "bench_head.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
