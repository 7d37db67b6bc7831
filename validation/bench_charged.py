"""Benchmark of the charged equilibrium: time against the accuracy of the final shape.

The charged curly tress at the paper's parameters (-7.7e-4 statC/cm, 330 tracers/m,
65 % RH), end to end through `hairfield.run`, and the deviation of the tip positions
from a tight reference as a function of
- the Coulomb engine and tolerance (reference: direct sum, solver tolerance 1e-9),
- the segment count (reference: the finest count of the sweep),
- the tracer density (reference: the highest density of the sweep),
which measures the paper's remark that more than two expansion terms make no visual
difference. Goal: the 300-fiber tress converged in under 30 s with the tips within
0.1 mm of the tight reference.

The curly tress has more than one equilibrium: fibers wound around each other can settle
on either side of a neighbour. A run with a fast engine can therefore land in another
local minimum than the reference, and its distance from the reference then measures
which minimum it found, not how accurate it is. So every engine's result is also
*polished*: minimised further from its own end state with the exact forces (direct sum,
solver tolerance 1e-9). Its distance from that polished state is the accuracy of the
shape it found. Where the polished state is not the reference's, the energy along the
straight path between the two (in joint rotations) shows whether they are separate
minima: an interior maximum above both ends is a barrier between them.

Usage: python validation/bench_charged.py [--resolution coarse|medium|full]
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
from hairfield.scene import builtin_scene_path, load_scene  # noqa: E402

COUNTS = {"coarse": 30, "medium": 100, "full": 300}
#: relative changes of the charge for the reference's conditioning
PERTURBATIONS = (1e-9, -1e-9, 1e-6, -1e-6)


def _scene(count: int, keep_probes: bool = False, **over: Any) -> Any:
    sc = load_scene(builtin_scene_path("tress_charged"))
    hair = sc.hair.__class__(**{**sc.hair.__dict__, "count": count, "segments": over.pop("segments", 100)})
    coul = sc.coulomb.__class__(**{**sc.coulomb.__dict__,
                                   **{k: over.pop(k) for k in ("method", "tolerance") if k in over}})
    charge = sc.charge.__class__(**{**sc.charge.__dict__, **({"tracer_density": over.pop("tracer_density")}
                                                             if "tracer_density" in over else {}),
                                    "line_density": sc.charge.line_density * over.pop("charge_factor", 1.0)})
    solver = sc.solver.__class__(**{**sc.solver.__dict__, **({"tolerance": over.pop("solver_tolerance")}
                                                             if "solver_tolerance" in over else {})})
    assert not over, over
    return sc.replace(hair=hair, coulomb=coul, charge=charge, solver=solver, probes=sc.probes if keep_probes else (),
                      fem=None)


def _tips(r: Any) -> np.ndarray:
    return r.nodes[:, -1]


def _deviation_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Largest coordinate difference between two sets of tips (F, 3), in mm."""
    return float(np.abs(a - b).max() * 1e3)


class _Exact:
    """The scene's rods with the exact (direct-sum) Coulomb energy, for polishing results."""

    def __init__(self, n: int) -> None:
        from hairfield.charged.tracers import tracer_map_for_system
        from hairfield.coulomb.potential import CoulombPotential
        from hairfield.pipeline.layouts import system_for_scene
        from hairfield.pipeline.planning import plan

        sc = _scene(n)
        p = plan(sc)
        _, self.system = system_for_scene(p.scene, p.material)
        tm = tracer_map_for_system(self.system, line_density=sc.charge.line_density,
                                   tracer_density=sc.charge.tracer_density)
        self.coul = CoulombPotential(tm, method="direct", tolerance=1e-6, regularisation=sc.coulomb.regularisation)

    def polish(self, theta: np.ndarray) -> Any:
        from hairfield.rod.statics import solve_equilibrium

        return solve_equilibrium(self.system, theta0=theta, tolerance=1e-9, max_iterations=2000,
                                 potentials=[self.coul], chunk=None)

    def tips(self, theta: np.ndarray) -> np.ndarray:
        return self.system.nodes_by_fiber(self.system.positions(theta)[0])[:, -1]

    def energy(self, theta: np.ndarray) -> float:
        """Total energy (J): elastic + gravity + Coulomb, as the solvers minimise it."""
        from hairfield.rod.statics import total_energy

        return total_energy(self.system, theta, potentials=[self.coul])

    def barrier(self, th_a: np.ndarray, th_b: np.ndarray, points: int = 17) -> float:
        """Highest energy on the straight path a -> b above the higher end (J); <= 0: no barrier seen."""
        e = [self.energy(th_a + t * (th_b - th_a)) for t in np.linspace(0.0, 1.0, points)]
        return float(max(e[1:-1]) - max(e[0], e[-1]))


