"""FEM vs the Coulomb engine for the paper's charged tress (issue 6, Sec. 4).

The 300-fiber curly tress (hanging under gravity, uncharged equilibrium) carries the
paper's -7.7e-4 statC/cm per fiber as tracers at 330 per metre. With the head
transparent, phi and E from the FEM are compared with the Coulomb direct sum over a
4 x 4 cm patch 12 cm from the tress surface along +y (21 x 21 points, worst error
relative to the largest |E| and |phi| on the patch). Every configuration is meshed from
scratch (no cache), so the wall times include meshing; the forms are compiled once
before timing (the JIT cost of a fresh machine is reported separately).

Goal: worst E error <= 1e-3 in <= 10 s including meshing, and a path to 1e-4.

    python validation/fem_vs_coulomb.py [coarse|full]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

from hairfield.fem.mesh import MeshSpec, Patch, build_mesh  # noqa: E402
from hairfield.pipeline.fem_stage import point_from_surface, tracers_of  # noqa: E402

LINE_DENSITY = -7.7e-4 * 3.33564e-10 / 1e-2  # statC/cm -> C/m: -2.568e-11
DISTANCE = 0.12
WIDTH = 0.04
NGRID = 21
#: the default configuration of the FEM stage (hairfield.pipeline.fem_stage)
DEFAULT = {
    "degree": 2,
    "mesh_size": 0.01,
    "probe_mesh_size": 0.0025,
    "grading": 0.25,
    "R": 0.5,
    "boundary": "robin",
}


def tress_charges() -> tuple[np.ndarray, np.ndarray]:
    """Tracer positions (M, 3) and charges (M,) of the paper's tress."""
    from hairfield.pipeline.planning import resolve_scene
    from hairfield.pipeline.runner import run
    from hairfield.scene import builtin_scene_path

    sc = resolve_scene(builtin_scene_path("tress"))  # the uncharged tress's hanging shape
    nodes = run(sc).nodes
    return tracers_of(sc, nodes, line_density=LINE_DENSITY)


def patch_of(pos: np.ndarray) -> tuple[Patch, np.ndarray]:
    probe = point_from_surface(pos, np.array([0.0, 1.0, 0.0]), DISTANCE)
    return Patch.centred(probe, np.array([0.0, 1.0, 0.0]), WIDTH), probe


def one(
    pos: np.ndarray,
    q: np.ndarray,
    patch: Patch,
    ref: tuple[np.ndarray, np.ndarray],
    cache: Path,
    *,
    degree: int,
    mesh_size: float,
    probe_mesh_size: float,
    grading: float,
    R: float,
    boundary: str,
    outer: float = 8.0,
) -> dict:
    from hairfield.fem.solve import solve

    t0 = time.perf_counter()
    c = pos.mean(axis=0)
    nfine = max(2, int(np.ceil(WIDTH / probe_mesh_size)) + 1)
    spec = MeshSpec(
        center=tuple(c),
        outer_radius=R,
        charge_points=pos,
        mesh_size=mesh_size,
        probe_points=patch.grid(nfine),
        probe_mesh_size=probe_mesh_size,
        grading=grading,
        outer_size=R / outer,
    )
    m = build_mesh(spec, cache_dir=cache, use_cache=False)
    s = solve(m, pos, q, degree=degree, boundary=boundary)
    pts = patch.grid(NGRID)
    phi, e = s.evaluate(pts)
    total = time.perf_counter() - t0
    t1 = time.perf_counter()
    s2 = solve(
        build_mesh(spec, cache_dir=cache), pos, q, degree=degree, boundary=boundary
    )  # cached mesh
    s2.evaluate(pts)
    resolve = time.perf_counter() - t1
    pr, er = ref
    e_err = float(np.linalg.norm(e - er, axis=1).max() / np.linalg.norm(er, axis=1).max())
    p_err = float(np.abs(phi - pr).max() / np.abs(pr).max())
    return {
        "degree": degree,
        "mesh_size": mesh_size,
        "probe_mesh_size": probe_mesh_size,
        "grading": grading,
        "R": R,
        "boundary": boundary,
        "outer": outer,
        "cells": s.cells,
        "dofs": s.dofs,
        "iterations": s.solver.nit,
        "converged": s.solver.success,
        "mesh_s": m.seconds,
        "solve_s": s.solve_seconds,
        "total_s": total,
        "resolve_s": resolve,
        "E_err": e_err,
        "phi_err": p_err,
        "E_err_map": (np.linalg.norm(e - er, axis=1) / np.linalg.norm(er, axis=1).max()).reshape(
            NGRID, NGRID
        ),
    }


