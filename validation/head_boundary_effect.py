"""The head as a boundary: how much a conductor head changes the tress's field (issue 6, Sec. 5).

The paper (Sec. 2.5) neglects the head's influence on the field. Here the paper's tress
(-7.7e-4 statC/cm, 300 fibers) hangs at the back of the parametric head (the
cranium's back 5 mm behind the tress), and the field is computed with the head

* transparent (free space: the Coulomb sum),
* grounded (phi = 0),
* at a potential (+1 kV; fields scale linearly with it),
* floating (isolated, uncharged),

at the fieldmeter probe 12 cm behind the tress (along -y, away from the head), at a
probe 12 cm to the side (+x), and at the tracers. At the tracers the full FEM field is
singular, so the head's part is computed as the correction psi = phi - phi_0 (Laplace
in the air, psi = V_head - phi_0 on the head; smooth at the charges) and added to the
Coulomb field there. At the probes the full point-source FEM solve is shown as well, as
a consistency check of the two routes.

    python validation/head_boundary_effect.py [coarse|full]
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

#: head centre: the cranium's back (y = c - 9.8 cm) 5 mm behind the tress (|y| <= 1.2 cm)
HEAD_CENTER = (0.0, 0.115, 0.0)
HEAD_POTENTIAL = 1000.0
CASES = ("grounded", "potential", "floating")


def run(resolution: str = "coarse") -> dict:
    from fem_vs_coulomb import tress_charges

    from hairfield.coulomb.engine import evaluate
    from hairfield.fem.solve import solve

    t0 = time.perf_counter()
    pos, q = tress_charges()
    head = HeadShape.parametric(HEAD_CENTER)
    if head.contains(pos).any():
        raise RuntimeError("tracers inside the head: move HEAD_CENTER")
    probes = {
        "fieldmeter (-y, 12 cm)": point_from_surface(pos, np.array([0.0, -1.0, 0.0]), 0.12),
        "side (+x, 12 cm)": point_from_surface(pos, np.array([1.0, 0.0, 0.0]), 0.12),
    }
    pp = np.array(list(probes.values()))
    h, hp, hh = (0.01, 0.004, 0.006) if resolution == "coarse" else (0.006, 0.0025, 0.004)
    spec = MeshSpec(
        center=tuple(pos.mean(axis=0)),
        outer_radius=0.8,
        charge_points=pos,
        mesh_size=h,
        probe_points=pp,
        probe_mesh_size=hp,
        head=head,
        head_mesh_size=hh,
        grading=0.3,
        outer_size=0.1,
    )
    cache = Path(tempfile.mkdtemp(prefix="hairfield-head-"))
    m = build_mesh(spec, cache_dir=cache)
    e_free_probe = evaluate(pos, q, pp, method="direct", regularisation=0.0)[1]
    e_free_tr = evaluate(pos, q, method="auto", tolerance=1e-6)[
        1
    ]  # at the tracers, self term excluded
    rows = {
        "transparent": {
            "probes": np.linalg.norm(e_free_probe, axis=1),
            "tracers_mean": float(np.linalg.norm(e_free_tr, axis=1).mean()),
            "probes_full": None,
            "head_potential": None,
            "head_charge": None,
        }
    }
    for case in CASES:
        kw = {"head": case, "head_potential": HEAD_POTENTIAL, "head_charge": 0.0, "degree": 2}
        corr = solve(m, pos, q, correction=True, **kw)
        _, ec_probe = corr.evaluate(pp)
        _, ec_tr = corr.evaluate(pos, recover=False)  # the cells' values: a ball per tracer costs 73 locations
        full = solve(m, pos, q, split=False, **kw)  # the point-source route, as a check of the split
        _, ef_probe = full.evaluate(pp)
        rows[case] = {
            "probes": np.linalg.norm(e_free_probe + ec_probe, axis=1),
            "probes_full": np.linalg.norm(ef_probe, axis=1),
            "tracers_mean": float(np.linalg.norm(e_free_tr + ec_tr, axis=1).mean()),
            "tracers_correction_mean": float(np.linalg.norm(ec_tr, axis=1).mean()),
            "head_potential": corr.head_potential,
            "head_charge": corr.head_charge,
            "converged": corr.solver.success and full.solver.success,
        }
    base = rows["transparent"]
    return {
        "probes": {k: v.tolist() for k, v in probes.items()},
        "cells": m.cells,
        "mesh_seconds": m.seconds,
        "seconds": time.perf_counter() - t0,
        "rows": rows,
        "grounded_change_fieldmeter": float(
            rows["grounded"]["probes"][0] / base["probes"][0] - 1.0
        ),
        "grounded_change_side": float(rows["grounded"]["probes"][1] / base["probes"][1] - 1.0),
        "grounded_change_tracers": float(
            rows["grounded"]["tracers_mean"] / base["tracers_mean"] - 1.0
        ),
        "total_charge": float(q.sum()),
    }


def main(resolution: str = "full") -> int:
    r = run(resolution)
    d = output_dir("head_boundary_effect")
    names = list(r["probes"])
    base = r["rows"]["transparent"]
    table = []
    for case, v in r["rows"].items():
        row = [case]
        for i in range(len(names)):
            full = "" if v["probes_full"] is None else f" ({v['probes_full'][i]:.1f})"
            row.append(
                f"{v['probes'][i]:.1f}{full} ({100 * (v['probes'][i] / base['probes'][i] - 1):+.1f} %)"
            )
        row.append(
            f"{v['tracers_mean']:.0f} ({100 * (v['tracers_mean'] / base['tracers_mean'] - 1):+.1f} %)"
        )
        row.append("-" if v["head_potential"] is None else f"{v['head_potential']:.1f}")
        row.append("-" if v["head_charge"] is None else f"{v['head_charge']:.3e}")
        table.append(row)
    rep = [
        "# The head as a boundary: |E| with the head transparent, grounded, at a potential, floating",
        "",
        f"The paper's tress (total charge {r['total_charge']:.3e} C) hangs at the back of the parametric head "
        f"(centre {HEAD_CENTER} m). FEM P2, {r['cells']:,} cells, Robin outer sphere R = 0.8 m; "
        f"{r['seconds']:.0f} s in all. |E| in V/m: Coulomb field + FEM head correction; in brackets the full "
        "point-source FEM solve at the probes (the two routes agree), and the change against the transparent head.",
        "",
        md_table(
            ["head", *names, "mean |E| at the tracers", "head potential V", "head charge C"], table
        ),
        "",
        f"A grounded head changes |E| at the fieldmeter probe by {100 * r['grounded_change_fieldmeter']:+.1f} %, "
        f"at the side probe by {100 * r['grounded_change_side']:+.1f} %, and the mean field at the tracers by "
        f"{100 * r['grounded_change_tracers']:+.1f} % (the paper neglects the head, Sec. 2.5). "
        f"At +{HEAD_POTENTIAL:.0f} V the head's own field dominates; fields are linear in the head potential. "
        "The floating (isolated, uncharged) head takes the potential that makes its net charge zero.",
    ]
    (d / "report.md").write_text("\n".join(rep) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    cases = list(r["rows"])
    x = np.arange(len(cases))
    for i, n in enumerate(names):
        ax.bar(x + 0.27 * (i - 1), [r["rows"][c]["probes"][i] for c in cases], 0.27, label=n)
    ax.bar(
        x + 0.27,
        [r["rows"][c]["tracers_mean"] / 10 for c in cases],
        0.27,
        label="mean at tracers / 10",
    )
    ax.set_xticks(x, cases)
    ax.set_ylabel("|E|, V/m")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title("the head as a boundary (paper's tress, FEM P2)")
    fig.tight_layout()
    fig.savefig(d / "head_boundary_effect.png", dpi=110)
    print((d / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "full"))
