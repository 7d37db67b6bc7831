"""Why the split coupling stalls on the charged half scalp: its noise floor and its spectrum.

Measures, at the state where the split coupling (`hairfield.charged.equilibrium`, the
default) stands after a fixed number of outer iterations on the stand-in (a half scalp
at 4x the paper's charge, the scalp charged, FMM at 1e-3):

1. The noise floor of the residual: the per-fiber relative torque residual of the same
   state, its Coulomb field evaluated (a) as the solver does (our FMM at 1e-3), (b) with
   the octree's root box shifted (a zero charge placed beyond the hair enlarges and moves
   the bounding box the tree is rooted at), (c) with the expansion order p + 1, and
   (r) by a reference (the float64 direct sum, or the FMM at 1e-8 where that is too
   slow). The largest and median differences of the fiber residuals say how far below the
   residual's goal the engine's error lets a solver go.
2. The spectrum of the Hessian of the total energy (rods, gravity, scalp barrier and
   eq. 8, Coulomb) at that state, preconditioned by the per-fiber blocks (rod, gravity,
   barrier, the Coulomb forces frozen as dead loads; made positive definite): Lanczos with
   full reorthogonalisation, Hessian-vector products by central differences of the exact
   gradient (float64 direct sum, or on large scenes our FMM at 1e-10 with its root box
   pinned, so that the differenced energy is one smooth function). Negative Ritz values are directions of
   negative curvature (Earnshaw: the collective part of the Coulomb Hessian only appears
   coupled); many small ones ask for a coarse space.

Usage: python validation/charged_spectrum.py [--resolution coarse|full] [--outer N] [--lanczos N]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402
from half_scalp_charged import _scene  # noqa: E402

import hairfield  # noqa: E402
from hairfield.charged.equilibrium import solve_charged  # noqa: E402
from hairfield.charged.tracers import tracer_map_for_system  # noqa: E402
from hairfield.constants import K_COULOMB  # noqa: E402
from hairfield.coulomb.engine import evaluate  # noqa: E402
from hairfield.coulomb.treecode import expansion_for_tolerance, tree_raw  # noqa: E402
from hairfield.head.model import from_scene as head_from_scene  # noqa: E402
from hairfield.pipeline.head_stage import head_potentials  # noqa: E402
from hairfield.pipeline.layouts import system_for_scene  # noqa: E402
from hairfield.rod.material import from_scene as material_from_scene  # noqa: E402
from hairfield.rod.statics import fiber_residual, reference_torque  # noqa: E402

#: (fibers, segments, charge multiple, outer iterations, Lanczos steps)
RESOLUTIONS = {"tiny": (48, 16, 4.0, 3, 12), "coarse": (256, 30, 4.0, 6, 20), "medium": (1024, 50, 4.0, 10, 25),
               "full": (4096, 100, 4.0, 12, 30)}
COULOMB_TOLERANCE = 1e-3
log = logging.getLogger("charged_spectrum")


def _setup(nf: int, segments: int, multiple: float) -> dict[str, Any]:
    """The stand-in's rod system, tracers and head loads (as `hairfield.run` builds them)."""
    raw = _scene(nf, segments, True, multiple)
    raw["coulomb"]["tolerance"] = COULOMB_TOLERANCE
    sc = hairfield.load_scene(raw)
    mat = material_from_scene(sc.environment.humidity, sc.material)
    head = head_from_scene(sc.head)
    _, system = system_for_scene(sc, mat, head=head)
    assert sc.charge is not None and head is not None
    tm = tracer_map_for_system(system, line_density=sc.charge.line_density, tracer_density=sc.charge.tracer_density)
    return {"scene": sc, "system": system, "tracers": tm, "potentials": head_potentials(sc, system, head),
            "regularisation": sc.coulomb.regularisation}


def _forces(s: dict[str, Any], nodes: np.ndarray, field: np.ndarray) -> np.ndarray:
    """Total node forces (N, 3): gravity, the tracers' Coulomb forces q E, minus the head loads' gradients."""
    tm, system = s["tracers"], s["system"]
    f = system.gravity_forces() + np.asarray(tm.to_nodes(tm.charges[:, None] * field))
    for p in s["potentials"]:
        f = f - p(nodes)[1]
    return f


def _fiber_residuals(s: dict[str, Any], theta: np.ndarray, field: np.ndarray, t_ref: np.ndarray) -> np.ndarray:
    system = s["system"]
    nodes, _ = system.positions(theta)
    g = system.energy_gradient(theta, _forces(s, nodes, field)).grad
    return fiber_residual(system, g, t_ref)