def run(resolution: str = "coarse") -> dict[str, Any]:
    warnings.simplefilter("ignore")
    n = COUNTS[resolution]
    out: dict[str, Any] = {"fibers": n}
    t = time.perf_counter()
    default = hairfield.run(_scene(n))
    out["default"] = {"seconds": time.perf_counter() - t, "converged": default.converged,
                      "evaluations": default.summary["solver"]["coulomb_evaluations"],
                      "coupling_criterion": default.summary["solver"]["criterion"],
                      "mean_field": default.summary.get("mean_field_at_tracers"),
                      "electric_to_gravity": default.summary.get("electric_to_gravity")}
    t = time.perf_counter()
    ref = hairfield.run(_scene(n, method="direct", solver_tolerance=1e-9))
    out["reference"] = {"seconds": time.perf_counter() - t, "converged": ref.converged,
                        "criterion": ref.summary["solver"]["criterion"], "residual": ref.summary["solver"]["residual"]}
    exact = _Exact(n)
    ref_min = exact.polish(ref.theta)
    ref_tips = exact.tips(ref_min.theta)
    out["reference"]["polish_moved_mm"] = _deviation_mm(ref_tips, _tips(ref))
    ref_energy = exact.energy(ref_min.theta)
    # conditioning: the same reference with the charge changed by a relative 1e-9 or 1e-6,
    # far below any physical or numerical precision. How far its tips move bounds how
    # closely any run can be expected to match the reference.
    out["conditioning"] = []
    for rel in PERTURBATIONS:
        t = time.perf_counter()
        rp = hairfield.run(_scene(n, method="direct", solver_tolerance=1e-9, charge_factor=1.0 + rel))
        shift = np.abs(_tips(rp) - _tips(ref)).max(axis=1)  # (F,) m
        out["conditioning"].append({"relative_charge_change": rel, "seconds": time.perf_counter() - t,
                                    "tip_deviation_mm": float(shift.max() * 1e3),
                                    "tips_beyond_0.1mm": int((shift > 1e-4).sum())})

    def basin(r: Any) -> dict[str, Any]:
        """Deviation of r from its own exact minimum, and whether that is the reference's."""
        own = exact.polish(r.theta)
        own_tips = exact.tips(own.theta)
        apart = _deviation_mm(own_tips, ref_tips)
        return {"own_minimum_deviation_mm": _deviation_mm(_tips(r), own_tips),
                "minima_apart_mm": apart,
                "barrier_J": exact.barrier(ref_min.theta, own.theta) if apart > 1e-3 else None,
                "energy_above_reference_J": exact.energy(own.theta) - ref_energy}

    rows = []
    engines = [("mixed", 1e-6), ("fmm", 1e-2), ("fmm", 1e-3), ("fmm", 1e-6)]
    for method, tol in engines:
        t = time.perf_counter()
        r = hairfield.run(_scene(n, method=method, tolerance=tol))
        rows.append({"method": method, "tolerance": tol, "seconds": time.perf_counter() - t, "converged": r.converged,
                     "tip_deviation_mm": _deviation_mm(_tips(r), _tips(ref)),
                     "evaluations": r.summary["solver"]["coulomb_evaluations"], **basin(r)})
    out["engines"] = rows
    out["default"]["tip_deviation_mm"] = _deviation_mm(_tips(default), _tips(ref))
    out["default"].update(basin(default))
    segs = [50, 100, 200] if resolution != "coarse" else [50, 100]
    runs = {s: hairfield.run(_scene(n, segments=s)) for s in segs}
    out["segments"] = [{"segments": s, "converged": r.converged,
                        "tip_deviation_mm": _deviation_mm(_tips(r), _tips(runs[segs[-1]]))}
                       for s, r in runs.items()]
    dens = [100, 330, 1000] if resolution != "coarse" else [100, 330]
    druns = {d: hairfield.run(_scene(n, tracer_density=d)) for d in dens}
    out["tracer_density"] = [{"tracer_density": d, "converged": r.converged,
                              "tip_deviation_mm": _deviation_mm(_tips(r), _tips(druns[dens[-1]]))}
                             for d, r in druns.items()]
    return out


