"""The charged equilibrium: Coulomb, scalp and gravity forces coupled to the rods.

The equilibrium minimises the total energy (paper eq. 11 with the Coulomb energy):

    U = U_rod(theta) - sum_m m_m g . x_m + 1/2 sum_i q_i phi_i + U_scalp

where phi_i is the potential at tracer i of all other tracers (`hairfield.coulomb`),
and the tracers follow the nodes linearly (`hairfield.charged.tracers`). Its gradient needs
one Coulomb evaluation (potential and field at the tracers): the tracer forces q_i E_i
go to the nodes through the tracer map's transpose and from there to the joint
rotations through the rod's torque sums (`hairfield.rod`).

Couplings (`[solver] coupling`):

- ``monolithic``: L-BFGS on the total energy, all fibers together (the
  Coulomb energy couples them); one Coulomb evaluation per energy evaluation.
- ``staggered`` (the paper's scheme, Sec. 4): freeze the Coulomb forces as dead loads,
  solve the rods (cheap, exact, chunked), recompute the forces, repeat with
  under-relaxation. Each outer iteration costs one Coulomb evaluation, so when the
  electric forces are a small perturbation of gravity (the paper's charge: 0.7 % of
  the weight) a handful of evaluations reach the equilibrium.

- ``split``: the close tracer pairs (within `near_radius`, 2 mm) exact inside the rod
  minimisation, the far field frozen between outer iterations (`_split` says why).
  Scenes with more than `GROUP_FIBERS` fibers solve that inner problem fiber by fiber
  in coloured Gauss-Seidel sweeps with every fiber's own field exact
  (`hairfield.charged.closepairs`); smaller ones as one coupled L-BFGS problem. Between the
  first sweeps the frozen far field of the lagging fibers follows the hair through the
  change of a coarse particle-mesh field (`far_correction`, `hairfield.coulomb.particlemesh`;
  measured at `FAR_MESH_CELL`).
- ``newton``: ``split`` for at most `NEWTON_SPLIT_OUTER` outer iterations (the far
  phase: fibers falling onto the head, crown fibers swinging out, each fiber solved
  nonlinearly), then the coupled trust-region Newton-CG of `hairfield.charged.newton`
  from where it stands (the collective modes no frozen far field resolves).
- ``lbfgs``: ``split`` for at most `NEWTON_SPLIT_OUTER` outer iterations, then the
  block-preconditioned L-BFGS of `hairfield.charged.quasinewton` on the coupled energy
  (the per-fiber Newton blocks as its initial inverse Hessian; a line search instead of
  a trust region, so negative curvature between like-charged neighbours does not stall it).
- ``auto`` (default): ``split`` while it contracts, then the block-preconditioned
  L-BFGS from there if the far field is too stiff (strong charge) for the split to
  converge (up to `AUTO_DIRECT_FINISH_MAX` tracers, with the float64 direct sum); above
  `AUTO_DIRECT_FINISH_MAX` tracers a local finish of the fibers left, then the Newton-CG
  where its blocks fit (`newton_fits`).

All stop on the same criterion: the relative torque residual of the *total* energy,
evaluated with fresh Coulomb forces (`hairfield.rod.statics`), and say which criterion
stopped them.

Charging in steps (paper Sec. 4): the charge the configuration absorbs decays
logarithmically over n steps. We apply the cumulative fraction

    f_k = ln(1 + (e - 1) k / n),   k = 1..n   (f_n = 1),

so the increments f_k - f_{k-1} decrease, each step starting from the previous
equilibrium.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from hairfield.charged.nearfield import GroupNear, NearField
from hairfield.coulomb.potential import CoulombPotential
from hairfield.errors import ConvergenceWarning
from hairfield.loads.protocol import NodePotential, as_load
from hairfield.rod.statics import EquilibriumResult, fiber_residual, reference_torque, solve_equilibrium
from hairfield.rod.system import RodSystem

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



#: couplings of `solve_charged`
COUPLINGS = ("auto", "monolithic", "staggered", "split", "newton", "lbfgs")
#: inner solves of the split coupling
INNER_SOLVES = ("auto", "sweeps", "coupled")
#: `auto` leaves the split scheme when the residual shrinks by less than this per outer
#: iteration twice in a row (measured factors: 0.4-0.5 at the paper's charge, ~1 at 30x)
SPLIT_STALL_RATIO = 0.8
#: depth of the Anderson acceleration of the split coupling's outer iteration (0: plain
#: frozen-field iteration); see `Anderson`. Measured (direct sum, split coupling): a
#: 1,024-fiber half scalp (50 segments, paper's charge) stalls at a residual of 1.4e-5
#: without it and reaches 3e-7 in 12 outer iterations with it; a 60-fiber tress needs 6
#: evaluations either way; at 30x the charge both stall near 1e-4 (`auto` then finishes
#: monolithically)
SPLIT_ANDERSON_DEPTH = 4
#: the Anderson history is dropped when the residual grows by more than this factor (a
#: reset on any growth, 1.0, kept a 1,024-fiber half scalp, whose residual wobbles by 1 %
#: per outer iteration near its plateau, from ever building a history)
ANDERSON_RESET_GROWTH = 2.0
#: above AUTO_DIRECT_FINISH_MAX tracers `auto` gives up (status "stalled", not converged)
#: after this many outer iterations in a row that shrink the residual by less than
#: SPLIT_STALL_RATIO: a 4,096-fiber half scalp with the FMM at 1e-3 levelled off near 4e-4
#: and would have spent its 50 outer iterations (an hour) there
SPLIT_STALL_LIMIT_LARGE = 4
#: the local finish of a stalled split on a large scene takes at most this many fibers
#: (those above tolerance and their close neighbours; a direct sum over their tracers)
LOCAL_FINISH_MAX = 256
#: up to this many tracers `auto` finishes with the block-preconditioned L-BFGS on the
#: float64 direct sum; above it (one full evaluation per line-search step) a local finish,
#: then the Newton-CG where its blocks fit
AUTO_DIRECT_FINISH_MAX = 60_000


def charging_schedule(steps: int) -> FloatArray:
    """(steps,) cumulative charge fractions f_k = ln(1 + (e - 1) k / n), ending at 1."""
    if steps < 1:
        raise ValueError(f"steps = {steps!r}: must be >= 1")
    k = np.arange(1, steps + 1)
    f = np.log1p((math.e - 1.0) * k / steps)
    f[-1] = 1.0
    return f


@dataclass(frozen=True)
class ChargedResult:
    """Result of a charged equilibrium (SciPy-style, with the coupling's statistics).

    Attributes
    ----------
    success : bool
    message : str
    status : str
        What stopped it: ``"torque residual"``, ``"force change"``, ``"max_iterations"``,
        ``"no descent"`` (a monolithic L-BFGS-B stopped before its iteration limit
        because no step lowered the energy: a tolerance below what the engine's float
        precision resolves), ``"max_evaluations"`` (its limit of energy evaluations),
        ``"not finite"``, ``"stalled"``, ``"diverged"``.
    nit : int
        Outer iterations (staggered) or L-BFGS iterations (monolithic), summed over steps.
    coulomb_evaluations : int
    residual : float
        Relative torque residual of the total energy with fresh Coulomb forces.
    force_change : float
        Last relative change of the Coulomb node forces (staggered), else NaN.
    equilibrium : EquilibriumResult
        The last rod solve (nodes, frames, theta).
    steps : list of dict
        Per charging step: fraction, iterations, residual, seconds.
    energy_history : list of float
        Total energy after every outer iteration (staggered) or step.
    minimisations : list of list of float
        The energy after every L-BFGS iteration of every minimisation it ran.
    fields : dict
        The last Coulomb evaluation: ``positions`` (M, 3), ``charges`` (M,),
        ``potential`` (M,), ``field`` (M, 3), ``method``; at the final nodes when the
        solve ended on a fresh-force criterion, so the output stage can reuse it.
    newton : dict
        ``newton`` coupling: the Newton-CG's ``nit``, ``cg_iterations``, ``nfev``,
        ``percentiles`` (p50, p99, p100 of the fiber residuals), ``noise_floor``,
        ``status``, ``seconds``, ``split_outer``, ``polish_tip_move`` (m: the largest tip
        move of an exact-force polish of the 20 worst fibers) (empty for the other couplings).
    """

    success: bool
    message: str
    status: str
    nit: int
    coulomb_evaluations: int
    coulomb_seconds: float
    residual: float
    force_change: float
    equilibrium: EquilibriumResult
    steps: list[dict[str, Any]] = field(default_factory=list)
    energy_history: list[float] = field(default_factory=list)
    minimisations: list[list[float]] = field(default_factory=list)
    fields: dict[str, Any] = field(default_factory=dict)
    newton: dict[str, Any] = field(default_factory=dict)

    @property
    def energy_monotone(self) -> bool:
        """Whether the energy never increased within any of the minimisations."""
        for h in self.minimisations:
            a = np.asarray(h)
            if a.size > 1 and np.any(np.diff(a) > 1e-12 * np.abs(a).max()):
                return False
        return True


@dataclass(frozen=True)
class CloseState:
    """The split coupling's state at its last fresh evaluation, for a local finish.

    Attributes
    ----------
    t_ref : (F,) float64
        Torque references of the fiber residuals, N m.
    fiber_residual : (F,) float64
        Relative torque residual of every fiber.
    pairs : (P, 2) int64
        The close tracer pairs listed last.
    """

    t_ref: FloatArray
    fiber_residual: FloatArray
    pairs: NDArray[np.int64]


@dataclass(frozen=True)
class CouplingResult:
    """How one charging step's outer iteration (split or staggered coupling) ended.

    Attributes
    ----------
    equilibrium : EquilibriumResult
        The last inner rod solve (or the best state seen).
    nit : int
        Outer iterations.
    residual : float
        Relative torque residual with fresh Coulomb forces.
    force_change : float
        Last relative change of the Coulomb node forces.
    status : str
        What stopped it (`ChargedResult.status`).
    success : bool
    energies : list of float
        Total energy after every outer iteration.
    close : CloseState or None
        Split coupling only: its state at the end.
    """

    equilibrium: EquilibriumResult
    nit: int
    residual: float
    force_change: float
    status: str
    success: bool
    energies: list[float]
    close: CloseState | None = None


@dataclass(frozen=True)
class LocalFinish:
    """A local finish (`_local_finish`): the whole system's state after it, judged afresh."""

    equilibrium: EquilibriumResult
    residual: float
    success: bool
    fibers: int


@dataclass(frozen=True)
class FullForces:
    """One full Coulomb evaluation and the node forces it gives (`_full_forces`).

    nodes (N, 3), tracer positions (M, 3), tracer forces (M, 3), their node forces (N, 3)
    and the total node forces with gravity and the potentials (N, 3).
    """

    nodes: FloatArray
    positions: FloatArray
    tracer_forces: FloatArray
    coulomb_node_forces: FloatArray
    forces: FloatArray


def _ended(eq: EquilibriumResult, nit: int, residual: float, change: float, status: str, success: bool,
           energies: list[float], close: CloseState | None = None) -> CouplingResult:
    """The `CouplingResult` of an outer iteration that stops here (keyword-built in one place)."""
    return CouplingResult(equilibrium=eq, nit=nit, residual=residual, force_change=change, status=status,
                          success=success, energies=energies, close=close)


def uncharged_start(system: RodSystem, potentials: Sequence[NodePotential], *, tolerance: float,
                    max_iterations: int) -> EquilibriumResult:
    """The uncharged equilibrium a charged solve starts from: gravity and the head's contact barrier.

    Solved to max(tolerance, 1e-4) and without a ConvergenceWarning: it is only an initial guess.
    """
    from hairfield.loads.barrier import HeadBarrier

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # only an initial guess
        return solve_equilibrium(system, tolerance=max(tolerance, 1e-4), max_iterations=max_iterations,
                                 potentials=[p for p in potentials if isinstance(p, HeadBarrier)])


def total_residual(
    system: RodSystem, theta: FloatArray, forces: FloatArray, t_ref: FloatArray
) -> tuple[float, FloatArray]:
    """Largest fiber residual of `system` at theta under `forces` (N, 3), and the per-fiber residuals (F,)."""
    _, g, _, _ = system.energy_gradient(theta, forces)
    fr = fiber_residual(system, g, t_ref)
    return float(fr.max()), fr


def solve_charged(
    system: RodSystem,
    tracers: Any,
    *,
    coupling: str = "auto",
    steps: int = 1,
    tolerance: float = 1e-7,
    max_iterations: int = 2000,
    max_outer: int = 50,
    relaxation: float = 1.0,
    force_tolerance: float = 0.0,
    method: str = "auto",
    coulomb_tolerance: float = 1e-6,
    regularisation: float | None = None,
    potentials: Sequence[NodePotential] = (),
    near_radius: float = 2e-3,
    group_size: int | None = None,
    anderson: int | None = None,
    inner: str = "auto",
    theta0: FloatArray | None = None,
    eliminate: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> ChargedResult:
    """Equilibrium of charged fibers under gravity, Coulomb forces and extra potentials.

    Parameters
    ----------
    system : RodSystem
    tracers : hairfield.charged.tracers.TracerMap
        Tracer charges (full charge) and their map from the nodes.
    coupling : {"auto", "monolithic", "staggered", "split", "newton", "lbfgs"}
        Module docstring.
    steps : int
        Charging steps (schedule in the module docstring).
    tolerance : float
        Relative torque residual of the total energy at convergence.
    max_iterations : int
        L-BFGS iterations per minimisation.
    max_outer : int
        Outer iterations per charging step (staggered).
    relaxation : float
        Under-relaxation factor omega in (0, 1] of the staggered force update; halved
        automatically when the residual grows.
    force_tolerance : float
        Staggered: also stop when the relative change of the Coulomb node forces falls
        below this (0 = judge on the torque residual only).
    method, coulomb_tolerance, regularisation
        Passed to `hairfield.coulomb.evaluate`.
    potentials : sequence of NodePotential
        Further conservative loads (scalp repulsion, head barrier).
    near_radius : float
        Split coupling: tracer pairs closer than this (m) are exact inside the rod solve.
    group_size : int, optional
        Split coupling: scenes with more fibers solve the inner problem in groups of this
        many spatial neighbours (`_grouped_inner`); default `GROUP_FIBERS`.
    anderson : int, optional
        Split coupling: depth of the Anderson acceleration of the outer iteration
        (0 = plain frozen-field iteration); default `SPLIT_ANDERSON_DEPTH`.
    inner : {"auto", "sweeps", "coupled"}
        Split coupling: how the inner problem (rods + close pairs, far field frozen) is
        solved. ``"sweeps"``: fiber by fiber in coloured Gauss-Seidel sweeps with the
        compiled per-fiber L-BFGS (`hairfield.charged.closepairs`); needs the loads it compiles
        (a head barrier, soft separable potentials). ``"coupled"``: one L-BFGS problem
        (in groups of `group_size` fibers above that). ``"auto"``: sweeps where they
        apply and the scene has more than `group_size` fibers or its fibers touch few
        others (`SWEEP_COLOURS`), else coupled.
    theta0 : (J, 3) float64, optional
        Start from these joint rotations (an equilibrium at a nearby charge: continuation
        in the charge, as `hairfield.pipeline.calibrate` does) instead of the uncharged
        equilibrium (split) or the rest state.
    eliminate : int
        The block-preconditioned L-BFGS (``lbfgs``, and the finish of ``auto``): fibers
        taken out by nonlinear elimination at most (`hairfield.charged.quasinewton`;
        0, the default: none).
    progress : callable, optional
        ``progress(done, total)`` over the charging steps and, within each, the outer
        iterations (split, staggered): total = steps x max_outer (steps for monolithic).
    """
    if inner not in INNER_SOLVES:
        raise ValueError(f"inner = {inner!r}: must be one of {', '.join(INNER_SOLVES)}")
    if isinstance(eliminate, bool) or int(eliminate) != eliminate or eliminate < 0:
        raise ValueError(f"eliminate = {eliminate!r}: must be an integer >= 0 (fibers taken out at most)")
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling = {coupling!r}: must be one of {', '.join(COUPLINGS)}")
    if not 0 < relaxation <= 1:
        raise ValueError(f"relaxation = {relaxation!r}: must be in (0, 1]")
    schedule = charging_schedule(steps)
    histories: list[list[float]] = []  # energy after every L-BFGS iteration, per minimisation
    coul = CoulombPotential(tracers, method=method, tolerance=coulomb_tolerance, regularisation=regularisation)
    grav = system.gravity_forces()
    theta = system.rest_theta.copy()
    if theta0 is not None:
        theta = np.array(theta0, dtype=np.float64)
        if theta.shape != (system.n_joints, 3):
            raise ValueError(f"theta0 has shape {theta.shape}; expected ({system.n_joints}, 3)")
    elif coupling in ("split", "auto", "newton", "lbfgs"):
        # Start from the uncharged equilibrium: at the paper's charge the electric force is
        # ~1 % of the weight, and without Coulomb the loads are separable, so the fast
        # per-fiber solver of `hairfield.rod.statics` does the large first move (hair falling
        # onto the head) that the coupled inner solve would otherwise do (measured on a
        # 4,096-fiber half scalp: 300 coupled L-BFGS iterations in the first outer step)
        t_w = time.perf_counter()
        eq0 = uncharged_start(system, potentials, tolerance=tolerance, max_iterations=max_iterations)
        if np.all(np.isfinite(eq0.theta)):
            theta = eq0.theta
        log.info("warm start from the uncharged equilibrium: %d iterations, %.1f s", eq0.nit, time.perf_counter() - t_w)
    nit = 0
    step_log: list[dict[str, Any]] = []
    energies: list[float] = []
    criterion = "torque residual"
    success = True
    force_change = math.nan
    eq: EquilibriumResult | None = None
    residual = math.inf
    newton_info: dict[str, Any] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        # progress over the charging steps and, within each, the outer iterations (at most
        # max_outer of them; a step that converges sooner jumps to the next step's start)
        per_step = 1 if coupling == "monolithic" else max_outer
        for si, frac in enumerate(schedule):
            t0 = time.perf_counter()
            tick = None if progress is None else (
                lambda k, si=si: progress(si * per_step + min(k, per_step), len(schedule) * per_step))
            coul.scale = float(frac)
            if coupling == "monolithic":
                eq = _monolithic(system, coul, potentials, theta, tolerance, max_iterations, histories, energies)
                theta, residual, ok, outer = eq.theta, eq.residual, eq.success, eq.nit
                nit += eq.nit
                crit = "torque residual" if ok else _lbfgs_stop(eq, max_iterations)
            elif coupling in ("split", "auto", "newton", "lbfgs"):
                small = len(coul.charges) <= AUTO_DIRECT_FINISH_MAX
                newton = coupling in ("newton", "lbfgs")  # the split only for the far phase, then the coupled solver
                cr = _split(  # type: ignore[no-untyped-call]
                    system, coul, theta, grav, tolerance, max_iterations,
                    min(max_outer, NEWTON_SPLIT_OUTER) if newton else max_outer, near_radius, potentials,
                    histories, stall_exit=coupling != "split",
                    stall_limit=2 if small or newton else SPLIT_STALL_LIMIT_LARGE, group_size=group_size,
                    anderson=anderson, inner=inner, on_outer=tick)
                eq, outer, residual, force_change, crit, ok = (cr.equilibrium, cr.nit, cr.residual, cr.force_change,
                                                               cr.status, cr.success)
                theta = eq.theta
                nit += outer
                energies.extend(cr.energies)
                if newton:
                    newton_info = {"split_outer": outer, "split_residual": residual}
                if newton and not ok and np.all(np.isfinite(theta)):
                    eq, nr = _newton_finish(system, tracers, coul, potentials, theta, tolerance, method,
                                            coulomb_tolerance, max_outer if coupling == "newton" else max_iterations,
                                            newton_info, solver=coupling, eliminate=int(eliminate))
                    theta, residual, ok = eq.theta, nr.residual, nr.success
                    name = "Newton-CG" if coupling == "newton" else "L-BFGS"
                    crit = f"torque residual (split, then {name})" if ok else f"{coupling}: {nr.status}"
                    outer += nr.nit
                    nit += nr.nit
                if (coupling == "auto" and not ok and not small and crit in ("stalled", "max_iterations")
                        and cr.close is not None):
                    fin_local = _local_finish(system, coul, eq, grav, potentials, tolerance, max_iterations, cr.close)
                    if fin_local.residual < residual:
                        eq, residual, ok = fin_local.equilibrium, fin_local.residual, fin_local.success
                        theta = eq.theta
                        crit = "torque residual (split, then local finish)" if ok else crit
                    log.info("local finish of %d fibers: residual %.2e", fin_local.fibers, fin_local.residual)
                if (coupling == "auto" and not ok and not small and crit in ("stalled", "max_iterations")
                        and np.all(np.isfinite(theta)) and newton_fits(system)):
                    # a large scene whose split stalled: the coupled Newton-CG from there (measured on
                    # 1,024 x 50 at 4x the charge: split + local finish stalled at 1.1e-5 after 25
                    # evaluations; split 6 + Newton-CG converged to 2.7e-8)
                    newton_info = {"split_outer": outer, "split_residual": residual}
                    eq, nr = _newton_finish(system, tracers, coul, potentials, theta, tolerance, method,
                                            coulomb_tolerance, max_outer, newton_info)
                    if nr.success or nr.residual < residual:
                        theta, residual, ok = eq.theta, nr.residual, nr.success
                        crit = "torque residual (split, then Newton-CG)" if ok else crit
                    outer += nr.nit
                    nit += nr.nit
                if (coupling == "auto" and not ok and small and np.all(np.isfinite(theta))
                        and not newton_fits(system)):
                    # blocks too large for the machine (few, very long fibers): scipy's monolithic
                    # L-BFGS-B on the float64 direct sum, as before the block-preconditioned finish
                    eq = _monolithic(system, coul, potentials, theta, tolerance, max_iterations, histories, energies,
                                     method="direct")
                    theta, residual, ok = eq.theta, eq.residual, eq.success
                    nit += eq.nit
                    outer += eq.nit
                    crit = "torque residual (split, then monolithic)" if ok else _lbfgs_stop(eq, max_iterations)
                elif coupling == "auto" and not ok and small and np.all(np.isfinite(theta)):
                    # strong charge: the far field is collectively stiff, finish with the coupled
                    # block-preconditioned L-BFGS (its line search needs an energy free of engine
                    # noise: the float64 direct sum up to AUTO_DIRECT_FINISH_MAX tracers). Measured on
                    # the full tress at 20x: scipy's monolithic L-BFGS-B had not converged after 24 min,
                    # this converged to 6.2e-8 in 283 evaluations (docs/notes/charged-tress.md)
                    newton_info = {"split_outer": outer, "split_residual": residual}
                    eq, nr = _newton_finish(system, tracers, coul, potentials, theta, tolerance, "direct",
                                            coulomb_tolerance, max_iterations, newton_info, solver="lbfgs",
                                            eliminate=int(eliminate))
                    theta, residual, ok = eq.theta, nr.residual, nr.success
                    crit = "torque residual (split, then L-BFGS)" if ok else f"lbfgs: {nr.status}"
                    outer += nr.nit
                    nit += nr.nit
            else:
                cr = _staggered(  # type: ignore[no-untyped-call]
                    system, coul, theta, grav, tolerance, max_iterations, max_outer, relaxation, force_tolerance,
                    potentials, histories, on_outer=tick,
                )
                eq, outer, residual, force_change, crit, ok = (cr.equilibrium, cr.nit, cr.residual, cr.force_change,
                                                               cr.status, cr.success)
                theta = eq.theta
                nit += outer
                energies.extend(cr.energies)
            step_log.append({"fraction": float(frac), "iterations": outer, "residual": residual, "criterion": crit,
                             "converged": ok, "seconds": time.perf_counter() - t0})
            log.info("charging step %d/%d (fraction %.3f): %s after %d iterations, residual %.2e",
                     si + 1, len(schedule), frac, crit, outer, residual)
            if progress is not None:
                progress((si + 1) * per_step, len(schedule) * per_step)
            if not ok:
                success = False
                criterion = crit
                break
            criterion = crit
    assert eq is not None
    if success:
        message = f"converged ({criterion}): residual {residual:.2e} <= {tolerance:.1e}"
    else:
        message = f"not converged ({criterion}): residual {residual:.2e} > {tolerance:.1e}"
        if criterion == "stalled":
            message += (f"; the outer iteration stopped contracting (a floor set by the Coulomb engine's error at "
                        f"tolerance {coulomb_tolerance:g}, or close pairs beyond near_radius = {near_radius:g} m)")
        warnings.warn(message, ConvergenceWarning, stacklevel=2)
    if not np.all(np.isfinite(eq.nodes)):
        success = False
        message = "not converged: non-finite node positions"
    return ChargedResult(success=success, message=message, status=criterion, nit=nit,
                         coulomb_evaluations=coul.evaluations, coulomb_seconds=coul.seconds, residual=residual,
                         force_change=force_change, equilibrium=eq, steps=step_log, energy_history=energies,
                         minimisations=[list(h) for h in histories], fields=dict(coul.last), newton=newton_info)


#: ``newton`` coupling: split outer iterations before the Newton-CG takes over
NEWTON_SPLIT_OUTER = 6
#: ``auto``: a stalled split on a large scene is finished by the Newton-CG when its blocks
#: take at most this share of the machine's memory (else the scene ends "stalled")
NEWTON_AUTO_MEMORY = 0.25


def newton_fits(system: RodSystem) -> bool:
    """Whether ``auto`` may finish with the Newton-CG: blocks within `NEWTON_AUTO_MEMORY` of the machine's memory."""
    from hairfield.charged.newton import block_bytes
    from hairfield.machine import machine_memory

    blocks = block_bytes(system.n_fibers, int(system.segments_per_fiber.max()))
    return blocks <= NEWTON_AUTO_MEMORY * machine_memory()


def _monolithic(system: RodSystem, coul: CoulombPotential, potentials: Sequence[NodePotential], theta: FloatArray,
                tolerance: float, max_iterations: int, histories: list[list[float]], energies: list[float],
                method: str | None = None) -> EquilibriumResult:
    """The monolithic solve: scipy's L-BFGS-B on the total energy from theta, all fibers together.

    With `method` another engine than `coul`'s (the float64 direct sum of a finish): its
    evaluations are counted in `coul` and its last field left in ``coul.last``.
    """
    load = coul if method is None else CoulombPotential(coul.tracers, scale=coul.scale, method=method,
                                                       tolerance=coul.tolerance, regularisation=coul.regularisation)
    eq = solve_equilibrium(system, theta0=theta, tolerance=tolerance, max_iterations=max_iterations,
                           potentials=[load, *potentials], chunk=None)
    if load is not coul:
        coul.evaluations += load.evaluations
        coul.seconds += load.seconds
        coul.last = dict(load.last)
    histories.append(eq.history)
    energies.append(eq.energy)
    return eq


def _newton_finish(system: RodSystem, tracers: Any, coul: CoulombPotential, potentials: Sequence[NodePotential],
                   theta: FloatArray, tolerance: float, method: str, coulomb_tolerance: float, max_steps: int,
                   info: dict[str, Any], solver: str = "newton", eliminate: int = 0
                   ) -> tuple[EquilibriumResult, Any]:
    """A coupled solver from theta, as an `EquilibriumResult` and its `NewtonResult`.

    `solver`: ``"newton"`` the trust-region Newton-CG (`hairfield.charged.newton`, at most
    `max_steps` steps), ``"lbfgs"`` the block-preconditioned L-BFGS
    (`hairfield.charged.quasinewton`, at most `max_steps` iterations). Counts its
    evaluations in `coul`, leaves its final field in ``coul.last`` (for the output stage)
    and its figures in `info` (`ChargedResult.newton`).
    """
    from hairfield.charged.newton import CoupledEnergy, solve_newton
    from hairfield.charged.quasinewton import solve_lbfgs

    engine = "direct" if method == "direct" else "auto"
    energy = CoupledEnergy(system, tracers, potentials, scale=coul.scale, tolerance=coulomb_tolerance,
                           regularisation=coul.regularisation, method=engine)
    if solver == "lbfgs":
        nr = solve_lbfgs(energy, theta, tolerance=tolerance, max_iterations=max_steps, eliminate=eliminate)
    else:
        nr = solve_newton(energy, theta, tolerance=tolerance, max_iterations=max_steps)
    ev = nr.evaluation
    _, frames = system.positions(ev.theta)
    eq = EquilibriumResult(success=nr.success, message=nr.message, nit=nr.nit, nfev=nr.nfev, residual=nr.residual,
                           energy=ev.separable_energy, theta=ev.theta, nodes=ev.nodes, frames=frames,
                           fiber_residual=ev.fiber_residual, seconds=nr.seconds, method=solver,
                           status="converged" if nr.success else "tolerance")
    coul.evaluations += nr.nfev
    coul.last = cast(dict[str, FloatArray], {"positions": tracers.positions(ev.nodes), "charges": energy.charges,
                                             "potential": ev.potential, "field": ev.field, "method": energy.method})
    info.update(solver="block-preconditioned L-BFGS" if solver == "lbfgs" else "trust-region Newton-CG",
                nit=nr.nit, cg_iterations=nr.cg_iterations, nfev=nr.nfev, percentiles=nr.percentiles,
                noise_floor=nr.noise_floor, status=nr.status, seconds=nr.seconds, message=nr.message,
                polish_tip_move=None if nr.polish is None else nr.polish.largest_tip_move)
    return eq, nr


def _staggered(system, coul, theta, grav, tolerance, max_iterations, max_outer, relaxation,  # type: ignore[no-untyped-def]
               force_tolerance, potentials, histories, on_outer=None):
    """Outer loop of the staggered scheme at one charging fraction; on_outer(k) after the k-th."""
    omega = relaxation
    nodes, _ = system.positions(theta)
    f_c = coul.node_forces(nodes)
    t_ref = reference_torque(system, grav + f_c)
    hist: list[float] = []
    residual_prev = math.inf
    change = math.nan
    eq = None
    for outer in range(1, max_outer + 1):
        eq = solve_equilibrium(system, external_forces=f_c, theta0=theta, tolerance=tolerance * 0.5,
                               max_iterations=max_iterations, potentials=potentials)
        histories.append(eq.history)
        theta = eq.theta
        f_new = coul.node_forces(eq.nodes)
        # residual of the total energy with fresh Coulomb forces (and the potentials)
        forces = grav + f_new
        for p in potentials:
            forces = forces - p(eq.nodes)[1]
        residual, _ = total_residual(system, theta, forces, t_ref)
        scale = float(np.abs(f_new).max()) or 1.0
        change = float(np.abs(f_new - f_c).max()) / scale
        if on_outer is not None:
            on_outer(outer)
        hist.append(eq.energy + 0.5 * float(coul.charges @ coul.last["potential"])
                    + float(np.sum(f_c * (eq.nodes - system.root_position[system.node_fiber]))))
        if not np.isfinite(residual):
            return _ended(eq, outer, residual, change, "diverged", False, hist)
        if residual <= tolerance:
            return _ended(eq, outer, residual, change, "torque residual", True, hist)
        if force_tolerance > 0 and change <= force_tolerance:
            return _ended(eq, outer, residual, change, "force change", True, hist)
        if residual > residual_prev:
            omega = max(0.05, omega * 0.5)
        residual_prev = residual
        f_c = (1 - omega) * f_c + omega * f_new
    assert eq is not None
    return _ended(eq, max_outer, residual, change, "max_iterations", False, hist)


class Anderson:
    """Anderson acceleration (type II; Walker & Ni 2011, Alg. AA) of a fixed-point map u -> g(u).

    The split coupling's outer iteration is a fixed-point iteration on the frozen far
    field: the far-field node forces u it solves the rods with give a configuration
    whose far field is g(u). Plain iteration (u <- g) contracts by the ratio of the
    collective electric stiffness to the elastic one (measured 0.4-0.5 per outer
    iteration at the paper's charge, ~1 at 30x). With the last `depth` residuals
    r = g - u it takes

        u_new = g_k - (dU + dR) gamma,   gamma = argmin || r_k - dR gamma ||_2,

    dU, dR the differences of successive inputs and residuals (a secant model of the
    few collective modes that make the iteration slow). `reset` drops the history.
    """

    def __init__(self, depth: int) -> None:
        if depth < 0:
            raise ValueError(f"anderson depth = {depth!r}: must be >= 0")
        self.depth = depth
        self.inputs: list[FloatArray] = []
        self.residuals: list[FloatArray] = []
        self.last_input: FloatArray | None = None

    def reset(self, restart: bool = False) -> None:
        """Drop the history; restart: also the last input (the next output is taken as it is)."""
        self.inputs.clear()
        self.residuals.clear()
        if restart:
            self.last_input = None

    def shift(self, c: FloatArray) -> FloatArray:
        """Add c to the last input and to every input of the history; returns the last input.

        A change of variables that leaves the differences, and so the secant model, as they are.
        """
        assert self.last_input is not None
        self.inputs = [u + c for u in self.inputs]
        self.last_input = self.last_input + c
        return self.last_input

    def next_input(self, g: FloatArray, beta: FloatArray | float = 1.0) -> FloatArray:
        """The next input, given the map's output g for the last input.

        beta: mixing factor, a scalar or per entry (broadcast against g): the step
        u_prev + beta r of a damped iteration, with the secant correction damped alike,
        u_new = u_k + B r_k - (dU + B dR) gamma (B = diag(beta); beta = 1: the above).
        """
        u_prev = self.last_input
        if u_prev is None:
            self.last_input = g
            return g
        r = g - u_prev
        if self.depth == 0:
            self.last_input = u_prev + beta * r
            return self.last_input
        self.inputs.append(u_prev)
        self.residuals.append(r)
        if len(self.inputs) > self.depth + 1:
            self.inputs.pop(0)
            self.residuals.pop(0)
        u = u_prev + beta * r
        k = len(self.inputs) - 1
        if k >= 1:
            d_r = [self.residuals[i + 1] - self.residuals[i] for i in range(k)]
            d_u = [self.inputs[i + 1] - self.inputs[i] for i in range(k)]
            gram = np.array([[float(np.vdot(a, b)) for b in d_r] for a in d_r])
            rhs = np.array([float(np.vdot(a, r)) for a in d_r])
            # small Tikhonov term: successive residuals can be nearly parallel
            gram += 1e-10 * np.trace(gram) * np.eye(k) / k
            try:
                gamma = np.linalg.solve(gram, rhs)
            except np.linalg.LinAlgError:
                gamma = np.zeros(k)
            for c in range(k):
                u = u - gamma[c] * (d_u[c] + beta * d_r[c])
        self.last_input = u
        return u


def _local_finish(system: RodSystem, coul: CoulombPotential, eq: EquilibriumResult, grav: FloatArray,
                  potentials: Sequence[NodePotential], tolerance: float, max_iterations: int,
                  state: CloseState) -> LocalFinish:
    """Finish the few fibers a stalled split leaves above tolerance, with the rest held.

    Why: on a half scalp the residual that stops contracting sits on a handful of soft
    fibers (1,024 fibers: 23 above 1e-7, in one clump near the midline), while a
    monolithic finish of the whole head is out of reach. The fibers above tolerance and
    every fiber sharing a close pair with them are minimised together, monolithically,
    with their mutual Coulomb energy exact (float64 direct sum over their tracers) and
    the field of all other tracers frozen at its last full evaluation (dead loads).
    A fresh full evaluation then judges the result, as everywhere in this module.

    Returns the whole system's state after it, its residual judged afresh.
    """
    from hairfield.rod.statics import solve_subset

    tm = coul.tracers
    fres, pairs, t_ref = state.fiber_residual, state.pairs, state.t_ref
    bad = fres > tolerance
    tf = np.asarray(tm.fiber)
    fi, fj = tf[pairs[:, 0]], tf[pairs[:, 1]]
    fibers = np.unique(np.concatenate([np.flatnonzero(bad), fj[bad[fi]], fi[bad[fj]]])).astype(np.int64)
    if len(fibers) > LOCAL_FINISH_MAX:
        # not a few fibers: the direct sum over their tracers, every energy evaluation, is out of reach
        log.info("no local finish: %d fibers above tolerance or next to one (at most %d)", len(fibers),
                 LOCAL_FINISH_MAX)
        return LocalFinish(equilibrium=eq, residual=math.inf, success=False, fibers=0)
    part = system.subset(fibers)
    js, ns = part.joints, part.nodes
    sub_map, tr = tm.subset(fibers, ns)
    own = CoulombPotential(sub_map, scale=coul.scale, method="direct", regularisation=coul.regularisation)
    q = coul.charges
    _, _, e_own = own.fields(eq.nodes[ns])
    e_ext = coul.last["field"][tr] - e_own  # the field of all other tracers, frozen
    f_ext = np.asarray(sub_map.to_nodes(q[tr][:, None] * e_ext))
    r = solve_subset(part, theta0=eq.theta[js], external_forces=f_ext, potentials=potentials, own_potentials=[own],
                     tolerance=0.5 * tolerance, max_iterations=max_iterations, solver="equilibrium")
    theta = eq.theta.copy()
    theta[js] = r.theta
    nodes, frames = system.positions(theta)
    _, _, e_full = coul.fields(nodes)
    forces = grav + np.asarray(tm.to_nodes(q[:, None] * e_full))
    for p in potentials:
        forces = forces - p(nodes)[1]
    residual, fr = total_residual(system, theta, forces, t_ref)
    ok = residual <= tolerance
    out = EquilibriumResult(success=ok, message="converged" if ok else "not converged", nit=eq.nit + r.nit,
                            nfev=eq.nfev + r.nfev, residual=residual, energy=eq.energy, theta=theta, nodes=nodes,
                            frames=frames, fiber_residual=fr, seconds=eq.seconds + r.seconds, history=[])
    return LocalFinish(equilibrium=out, residual=residual, success=ok, fibers=len(fibers))


def _full_forces(system: RodSystem, coul: CoulombPotential, theta: FloatArray, grav: FloatArray,
                 potentials: Sequence[NodePotential]) -> FullForces:
    """One full Coulomb evaluation at theta, and the node forces it gives."""
    nodes, _ = system.positions(theta)
    pos, _, e_full = coul.fields(nodes)
    f_full = coul.charges[:, None] * e_full
    f_nodes = np.asarray(coul.tracers.to_nodes(f_full))
    forces = grav + f_nodes
    for p in potentials:
        forces = forces - p(nodes)[1]
    return FullForces(nodes=nodes, positions=pos, tracer_forces=f_full, coulomb_node_forces=f_nodes, forces=forces)


def _lbfgs_stop(eq: EquilibriumResult, max_iterations: int) -> str:
    """Why a monolithic minimisation that missed its tolerance stopped.

    Before, every such stop was reported as ``"max_iterations"``; the tress reference at
    solver tolerance 1e-9 (direct sum) stopped in its monolithic finish long before the
    limit of 2,000 (18 iterations in all, the split's included), at a residual of 1.2e-8,
    because L-BFGS-B found no step that lowered the energy (measured). Taken from the
    minimiser's own status (`EquilibriumResult.status`): before that was recorded,
    a stop on scipy's evaluation limit was called "no descent".
    """
    if eq.status in ("max_iterations", "max_evaluations", "not finite"):
        return eq.status
    return "max_iterations" if eq.nit >= max_iterations else "no descent"


def _split(system, coul, theta, grav, tolerance, max_iterations, max_outer, near_radius, potentials,  # type: ignore[no-untyped-def]
           histories, stall_exit=False, group_size=None, anderson=None, stall_limit=2, inner="auto",
           on_outer=None):
    """Exact near field inside the minimisation, frozen far field between outer iterations.

    Why: the stiff part of the Coulomb coupling is the few close pairs between
    neighbouring fibers (a pair 0.1 mm apart is stiffer than the floppy fiber that
    carries it), which makes the paper's frozen-force iteration oscillate; the far
    field beyond `near_radius` is smooth and soft. Keeping the close pairs exact in the
    rod minimisation (cheap: a KD-tree pair list, O(pairs)) and freezing only the far
    field needs a handful of full Coulomb evaluations.

    It is a fixed-point iteration on the far field, so it converges only while the far
    field is collectively softer than the fibers: on the 65,000-fiber half scalp (6.4
    million tracers, a dense charged layer) the residual fell from 6.2e-2 to 2.7e-2 in
    six outer iterations, 0.9 per iteration at the end (measured).
    """
    from scipy.spatial import cKDTree

    from hairfield.charged.closepairs import CloseList, Springs, near_radius_for, self_forces, solve_sweeps
    from hairfield.constants import K_COULOMB
    from hairfield.coulomb.engine import DEFAULT_REGULARISATION

    tfib = np.asarray(coul.tracers.fiber)
    a = DEFAULT_REGULARISATION if coul.regularisation is None else coul.regularisation
    group_size = GROUP_FIBERS if group_size is None else int(group_size)
    # auto: sweeps where the coupled inner solve would be cut into groups, and where the
    # fibers are coupled to few others (colours of the close-pair graph <= SWEEP_COLOURS of
    # the fibers, decided at the first listing). Measured: the curly tress (300 intertwined
    # fibers, 87 colours) stalled with sweeps (67 s with a monolithic finish, 11.5 s
    # coupled); a 1,024-fiber half scalp (18 colours) converged with sweeps in 10
    # evaluations, 16 s, and stalled coupled at 8.3e-7 (38 s); on 4,096 fibers an outer
    # iteration takes 5-10 s with sweeps against 60-90 s for the grouped coupled solve
    sweep_loads = _sweep_loads(potentials) if inner in ("auto", "sweeps") else None  # type: ignore[no-untyped-call]
    if inner == "sweeps" and sweep_loads is None:
        raise ValueError("inner = 'sweeps' needs separable potentials with at most one compiled HeadBarrier")
    undecided = inner == "auto" and system.n_fibers <= group_size and sweep_loads is not None
    depth = SPLIT_ANDERSON_DEPTH if anderson is None else int(anderson)
    mixer = Anderson(depth)
    q = coul.charges
    hist: list[float] = []
    eq = None
    t_ref = None
    residual = math.inf
    change = math.nan
    f_prev = None
    slow = 0
    listed_at: FloatArray | None = None
    pairs = np.zeros((0, 2), dtype=np.int64)
    spring = np.zeros(system.n_fibers)  # per-fiber proximal spring, in multiples of the plasma stiffness
    wide = np.zeros(system.n_fibers, dtype=bool)  # fibers with a wider close-pair radius
    radius: float | None = None
    close = None
    near = None  # the listed pairs as a potential, for the coupled inner solves (close is None)
    tips_prev: FloatArray | None = None
    step_prev: FloatArray | None = None
    best: tuple[Any, ...] = (math.inf,)  # (residual, eq, fiber residuals, fields, pairs) of the best state

    def listed_forces(pos: FloatArray) -> FloatArray:
        """(M, 3) forces on the tracers at pos from the listed pairs (as listed now)."""
        if close is not None:
            return close.tracer_forces(pos, q, a)
        assert near is not None  # listed with close at the first outer iteration
        return cast(FloatArray, near.tracer_forces(pos)[1])

    def widen(fibers: NDArray[np.int64], why: str, outer: int) -> None:
        """Give `fibers` their close pairs within WIDE_FACTOR x the radius (from the next listing)."""
        wide[fibers] = True
        mixer.reset(restart=True)  # the far field it mixes loses those pairs: old inputs mislead
        log.debug("split outer %d: %d %s fibers get close pairs within %.3g m", outer, len(fibers), why,
                  WIDE_FACTOR * (radius or near_radius))

    for outer in range(1, max_outer + 1):
        full = _full_forces(system, coul, theta, grav, potentials)
        nodes, pos, f_full, f_nodes, forces = (full.nodes, full.positions, full.tracer_forces,
                                               full.coulomb_node_forces, full.forces)
        if t_ref is None:
            t_ref = reference_torque(system, forces)
        if outer > 1:
            prev_residual = residual
            residual, fres = total_residual(system, theta, forces, t_ref)
            if residual < best[0]:
                best = (residual, eq, fres, dict(coul.last), pairs)
            log.info("split outer %d/%d: fresh residual %.3e, median fiber %.3e, fibers above 1e-4 %d, above 1e-3 %d",
                     outer - 1, max_outer, residual, float(np.median(fres)), int((fres > 1e-4).sum()),
                     int((fres > 1e-3).sum()))
            if on_outer is not None:
                on_outer(outer - 1)
            # the few fibers that hold the residual once the rest has settled get all their
            # pairs within WIDE_FACTOR x near_radius exact (`wide_pairs`)
            lagging = fres > max(tolerance, WIDE_SHARE * residual)
            if (sweep_loads is not None and lagging.sum() <= max(8, system.n_fibers // 100)
                    and (lagging & ~wide).any() and (lagging | wide).sum() <= WIDE_MAX // 2):
                widen(np.flatnonzero(lagging & ~wide), "lagging", outer)
                listed_at = None  # re-list now
            # stalled: the far field is collectively too stiff for the frozen iteration
            slow = slow + 1 if residual > SPLIT_STALL_RATIO * prev_residual else 0
            scale = float(np.abs(f_nodes).max()) or 1.0
            assert f_prev is not None and eq is not None  # an inner solve ran at the last outer iteration
            change = float(np.abs(f_nodes - f_prev).max()) / scale
            hist.append(float(eq.energy))
            closed = CloseState(t_ref=t_ref, fiber_residual=fres, pairs=pairs)
            if not np.isfinite(residual):
                return _ended(eq, outer - 1, residual, change, "diverged", False, hist, closed)
            if residual <= tolerance:
                return _ended(eq, outer - 1, residual, change, "torque residual", True, hist, closed)
            if stall_exit and slow >= stall_limit:
                return _ended(eq, outer - 1, residual, change, "stalled", False, hist, closed)
            if residual > ANDERSON_RESET_GROWTH * prev_residual:
                mixer.reset()  # the history no longer describes the map near here
        f_prev = f_nodes
        tips = nodes[system.node_offsets[1:] - 1]
        # (swept inner solves only: on the curly tress, solved coupled, the damping cost two
        # more Coulomb evaluations, 9 instead of 7, measured)
        if tips_prev is not None and sweep_loads is not None:
            step = tips - tips_prev
            if step_prev is not None:
                # a fiber whose tip steps back against its last step by about as much (not a
                # decaying overshoot) oscillates in the frozen far field: it gets a proximal
                # spring (SPRING_START times the plasma stiffness, doubled at every further swing,
                # up to SPRING_MAX; see there)
                flip = _swinging(step, step_prev)
                n_now = np.linalg.norm(step, axis=1)
                spring[flip] = np.clip(2.0 * spring[flip], SPRING_START, SPRING_MAX)
                if flip.any():
                    log.debug("split outer %d: %d fibers oscillate; springs on %d fibers, up to %.3g x the plasma "
                              "stiffness", outer, int(flip.sum()), int((spring > 0).sum()), float(spring.max()))
                # ... and swinging by more than the list's hysteresis band, it gets its close pairs
                # within WIDE_FACTOR x the radius (a 4,096-fiber half scalp: one fiber swung 1.1 mm
                # to and fro, the band is 0.75 mm)
                swing = np.flatnonzero(flip & (n_now > NEAR_SKIN * (radius or near_radius)) & ~wide)
                room = WIDE_MAX - int(wide.sum())
                if swing.size and room > 0:
                    widen(swing[np.argsort(-n_now[swing])][:room], "swinging", outer)
                    listed_at = None
            step_prev = step
        tips_prev = tips
        relist = radius is None or listed_at is None or float(np.abs(pos - listed_at).max()) > NEAR_SKIN * radius
        tree = cKDTree(pos) if relist else None
        # the mixer's last input split the field with the old list: its output for this
        # configuration is taken with the same split, and only then are the pairs that enter
        # or leave the list moved between the frozen field and the exact part (below; each
        # fiber's own field is on the exact side either way)
        f_listed_old = listed_forces(pos) if relist and mixer.last_input is not None else None
        if radius is None:
            # dense hair: NEAR_PAIRS_MAX close pairs at most (65,000 fibers on a half scalp have
            # ~1e9 pairs within 2 mm, 2.4e7 within 0.5 mm)
            radius = near_radius_for(pos, near_radius, 2.0 * NEAR_PAIRS_MAX / len(pos), tree=tree)
            if radius < near_radius:
                log.info("close pairs within %.3g m (near_radius %.3g m holds more than %.3g pairs)", radius,
                         near_radius, NEAR_PAIRS_MAX)
        # Verlet-style list: rebuilt only when a tracer has moved more than a skin since the
        # last listing. Re-listing at every outer iteration let pairs near the radius hop
        # between the exact and the frozen part, which kept a 1,024-fiber half scalp in a
        # two-cycle at a residual of 1e-5 (measured; with the list kept it converged).
        # With hysteresis: a pair enters within near_radius and leaves beyond
        # (1 + 2 NEAR_SKIN) near_radius. Without it, two fibers of a 4,096-fiber half scalp
        # that swing by more than the skin re-listed at every outer iteration, and the
        # ~150 pairs that fell out of the list at one end of the swing and back in at the
        # other kept them swinging by 1.46 mm (a two-cycle at a residual of 4e-4, measured)
        if relist:
            pairs = hysteresis_pairs(pos, pairs, radius, (1.0 + 2.0 * NEAR_SKIN) * radius, tree=tree)
            if wide.any():
                pairs = wide_pairs(pos, pairs, np.flatnonzero(wide[tfib]), WIDE_FACTOR * radius, tree=tree)
            listed_at = pos
            close = CloseList.build(pairs, tfib, system.n_fibers) if sweep_loads is not None else None
            if undecided and close is not None:
                undecided = False
                swept = close.n_colours <= SWEEP_COLOURS * system.n_fibers
                log.debug("split: %s inner solve (%d colours for %d fibers)", "swept" if swept else "coupled",
                          close.n_colours, system.n_fibers)
                if not swept:
                    sweep_loads = close = None
            near = None if close is not None else NearField(coul.tracers, pairs, q, a)
        f_listed = listed_forces(pos)
        # each fiber's own field is exact in the sweeps (all its pairs, `closepairs`)
        f_own = self_forces(np.asarray(coul.tracers.offsets), pos, q, a, K_COULOMB) if close is not None else 0.0
        f_far_nodes = mixer.next_input(
            np.asarray(coul.tracers.to_nodes(f_full - f_own - (f_listed if f_listed_old is None else f_listed_old))))
        if f_listed_old is not None:
            # Why: a mixed input that keeps part of earlier far fields (Anderson's combination;
            # formerly also 1 - beta of the last one) holds the force of
            # each pair that entered the list since, which the inner solve also counts exactly,
            # and only part of each pair that left it. Measured on a 4,096 x 100 half scalp at
            # 4x the charge (re-listed at every outer iteration, 12 outer iterations): before,
            # 11 fibers swung 4-14 mm to and fro through the last 4 iterations, now none by
            # more than 1 mm (the largest residual stays near 1e-2 either way); at the
            # paper's charge, 30 outer iterations: best residual 6.1e-7 (317 s) against
            # 1.3e-6 (336 s); 8 fibers at 100x: converges in 36 evaluations, before not in 51
            f_far_nodes = mixer.shift(np.asarray(coul.tracers.to_nodes(f_listed_old - f_listed)))
        inner_tol = (max(0.5 * tolerance, INNER_FORCING * residual) if np.isfinite(residual)
                     else max(0.5 * tolerance, 1e-4))
        # the sweeps solve fiber by fiber: their tolerance follows the bulk (0.05 x the median
        # fiber residual), not the few fibers that hold the largest. Measured on 4,096 x 100
        # at the paper's charge, FMM 1e-3: converged (9.8e-8) after 24 outer iterations,
        # 316 s; with 0.05 x the largest residual, not after 30 (best 6.1e-7, 317 s), the
        # sweeps skipping most fibers in most iterations. (Before the re-listing bookkeeping
        # above, the median rule was worse: three fibers swung in a two-cycle at 1e-4.)
        inner_tol_outer = (max(0.5 * tolerance, 0.05 * float(np.median(fres))) if np.isfinite(residual)
                           else inner_tol)  # the sweeps measure against t_ref itself
        # the inner solve measures its residual against the torque of the forces it starts
        # from, the outer one against those of the first configuration: convert, so that an
        # inner "converged" means converged here too (else it stops at once, above tolerance)
        ratio = float(np.min(t_ref / reference_torque(system, forces)))
        inner_tol *= min(1.0, max(ratio, INNER_RATIO_FLOOR))
        if sweep_loads is not None:
            barrier, frozen = sweep_loads
            dead = f_far_nodes.copy()
            for p in frozen:
                dead -= p(nodes)[1]
            springs = None
            if spring.any():  # anchored where the far field was frozen
                springs = Springs(spring[system.node_fiber] * plasma_stiffness(coul.tracers, pos, q), nodes)
            assert close is not None  # listed whenever the inner solve is swept
            sw = solve_sweeps(system, coul.tracers, theta, close, dead_loads=dead, barrier=barrier, regularisation=a,
                              t_ref=t_ref, tolerance=inner_tol_outer, max_iterations=max_iterations,
                              max_sweeps=MAX_SWEEPS, charges=q, spring=springs,
                              far_update=_far_update_for(coul.tracers, pos, q, residual, fres if outer > 1 else None),
                              max_far_updates=FAR_MESH_UPDATES or None)
            eq = EquilibriumResult(success=sw.success, message=sw.message, nit=sw.nit, nfev=sw.nfev,
                                   residual=float(sw.fiber_residual.max()), energy=sw.energy, theta=sw.theta,
                                   nodes=sw.nodes, frames=sw.frames, fiber_residual=sw.fiber_residual,
                                   seconds=sw.seconds, history=sw.history)
            log.debug("split outer %d: %d colours, %d sweeps, %d far-field updates: %s", outer, sw.colours, sw.sweeps,
                      sw.far_updates, sw.message)
        elif system.n_fibers > group_size:
            eq = _grouped_inner(system, coul.tracers, theta, nodes, f_far_nodes, pos, q, a, pairs,  # type: ignore[no-untyped-call]
                                potentials, inner_tol, max_iterations, group_size)
        else:
            assert near is not None  # listed at the first outer iteration when close is None
            eq = solve_equilibrium(system, external_forces=f_far_nodes, theta0=theta, tolerance=inner_tol,
                                   max_iterations=max_iterations, potentials=[near, *potentials], chunk=None)
        histories.extend(sw.histories if sweep_loads is not None else [eq.history])
        theta = eq.theta
        log.debug("split outer %d: %d near pairs, inner %d iterations, residual %.2e (inner tolerance %.1e)", outer,
                  len(pairs), eq.nit, residual, inner_tol)
    assert eq is not None and t_ref is not None
    # out of outer iterations: judge the state returned (one more full evaluation), so that
    # the residual reported is its own and a local finish starts from its fields
    forces = _full_forces(system, coul, theta, grav, potentials).forces
    residual, fres = total_residual(system, theta, forces, t_ref)
    if residual > best[0]:
        # the last step made it worse (a 4,096-fiber half scalp: 1.3e-6 before its 30th and
        # last inner solve, 2.1e-5 after): return the best state seen, with its fields
        residual, eq, fres, coul.last, pairs = best
        log.info("split: out of outer iterations; the best state had residual %.2e", residual)
    hist.append(float(eq.energy))
    ok = bool(residual <= tolerance)
    return _ended(eq, max_outer, residual, change, "torque residual" if ok else "max_iterations", ok, hist,
                  CloseState(t_ref=t_ref, fiber_residual=fres, pairs=pairs))


#: A fiber whose tip swings to and fro between outer iterations of the split coupling
#: (swept inner solve) gets a proximal spring 1/2 k |x - x_frozen|^2 on its nodes in the
#: next inner solves, towards where the far field was frozen: k = SPRING_START times the
#: plasma stiffness of its tracers (`plasma_stiffness`), doubled at every further swing
#: up to SPRING_MAX times it. Why a spring: the frozen far field misses the restoring
#: force of the charged hair around a fiber (about the plasma stiffness), so soft fibers
#: overshoot and swing. Formerly such a fiber had its mixing factor of
#: the far field halved (down to 1/16), which slows all of its modes alike, the stiff
#: ones that converged too; a spring slows only the modes softer than itself. At the
#: fixed point x = x_frozen, so the springs leave the equilibrium as it is. Measured
#: (4,096 x 100 half scalp, FMM 1e-3, a driver calling `solve_charged(coupling="split")`):
#: at 4x the paper's charge after 20 outer iterations the largest fiber residual was
#: 1.5e-3 and the median 3.2e-5, against 1.5e-2 and 1.6e-4 with the halved mixing factor
#: (measured, docs/notes/charged-half-scalp.md); at the paper's charge it converged in 19 outer iterations
#: against 27 (same day). The 65,000-fiber half scalp: median halved after 10 outer
#: iterations (1.3e-4 against 2.8e-4), the largest residual not lower (docs/notes/charged-half-scalp.md).
#: Starting the spring at 1/16 gave 1.3e-3 and 3.4e-5 at 4x but 8e-6 after 14
#: at 1x (as slow as before); the plasma stiffness on every fiber from the start, 2.8e-2
#: and 5.8e-4 after 12 at 4x (1.6e-2 and 2.4e-4 without). Worse: small tresses forced to
#: inner = "sweeps" at 30-100x, where the plasma stiffness holds the fibers back (`auto`
#: solves those coupled, without this damping; docs/notes/charged-half-scalp.md).
SPRING_START = 0.25
SPRING_MAX = 4.0
#: cell of the charge-density grid of `plasma_stiffness`, m
PLASMA_CELL = 5e-3


def plasma_stiffness(tracers: Any, pos: FloatArray, charges: FloatArray, cell: float | None = None) -> FloatArray:
    """(N,) node stiffness k = sum_i w_i |q_i| |rho(p_i)| / eps0 of the tracers' compressional modes, N/m.

    A tracer of charge q in a medium of charge density rho, displaced against it in a
    long-wavelength compression, feels the restoring force q rho / eps0 per metre
    (Gauss's law: the displaced charge -rho div xi gives E = -rho xi / eps0). The frozen
    far field of the split coupling misses it, so those modes overshoot by k / K_fiber
    between outer iterations. rho is the tracers' charge binned on a grid of `cell`
    (default `PLASMA_CELL`); w_i the tracer map's weights onto the nodes.
    """
    from hairfield.constants import EPSILON_0

    h = PLASMA_CELL if cell is None else float(cell)
    lo = pos.min(axis=0)
    idx = np.floor((pos - lo) / h).astype(np.int64)
    dims = idx.max(axis=0) + 1
    # occupied cells only: one stray tracer far out must not allocate the whole box
    _, cell_of = np.unique((idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2], return_inverse=True)
    rho = np.bincount(cell_of, weights=charges)[cell_of] / h**3
    k = np.abs(charges * rho) / EPSILON_0
    return np.asarray(tracers.to_nodes(np.stack([k, np.zeros_like(k), np.zeros_like(k)], axis=1)))[:, 0]


#: `auto` sweeps the inner problem of a scene with up to `GROUP_FIBERS` fibers when its
#: close-pair graph needs at most this share of the fibers as colours
SWEEP_COLOURS = 0.1
#: sweeps of the split coupling's coloured inner solve per outer iteration at most
#: (`hairfield.charged.closepairs.solve_sweeps`)
MAX_SWEEPS = 10


#: cell of the split coupling's particle-mesh correction of the frozen far field between
#: sweeps (`far_correction`), m; 0 switches it off. It is given only to the fibers that
#: lag (`FAR_MESH_LAGGING`), from the second outer iteration on. Measured (docs/notes/charged-half-scalp.md;
#: 4,096 x 100 half scalp, FMM 1e-3, one run each; docs/notes/charged-half-scalp.md):
#: - 4x the paper's charge, after 11 outer iterations (largest residual, median,
#:   fibers above 1e-3, time): off 1.65e-2, 8.25e-5, 113, 177.6 s; on the lagging
#:   fibers 3.0e-3, 7.8e-5, 61, 192.1 s; on all fibers 8.8e-4,
#:   1.7e-5, 0 but 1.4-1.5 times the time, and on 65,000 fibers no better per outer
#:   iteration while each took 1.55 times as long (nearly all fibers re-swept after
#:   every update);
#: - at the paper's charge: converged after 19 outer iterations either way (180.5 s
#:   against 178.9 s);
#: - 65,000 x 100, 16 outer iterations: about the same residuals per outer iteration
#:   (after the 15th median 7.6e-5 either way), 4 % more time, the best state 1.10e-2
#:   against 1.54e-2 (close pairs within 0.40 mm instead of 0.386 mm).
FAR_MESH_CELL = 5e-3
#: far-field updates per inner solve at most (0: after every sweep but the last)
FAR_MESH_UPDATES = 3
#: the correction is used while the fresh residual is above this
FAR_MESH_ABOVE = 1e-4
#: only fibers whose last fresh residual is above this multiple of the median get it
#: (0: all). Why: every fiber that gets it is swept again after each update
FAR_MESH_LAGGING = 10.0
#: ... and at the first outer iteration (no fresh residuals yet) all fibers get it when
#: true. Off: on the stand-in at 4x it cost 19 s (211.0 s against 192.1 s) for a
#: largest residual of 2.5e-3 against 3.0e-3 after 11
FAR_MESH_FIRST = False
#: margin of its grid around the tracers, m
FAR_MESH_MARGIN = 0.03


def far_correction(tracers: Any, pos0: FloatArray, q: FloatArray, cell: float,
                    fibers: NDArray[np.bool_] | None = None) -> Callable[[FloatArray], FloatArray]:
    """far_update(pos) -> (N, 3) node forces q (E_pm(pos) at pos - E_pm(pos0) at pos0) for `solve_sweeps`.

    The frozen far field is a dead load: between full evaluations it misses how the
    field changes as the hair moves (the charged layer's restoring force, a fiber
    sliding off it). The change of the coarse particle-mesh field (`ParticleMesh`) from
    the frozen configuration pos0 (M, 3), on a grid of `cell` (m) around it, adds it
    between sweeps. It vanishes where pos = pos0, so the fixed point (the equilibrium)
    is the same. fibers (F,): only these fibers get it (it is interpolated at their
    tracers only; the other nodes get zero).
    """
    from hairfield.coulomb.particlemesh import ParticleMesh

    pm = ParticleMesh(pos0.min(axis=0) - FAR_MESH_MARGIN, pos0.max(axis=0) + FAR_MESH_MARGIN, cell)
    at = slice(None) if fibers is None else np.flatnonzero(fibers[np.asarray(tracers.fiber)])
    e0 = pm.field(pos0, q, at=pos0[at])

    def update(pos: FloatArray) -> FloatArray:
        f = np.zeros_like(pos)
        f[at] = q[at, None] * (pm.field(pos, q, at=pos[at]) - e0)
        return np.asarray(tracers.to_nodes(f))

    return update


def _far_update_for(tracers: Any, pos: FloatArray, q: FloatArray, residual: float,
                    fres: FloatArray | None) -> Callable[[FloatArray], FloatArray] | None:
    """The sweeps' far_update for this outer iteration (`far_correction`), or None.

    pos: (M, 3) tracers where the far field was frozen; residual and fres (F,): the
    largest and the fiber residuals of the last fresh evaluation (fres None at the first
    outer iteration). Off while FAR_MESH_CELL is 0 or the residual is at most
    FAR_MESH_ABOVE; with FAR_MESH_LAGGING > 0 only the fibers above FAR_MESH_LAGGING x
    the median residual get it (at the first outer iteration all, when FAR_MESH_FIRST).
    """
    if FAR_MESH_CELL <= 0 or residual <= FAR_MESH_ABOVE:
        return None
    if FAR_MESH_LAGGING <= 0 or (fres is None and FAR_MESH_FIRST):
        return far_correction(tracers, pos, q, FAR_MESH_CELL)
    if fres is None:
        return None
    chosen = fres > FAR_MESH_LAGGING * float(np.median(fres))
    log.debug("split: particle-mesh correction on %d fibers", int(chosen.sum()))
    return far_correction(tracers, pos, q, FAR_MESH_CELL, chosen) if chosen.any() else None


def _swinging(step: FloatArray, step_prev: FloatArray) -> NDArray[np.bool_]:
    """(F,) fibers whose tip step (F, 3) goes back against the last one by about as much.

    Back: an angle above 120 degrees; about as much: more than `OSCILLATION_RATIO` of the
    last step, and more than 10 um (not a decaying overshoot).
    """
    dot = np.einsum("ij,ij->i", step, step_prev)
    n_now, n_prev = np.linalg.norm(step, axis=1), np.linalg.norm(step_prev, axis=1)
    swung = (dot < -0.5 * n_now * n_prev) & (n_now > OSCILLATION_RATIO * n_prev) & (n_now > 1e-5)
    return cast(NDArray[np.bool_], swung)


def _sweep_loads(potentials):  # type: ignore[no-untyped-def]
    """(head barrier or None, potentials frozen as dead loads) for the coloured sweeps, or None.

    The sweeps compile one `HeadBarrier`; the other separable potentials (the scalp
    repulsion, paper eq. 8) are frozen at the outer iteration's nodes like the far field.
    They are soft: the repulsion of a Q_S = 1e-12 C scalp has a stiffness of about 1e-8
    N/m at 5 mm, against 1e-4 N/m for a close tracer pair. Non-separable extras (the FEM
    image forces) need the coupled inner solve.
    """
    from hairfield.loads.barrier import HeadBarrier

    barrier = None
    frozen = []
    for p in potentials:
        if isinstance(p, HeadBarrier) and barrier is None and p.grid_kernel() is not None:
            barrier = p
        elif as_load(p).separable and not isinstance(p, HeadBarrier):
            frozen.append(p)
        else:
            return None
    return barrier, frozen


#: a fiber oscillates (`SPRING_START`) when its tip steps back by more than this fraction
#: of its last step (and 10 um). Why damp at all: on a 4,096-fiber half scalp two soft
#: fibers swung 1.46 mm to and fro for 14 outer iterations and held the residual at 4e-4
#: (measured; the frozen field of neighbours beyond `near_radius` is stiffer than them)
OSCILLATION_RATIO = 0.7


#: once at most 1 % of the fibers (or 8) hold residuals above WIDE_SHARE x the largest
#: (and the tolerance), those fibers get their close pairs within WIDE_FACTOR x
#: near_radius: soft fibers (balanced on the midline, resting on others) are
#: outweighed by the frozen field of neighbours a few mm away. Measured on a 4,096-fiber
#: half scalp: ten such fibers held the residual near 5e-5-1e-4 over 12 outer iterations
WIDE_SHARE = 0.1
WIDE_FACTOR = 4.0
WIDE_MAX = 64


#: the split coupling lists close pairs within near_radius, or within a smaller radius
#: where that holds more than this many pairs (`near_radius_for`; memory: ~50 bytes a
#: pair). A radius smaller than needed costs outer iterations: capped at 10 partners per
#: tracer, the charged tress needed a monolithic finish (84 s instead of 9 s, measured).
#: Larger than needed costs time: on the 65,000-fiber half scalp (one
#: run each, docs/notes/charged-half-scalp.md) a radius of 0.40 mm (1.28e7 pairs) against 0.62 mm (4.6e7, the
#: cap of 5e7 before) gave about the same residuals per outer iteration and outer
#: iterations 1.3 times as fast: median fiber residual 1.08e-4 after 12 against 1.53e-4
#: after 9, both about 24 min after the warm start; peak memory 9.8 GB against 11.1 GB
NEAR_PAIRS_MAX = 12_500_000


#: the split coupling re-lists its close pairs when a tracer has moved more than this
#: fraction of `near_radius` since the last listing
NEAR_SKIN = 0.25
#: lower bound of the conversion factor between the inner and outer torque references
INNER_RATIO_FLOOR = 1e-2
#: the coupled inner solve's tolerance: this share of the last full residual. Measured on
#: the default tress (2026-12-24, `hairfield.run` without FEM): 0.05 and 0.1 converge in 7
#: outer iterations (equilibrium 7.6-7.8 s); 0.2 and 0.3 need 29 and 33 (37.8 s): a looser
#: inner solve leaves errors that the frozen far field then carries into the next one
INNER_FORCING = 0.05
#: the split coupling's inner rod solve works on groups of at most this many fibers
#: (spatial neighbours) when a scene has more; one problem up to it (`_grouped_inner`)
GROUP_FIBERS = 2048


def union_pairs(a: NDArray[np.int64], b: NDArray[np.int64], m: int) -> NDArray[np.int64]:
    """Pairs (i < j) of a and b, each once, in first-seen order; m: the tracer count."""
    both = np.concatenate([a, b])
    _, first = np.unique(both[:, 0] * m + both[:, 1], return_index=True)
    return both[np.sort(first)]


def wide_pairs(pos: FloatArray, pairs: NDArray[np.int64], tracers: NDArray[np.int64], radius: float,
                tree: Any = None) -> NDArray[np.int64]:
    """`pairs` plus every pair of one of `tracers` with any tracer within `radius` ((P', 2), i < j, unique).

    tree: a `scipy.spatial.cKDTree` of pos, if the caller has one.
    """
    from scipy.spatial import cKDTree

    near = (cKDTree(pos) if tree is None else tree).query_ball_point(pos[tracers], radius)
    cnt = np.array([len(n) for n in near], dtype=np.int64)
    i = np.repeat(tracers, cnt)
    j = np.concatenate([np.asarray(n, dtype=np.int64) for n in near]) if len(near) else np.zeros(0, np.int64)
    extra = np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1)[i != j]
    return union_pairs(pairs, extra, len(pos))


def hysteresis_pairs(pos: FloatArray, old: NDArray[np.int64], enter: float, leave: float,
                      tree: Any = None) -> NDArray[np.int64]:
    """(P, 2) tracer pairs (i < j) closer than `enter`, plus those of `old` still closer than `leave`.

    tree: a `scipy.spatial.cKDTree` of pos, if the caller has one.
    """
    from scipy.spatial import cKDTree

    from hairfield.charged.closepairs import pair_distance

    # The old pairs kept are those in the band [enter, leave): the rest of the old pairs
    # are in `new` already. Both sides are cut with one distance function, so they are
    # disjoint and a concatenation is their union, in the same order as `union_pairs`
    # gives; its unique over one key per pair took about 35 s per listing of 4.6e7 pairs on
    # 65,000 fibers (measured, docs/notes/charged-half-scalp.md). The tree's query is taken a hair wider than
    # `enter` so that its rounding cannot drop a pair that the cut below keeps.
    cand = (cKDTree(pos) if tree is None else tree).query_pairs(enter * (1.0 + 1e-9), output_type="ndarray")
    cand = cand.astype(np.int64)
    new: NDArray[np.int64] = cand[pair_distance(pos, cand) < enter]
    if len(old) == 0:
        return new
    d = pair_distance(pos, old)
    return np.concatenate([new, old[(d >= enter) & (d < leave)]])


def fiber_groups(system: RodSystem, nodes: FloatArray, size: int) -> list[NDArray[np.int64]]:
    """Fibers cut into groups of at most `size` spatial neighbours.

    Fibers are sorted along a Morton (Z-order) curve of their node centroids and the
    sorted list is cut into equal runs, so that fibers lying side by side - the ones
    whose close tracer pairs matter - mostly share a group.

    Parameters
    ----------
    system : RodSystem
    nodes : (N, 3) float64
        Current node positions, m.
    size : int
        Most fibers per group (>= 1).

    Returns
    -------
    list of (g,) int64
        Fiber indices of every group; together a permutation of all fibers.
    """
    if size < 1:
        raise ValueError(f"size = {size!r}: must be >= 1")
    no = system.node_offsets
    cnt = np.diff(no).astype(np.float64)
    cen = np.add.reduceat(nodes, no[:-1], axis=0) / cnt[:, None]
    from hairfield.coulomb.treecode import MORTON_LEVELS, morton

    lo = cen.min(axis=0)
    ext = float(np.max(cen.max(axis=0) - lo)) or 1.0
    code = morton(np.ascontiguousarray(cen), lo, (1 << MORTON_LEVELS) / ext)  # clamps to the grid
    order = np.argsort(code, kind="stable").astype(np.int64)
    n_groups = -(-len(order) // size)
    return [np.sort(g) for g in np.array_split(order, n_groups)]


def _grouped_inner(system, tracers, theta, nodes0, f_far_nodes, pos, q, a, pairs, potentials,  # type: ignore[no-untyped-def]
                   tolerance, max_iterations, group_size):
    """The split coupling's inner rod solve, one group of neighbouring fibers at a time.

    Why: with the far field frozen, the inner problem couples fibers only through the
    close pairs, which join neighbours, not the whole head of hair. Solving it as one
    L-BFGS problem over 65,000 fibers costs the iterations of the slowest fiber for
    all of them (the contact with the head needs hundreds); in groups of
    `GROUP_FIBERS` spatial neighbours (`fiber_groups`) each group stops when it is
    done, and a group sees the tracers of the others as fixed at their latest
    positions (block Gauss-Seidel). Pairs across groups are thereby lagged by one
    sweep; the outer iteration's residual, computed with all forces fresh, is what
    judges convergence, so the lag can cost outer iterations but not accuracy.
    """
    from hairfield.rod.statics import solve_subset

    t0 = time.perf_counter()
    groups = fiber_groups(system, nodes0, group_size)
    tfib = np.asarray(tracers.fiber)
    gid = np.empty(system.n_fibers, dtype=np.int64)
    for k, g in enumerate(groups):
        gid[g] = k
    pos = pos.copy()
    gi, gj = gid[tfib[pairs[:, 0]]], gid[tfib[pairs[:, 1]]]
    theta = theta.copy()
    nodes = np.empty((system.n_nodes, 3))
    frames = np.empty((system.n_joints, 3, 3))
    fres = np.empty(system.n_fibers)
    energy = 0.0
    nit = nfev = 0
    failed: list[str] = []
    loc = np.full(len(q), -1, dtype=np.int64)
    for k, g in enumerate(groups):
        part = system.subset(g)
        js, ns = part.joints, part.nodes
        sub_map, tr = tracers.subset(g, ns)
        loc[tr] = np.arange(len(tr))
        in_i, in_j = gi == k, gj == k
        intra = pairs[in_i & in_j]
        c1 = pairs[in_i & ~in_j]
        c2 = pairs[in_j & ~in_i]
        ci = np.concatenate([loc[c1[:, 0]], loc[c2[:, 1]]])
        cj = np.concatenate([c1[:, 1], c2[:, 0]])
        near = GroupNear(sub_map, loc[intra], q[tr], a, ci, pos[cj], q[cj])
        r = solve_subset(part, theta0=theta[js], external_forces=f_far_nodes[ns], potentials=potentials,
                         own_potentials=[near], tolerance=tolerance, max_iterations=max_iterations,
                         solver="equilibrium")
        theta[js], nodes[ns], frames[js], fres[g] = r.theta, r.nodes, r.frames, r.fiber_residual
        pos[tr] = sub_map.positions(r.nodes)
        loc[tr] = -1
        energy += r.energy
        nit = max(nit, r.nit)
        nfev += r.nfev
        if not r.success:
            failed.append(f"group {k} ({len(g)} fibers): {r.message}")
        log.debug("group %d/%d: %d fibers, %d intra and %d cross pairs, %d iterations", k + 1, len(groups), len(g),
                  len(intra), len(ci), r.nit)
    residual = float(fres.max())
    ok = not failed
    msg = "converged" if ok else "not converged: " + "; ".join(failed)
    return EquilibriumResult(success=ok, message=msg, nit=nit, nfev=nfev, residual=residual, energy=energy,
                             theta=theta, nodes=nodes, frames=frames, fiber_residual=fres,
                             seconds=time.perf_counter() - t0, history=[])


def force_ratio(tracers: Any, field: FloatArray, system: RodSystem) -> float:
    """Electric over gravitational force: sum_i |q_i E_i| / sum_m m_m |g|."""
    fe = float(np.abs(np.asarray(tracers.charges)) @ np.linalg.norm(field, axis=1))
    fg = float(system.node_mass.sum() * np.linalg.norm(system.gravity))
    return fe / fg if fg > 0 else math.inf
