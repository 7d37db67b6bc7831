"""Benchmark of the Coulomb engines on hair-like charges (issue 3, section 7).

For N hair-like charges (helical 30 cm fibers of 99 tracers each, roots at the scalp's
density of about 1.6 fibers per mm^2, so a million charges is a patch of 10,100 fibers),
every engine of `hairfield.coulomb` evaluates the field at the charges themselves. We
report wall time, peak memory (the process's high-water mark, reset before each
engine through /proc/self/clear_refs) and the field error against the float64 direct
sum, all measured in the same run, and the crossover N between the engines.

Where the full float64 direct sum would take too long (large N), the reference and
its time are taken at a random subset of 2,000 of the charges as targets (the field
there from all N sources) and the full time is extrapolated from it (marked "est").

The half scalp's 6.4 million charges are not run: the fmm3dpy wheel would need an
estimated 26-37 GB (issue 3), more than this machine's 24 GB, and a direct sum 4e13
pairs.

Usage: python validation/bench_coulomb.py [--resolution coarse|medium|full]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

from hairfield import coulomb  # noqa: E402

LINE_DENSITY = -7.7e-4 * 3.33564e-10 * 100.0  # C/m, the paper's
FIBERS_PER_M2 = 1.6e6  # about 100,000 hairs on 600 cm^2 of scalp


def hair_like(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """About n charges on curly 30 cm fibers (99 tracers each), roots on a disc."""
    rng = np.random.default_rng(seed)
    per = 99
    nf = max(1, int(round(n / per)))
    radius = np.sqrt(nf / FIBERS_PER_M2 / np.pi)
    rr = radius * np.sqrt(rng.uniform(size=nf))
    th = rng.uniform(0, 2 * np.pi, nf)
    s = (np.arange(per) + 0.5) * 0.30 / per
    phase = rng.uniform(0, 2 * np.pi, nf)[:, None]
    curl = 5e-3 * (0.5 + rng.uniform(size=nf))[:, None]
    arg = 2 * np.pi * s[None, :] / 0.02 + phase
    x = (rr * np.cos(th))[:, None] + curl * np.cos(arg)
    y = (rr * np.sin(th))[:, None] + curl * np.sin(arg)
    z = -np.broadcast_to(s, x.shape)
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return pts, np.full(len(pts), LINE_DENSITY * 0.30 / per)


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def _measure(fn) -> tuple[float, float, object]:
    """(seconds, peak extra memory in MB, result) of fn()."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    base = _rss_kb("VmRSS:")
    t = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t
    peak = max(_rss_kb("VmHWM:") - base, 0) / 1024
    return dt, peak, out


def _err(e: np.ndarray, e0: np.ndarray) -> tuple[float, float]:
    d = np.linalg.norm(e - e0, axis=1)
    rms = np.sqrt(np.mean(np.sum(e0**2, axis=1)))
    return float(np.linalg.norm(e - e0) / np.linalg.norm(e0)), float(d.max() / rms)