def configurations(resolution: str) -> list[dict]:
    d = DEFAULT
    cfg = [dict(d)]
    if resolution == "coarse":
        cfg += [dict(d, degree=3, probe_mesh_size=0.006, grading=0.3)]
        return cfg
    for hp in (0.006, 0.004, 0.0018):
        cfg.append(dict(d, probe_mesh_size=hp))
    for hp in (0.01, 0.005, 0.0025):
        cfg.append(dict(d, degree=1, probe_mesh_size=hp))
    for hp in (0.008, 0.006, 0.004):
        cfg.append(dict(d, degree=3, probe_mesh_size=hp, grading=0.3))
    for R in (0.3, 1.0):
        cfg.append(dict(d, R=R))
    cfg.append(dict(d, boundary="dirichlet"))
    cfg.append(dict(d, degree=3, probe_mesh_size=0.008, grading=0.3, R=1.0, outer=16))
    # the path to 1e-4: P3 with the charges' free-space data on the outer sphere
    cfg.append(dict(d, boundary="coulomb"))
    cfg.append(dict(d, degree=3, probe_mesh_size=0.006, grading=0.3, R=0.3, boundary="coulomb"))
    cfg.append(dict(d, degree=3, probe_mesh_size=0.004, grading=0.3, boundary="coulomb"))
    return cfg


