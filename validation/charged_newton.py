"""The coupled Newton-CG on the charged half scalp's stand-in (issue 20): does it converge, how fast, how exactly.

Runs `hairfield.charged.equilibrium.solve_charged` with ``coupling = "newton"`` (the split
coupling for at most 6 outer iterations, then the trust-region Newton-CG of
`hairfield.charged.newton` on one fixed FMM tree) on the scene of
`validation/charged_spectrum.py`: a half scalp at 4x the paper's charge, the scalp
charged, our FMM at 1e-3, from the uncharged equilibrium. Reports the split's and the
Newton's share, the residual percentiles, the noise floor measured at the end (the
same state on a tree with another root box), the largest tip move of an exact-force
polish of the 20 worst fibers, the Coulomb evaluations and the time; the figure shows
the largest and median fiber residual after every Newton step.

With ``--curvature`` it measures instead why the Newton-CG's trust region stays small: at
the split's state, the per-fiber blocks' negative eigenvalues and, along the first CG
direction d = -P^-1 g, each fiber's share of the curvature d . H d.

Usage: python validation/charged_newton.py [--resolution tiny|coarse|medium|full] [--newton N] [--curvature]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import warnings
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402
from charged_spectrum import COULOMB_TOLERANCE, RESOLUTIONS, _setup  # noqa: E402

import hairfield.charged.equilibrium as ce  # noqa: E402
from hairfield.charged.equilibrium import solve_charged  # noqa: E402

#: the stand-in's goal (issue 20): largest fiber residual
TOLERANCE = 1e-6
log = logging.getLogger("charged_newton")


def run(resolution: str = "coarse", newton: int | None = None, coupling: str = "newton",
        multiple: float | None = None, tolerance: float = TOLERANCE,
        coulomb_tolerance: float = COULOMB_TOLERANCE, eliminate: int = 0) -> dict[str, Any]:
    """One solve at `resolution` (`charged_spectrum.RESOLUTIONS`); `newton` caps the Newton steps (and outer ones).

    `multiple` replaces the resolution's charge (times the paper's line density),
    `tolerance` the goal on the largest fiber residual, `coulomb_tolerance` the FMM's,
    `eliminate` the L-BFGS's fibers taken out by nonlinear elimination at most.
    """
    nf, segments, default_multiple, _, _ = RESOLUTIONS[resolution]
    multiple = default_multiple if multiple is None else multiple
    t = time.perf_counter()
    s = _setup(nf, segments, multiple)
    t_setup = time.perf_counter() - t
    sc = s["scene"]
    steps: list[dict[str, Any]] = []

    class Record(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            # the per-step lines only (a failed line search logs "lbfgs %d: line search failed")
            if ((record.name == "hairfield.charged.newton" and record.msg.startswith("newton %d: residual"))
                    or (record.name == "hairfield.charged.quasinewton"
                        and record.msg.startswith("lbfgs %d: residual"))):
                steps.append({"step": record.args[0], "residual": record.args[1], "median": record.args[2],
                              "finish": "L-BFGS" if record.name.endswith("quasinewton") else "Newton-CG"})

    handler = Record()
    logging.getLogger("hairfield.charged.newton").addHandler(handler)
    logging.getLogger("hairfield.charged.quasinewton").addHandler(handler)
    t = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cr = solve_charged(s["system"], s["tracers"], coupling=coupling, tolerance=tolerance,
                               max_outer=newton or 50, method=sc.coulomb.method,
                               max_iterations=(newton or 500) if coupling == "lbfgs" else sc.solver.max_iterations,
                               coulomb_tolerance=coulomb_tolerance, regularisation=sc.coulomb.regularisation,
                               potentials=s["potentials"], eliminate=eliminate)
    finally:
        logging.getLogger("hairfield.charged.newton").removeHandler(handler)
        logging.getLogger("hairfield.charged.quasinewton").removeHandler(handler)
    seconds = time.perf_counter() - t
    nw = cr.newton
    return {"resolution": resolution, "fibers": nf, "segments": segments, "multiple": multiple,
            "tracers": len(s["tracers"].charges), "success": cr.success, "status": cr.status,
            "residual": cr.residual, "split_outer": nw.get("split_outer"), "split_residual": nw.get("split_residual"),
            "newton_steps": nw.get("nit", 0), "cg_iterations": nw.get("cg_iterations", 0),
            "percentiles": nw.get("percentiles"), "noise_floor": nw.get("noise_floor"),
            "polish_tip_move": nw.get("polish_tip_move"), "coulomb_evaluations": cr.coulomb_evaluations,
            "newton_seconds": nw.get("seconds"), "seconds": seconds, "setup_seconds": t_setup, "history": steps,
            "newton_cap": newton or 50, "split_cap": ce.NEWTON_SPLIT_OUTER, "coupling": coupling,
            "tolerance": tolerance, "coulomb_tolerance": coulomb_tolerance, "eliminate": eliminate,
            "finish": steps[-1]["finish"] if steps else ("L-BFGS" if coupling == "lbfgs" else "Newton-CG")}


def curvature(resolution: str) -> dict[str, Any]:
    """Blocks and per-fiber curvature along -P^-1 g at the state of `NEWTON_SPLIT_OUTER` split iterations."""
    import numpy as np

    from hairfield.charged.newton import BlockPreconditioner, CoupledEnergy

    nf, segments, multiple, _, _ = RESOLUTIONS[resolution]
    s = _setup(nf, segments, multiple)
    sc = s["scene"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cr = solve_charged(s["system"], s["tracers"], coupling="split", tolerance=TOLERANCE,
                           max_outer=ce.NEWTON_SPLIT_OUTER, method=sc.coulomb.method,
                           coulomb_tolerance=COULOMB_TOLERANCE, regularisation=sc.coulomb.regularisation,
                           potentials=s["potentials"], max_iterations=sc.solver.max_iterations)
    en = CoupledEnergy(s["system"], s["tracers"], s["potentials"], tolerance=COULOMB_TOLERANCE,
                       regularisation=sc.coulomb.regularisation)
    ev = en.gradient(cr.equilibrium.theta, rebuild=True)
    t = time.perf_counter()
    pre = BlockPreconditioner(en, ev)
    t_blocks = time.perf_counter() - t
    d = -pre.apply(ev.grad)
    hd = en.hvp(ev, d)
    kap = np.zeros(nf)
    np.add.at(kap, s["system"].joint_fiber, np.sum(d * hd, axis=1))
    neg = kap < 0
    order = np.argsort(kap)[:5]
    nodes = s["system"].nodes_by_fiber(ev.nodes)
    return {"resolution": resolution, "split_residual": cr.residual, "block_negative_eigenvalues": pre.negative,
            "indefinite_blocks": pre.indefinite, "blocks_seconds": t_blocks, "curvature": float(kap.sum()),
            "fibers_negative": int(neg.sum()), "negative_share": float(np.abs(kap[neg]).sum() / np.abs(kap).sum()),
            "most_negative": order.tolist(), "their_residuals": ev.fiber_residual[order].tolist(),
            "their_root_z": nodes[order, 0, 2].tolist(), "their_tip_z": nodes[order, -1, 2].tolist()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", choices=list(RESOLUTIONS), default="coarse")
    ap.add_argument("--newton", type=int, default=None, help="Newton steps at most (default 50)")
    ap.add_argument("--curvature", action="store_true", help="measure the curvature along -P^-1 g instead")
    ap.add_argument("--coupling", choices=["newton", "auto", "lbfgs"], default="newton",
                    help="auto: the default coupling (split, local finish, then the Newton-CG where it fits); "
                         "lbfgs: split, then the block-preconditioned L-BFGS (at most --newton iterations, "
                         "default 500)")
    ap.add_argument("--multiple", type=float, default=None,
                    help="the charge, times the paper's line density (default: the resolution's, 4)")
    ap.add_argument("--tolerance", type=float, default=TOLERANCE, help=f"goal (default {TOLERANCE:g})")
    ap.add_argument("--coulomb-tolerance", type=float, default=COULOMB_TOLERANCE,
                    help=f"FMM tolerance (default {COULOMB_TOLERANCE:g})")
    ap.add_argument("--eliminate", type=int, default=0,
                    help="lbfgs: fibers taken out by nonlinear elimination at most (default 0: none)")
    a = ap.parse_args(argv)
    if a.eliminate < 0:
        ap.error(f"--eliminate {a.eliminate}: must be >= 0")
    for name, v in (("--tolerance", a.tolerance), ("--coulomb-tolerance", a.coulomb_tolerance)):
        if not 0 < v < 1:
            ap.error(f"{name} {v}: must be in (0, 1)")
    if a.multiple is not None and not a.multiple > 0:
        ap.error(f"--multiple {a.multiple}: must be > 0")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    for name in ("numba", "hairfield.rod.statics"):
        logging.getLogger(name).setLevel(logging.WARNING)
    if a.curvature:
        c = curvature(a.resolution)
        text = "\n".join(f"- {k}: {v}" for k, v in c.items())
        (output_dir("charged_newton") / f"curvature_{a.resolution}.md").write_text(
            f"# Curvature along -P^-1 g after the split ({a.resolution})\n\nCommand: `python "
            f"validation/charged_newton.py --resolution {a.resolution} --curvature`\n\n{text}\n")
        print(text)
        return 0
    r = run(a.resolution, a.newton, a.coupling, a.multiple, a.tolerance, a.coulomb_tolerance, a.eliminate)
    d = output_dir("charged_newton")
    pct = r["percentiles"] or {}
    fin = r["finish"]
    steps_col = "Newton steps (CG)" if fin == "Newton-CG" else f"{fin} iterations"
    cols = ["size", "tracers", "split outer (residual)", steps_col, "largest residual", "p50 / p99",
            "noise floor", "polish tip move (mm)", "Coulomb evaluations", "converged", "time (s)"]
    split_text = "-" if r["split_outer"] is None else f"{r['split_outer']} ({r['split_residual']:.2e})"
    row = [f"{r['fibers']:,} x {r['segments']}", r["tracers"], split_text,
           f"{r['newton_steps']} ({r['cg_iterations']})" if fin == "Newton-CG" else str(r["newton_steps"]),
           f"{r['residual']:.2e}",
           f"{pct.get('p50', float('nan')):.1e} / {pct.get('p99', float('nan')):.1e}",
           "-" if r["noise_floor"] is None else f"{r['noise_floor']:.1e}",
           "-" if r["polish_tip_move"] is None else f"{1e3 * r['polish_tip_move']:.2g}",
           r["coulomb_evaluations"], "yes" if r["success"] else f"no ({r['status']})", f"{r['seconds']:.0f}"]
    lines = [f"# {fin} on the charged half scalp ({r['fibers']:,} x {r['segments']} at {r['multiple']:g}x the "
             f"paper's charge, {r['resolution']})", "",
             f"Command: `python validation/charged_newton.py --resolution {r['resolution']}"
             + (f" --newton {a.newton}" if a.newton else "")
             + (f" --coupling {a.coupling}" if a.coupling != "newton" else "")
             + (f" --multiple {a.multiple:g}" if a.multiple is not None else "")
             + (f" --tolerance {a.tolerance:g}" if a.tolerance != TOLERANCE else "")
             + (f" --coulomb-tolerance {a.coulomb_tolerance:g}" if a.coulomb_tolerance != COULOMB_TOLERANCE else "")
             + (f" --eliminate {a.eliminate}" if a.eliminate else "")
             + f"`. Coupling `{r['coupling']}`. Goal: largest fiber residual <= {r['tolerance']:g} "
             f"(FMM {r['coulomb_tolerance']:g}); split for at most {r['split_cap']} outer iterations, then {fin} "
             f"(at most {r['newton_cap']} steps). Setup (head, scalp, uncharged start) {r['setup_seconds']:.0f} s, "
             "not in the time below.", "", md_table(cols, [row])]
    tag = (r["resolution"] + ("" if a.coupling == "newton" else f"_{a.coupling}")
           + ("" if a.multiple is None else f"_{a.multiple:g}x") + (f"_eliminate{a.eliminate}" if a.eliminate else ""))
    (d / f"report_{tag}.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = r["history"]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    if h:
        k = [x["step"] for x in h]
        ax.semilogy(k, [x["residual"] for x in h], "o-", ms=3, label="largest fiber residual")
        ax.semilogy(k, [x["median"] for x in h], "s-", ms=3, label="median")
        ax.semilogy([k[-1] + 1], [r["residual"]], "*", color="C0", ms=9, label="largest, final (fresh tree)")
    ax.axhline(r["tolerance"], color="0.5", ls="--", lw=0.8, label="goal")
    if r["noise_floor"]:
        ax.axhline(r["noise_floor"], color="C3", ls=":", lw=0.8, label="noise floor at the end")
    ax.set_xlabel(f"{fin} {'step' if fin == 'Newton-CG' else 'iteration'} (after the split)")
    ax.set_ylabel("relative torque residual")
    ax.set_title(f"{r['fibers']:,} x {r['segments']} at {r['multiple']:g}x: "
                 + ("converged" if r["success"] else "not converged"))
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(d / f"newton_{tag}.png", dpi=120)
    print("\n".join(lines))
    return 0 if r["success"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