def run(resolution: str = "coarse") -> dict:
    sizes = {
        "coarse": [1_000, 3_000, 10_000, 30_000],
        "medium": [1_000, 3_000, 10_000, 30_000, 100_000, 300_000, 1_000_000],
        "full": [1_000, 3_000, 10_000, 30_000, 100_000, 300_000, 1_000_000],
    }[resolution]
    full_direct_max = 30_000 if resolution == "coarse" else 100_000
    full_mixed_max = 30_000 if resolution == "coarse" else 100_000
    load0 = os.getloadavg()[0]
    xw, qw = hair_like(2000, seed=99)
    for m in ("direct", "mixed"):
        coulomb.evaluate(xw, qw, method=m)
    coulomb.evaluate(xw, qw, method="fmm", tolerance=1e-3)
    coulomb.evaluate(xw, qw, method="tree", tolerance=1e-3)
    rows = []
    rng = np.random.default_rng(1)
    for n in sizes:
        x, q = hair_like(n)
        n = len(q)
        sub = np.sort(rng.choice(n, size=min(n, 2000), replace=False))
        # reference: float64 direct at the subset (field from all sources)
        if n <= full_direct_max:
            dt, mem, (_, e0full) = _measure(lambda x=x, q=q: coulomb.evaluate(x, q, method="direct"))
            e0 = e0full[sub]
            rows.append(
                {
                    "N": n,
                    "engine": "direct",
                    "tol": None,
                    "seconds": dt,
                    "estimated": False,
                    "memory_mb": mem,
                    "l2": 0.0,
                    "max_over_rms": 0.0,
                }
            )
        else:
            t = time.perf_counter()
            _, e0 = coulomb.evaluate(x, q, x[sub], method="direct")
            # the targets path adds nothing at r = 0 except the ball's centre potential;
            # the field at a charge from itself is zero either way
            dt = (time.perf_counter() - t) * n / len(sub)
            rows.append(
                {
                    "N": n,
                    "engine": "direct",
                    "tol": None,
                    "seconds": dt,
                    "estimated": True,
                    "memory_mb": None,
                    "l2": 0.0,
                    "max_over_rms": 0.0,
                }
            )
        if n <= full_mixed_max:
            dt, mem, (_, e) = _measure(lambda x=x, q=q: coulomb.evaluate(x, q, method="mixed"))
            l2, mx = _err(e[sub], e0)
            rows.append(
                {
                    "N": n,
                    "engine": "mixed",
                    "tol": None,
                    "seconds": dt,
                    "estimated": False,
                    "memory_mb": mem,
                    "l2": l2,
                    "max_over_rms": mx,
                }
            )
        else:
            rows.append(
                {
                    "N": n,
                    "engine": "mixed",
                    "tol": None,
                    "estimated": True,
                    "memory_mb": None,
                    "seconds": rows[-1]["seconds"]
                    * coulomb.PAIRS_PER_SECOND["direct"]
                    / coulomb.PAIRS_PER_SECOND["mixed"],
                    "l2": None,
                    "max_over_rms": None,
                }
            )
        for tol in (1e-3,):
            dt, mem, (_, e) = _measure(lambda tol=tol, x=x, q=q: coulomb.evaluate(x, q, method="tree", tolerance=tol))
            l2, mx = _err(e[sub], e0)
            rows.append(
                {
                    "N": n,
                    "engine": "tree",
                    "tol": tol,
                    "seconds": dt,
                    "estimated": False,
                    "memory_mb": mem,
                    "l2": l2,
                    "max_over_rms": mx,
                }
            )
        for tol in (1e-3, 1e-6):
            dt, mem, (_, e) = _measure(lambda tol=tol, x=x, q=q: coulomb.evaluate(x, q, method="fmm", tolerance=tol))
            l2, mx = _err(e[sub], e0)
            rows.append(
                {
                    "N": n,
                    "engine": "fmm",
                    "tol": tol,
                    "seconds": dt,
                    "estimated": False,
                    "memory_mb": mem,
                    "l2": l2,
                    "max_over_rms": mx,
                }
            )
        print(f"N = {n:,} done", flush=True)
    # crossovers: where the fmm at each tolerance becomes faster than the mixed/direct sum
    cross = {}
    for tol in (1e-3, 1e-6):
        for eng in ("direct", "mixed", "tree"):
            ns = np.array([r["N"] for r in rows if r["engine"] == eng], float)
            td = np.array([r["seconds"] for r in rows if r["engine"] == eng])
            if eng == "tree" and tol != 1e-3:
                continue
            tf = np.array([r["seconds"] for r in rows if r["engine"] == "fmm" and r["tol"] == tol])
            ratio = np.log(td / tf)
            k = np.flatnonzero((ratio[:-1] < 0) & (ratio[1:] >= 0))
            if len(k):
                i = k[0]
                f = -ratio[i] / (ratio[i + 1] - ratio[i])
                cross[f"{eng}_vs_fmm_{tol:.0e}"] = float(np.exp(np.log(ns[i]) + f * np.log(ns[i + 1] / ns[i])))
            else:
                cross[f"{eng}_vs_fmm_{tol:.0e}"] = None
    return {
        "rows": rows,
        "crossover": cross,
        "load": (load0, os.getloadavg()[0]),
        "cpus": os.cpu_count(),
        "threads": coulomb.numba.get_num_threads(),
    }