def run(resolution: str = "coarse") -> dict:
    """Compare FEM and Coulomb over the patch for the configurations of `resolution`."""
    from hairfield.coulomb.engine import evaluate
    from hairfield.fem.solve import solve

    t = time.perf_counter()
    pos, q = tress_charges()
    t_tress = time.perf_counter() - t
    patch, probe = patch_of(pos)
    ref = evaluate(pos, q, patch.grid(NGRID), method="direct", regularisation=0.0)
    cache = Path(tempfile.mkdtemp(prefix="hairfield-fem-"))
    # compile the forms once (JIT) on a tiny mesh, so the timings below are steady state
    t = time.perf_counter()
    for deg in sorted({c["degree"] for c in configurations(resolution)}):
        tiny = MeshSpec(
            center=(0.0, 0.0, 0.0), outer_radius=0.2, charge_points=np.zeros((1, 3)), mesh_size=0.05
        )
        solve(build_mesh(tiny, cache_dir=cache), np.zeros((1, 3)), np.array([1e-12]), degree=deg)
    t_jit = time.perf_counter() - t
    rows = [one(pos, q, patch, ref, cache, **c) for c in configurations(resolution)]
    default = rows[0]
    return {
        "tracers": len(pos),
        "total_charge": float(q.sum()),
        "probe": probe.tolist(),
        "E_probe_coulomb": float(np.linalg.norm(ref[1][NGRID * NGRID // 2])),
        "seconds_tress": t_tress,
        "seconds_jit_warmup": t_jit,
        "rows": rows,
        "default": default,
        "goal_met": bool(default["E_err"] <= 1e-3 and default["total_s"] <= 10.0),
    }


def main(resolution: str = "full") -> int:
    r = run(resolution)
    d = output_dir("fem_vs_coulomb")
    keys = [
        "degree",
        "probe_mesh_size",
        "R",
        "boundary",
        "outer",
        "cells",
        "dofs",
        "iterations",
        "mesh_s",
        "solve_s",
        "total_s",
        "resolve_s",
        "E_err",
        "phi_err",
    ]
    rows = [[x[k] * 1e3 if k == "probe_mesh_size" else x[k] for k in keys] for x in r["rows"]]
    df = r["default"]
    rep = [
        "# FEM vs Coulomb: the paper's tress, a 4 x 4 cm patch 12 cm from its surface",
        "",
        f"{r['tracers']:,} tracers, total charge {r['total_charge']:.3e} C; "
        f"patch centre {np.round(r['probe'], 4).tolist()} m, "
        f"|E| there {r['E_probe_coulomb']:.1f} V/m (Coulomb direct sum). Errors: worst over a {NGRID} x {NGRID} grid, "
        "relative to the largest |E| (|phi|) on the patch. Times in s on this machine (2 cores), meshing included "
        f"(`total_s`: mesh + solve + evaluation, no cache; `resolve_s`: the same with the cached mesh). "
        f"Form compilation (JIT) before timing: {r['seconds_jit_warmup']:.1f} s (once per machine).",
        "",
        md_table(
            [
                "P",
                "h_probe mm",
                "R m",
                "outer BC",
                "R/h_outer",
                "cells",
                "dofs",
                "CG its",
                "mesh s",
                "solve s",
                "total s",
                "re-solve s",
                "E err",
                "phi err",
            ],
            rows,
        ),
        "",
        f"**Default (P2, Robin, h = 1 cm at the charges, 2.5 mm over the patch, R = 0.5 m):** worst E error "
        f"{df['E_err']:.2e}, phi error {df['phi_err']:.2e}, {df['total_s']:.1f} s including meshing "
        f"({df['cells']:,} cells). Goal (E <= 1e-3 in <= 10 s): {'met' if r['goal_met'] else 'NOT met'}.",
        "",
        "E is the mean of the finite-element field over a ball about each point (radius 4 probe cells, "
        "`hairfield.fem.solve.BallRecovery`, exact for harmonic fields by the mean-value property): "
        "measured 8.7e-4 in the point's own cell, 1.4e-4 from the ball (P2 default, issue 21). "
        "What limits the error: with the Robin condition (exact for the monopole; the dipole vanishes "
        "about the charge centroid) the tress's quadrupole and higher moments see the truncation, so P3 "
        "saturates at about 2e-4 on E and 7e-5 on phi at R = 0.5 m (R = 1 m: phi 3e-6). The path to 1e-4: "
        'P3 with `boundary = "coulomb"` (the same Robin operator with the charges\' own free-space data '
        "on the sphere; exact in free space, not independent of the Coulomb sum at the boundary, so the "
        "cross-check itself uses Robin). P1 does not get below about 1 % on E (piecewise-constant field). "
        "The Dirichlet outer boundary (phi = 0) shifts phi by about -Q/(4 pi eps0 R).",
    ]
    (d / "report.md").write_text("\n".join(rep) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    for deg, mk in ((1, "s"), (2, "o"), (3, "^")):
        xs = [
            x
            for x in r["rows"]
            if x["degree"] == deg and x["boundary"] == "robin" and x["R"] == DEFAULT["R"]
        ]
        if xs:
            ax[0].loglog(
                [x["total_s"] for x in xs], [x["E_err"] for x in xs], mk + "-", label=f"P{deg}"
            )
    ax[0].axhline(1e-3, color="k", lw=0.6, ls="--")
    ax[0].axvline(10, color="k", lw=0.6, ls="--")
    ax[0].set_xlabel("wall time incl. meshing, s")
    ax[0].set_ylabel("worst |E| error over the patch")
    ax[0].legend()
    ax[0].set_title("FEM vs Coulomb direct sum")
    im = ax[1].imshow(df["E_err_map"].T, origin="lower", extent=[-2, 2, -2, 2], cmap="viridis")
    fig.colorbar(im, ax=ax[1], label="|E_fem - E_coulomb| / max|E|")
    ax[1].set_xlabel("x, cm")
    ax[1].set_ylabel("z, cm")
    ax[1].set_title("default P2: error over the patch")
    fig.tight_layout()
    fig.savefig(d / "fem_vs_coulomb.png", dpi=110)
    print((d / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "full"))
