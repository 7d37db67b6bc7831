"""The patent's fieldmeter vs the paper's tress (issue 6, Sec. 8).

The paper compares its mean field at the tracers (13 kV/m) with a patent's fieldmeter
readings, 20-120 kV/m with the sensing probe 12 cm from the surface of combed tresses.
Here, for the paper's tress (300 curly fibers, 30 cm, -7.7e-4 statC/cm per fiber,
tracers at 330 per metre, hanging under gravity), side by side:

* the field 12 cm from the tress surface by FEM (P2, transparent head) and by the
  Coulomb direct sum,
* the mean field at the tracers (Coulomb engine, the paper's figure),
* the patent's range,

and the inverse: the line charge density that gives 20 kV/m and 120 kV/m at the probe,
without a head and with the tress at the back of a grounded parametric head. The inverse
is linear at the hanging shape; at those charges the fibers would spread (the charged
equilibrium), so it is a lower bound on the shape change, not a prediction of it.

At ``full`` resolution, the self-consistent answer beside it (issue 25): the charge whose
*charged equilibrium* reads 20, 45 and 120 kV/m at the fieldmeter fixed where the hanging
tress puts it (`hairfield.pipeline.calibrate`, the built-in ``tress_charged`` scene), free
standing and at the back of a grounded parametric head (the fieldmeter on the far side,
read by the FEM). Minutes to an hour per target on two cores (docs/notes/calibrate.md);
``--calibration lite`` calibrates the same tress with 50 segments and 100 tracers per
metre (9,000 tracers, about 3x faster), ``--targets`` and ``--settings`` pick a part.

    python validation/patent_fieldmeter.py [coarse|full] [--calibration full|lite]
        [--targets 20,45,120] [--settings free,grounded]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

from hairfield.fem.mesh import HeadShape, MeshSpec, build_mesh  # noqa: E402
from hairfield.pipeline.fem_stage import point_from_surface  # noqa: E402

STATC_PER_CM = 3.33564e-10 / 1e-2  # C/m per statC/cm
PAPER_DENSITY = -7.7e-4  # statC/cm
PATENT = (20e3, 120e3)  # V/m
PAPER_MEAN = 13e3  # V/m


def run(resolution: str = "coarse") -> dict:
    from fem_vs_coulomb import LINE_DENSITY, tress_charges
    from head_boundary_effect import HEAD_CENTER

    from hairfield.coulomb.engine import evaluate
    from hairfield.fem.solve import solve

    t0 = time.perf_counter()
    pos, q = tress_charges()
    cache = Path(tempfile.mkdtemp(prefix="hairfield-patent-"))
    hp = 0.004 if resolution == "coarse" else 0.0025
    out: dict = {"line_density_C_per_m": LINE_DENSITY, "tracers": len(pos)}
    e_tr = np.linalg.norm(evaluate(pos, q, method="auto", tolerance=1e-6)[1], axis=1)
    out["mean_field_tracers"] = float(e_tr.mean())
    out["median_field_tracers"] = float(np.median(e_tr))
    cases = {}
    for name, direction, head in (
        ("free (+y)", (0.0, 1.0, 0.0), None),
        ("grounded head (-y, behind)", (0.0, -1.0, 0.0), HeadShape.parametric(HEAD_CENTER)),
    ):
        probe = point_from_surface(pos, np.array(direction), 0.12)
        spec = MeshSpec(
            center=tuple(pos.mean(axis=0)),
            outer_radius=0.5 if head is None else 0.8,
            charge_points=pos,
            mesh_size=0.01,
            probe_points=probe[None],
            probe_mesh_size=hp,
            head=head,
            head_mesh_size=0.006,
            grading=0.25 if head is None else 0.3,
            outer_size=0.0625 if head is None else 0.1,
        )
        m = build_mesh(spec, cache_dir=cache)
        s = solve(m, pos, q, degree=2, head="transparent" if head is None else "grounded")
        e_fem = float(np.linalg.norm(s.evaluate(probe[None])[1][0]))
        e_coul = float(
            np.linalg.norm(evaluate(pos, q, probe[None], method="direct", regularisation=0.0)[1][0])
        )
        cases[name] = {
            "probe": probe.tolist(),
            "E_fem": e_fem,
            "E_coulomb": e_coul,
            "cells": s.cells,
            # linear in the charge at fixed shape
            "density_for": {f"{int(e / 1e3)} kV/m": PAPER_DENSITY * e / e_fem for e in PATENT},
        }
    out["cases"] = cases
    out["seconds"] = time.perf_counter() - t0
    free = cases["free (+y)"]
    out["E_probe_fem"] = free["E_fem"]
    out["ratio_patent_low_to_fem"] = PATENT[0] / free["E_fem"]
    return out


def calibration_scene(setting: str = "free", calibration: str = "full") -> dict:
    """The built-in charged tress as a scene mapping for `calibrate`.

    `setting` ``"free"``: as built in (fieldmeter on +y); ``"grounded"``: the parametric
    head behind the tress (`head_boundary_effect.HEAD_CENTER`), ``[fem] head =
    "grounded"``, the fieldmeter on the far side (-y). `calibration` ``"lite"``: 50
    segments and 100 tracers per metre. No field map (the calibration reads one probe).
    """
    import tomllib

    from head_boundary_effect import HEAD_CENTER

    if setting not in ("free", "grounded") or calibration not in ("full", "lite"):
        raise ValueError(f"setting = {setting!r}, calibration = {calibration!r}: free|grounded, full|lite")
    path = Path(__file__).resolve().parents[1] / "hairfield" / "scenes" / "tress_charged.toml"
    raw = tomllib.loads(path.read_text())
    raw["output"].pop("grid", None)
    if calibration == "lite":
        raw["hair"]["segments"] = 50
        raw["charge"]["tracer_density"] = "100 /m"
    if setting == "grounded":
        raw["head"] = {"shape": "parametric", "center": [f"{100 * c:g} cm" for c in HEAD_CENTER]}
        raw["fem"]["head"] = "grounded"
        raw["probe"][0]["along"] = [0, -1, 0]
    return raw


def self_consistent(targets: tuple[float, ...] = (20e3, 45e3, 120e3), settings: tuple[str, ...] = ("free",),
                    calibration: str = "full") -> dict[str, dict]:
    """`calibrate` the paper's charged tress to each target (V/m) at the fixed fieldmeter."""
    paper = PAPER_DENSITY * STATC_PER_CM
    return {f"{int(e / 1e3)} kV/m, {setting}": _calibrated(calibration_scene(setting, calibration), e, paper)
            for setting in settings for e in targets}