def half_scalp(n: int = 6_400_000, tolerance: float = 1e-3) -> dict:
    """The half scalp's 6.4 million charges: treecode and fmm3dpy wheel, one run."""
    x, q = hair_like(n)
    rng = np.random.default_rng(2)
    sub = np.sort(rng.choice(len(q), size=1000, replace=False))
    t = time.perf_counter()
    _, e0 = coulomb.evaluate(x, q, x[sub], method="direct")
    t_ref = (time.perf_counter() - t) * len(q) / len(sub)
    out = {"N": len(q), "tol": tolerance, "direct_estimate_seconds": t_ref}
    for m in ("tree", "fmm"):
        dt, mem, (_, e) = _measure(lambda m=m: coulomb.evaluate(x, q, method=m, tolerance=tolerance))
        l2, mx = _err(e[sub], e0)
        out[m] = {"seconds": dt, "memory_mb": mem, "l2": l2, "max_over_rms": mx}
        del e
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="medium", choices=["coarse", "medium", "full"])
    a = ap.parse_args(argv)
    r = run(a.resolution)
    if a.resolution == "full":
        r["half_scalp"] = half_scalp()
    d = output_dir("bench_coulomb")

    def fmt_mem(v):
        return "" if v is None else f"{v:.0f}"

    table = md_table(
        [
            "N",
            "engine",
            "eps",
            "time (s)",
            "peak extra memory (MB)",
            "L2 rel error",
            "max err / rms",
        ],
        [
            [
                f"{x['N']:,}",
                x["engine"],
                "" if x["tol"] is None else f"{x['tol']:.0e}",
                f"{x['seconds']:.3g}" + (" (est)" if x["estimated"] else ""),
                fmt_mem(x["memory_mb"]),
                "" if x["l2"] is None else x["l2"],
                "" if x["max_over_rms"] is None else x["max_over_rms"],
            ]
            for x in r["rows"]
        ],
    )
    cr = r["crossover"]

    def fmt_n(v):
        return "beyond the largest N run" if v is None else f"N = {v:,.0f}"

    lines = [
        "# Coulomb engines on hair-like charges",
        "",
        f"{r['cpus']} CPUs, numba threads {r['threads']} (direct and mixed), fmm3dpy wheel single-threaded; "
        f"load average {r['load'][0]:.1f} at the start and {r['load'][1]:.1f} at the end (other jobs "
        "shared the machine: compare engines within the run).",
        "Errors against the float64 direct sum at 2,000 random charges; 'est' = extrapolated from that "
        "subset (direct) or from the measured direct/mixed throughput ratio (mixed).",
        "",
        table,
        "",
        "Crossovers (sources-only, M = N):",
        f"- fmm at 1e-3 beats the float64 direct sum from {fmt_n(cr['direct_vs_fmm_1e-03'])}, "
        f"the mixed sum from {fmt_n(cr['mixed_vs_fmm_1e-03'])};",
        f"- fmm at 1e-6 beats the float64 direct sum from {fmt_n(cr['direct_vs_fmm_1e-06'])}, "
        f"the mixed sum from {fmt_n(cr['mixed_vs_fmm_1e-06'])};",
        f"- the treecode at 1e-3 against fmm at 1e-3: fmm faster from {fmt_n(cr['tree_vs_fmm_1e-03'])}.",
        "",
        "Goals (issue 3, section 7): a million charges at 1e-3 in at most 8 s; see the tree and fmm rows "
        "at N = 1,000,000 above.",
        "",
        "The half scalp (6.4 million charges) runs with `--resolution full` (treecode and fmm3dpy "
        "wheel at 1e-3; a direct sum would be 4e13 pairs).",
    ]
    if "half_scalp" in r:
        h = r["half_scalp"]
        lines += [
            "",
            f"Half scalp, {h['N']:,} hair-like charges at {h['tol']:.0e} (errors at 1,000 charges "
            f"against the float64 sum, which would take about {h['direct_estimate_seconds']:.0f} s in full):",
        ]
        for m, name in (("tree", "treecode"), ("fmm", "fmm3dpy wheel")):
            v = h[m]
            lines.append(
                f"- {name}: {v['seconds']:.1f} s, peak extra memory {v['memory_mb']:.0f} MB, "
                f"L2 error {v['l2']:.2e}, largest error / rms {v['max_over_rms']:.2e}"
            )
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5), constrained_layout=True)
    for eng, tol, mk in (
        ("direct", None, "s-"),
        ("mixed", None, "^-"),
        ("tree", 1e-3, "v-"),
        ("fmm", 1e-3, "o-"),
        ("fmm", 1e-6, "o--"),
    ):
        sel = [x for x in r["rows"] if x["engine"] == eng and x["tol"] == tol]
        lab = eng if tol is None else f"{eng} eps {tol:.0e}"
        ax.loglog([x["N"] for x in sel], [x["seconds"] for x in sel], mk, label=lab)
    ax.set_xlabel("charges N")
    ax.set_ylabel("wall time (s)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(d / "bench_coulomb.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