def _tree_field(pos: np.ndarray, q: np.ndarray, a: float, *, tolerance: float, order: int | None = None,
                theta: float | None = None, shift: bool = False) -> np.ndarray:
    """Field (M, 3) at the tracers by our FMM; `shift` adds a zero charge that moves the root box."""
    src, qq = pos, q
    if shift:
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        src = np.vstack([pos, hi + 0.137 * (hi - lo)])  # the box grows by 13.7 % towards +x, +y, +z
        qq = np.concatenate([q, [0.0]])
    _, field, _ = tree_raw(src, qq, None, tolerance, a, order=order, theta=theta)
    return K_COULOMB * field[: len(pos)]


def noise_floor(s: dict[str, Any], theta: np.ndarray) -> dict[str, Any]:
    """Fiber residuals of one state under four evaluations of its field (see the module docstring)."""
    tm, system = s["tracers"], s["system"]
    nodes, _ = system.positions(theta)
    pos, q, a = tm.positions(nodes), np.asarray(tm.charges), s["regularisation"]
    p, th = expansion_for_tolerance(COULOMB_TOLERANCE)
    t = time.perf_counter()
    fields = {"FMM (tree) at 1e-3": _tree_field(pos, q, a, tolerance=COULOMB_TOLERANCE),
              "root box shifted": _tree_field(pos, q, a, tolerance=COULOMB_TOLERANCE, shift=True),
              f"order p+1 = {p + 1}": _tree_field(pos, q, a, tolerance=COULOMB_TOLERANCE, order=p + 1, theta=th)}
    ref_method = "direct" if len(q) <= 60_000 else "tree"
    fields[f"reference ({ref_method})"] = evaluate(pos, q, method=ref_method, tolerance=1e-8, regularisation=a)[1]
    seconds = time.perf_counter() - t
    t_ref = reference_torque(system, _forces(s, nodes, fields[f"reference ({ref_method})"]))
    res = {k: _fiber_residuals(s, theta, f, t_ref) for k, f in fields.items()}
    base = res["FMM (tree) at 1e-3"]
    ref = res[f"reference ({ref_method})"]
    rows = []
    for k, r in res.items():
        d = np.abs(r - base)
        e = np.linalg.norm(fields[k] - fields[f"reference ({ref_method})"], axis=1)
        rms = float(np.sqrt(np.mean(np.sum(fields[f"reference ({ref_method})"] ** 2, axis=1))))
        rows.append({"evaluation": k, "largest residual": float(r.max()), "median residual": float(np.median(r)),
                     "largest |diff| vs FMM 1e-3": float(d.max()),
                     "median |diff| vs FMM 1e-3": float(np.median(d)),
                     "largest |diff| vs reference": float(np.abs(r - ref).max()),
                     "field error / RMS (max)": float(e.max() / rms)})
    return {"order": p, "theta": th, "tracers": len(q), "seconds": seconds, "rows": rows}


#: tracers up to which the Hessian-vector products use the float64 direct sum; above, our
#: FMM at `HVP_TOLERANCE` with its root box pinned (two zero charges at fixed corners), so
#: that the energy the central differences see is one smooth function of the positions
DIRECT_MAX = 40_000
HVP_TOLERANCE = 1e-10


def _field_exact(s: dict[str, Any], pos: np.ndarray) -> np.ndarray:
    q, a = np.asarray(s["tracers"].charges), s["regularisation"]
    if len(q) <= DIRECT_MAX:
        return evaluate(pos, q, method="direct", regularisation=a)[1]
    box = s.setdefault("_box", (pos.min(axis=0) - 0.05, pos.max(axis=0) + 0.05))
    src = np.vstack([pos, box[0], box[1]])
    _, field, _ = tree_raw(src, np.concatenate([q, [0.0, 0.0]]), None, HVP_TOLERANCE, a)
    return K_COULOMB * field[: len(pos)]


def _gradient(s: dict[str, Any], theta: np.ndarray) -> np.ndarray:
    """Gradient (J, 3) of the total energy, its Coulomb field by `_field_exact`."""
    tm, system = s["tracers"], s["system"]
    nodes, _ = system.positions(theta)
    field = _field_exact(s, tm.positions(nodes))
    return np.asarray(system.energy_gradient(theta, _forces(s, nodes, field)).grad)