#: issue 20, step 6: the default run's aggregates within this of a tight from-scratch reference
AGGREGATE_GOAL = 5e-3


def _aggregates(r: Any) -> dict[str, float]:
    """Tip spread across the tress (RMS, two axes, m), mean |E| at the tracers and the fieldmeter's |E| (V/m)."""
    sm = r.summary
    spread = sm["tips"]["spread"]
    return {"tip spread x": spread[0], "tip spread y": spread[1],
            "mean |E| at the tracers": sm["mean_field_at_tracers"],
            "fieldmeter |E|": float(np.linalg.norm(sm["probes"]["fieldmeter"]["field"]))}


def aggregates(resolution: str = "full") -> dict[str, Any]:
    """The default run against a tight from-scratch reference (direct sum, solver 1e-9), on aggregates.

    The tips of wound fibers are not determined to 0.1 mm (docs/validation.md); what a user
    reads from a run is its aggregates. Also: the default run's tips against its own
    exact-force polished minimum.
    """
    warnings.simplefilter("ignore")
    n = COUNTS[resolution]
    t = time.perf_counter()
    default = hairfield.run(_scene(n, keep_probes=True))
    t_default = time.perf_counter() - t
    t = time.perf_counter()
    ref = hairfield.run(_scene(n, keep_probes=True, method="direct", solver_tolerance=1e-9))
    t_ref = time.perf_counter() - t
    own = _Exact(n).polish(default.theta)
    a, b = _aggregates(default), _aggregates(ref)
    rows = [{"quantity": k, "default": a[k], "reference": b[k], "relative difference": abs(a[k] - b[k]) / abs(b[k])}
            for k in a]
    return {"fibers": n, "rows": rows, "default_seconds": t_default, "reference_seconds": t_ref,
            "default_converged": default.converged, "reference_converged": ref.converged,
            "own_minimum_deviation_mm": _deviation_mm(_tips(default), _Exact(n).tips(own.theta)),
            "met": all(r["relative difference"] <= AGGREGATE_GOAL for r in rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="full", choices=list(COUNTS))
    ap.add_argument("--aggregates", action="store_true",
                    help="only the default run's aggregates against the tight reference (issue 20, step 6)")
    a = ap.parse_args(argv)
    if a.aggregates:
        g = aggregates(a.resolution)
        cols = ["quantity", "default", "reference", "relative difference"]
        text = "\n".join([
            f"# Charged tress aggregates: default run against a tight reference ({g['fibers']} fibers)", "",
            f"Command: `python validation/bench_charged.py --resolution {a.resolution} --aggregates`. Default run "
            f"{g['default_seconds']:.1f} s (converged: {g['default_converged']}); reference (direct sum, solver "
            f"tolerance 1e-9, from scratch) {g['reference_seconds']:.1f} s (converged: {g['reference_converged']}).",
            "", md_table(cols, [[r[c] for c in cols] for r in g["rows"]]), "",
            f"- goal: every aggregate within {AGGREGATE_GOAL:.1%} of the reference: {'met' if g['met'] else 'NOT met'}",
            f"- the default run's tips against its own exact-force polished minimum: "
            f"{g['own_minimum_deviation_mm']:.3g} mm (goal 0.1 mm)"])
        (output_dir("bench_charged") / f"aggregates_{a.resolution}.md").write_text(text + "\n")
        print(text)
        return 0 if g["met"] else 1
    r = run(a.resolution)
    d = output_dir("bench_charged")
    df = r["default"]
    lines = [f"# Charged tress benchmark ({r['fibers']} fibers, 100 segments, paper's charge)", "",
             f"Default scene (`hairfield/scenes/tress_charged.toml`, coupling auto, engine auto): "
             f"{df['seconds']:.1f} s end to end, converged {df['converged']}, {df['evaluations']} Coulomb evaluations "
             f"({df['coupling_criterion']}); tips within {df['tip_deviation_mm']:.3g} mm of the tight reference "
             f"(direct sum, solver tolerance 1e-9, {r['reference']['seconds']:.1f} s, "
             + ("converged" if r["reference"]["converged"] else
                f"stopped by {r['reference']['criterion']} at residual {r['reference']['residual']:.2g}")
             + "). Mean |E| at the tracers "
             f"{(df['mean_field'] or 0) / 1e3:.2f} kV/m; "
             f"electric / gravitational force {df['electric_to_gravity']:.4f}.",
             "", f"Polished with the exact forces (direct sum, solver tolerance 1e-9) from its own end state, the "
             f"default result's tips move by {df['own_minimum_deviation_mm']:.3g} mm: that is its accuracy. Its "
             f"minimum lies {df['minima_apart_mm']:.3g} mm from the reference's"
             + (f", {df['energy_above_reference_J']:.2e} J above it, behind a barrier of {df['barrier_J']:.2e} J on "
                f"the straight path between them (separate local minima)" if (df["barrier_J"] or 0) > 0 else
                (" (the same minimum)" if df["barrier_J"] is None else
                 ", with no barrier on the straight path between them")) + ". The reference itself moves by "
             f"{r['reference']['polish_moved_mm']:.3g} mm when polished.",
             "", "## Conditioning of the reference", "",
             "The reference run again with the line charge changed by a relative 1e-9 or 1e-6 (far below any "
             "physical or numerical precision). The largest tip shift bounds how closely any other run can be "
             "expected to match the reference: the wound fibers pick a side of a neighbour on differences that "
             "small.", "",
             md_table(["relative charge change", "time (s)", "max tip shift from the reference (mm)",
                       "tips beyond 0.1 mm"],
                      [[f"{x['relative_charge_change']:+.0e}", x["seconds"], x["tip_deviation_mm"],
                        x["tips_beyond_0.1mm"]] for x in r["conditioning"]]),
             "", "## Coulomb engine and tolerance", "",
             "Deviation from the reference (from scratch), from the engine's own exact minimum (polished), and "
             "the distance between the two minima; barrier: highest energy on the straight path between them "
             "above the higher end.", "",
             md_table(["method", "tolerance", "time (s)", "Coulomb evals", "tip deviation (mm)",
                       "from own minimum (mm)", "minima apart (mm)", "barrier (J)", "converged"],
                      [[x["method"], x["tolerance"], x["seconds"], x["evaluations"], x["tip_deviation_mm"],
                        x["own_minimum_deviation_mm"], x["minima_apart_mm"],
                        "-" if x["barrier_J"] is None else f"{x['barrier_J']:.2e}", x["converged"]]
                       for x in r["engines"]]),
             "", "## Segment count (against the finest)", "",
             md_table(["segments", "max tip deviation (mm)", "converged"],
                      [[x["segments"], x["tip_deviation_mm"], x["converged"]] for x in r["segments"]]),
             "", "## Tracer density (against the highest)", "",
             md_table(["tracers / m", "max tip deviation (mm)", "converged"],
                      [[x["tracer_density"], x["tip_deviation_mm"], x["converged"]] for x in r["tracer_density"]])]
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5), constrained_layout=True)
    for x in r["engines"]:
        ax.loglog(x["seconds"], max(x["tip_deviation_mm"], 1e-6), "o", color="C0")
        ax.loglog(x["seconds"], max(x["own_minimum_deviation_mm"], 1e-6), "s", color="C1")
        ax.annotate(f"{x['method']} {x['tolerance']:g}", (x["seconds"], max(x["tip_deviation_mm"], 1e-6)), fontsize=7)
    ax.plot([], [], "o", color="C0", label="from the reference")
    ax.plot([], [], "s", color="C1", label="from its own exact minimum")
    ax.legend(fontsize=7)
    ax.axhline(0.1, color="k", ls=":")
    spread = max(x["tip_deviation_mm"] for x in r["conditioning"])
    ax.axhline(spread, color="C3", ls="--", lw=0.8)
    ax.annotate("reference under a 1e-9..1e-6 charge change", (ax.get_xlim()[0], spread), fontsize=6, color="C3",
                va="bottom")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("max tip deviation (mm)")
    fig.savefig(d / "bench_charged.png", dpi=110)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
