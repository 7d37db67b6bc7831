"""Block-preconditioned L-BFGS on the coupled charged energy (issue 20).

The trust-region Newton-CG (`hairfield.charged.newton`) converges where the Hessian of
the total energy is positive definite near the path, and stalls where it is not: on the
4,096-fiber stand-in and on the curly tress at 20x the paper's charge, CG meets negative
curvature (like-charged neighbours moving past each other) at its first or second
iteration, the step goes to the trust region's edge and fails, and the region stays
small (docs/notes/charged-half-scalp.md, "Coupled Newton-CG"). The plain monolithic
L-BFGS (scipy's L-BFGS-B) handles the negative curvature with its line search but
needs hundreds to thousands of iterations, because the rods' own stiffness spreads the
spectrum over h^-2 (100-segment fibers: the 20x tress did not converge in 24 min).

This solver keeps both strengths: L-BFGS's search directions and line search (every
direction is a descent direction; negative curvature only shortens or lengthens the
step) with the per-fiber Hessian blocks of `BlockPreconditioner` as the initial inverse
Hessian H0 = P^-1 of the two-loop recursion (Nocedal & Wright 2006, Alg. 7.4 with a
general H0; preconditioned L-BFGS as in Packwood et al. 2016, J. Chem. Phys. 144,
164109). The blocks take the rods' stiffness out of the spectrum; the memory pairs
learn the collective Coulomb modes that no block holds.

- Energy: `CoupledEnergy` (float64 direct sum up to `DIRECT_MAX` tracers, else one
  fixed FMM tree rebuilt when a tracer leaves its skin). The line search compares
  energy changes: with the direct sum the exact change (separable energies and
  1/2 q . phi), with the tree the trapezoidal rule on the Coulomb forces
  (`CoupledEnergy.change`: a rebuilt tree's potentials differ by the engine's error);
  near a minimum, where the change is rounding, the gradient's trapezoid.
- Line search: Armijo backtracking by safeguarded quadratic interpolation from a step
  capped so that no joint turns by more than `MAX_STEP_ROTATION` (the far phase: a
  crown fiber swinging 10 cm takes many bounded steps). Pairs with s . y <= 0
  (negative curvature along the step) are not stored.
- Convergence: the largest relative fiber torque residual, as `solve_newton`, judged on
  a fresh tree; the noise floor and the exact-force polish of the worst fibers at the
  end (`hairfield.charged.newton.noise_floor`, `polish_worst`).
- Nonlinear elimination (`eliminate` > 0; off by default): the few fibers whose
  residual stays far above the median's (on 1,024 x 50 at 30x they sit on negative
  curvature of their own blocks, 10-1000x the median fiber's stiffness: a fiber pressed
  onto the convex head slides off, docs/notes/charged-half-scalp.md) are taken out of
  the L-BFGS. At every evaluation each is solved alone to its minimum with the rest held
  (`hairfield.charged.newton.relax_fibers`, the held tracers' field following it), so
  the L-BFGS minimises the reduced energy F(x) = min_y U(x, y) over the other fibers'
  joints x; by the envelope theorem dF/dx = dU/dx at y*(x), the gradient with the
  taken-out rows set to zero (Lanzkron, Rose & Wilkes 1996, SIAM J. Sci. Comput. 17,
  "An analysis of approximate nonlinear elimination"; Cai & Li 2011, SIAM J. Sci.
  Comput. 33, nonlinearly eliminating the "bad" components before the global step). Their
  response to a step is then inside every pair's y (the reduced gradient carries it),
  which re-solving them between steps was not (that variant was measured worse). The
  line search on the fixed tree compares the reduced gradient's trapezoid
  (`exact_change` with the mask).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from hairfield.charged.newton import (
    ENERGY_ROUNDING,
    POLISH_FIBERS,
    POLISH_TOLERANCE,
    BlockPreconditioner,
    CoupledEnergy,
    Evaluation,
    NewtonResult,
    finish,
    judge_fresh,
    relax_fibers,
)

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: L-BFGS memory (pairs)
MEMORY = 20
#: the blocks are computed again after this many iterations
LBFGS_BLOCK_REFRESH = 10
#: the largest joint rotation (rad) of a first trial step
MAX_STEP_ROTATION = 0.2
#: the blocks carry the Coulomb forces as dead loads (their geometric stiffness)
BLOCK_COULOMB = 1
#: Armijo's sufficient-decrease constant
ARMIJO = 1e-4
#: backtracking steps of one line search at most
LINE_SEARCH_MAX = 12
#: fibers taken out by nonlinear elimination at most (0: none; module docstring)
ELIMINATE = 0
#: a fiber is taken out when its residual exceeds this multiple of the median fiber's
ELIMINATE_SHARE = 30.0
#: a relaxed fiber's residual may exceed the relaxation's tolerance by this factor at most
#: (or reach the solve's tolerance: the fixed tree's noise is not the relaxation's failure)
RELAX_ACCEPT = 100.0


def exact_change(energy: CoupledEnergy, a: Evaluation, b: Evaluation, predicted: float,
                 mask: FloatArray | None = None) -> float:
    """U(b) - U(a), J, for the line search.

    Direct sum: the separable energies and the Coulomb energy 1/2 q . phi, both exact.
    Fixed tree: `CoupledEnergy.change` (the Coulomb part by the trapezoidal rule on its
    forces: a tree rebuilt between a and b has another error pattern in its potentials).
    Where `predicted` is within `ENERGY_ROUNDING` of the energies' size, the gradient's
    trapezoid 1/2 (g_a + g_b) . (theta_b - theta_a) (`CoupledEnergy.model_change`).
    With `mask` (J, 1) (fibers taken out by nonlinear elimination) on the fixed tree: the
    reduced gradient's trapezoid, since the taken-out fibers' large moves would spoil the
    Coulomb trapezoid on the nodes (the direct sum stays exact either way).
    """
    if energy.method != "direct" and mask is not None:
        return 0.5 * float(np.vdot((a.grad + b.grad) * mask, b.theta - a.theta))
    if energy.method != "direct":
        return CoupledEnergy.model_change(a, b, predicted)
    ca = 0.5 * float(energy.charges @ a.potential)
    cb = 0.5 * float(energy.charges @ b.potential)
    size = abs(a.separable_energy) + abs(b.separable_energy) + abs(ca) + abs(cb)
    if abs(predicted) <= ENERGY_ROUNDING * size:
        return 0.5 * float(np.vdot(a.grad + b.grad, b.theta - a.theta))
    return (b.separable_energy - a.separable_energy) + (cb - ca)


def two_loop(g: FloatArray, pairs: deque[tuple[FloatArray, FloatArray, float]],
             h0: Callable[[FloatArray], FloatArray]) -> FloatArray:
    """H g (J, 3) by the L-BFGS two-loop recursion with initial inverse Hessian `h0` (Nocedal & Wright Alg. 7.4)."""
    q = g.copy()
    alphas = []
    for s, y, rho in reversed(pairs):
        a = rho * float(np.vdot(s, q))
        alphas.append(a)
        q -= a * y
    r = h0(q)
    for (s, y, rho), a in zip(pairs, reversed(alphas), strict=True):
        b = rho * float(np.vdot(y, r))
        r += (a - b) * s
    return r


def solve_lbfgs(energy: CoupledEnergy, theta0: FloatArray, *, tolerance: float = 1e-7, max_iterations: int = 500,
                memory: int = MEMORY, block_refresh: int = LBFGS_BLOCK_REFRESH,
                max_rotation: float = MAX_STEP_ROTATION, eliminate: int = ELIMINATE,
                eliminate_share: float = ELIMINATE_SHARE, check_noise: bool = True, polish: int = POLISH_FIBERS,
                progress: Callable[[int, int], None] | None = None) -> NewtonResult:
    """Minimise the total energy from theta0 (J, 3) by block-preconditioned L-BFGS (module docstring).

    Parameters
    ----------
    energy : CoupledEnergy
    theta0 : (J, 3) float64
        Start (the uncharged equilibrium, or an equilibrium at a nearby charge).
    tolerance : float
        Largest relative fiber torque residual at convergence (> 0).
    max_iterations : int
        Iterations (line searches) at most.
    memory : int
        L-BFGS pairs kept (>= 1).
    block_refresh : int
        Iterations between two computations of the per-fiber blocks (>= 1).
    max_rotation : float
        Largest joint rotation of a first trial step, rad (> 0).
    eliminate : int
        Fibers taken out by nonlinear elimination at most (>= 0; 0: none).
    eliminate_share : float
        At each block computation, fibers whose residual exceeds this multiple of the
        median fiber's are taken out, worst first (> 0).
    check_noise, polish, progress
        As in `hairfield.charged.newton.solve_newton`.

    Returns
    -------
    NewtonResult
        ``nit`` iterations, ``nfev`` gradient evaluations, ``cg_iterations`` 0; the
        history rows carry the step length, the backtracks and whether the pair was kept.
    """
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance = {tolerance!r}: must be a finite number > 0")
    for name, v in (("max_iterations", max_iterations), ("memory", memory), ("block_refresh", block_refresh)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name} = {v!r}: must be an integer >= 1")
    if not (math.isfinite(max_rotation) and max_rotation > 0):
        raise ValueError(f"max_rotation = {max_rotation!r}: must be an angle > 0 in radians")
    if isinstance(eliminate, bool) or int(eliminate) != eliminate or eliminate < 0:
        raise ValueError(f"eliminate = {eliminate!r}: must be an integer >= 0 (fibers taken out at most)")
    if not (math.isfinite(eliminate_share) and eliminate_share > 0):
        raise ValueError(f"eliminate_share = {eliminate_share!r}: must be a finite number > 0")
    t_start = time.perf_counter()
    theta = np.array(theta0, dtype=np.float64)
    if theta.shape != (energy.system.n_joints, 3):
        raise ValueError(f"theta0 has shape {theta.shape}; expected ({energy.system.n_joints}, 3)")
    ev = energy.gradient(theta, rebuild=True)
    eliminated = np.zeros(0, dtype=np.int64)
    mask = np.ones((energy.system.n_joints, 1))  # 0 on the joints of the fibers taken out
    relax_tolerance = POLISH_TOLERANCE

    def evaluate_at(th: FloatArray) -> tuple[Evaluation, bool]:
        # nonlinear elimination: the fibers taken out at their minimum given the rest. A
        # relaxation that ends far above its tolerance (a fiber solve stopped in the head's
        # layer) is no point of the reduced energy: its gradient row is hidden by the mask,
        # so the trial is refused (measured: accepted, it took the largest residual to 2.6e2)
        if not eliminated.size:
            return energy.gradient(th), True
        out = energy.gradient(relax_fibers(energy, th, eliminated, tolerance=relax_tolerance))
        relaxed = out.fiber_residual[eliminated]
        log.debug("fibers taken out: residuals %s after relaxing", relaxed)
        return out, float(relaxed.max()) <= max(RELAX_ACCEPT * relax_tolerance, tolerance)

    pairs: deque[tuple[FloatArray, FloatArray, float]] = deque(maxlen=int(memory))
    history: list[dict[str, object]] = []
    status = "max_iterations"
    pre: BlockPreconditioner | None = None
    since_blocks = 0
    fresh_checks = 0
    fresh_ok = False
    failures = 0
    nit = 0
    for nit in range(1, max_iterations + 1):
        if not np.all(np.isfinite(ev.grad)):
            status = "not finite"
            break
        if ev.residual <= tolerance:
            ev, fresh_checks, fresh_ok, stop = judge_fresh(energy, ev, tolerance, fresh_checks, fresh_ok)
            if stop is not None:
                status = stop
                nit -= 1
                break
        t0 = time.perf_counter()
        if pre is None or since_blocks >= block_refresh:
            pre = BlockPreconditioner(energy, ev, coulomb_loads=bool(BLOCK_COULOMB))
            since_blocks = 0
            if eliminated.size < eliminate:
                new = _to_eliminate(ev.fiber_residual, eliminated, int(eliminate), eliminate_share)
                if new.size:  # another reduced energy: the pairs of the last one no longer apply
                    eliminated = np.concatenate([eliminated, new])
                    mask = (~np.isin(energy.system.joint_fiber, eliminated)).astype(np.float64)[:, None]
                    pairs.clear()
                    ev = energy.gradient(relax_fibers(energy, ev.theta, eliminated))
                    log.info("lbfgs %d: %d fibers taken out (%s), residual %.2e", nit, eliminated.size,
                             new.tolist(), ev.residual)
        since_blocks += 1
        t_pre = time.perf_counter() - t0
        # the fibers taken out are solved to a tenth of the median fiber's residual: the
        # reduced gradient is then exact to well below what the line search resolves
        relax_tolerance = max(1e-2 * tolerance, 0.1 * float(np.median(ev.fiber_residual)))
        g_red = ev.grad * mask  # the reduced energy's gradient (envelope theorem, module docstring)
        h0 = functools.partial(_masked, pre, mask)
        d = -two_loop(g_red, pairs, h0)
        gd = float(np.vdot(g_red, d))
        if not gd < 0:  # not a descent direction (a stale pair): the preconditioned gradient
            pairs.clear()
            d = -h0(g_red)
            gd = float(np.vdot(g_red, d))
        rot = float(np.linalg.norm(d, axis=1).max())
        alpha = min(1.0, max_rotation / rot) if rot > 0 else 1.0
        trial: Evaluation | None = None
        backtracks = 0
        for k in range(LINE_SEARCH_MAX + 1):
            backtracks = k
            cand, relaxed = evaluate_at(ev.theta + alpha * d)
            if np.all(np.isfinite(cand.grad)) and relaxed:
                df = exact_change(energy, ev, cand, alpha * gd, mask if eliminated.size else None)
                if df <= ARMIJO * alpha * gd:
                    trial = cand
                    break
                # the quadratic through f(0), f'(0) and f(alpha), kept within [0.1, 0.5] alpha
                curv = (df - alpha * gd) / (alpha * alpha)
                a_new = -gd / (2 * curv) if curv > 0 else 0.5 * alpha
                alpha = min(max(a_new, 0.1 * alpha), 0.5 * alpha)
            else:
                alpha *= 0.1
        kept = False
        if trial is None:
            failures += 1
            log.info("lbfgs %d: line search failed (%d backtracks), memory cleared", nit, backtracks)
            if failures >= 2 or not pairs:
                status = "line search failed"
                break
            pairs.clear()
        else:
            failures = 0
            s = (trial.theta - ev.theta) * mask
            y = (trial.grad - ev.grad) * mask
            sy = float(np.vdot(s, y))
            if sy > 1e-12 * math.sqrt(float(np.vdot(s, s)) * float(np.vdot(y, y))):
                pairs.append((s, y, 1.0 / sy))
                kept = True
            ev = trial
        row: dict[str, object] = {"step": nit, "residual": ev.residual, "median": float(np.median(ev.fiber_residual)),
                                  "alpha": alpha, "backtracks": backtracks, "kept": kept, "memory": len(pairs),
                                  "eliminated": int(eliminated.size),
                                  "seconds_blocks": t_pre, "seconds": time.perf_counter() - t0}
        history.append(row)
        log.info("lbfgs %d: residual %.2e (median %.2e), step %.3g, %d backtracks, pair %s, %.1f s (blocks %.1f s)",
                 nit, ev.residual, row["median"], alpha, backtracks, "kept" if kept else "skipped",
                 row["seconds"], t_pre)
        if progress is not None:
            progress(nit, max_iterations)
    else:
        if ev.residual <= tolerance:
            if energy.method != "direct":
                ev = energy.gradient(ev.theta, rebuild=True)
            status = "converged" if ev.residual <= tolerance else "max_iterations"
    return finish(energy, ev, status, tolerance=tolerance, nit=nit, cg_iterations=0, history=history,
                  t_start=t_start, check_noise=check_noise, polish=polish, steps="L-BFGS iterations")


def _masked(pre: BlockPreconditioner, mask: FloatArray, r: FloatArray) -> FloatArray:
    """P^-1 r (J, 3) with the rows of the fibers taken out (mask 0) set to zero."""
    return pre.apply(r) * mask


def _to_eliminate(residual: FloatArray, taken: IntArray, cap: int, share: float) -> IntArray:
    """Fibers (worst first) whose residual (F,) exceeds `share` x the median, not in `taken`, up to `cap` in all."""
    limit = share * float(np.median(residual))
    order = np.argsort(residual)[::-1]
    order = order[residual[order] > limit]
    order = order[~np.isin(order, taken)]
    return order[: max(cap - taken.size, 0)].astype(np.int64)


__all__ = ["exact_change", "solve_lbfgs", "two_loop"]