def _fiber_blocks(s: dict[str, Any], theta: np.ndarray, frozen: np.ndarray, h: float) -> list[np.ndarray]:
    """Per-fiber Hessian blocks (3n, 3n) of rod + gravity + head loads, the Coulomb forces frozen (dead loads).

    Column k of every fiber's block at once: joint k // 3, component k % 3 of every fiber
    is perturbed together (the blocks are separable by fiber).
    """
    system = s["system"]
    jo = system.joint_offsets
    nj = np.diff(jo)
    nmax = int(nj.max())
    cols: list[list[np.ndarray]] = [[] for _ in range(system.n_fibers)]

    def grad(th: np.ndarray) -> np.ndarray:
        nodes, _ = system.positions(th)
        f = frozen.copy()
        for p in s["potentials"]:
            f = f - p(nodes)[1]
        return np.asarray(system.energy_gradient(th, f).grad)

    for k in range(3 * nmax):
        j, c = divmod(k, 3)
        dv = np.zeros_like(theta)
        has = nj > j
        dv[jo[:-1][has] + j, c] = h
        gp, gm = grad(theta + dv), grad(theta - dv)
        col = (gp - gm) / (2 * h)
        for f in np.flatnonzero(has):
            cols[f].append(col[jo[f]:jo[f + 1]].ravel())
    return [0.5 * (np.array(c).T + np.array(c)) for c in cols]