def _calibrated(scene: dict, e: float, paper: float) -> dict:
    """One target's row of the self-consistent table."""
    from hairfield.pipeline.calibrate import calibrate

    t = time.perf_counter()
    c = calibrate(scene, probe="fieldmeter", target=e, rtol=1e-2)
    last = c.run.summary if c.run is not None else {}
    best = max((p for p in c.points if p.reading is not None), key=lambda p: abs(p.line_density))
    return {
        "success": c.success, "message": c.message, "times_paper": c.line_density / paper,
        "linear_times_paper": c.linear_estimate / paper, "reading": c.reading,
        "tip_spread": last.get("tips", {}).get("spread", best.tip_spread),
        "mean_field_tracers": last.get("mean_field_at_tracers", best.mean_field_at_tracers),
        "evaluations": c.nfev, "seconds": time.perf_counter() - t,
    }


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("resolution", nargs="?", default="full", choices=("coarse", "full"))
    ap.add_argument("--calibration", default="full", choices=("full", "lite"))
    ap.add_argument("--targets", default="20,45,120", help="kV/m, comma-separated")
    ap.add_argument("--settings", default="free,grounded", help="free, grounded, comma-separated")
    a = ap.parse_args(argv)
    resolution = a.resolution
    # checked before any work
    settings = tuple(x.strip() for x in a.settings.split(",") if x.strip())
    bad = [x for x in settings if x not in ("free", "grounded")]
    if bad:
        ap.error(f"--settings {a.settings!r}: {bad[0]!r} is not free or grounded")
    try:
        targets = tuple(float(x) * 1e3 for x in a.targets.split(","))
    except ValueError:
        ap.error(f"--targets {a.targets!r}: numbers in kV/m, comma-separated")
    r = run(resolution)
    if resolution == "full":
        r["self_consistent"] = self_consistent(targets, settings, a.calibration)
    d = output_dir("patent_fieldmeter")
    free = r["cases"]["free (+y)"]
    gh = r["cases"]["grounded head (-y, behind)"]
    side = [
        ["field 12 cm from the tress, FEM (no head)", f"{free['E_fem'] / 1e3:.3f} kV/m"],
        ["field 12 cm from the tress, Coulomb direct sum", f"{free['E_coulomb'] / 1e3:.3f} kV/m"],
        ["field 12 cm behind the tress on a grounded head, FEM", f"{gh['E_fem'] / 1e3:.3f} kV/m"],
        [
            "mean field at the tracers (Coulomb engine)",
            f"{r['mean_field_tracers'] / 1e3:.1f} kV/m "
            f"(median {r['median_field_tracers'] / 1e3:.1f})",
        ],
        ["the paper: mean field at the tracers", f"{PAPER_MEAN / 1e3:.0f} kV/m"],
        [
            "the patent: fieldmeter 12 cm from the tress",
            f"{PATENT[0] / 1e3:.0f}-{PATENT[1] / 1e3:.0f} kV/m",
        ],
    ]
    inv = [
        [
            name,
            f"{c['density_for']['20 kV/m']:.3g}",
            f"{c['density_for']['120 kV/m']:.3g}",
            f"{c['density_for']['20 kV/m'] / PAPER_DENSITY:.0f}x - {c['density_for']['120 kV/m'] / PAPER_DENSITY:.0f}x",
        ]
        for name, c in r["cases"].items()
    ]
    rep = [
        "# The patent's fieldmeter and the paper's tress",
        "",
        f"The paper's tress, {r['tracers']:,} tracers, "
        f"{PAPER_DENSITY:g} statC/cm = {r['line_density_C_per_m']:.3e} C/m "
        f"per fiber, hanging under gravity. FEM P2 ({free['cells']:,} / {gh['cells']:,} cells); {r['seconds']:.0f} s.",
        "",
        md_table(["quantity", "value"], side),
        "",
        "The paper's 13 kV/m is a mean *at the tracers*, inside the tress; the patent's fieldmeter reads the field "
        f"12 cm away, where this tress gives about {free['E_fem'] / 1e3:.2f} kV/m: the two are not the same "
        f"quantity, and the patent's low end is {r['ratio_patent_low_to_fem']:.0f}x the field of the paper's "
        "charge at the probe.",
        "",
        "Line charge density per fiber (statC/cm) that gives the patent's readings at the probe (linear, at the "
        "hanging shape):",
        "",
        md_table(["setting", "for 20 kV/m", "for 120 kV/m", "x the paper's"], inv),
    ]
    if "self_consistent" in r:
        rows = [[k, f"{v['times_paper']:.1f}x" if v["success"] else "not reached",
                 f"{v['linear_times_paper']:.1f}x", f"{v['reading'] / 1e3:.2f} kV/m",
                 f"{v['tip_spread'][0] * 100:.1f} x {v['tip_spread'][1] * 100:.1f} cm",
                 f"{v['mean_field_tracers'] / 1e3:.0f} kV/m", str(v["evaluations"]), f"{v['seconds']:.0f} s"]
                for k, v in r["self_consistent"].items()]
        rep += ["", "Self-consistent (the charged equilibrium, fieldmeter fixed where the hanging tress puts it; "
                "`hairfield calibrate`; grounded: read by the FEM):", "",
                md_table(["target", "charge (x the paper's)", "linear estimate", "reading", "tip spread",
                          "mean |E| at tracers", "equilibria", "time"], rows)]
    (d / "report.md").write_text("\n".join(rep) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.8))
    labels = [
        "FEM\n12 cm",
        "Coulomb\n12 cm",
        "grounded head\n12 cm",
        "mean at\ntracers",
        "paper\nmean",
    ]
    vals = [free["E_fem"], free["E_coulomb"], gh["E_fem"], r["mean_field_tracers"], PAPER_MEAN]
    ax.bar(labels, np.array(vals) / 1e3, color=["C0", "C1", "C2", "C3", "C4"])
    ax.axhspan(
        PATENT[0] / 1e3, PATENT[1] / 1e3, color="0.85", zorder=0, label="patent fieldmeter, 12 cm"
    )
    ax.set_yscale("log")
    ax.set_ylabel("|E|, kV/m")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("the paper's tress (-7.7e-4 statC/cm) vs the patent's readings")
    fig.tight_layout()
    fig.savefig(d / "patent_fieldmeter.png", dpi=110)
    print((d / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
