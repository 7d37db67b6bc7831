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

The large-N part (`large_n`, issue 3's goals) runs 1e5, 1e6 and the half scalp's 6.4
million charges at tolerance 1e-3 with our FMM (``method="tree"``), the earlier
Barnes-Hut treecode (loaded from git as the in-run baseline) and the fmm3dpy wheel;
issue 3 estimated 26-37 GB for the wheel at 6.4 million (more than this machine's 24
GB), but it was measured at 6.1 GB, so it runs there unless `--fmm-max-n` is lower (a
skipped engine is listed with the reason in the report). A direct sum there
would be 4e13 pairs, so errors are measured at 1,000 random charges.

Usage: python validation/bench_coulomb.py [--resolution coarse|medium|full]
       python validation/bench_coulomb.py --large-n [--sizes 100000,1000000,6400000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

from hairfield import constants
from hairfield.coulomb import engine as coulomb  # noqa: E402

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
        "threads": numba.get_num_threads(),
    }


#: the treecode before issue 3's large-N work (a Barnes-Hut treecode with quadrupoles),
#: run from git as the in-run baseline of `large_n`
BASELINE_TREE_COMMIT = "fed67c2^"
#: the fmm3dpy wheel is not run above this N (`--fmm-max-n`): issue 3 estimated 26-37 GB
#: for it at 6.4e6, more than this machine's 24 GB; measured here 6.1 GB (README), so
#: by default it runs at the half scalp too
FMM_MAX_N = 6_400_000


def _baseline_tree():
    """The earlier treecode's module, loaded from git (None, with the reason, if it cannot be)."""
    import importlib.util
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(
            ["git", "show", f"{BASELINE_TREE_COMMIT}:hairfield/treecode.py"],
            cwd=root,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        return None, f"git show {BASELINE_TREE_COMMIT}:hairfield/treecode.py failed ({err})"
    # a real file, so that numba can cache its kernels; imported inside the package
    path = output_dir("bench_coulomb") / "baseline_treecode.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("hairfield._treecode_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # numba's cache looks the module up by name
    spec.loader.exec_module(mod)
    return mod, ""


def large_n(
    sizes=(100_000, 1_000_000, 6_400_000),
    tolerance: float = 1e-3,
    baseline: bool = True,
    fmm_max_n: int = FMM_MAX_N,
) -> dict:
    """Large-N goals of issue 3: our FMM (``tree``) against the baselines, in one run.

    For each N of hair-like charges: ``method="tree"`` (our FMM), the earlier
    Barnes-Hut treecode (from git, `BASELINE_TREE_COMMIT`) and the fmm3dpy wheel
    (up to `fmm_max_n`), each timed (wall and process CPU seconds), with its peak
    extra memory (the process's high-water mark, reset before each) and its field
    error against the float64 direct sum at 1,000 random charges. The load average is
    recorded before and after every engine.
    """
    a = coulomb.DEFAULT_REGULARISATION
    xw, qw = hair_like(3000, seed=99)
    coulomb.evaluate(xw, qw, method="tree", tolerance=tolerance)
    coulomb.evaluate(xw, qw, method="fmm", tolerance=tolerance)
    old, why_not = _baseline_tree() if baseline else (None, "not asked for")
    if old is not None:
        old.tree_raw(xw, qw, None, tolerance, a)
    rows = []
    rng = np.random.default_rng(2)
    for n in sizes:
        x, q = hair_like(n)
        n = len(q)
        sub = np.sort(rng.choice(n, size=min(n, 1000), replace=False))
        t = time.perf_counter()
        _, e0 = coulomb.evaluate(x, q, x[sub], method="direct")
        t_ref = (time.perf_counter() - t) * n / len(sub)
        engines = [("tree", "hairfield FMM (method='tree')")]
        engines.append(("baseline", "earlier Barnes-Hut treecode") if old is not None else ("baseline", None))
        engines.append(("fmm", "fmm3dpy wheel") if n <= fmm_max_n else ("fmm", None))
        for key, name in engines:
            row = {"N": n, "engine": key, "name": name, "tol": tolerance, "direct_estimate_seconds": t_ref}
            if name is None:
                row["skipped"] = (
                    why_not
                    if key == "baseline"
                    else f"N > --fmm-max-n = {fmm_max_n:,} (issue 3 estimated 26-37 GB for the wheel at "
                    "6.4e6, more than this machine's 24 GB)"
                )
                rows.append(row)
                continue
            stats: dict = {}
            if key == "baseline":

                def fn(x=x, q=q):
                    pot, e, _ = old.tree_raw(x, q, None, tolerance, a)
                    return pot * constants.K_COULOMB, e * constants.K_COULOMB
            elif key == "tree":

                def fn(x=x, q=q, stats=stats):
                    return coulomb.evaluate(x, q, method="tree", tolerance=tolerance, info=stats)
            else:

                def fn(x=x, q=q):
                    return coulomb.evaluate(x, q, method="fmm", tolerance=tolerance)

            load0 = os.getloadavg()[0]
            c0 = time.process_time()
            dt, mem, (_, e) = _measure(fn)
            cpu = time.process_time() - c0
            # the process's peak resident memory during fn (all its arrays, inputs included)
            row["process_peak_mb"] = _rss_kb("VmHWM:") / 1024
            l2, mx = _err(e[sub], e0)
            row.update(seconds=dt, cpu_seconds=cpu, memory_mb=mem, l2=l2, max_over_rms=mx)
            row["load"] = (load0, os.getloadavg()[0])
            rows.append(row)
            del e
            print(f"N = {n:,} {key}: {dt:.1f} s, {mem:.0f} MB, max err / rms {mx:.2e}", flush=True)
        del x, q
    from hairfield.coulomb import treecode

    p, theta = treecode.expansion_for_tolerance(tolerance)
    return {
        "rows": rows,
        "order": p,
        "theta": theta,
        "cpus": os.cpu_count(),
        "threads": numba.get_num_threads(),
    }


def large_n_report(r: dict) -> list[str]:
    """Markdown lines of a `large_n` result."""
    table = md_table(
        [
            "N",
            "engine",
            "wall (s)",
            "CPU (s)",
            "peak extra memory (MB)",
            "process peak (MB)",
            "L2 rel error",
            "max err / rms",
            "load",
        ],
        [
            [f"{x['N']:,}", x["name"] or x["engine"], "skipped: " + x["skipped"], "", "", "", "", "", ""]
            if "skipped" in x
            else [
                f"{x['N']:,}",
                x["name"],
                f"{x['seconds']:.2f}",
                f"{x['cpu_seconds']:.1f}",
                f"{x['memory_mb']:.0f}",
                f"{x['process_peak_mb']:.0f}",
                f"{x['l2']:.2e}",
                f"{x['max_over_rms']:.2e}",
                f"{x['load'][0]:.1f} -> {x['load'][1]:.1f}",
            ]
            for x in r["rows"]
        ],
    )
    return [
        "## Large N: our FMM against the baselines (issue 3 goals)",
        "",
        f"Hair-like charges, tolerance {r['rows'][0]['tol']:.0e} (our FMM: p = {r['order']}, theta = "
        f"{r['theta']}), {r['cpus']} CPUs, numba threads {r['threads']} (the fmm3dpy wheel is "
        "single-threaded); errors against the float64 direct sum at 1,000 random charges. Load "
        "average before -> after each engine: other jobs shared the machine, compare within the run "
        "(CPU seconds are the process's, all threads).",
        "",
        table,
        "",
        "Goals: 1,000,000 charges at 1e-3 in at most 8 s; 6,400,000 in at most 60 s within 8 GB.",
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="medium", choices=["coarse", "medium", "full"])
    ap.add_argument(
        "--large-n",
        action="store_true",
        help="only the large-N part: our FMM, the earlier treecode and the fmm3dpy wheel at 1e5, 1e6 "
        "and the half scalp's 6.4e6 charges (report_large_n.md)",
    )
    ap.add_argument("--sizes", default="100000,1000000,6400000", help="N of the large-N part, comma-separated")
    ap.add_argument("--fmm-max-n", type=int, default=FMM_MAX_N, help="largest N at which the fmm3dpy wheel runs")
    a = ap.parse_args(argv)
    d = output_dir("bench_coulomb")
    if a.large_n:
        big = large_n(tuple(int(v) for v in a.sizes.split(",")), fmm_max_n=a.fmm_max_n)
        lines = large_n_report(big)
        (d / "report_large_n.md").write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return 0
    r = run(a.resolution)
    if a.resolution == "full":
        r["large_n"] = large_n()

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
        "The large-N part (1e5, 1e6 and the half scalp's 6.4 million charges: our FMM, the earlier "
        "treecode and the fmm3dpy wheel) runs with `--resolution full` or `--large-n`.",
    ]
    if "large_n" in r:
        lines += [""] + large_n_report(r["large_n"])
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