def lanczos(matvec: Any, n: int, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Ritz values of a symmetric operator: Lanczos with full reorthogonalisation.

    Returns the Ritz values (ascending), their residual norms |beta_k y_k| and the steps taken.
    """
    rng = np.random.default_rng(seed)
    q = rng.normal(size=n)
    basis = [q / np.linalg.norm(q)]
    alpha: list[float] = []
    beta: list[float] = []
    for k in range(steps):
        w = matvec(basis[-1])
        a = float(basis[-1] @ w)
        alpha.append(a)
        w = w - a * basis[-1] - (beta[-1] * basis[-2] if k > 0 else 0.0)
        for b in basis:  # full reorthogonalisation
            w -= (b @ w) * b
        bn = float(np.linalg.norm(w))
        beta.append(bn)
        if bn < 1e-12 or k == steps - 1:
            break
        basis.append(w / bn)
    m = len(alpha)
    tri = np.diag(alpha) + np.diag(beta[: m - 1], 1) + np.diag(beta[: m - 1], -1)
    ritz, vecs = np.linalg.eigh(tri)
    return ritz, np.abs(beta[m - 1] * vecs[-1, :]), m


def spectrum(s: dict[str, Any], theta: np.ndarray, steps: int, seed: int = 0) -> dict[str, Any]:
    """Ritz values of the block-preconditioned Hessian at theta (Lanczos, full reorthogonalisation)."""
    system, tm = s["system"], s["tracers"]
    h = 1e-6  # rad: the direct sum is exact in float64, the central difference's error ~ h^2
    nodes, _ = system.positions(theta)
    field = _field_exact(s, tm.positions(nodes))
    frozen = system.gravity_forces() + np.asarray(tm.to_nodes(tm.charges[:, None] * field))
    t = time.perf_counter()
    blocks = _fiber_blocks(s, theta, frozen, h)
    # made positive definite: |lambda|, floored at 1e-8 of the block's largest
    half_inv, clipped = [], 0
    for b in blocks:
        w, v = np.linalg.eigh(b)
        clipped += int((w <= 0).sum())
        w = np.maximum(np.abs(w), 1e-8 * np.abs(w).max())
        half_inv.append((v / np.sqrt(w)) @ v.T)
    t_blocks = time.perf_counter() - t
    jo = system.joint_offsets

    def apply_p(x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        for f, m in enumerate(half_inv):
            out[3 * jo[f]:3 * jo[f + 1]] = m @ x[3 * jo[f]:3 * jo[f + 1]]
        return out

    g0 = _gradient(s, theta)
    n = g0.size

    def hvp(x: np.ndarray) -> np.ndarray:
        v = apply_p(x).reshape(-1, 3)
        scale = h / max(float(np.abs(v).max()), 1e-300)
        hv = (_gradient(s, theta + scale * v) - _gradient(s, theta - scale * v)) / (2 * scale)
        return apply_p(hv.ravel())

    t = time.perf_counter()
    ritz, resid, n_steps = lanczos(hvp, n, steps, seed)
    t_lanczos = time.perf_counter() - t
    return {"ritz": ritz.tolist(), "ritz_residual": resid.tolist(), "steps": n_steps,
            "negative": int((ritz < 0).sum()), "small": int(((ritz > 0) & (ritz < 0.1)).sum()),
            "unknowns": n, "block_negative_eigenvalues": clipped, "seconds_blocks": t_blocks,
            "seconds_lanczos": t_lanczos}


def run(resolution: str = "coarse", outer: int | None = None, lanczos_steps: int | None = None,
        keep_state: bool = False) -> dict[str, Any]:
    warnings.simplefilter("ignore")
    nf, segments, multiple, n_outer, n_lanczos = RESOLUTIONS[resolution]
    outer = outer or n_outer
    lanczos_steps = lanczos_steps or n_lanczos
    t = time.perf_counter()
    s = _setup(nf, segments, multiple)
    sc = s["scene"]
    # the stalled state is kept (validation/output/charged_spectrum/state_<resolution>.npz): a
    # rerun measures it again without the split's minutes
    cache = output_dir("charged_spectrum") / f"state_{resolution}_{outer}.npz"
    if keep_state and cache.exists():
        z = np.load(cache)
        theta, status, residual, t_split = z["theta"], str(z["status"]), float(z["residual"]), float(z["seconds"])
        method = str(z["method"])
    else:
        cr = solve_charged(s["system"], s["tracers"], coupling="split", tolerance=1e-7, max_outer=outer,
                           method=sc.coulomb.method, coulomb_tolerance=COULOMB_TOLERANCE,
                           regularisation=sc.coulomb.regularisation, potentials=s["potentials"],
                           max_iterations=sc.solver.max_iterations)
        t_split = time.perf_counter() - t
        theta, status, residual = cr.equilibrium.theta, cr.status, cr.residual
        method = str(cr.fields.get("method", sc.coulomb.method))  # the engine the solver's last evaluation used
        if keep_state:
            np.savez(cache, theta=theta, status=status, residual=residual, seconds=t_split, method=method)
    out: dict[str, Any] = {"resolution": resolution, "fibers": nf, "segments": segments, "multiple": multiple,
                           "outer": outer, "split_status": status, "split_residual": residual,
                           "split_seconds": t_split, "coulomb_method": method}
    out["noise"] = noise_floor(s, theta)
    log.info("noise floor: %s", out["noise"]["rows"])
    out["spectrum"] = spectrum(s, theta, lanczos_steps)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", choices=list(RESOLUTIONS), default="coarse")
    ap.add_argument("--outer", type=int, default=None, help="outer iterations of the split before measuring")
    ap.add_argument("--lanczos", type=int, default=None, help="Lanczos steps")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    r = run(a.resolution, a.outer, a.lanczos, keep_state=True)
    d = output_dir("charged_spectrum")
    nz, sp = r["noise"], r["spectrum"]
    cols = list(nz["rows"][0])
    ritz = np.array(sp["ritz"])
    lines = [f"# Noise floor and spectrum of the charged half scalp ({r['fibers']:,} x {r['segments']} at "
             f"{r['multiple']:g}x the paper's charge, {r['resolution']})", "",
             f"Command: `python validation/charged_spectrum.py --resolution {r['resolution']}`. State: the split "
             f"coupling after {r['outer']} outer iterations ({r['split_status']}, residual {r['split_residual']:.3e}, "
             f"{r['split_seconds']:.0f} s); engine `{r['coulomb_method']}` at {COULOMB_TOLERANCE:g}.", "",
             f"## Noise floor ({nz['tracers']:,} tracers; FMM p = {nz['order']}, theta = {nz['theta']:.3f}; "
             f"{nz['seconds']:.0f} s)", "",
             md_table(cols, [[row[c] for c in cols] for row in nz["rows"]]), "",
             f"## Spectrum ({sp['unknowns']:,} unknowns, {sp['steps']} Lanczos steps, block-preconditioned; "
             f"{sp['seconds_blocks']:.0f} s blocks, {sp['seconds_lanczos']:.0f} s Lanczos)", "",
             f"- negative Ritz values: {sp['negative']}; small (0 < lambda < 0.1): {sp['small']}; "
             f"negative eigenvalues inside the per-fiber blocks (clipped): {sp['block_negative_eigenvalues']}",
             f"- lowest Ritz values: {', '.join(f'{v:.3g}' for v in ritz[:8])}",
             f"- highest Ritz values: {', '.join(f'{v:.3g}' for v in ritz[-4:])}",
             f"- residual norms of the lowest: {', '.join(f'{v:.2g}' for v in sp['ritz_residual'][:8])}"]
    (d / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    ax.axvline(0, color="0.6", lw=0.8)
    ax.plot(ritz, np.zeros_like(ritz), "|", ms=30, color="C3")
    ax.set_xscale("symlog", linthresh=1e-2)
    ax.set_yticks([])
    ax.set_xlabel("Ritz value of the block-preconditioned Hessian")
    ax.set_title(f"{r['fibers']:,} x {r['segments']} at {r['multiple']:g}x: {sp['negative']} negative, "
                 f"{sp['small']} small")
    fig.tight_layout()
    fig.savefig(d / "spectrum.png", dpi=120)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
