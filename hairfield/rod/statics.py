"""Static equilibrium of clamped rods: energy minimisation and follower-load continuation.

Dead loads (gravity, Coulomb forces in the global frame, paper Sec. 3.4.1) have a
potential, so the equilibrium is a minimum of the rod energy (`hairfield.rod`); we
minimise it with scipy's L-BFGS-B in *relative* coordinates (the joint rotations,
paper Sec. 3.3), scaled so that the elastic Hessian is the identity:

    z_k = sqrt(C / (l_k U_ref)) * (theta_k - rest_theta_k)

With this scaling L-BFGS needs about the same few dozen iterations whatever the
segment count. Convergence is judged on the torque residual of every fiber:

    max_k |dU/dtheta_k| <= tolerance * T_ref,   T_ref = max(C_max / L, L * sum_m |F_m|)

Fibers that do not interact are minimised in chunks of `DEFAULT_CHUNK` fibers sharing
one L-BFGS memory (``method="chunks"``), or, when the loads compile (dead loads and the
head barrier, the contact case), each by its own L-BFGS in numba (``method="fibers"``:
its own memory of 20 pairs and weak Wolfe line search, Nocedal & Wright Alg. 7.4 with
Lewis & Overton's bracketing), spread over the cores in threads. Under contact the
shared memory has to model thousands of unrelated contacts at once (500 iterations for
2,048 half-scalp fibers) where a fiber alone needs about 35.

Follower loads (configuration dependent, paper Fig. 3 left) have no potential;
`solve_follower` applies Newton's method to the equilibrium residual with continuation
in the load.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numba
import numpy as np
from numpy.typing import NDArray

from hairfield.errors import ConvergenceWarning
from hairfield.loads.barrier import GRID, BarrierGrid, barrier_fiber, empty_geometry
from hairfield.loads.pairs import near_pairs_fiber, no_near_pairs
from hairfield.loads.protocol import NodePotential, as_load
from hairfield.rod.system import RodSubset, RodSystem, chain_fiber, grad_fiber

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


#: fibers per independent L-BFGS problem when the fibers do not interact
DEFAULT_CHUNK = 2048


@dataclass(frozen=True)
class EquilibriumResult:
    """Result of an equilibrium solve (SciPy-style).

    Attributes
    ----------
    success : bool
        Whether the torque residual met the tolerance.
    message : str
        Why the solver stopped.
    nit : int
        Iterations (the largest over independent chunks).
    nfev : int
        Energy/gradient evaluations (summed over chunks).
    residual : float
        Largest relative torque residual max_k |dU/dtheta_k| / T_ref over the fibers.
    energy : float
        Total energy, J.
    theta : (J, 3) float64
        Joint rotations at the solution.
    nodes : (N, 3) float64
        Node positions, m.
    frames : (J, 3, 3) float64
        Segment frames.
    fiber_residual : (F,) float64
        Relative torque residual per fiber.
    seconds : float
        Wall time.
    history : list of float
        Energy (J) after every L-BFGS iteration (when the fibers were one problem).
    method : str
        The minimiser that ran: ``"chunks"`` (scipy's L-BFGS-B) or ``"fibers"`` (one
        compiled L-BFGS per fiber).
    fiber_iterations : (F,) int64
        Iterations per fiber (``"fibers"`` only; empty otherwise).
    status : str
        Why the minimiser stopped: ``"converged"``, ``"max_iterations"``,
        ``"max_evaluations"`` (scipy's limit of 4 max_iterations + 20 energy evaluations),
        ``"no descent"`` (the line search found no lower energy), ``"not finite"`` or
        ``"tolerance"`` (the minimiser ended but a fiber's residual is above the
        tolerance). Over chunks or fibers: the first in `STOPS` that one of them reported.
    """

    success: bool
    message: str
    nit: int
    nfev: int
    residual: float
    energy: float
    theta: FloatArray
    nodes: FloatArray
    frames: FloatArray
    fiber_residual: FloatArray
    seconds: float = 0.0
    history: list[float] = field(default_factory=list)
    method: str = "chunks"
    fiber_iterations: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    status: str = "converged"


#: the values of `EquilibriumResult.status`, the first failing one taken for a result over chunks
STOPS = ("converged", "not finite", "max_iterations", "max_evaluations", "no descent", "tolerance")


def _first_stop(stops: Sequence[str]) -> str:
    """The stop of a result over chunks: the first of `STOPS` (after "converged") among the failing ones."""
    failing = [s for s in stops if s != "converged"]
    return min(failing, key=STOPS.index) if failing else "tolerance"


@lru_cache(maxsize=1)
def _blas_controller():  # type: ignore[no-untyped-def]
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def reference_torque(system: RodSystem, forces: FloatArray) -> FloatArray:
    """(F,) torque scale T_ref = max(C_max / L, L * W) per fiber, N m.

    W = sum_m min(|F_m|, LOAD_CAP * median of the fiber's non-zero |F_m|): no node counts
    for more than `LOAD_CAP` typical nodes, so one singular pair (two tracers 1e-12 m
    apart with bare 1/r) or an absurd barrier cannot swamp the reference and make every
    residual look small (issue 23). Non-finite forces give an infinite T_ref, whose
    residual `fiber_residual` reports as infinite (never converged).
    """
    lengths = system.lengths
    norms = np.linalg.norm(forces, axis=1)
    load = np.zeros(system.n_fibers)
    for f, (a, b) in enumerate(zip(system.node_offsets[:-1], system.node_offsets[1:], strict=True)):
        load[f] = robust_load(norms[a:b])
    return np.maximum(system.stiffness.max(axis=1) / lengths, lengths * load)


#: a node's load counts at most this many times its fiber's median nodal load (`reference_torque`)
LOAD_CAP = 10.0


@numba.njit(cache=True)
def robust_load(norms: FloatArray) -> float:
    """sum_m min(|F_m|, LOAD_CAP * median of the non-zero |F_m|) of one fiber's node loads (n,), N."""
    total = 0.0
    nz = norms[norms > 0.0]
    if nz.shape[0] == 0:
        return 0.0
    if not np.isfinite(nz).all():
        return np.inf
    cap = LOAD_CAP * np.median(nz)
    for v in nz:
        total += min(v, cap)
    return total


def fiber_residual(system: RodSystem, grad: FloatArray, t_ref: FloatArray) -> FloatArray:
    """(F,) largest |dU/dtheta| over each fiber's joints, divided by T_ref; inf where either is not finite."""
    gmax = np.abs(grad).max(axis=1)
    out = np.zeros(system.n_fibers)
    with np.errstate(invalid="ignore", over="ignore"):
        np.maximum.at(out, system.joint_fiber, gmax)
        res = out / t_ref
    return np.where(np.isfinite(res) & np.isfinite(t_ref), res, np.inf)  # nan, inf/inf or g/inf: not converged


def solve_equilibrium(
    system: RodSystem,
    *,
    external_forces: FloatArray | None = None,
    theta0: FloatArray | None = None,
    tolerance: float = 1e-7,
    max_iterations: int = 2000,
    chunk: int | None = DEFAULT_CHUNK,
    progress: Callable[[int, int], None] | None = None,
    potentials: Sequence[NodePotential] = (),
    method: str = "auto",
    workers: int | None = None,
) -> EquilibriumResult:
    """Minimise the rod energy under gravity and dead external point loads.

    Parameters
    ----------
    system : RodSystem
    external_forces : (N, 3) float64, optional
        Dead loads at the nodes in the global frame, N (gravity is added here).
    theta0 : (J, 3) float64, optional
        Initial joint rotations; default the rest shape.
    tolerance : float
        Relative torque residual at convergence (> 0).
    max_iterations : int
        Iteration limit per chunk.
    chunk : int or None
        Fibers per independent minimisation (they do not interact here); None = all at once.
    progress : callable, optional
        Called as ``progress(fibers_done, fibers_total)``.
    potentials : sequence of NodePotential
        Extra conservative loads (energy of the node positions). Their forces
        -dE/dx enter the gradient through the same torque sums as dead loads. A
        non-separable one (e.g. Coulomb) makes the whole set one problem.
    method : {"auto", "fibers", "chunks"}
        ``"chunks"``: scipy's L-BFGS-B on `chunk` fibers at a time, one shared memory of
        20 pairs. ``"fibers"``: every fiber its own compiled L-BFGS (own memory and line
        search, stops when that fiber meets the tolerance), fibers spread over the cores;
        needs separable loads that compile: dead loads and at most one `HeadBarrier`
        (`HeadBarrier.grid_kernel`). Under contact a shared memory has to model thousands
        of unrelated contacts at once: on the half scalp a fiber alone converges in about
        30 iterations, a chunk of 2,048 in 500. ``"auto"``: ``"fibers"`` when the
        potentials are one such barrier, else ``"chunks"``; ``history`` stays empty then.
    workers : int, optional
        Threads of the ``"fibers"`` solver (default: numba's thread count, the cores);
        the result is the same for any number.

    Returns
    -------
    EquilibriumResult
        ``success`` is False (and a ConvergenceWarning issued) when any fiber misses
        the tolerance.
    """
    if not (tolerance > 0 and np.isfinite(tolerance)):
        raise ValueError(f"tolerance = {tolerance!r}: must be a finite number > 0")
    if max_iterations < 1:
        raise ValueError(f"max_iterations = {max_iterations!r}: must be >= 1")
    nn = system.n_nodes
    if external_forces is not None:
        external_forces = np.asarray(external_forces, dtype=np.float64)
        if external_forces.shape != (nn, 3):
            raise ValueError(f"external_forces has shape {external_forces.shape}; expected ({nn}, 3)")
        if not np.all(np.isfinite(external_forces)):
            raise ValueError("external_forces contains NaN or inf")
    if theta0 is not None:
        theta0 = np.asarray(theta0, dtype=np.float64)
        if theta0.shape != (system.n_joints, 3):
            raise ValueError(f"theta0 has shape {theta0.shape}; expected ({system.n_joints}, 3)")
    if workers is not None and not (isinstance(workers, int | np.integer) and workers >= 1):
        raise ValueError(f"workers = {workers!r}: must be an integer >= 1 (or None: the cores)")
    if method not in ("auto", "fibers", "chunks"):
        raise ValueError(f"method = {method!r}: must be 'auto', 'fibers' or 'chunks'")
    t_start = time.perf_counter()
    nf = system.n_fibers
    potentials = [as_load(p) for p in potentials]  # the protocol from here on (`hairfield.loads.protocol`)
    coupled = any(not p.separable for p in potentials)
    if coupled:
        chunk = None  # coupled fibers: one problem
    step = nf if chunk is None else max(1, int(chunk))
    grids = [p.grid_kernel() for p in potentials]
    compiles = not coupled and len(potentials) <= 1 and all(g is not None for g in grids)
    if method == "fibers" and not compiles:
        raise ValueError("method = 'fibers' needs separable loads: dead loads and at most one HeadBarrier "
                         "with a scalar stiffness on a tricubic distance field")
    if method == "fibers" or (method == "auto" and compiles and len(potentials) == 1):
        return _equilibrium_per_fiber(system, external_forces, theta0, tolerance, max_iterations,
                                      grids[0] if grids else None, potentials, workers, progress, t_start)
    theta = np.empty((system.n_joints, 3))
    nodes = np.empty((nn, 3))
    frames = np.empty((system.n_joints, 3, 3))
    fres = np.empty(nf)
    energy = 0.0
    nit = nfev = 0
    messages = []
    stops: list[str] = []
    history: list[float] = []
    for f0 in range(0, nf, step):
        f1 = min(nf, f0 + step)
        js: slice | NDArray[np.int64]
        ns: slice | NDArray[np.int64]
        if (f0, f1) == (0, nf):
            js, ns = slice(None), slice(None)
            r = minimise(system, external_forces, theta0, tolerance, max_iterations, list(potentials))
        else:
            part = system.subset(slice(f0, f1))
            js, ns = part.joints, part.nodes
            r = solve_subset(part, theta0=None if theta0 is None else theta0[js],
                             external_forces=None if external_forces is None else external_forces[ns],
                             potentials=potentials, tolerance=tolerance, max_iterations=max_iterations)
        theta[js], nodes[ns], frames[js], fres[f0:f1] = r.theta, r.nodes, r.frames, r.fiber_residual
        energy += r.energy
        if (f0, f1) == (0, nf):
            history = r.history
        nit = max(nit, r.nit)
        nfev += r.nfev
        if not r.success:
            messages.append(f"fibers {f0}-{f1 - 1}: {r.message}")
            stops.append(r.status)
        if progress is not None:
            progress(f1, nf)
    # Retry the fibers that missed the tolerance on their own: in a chunk of thousands, the
    # summed energy can no longer resolve their last gains in float64 (L-BFGS stops on the
    # relative reduction of F), while alone they converge in a few dozen iterations
    # (measured on the half scalp: 29 of 2,048 fibers, 31 iterations, 1.6 s).
    failed = np.flatnonzero(fres > tolerance)
    if step < nf and 0 < failed.size < nf:
        r = _retry_alone(system, failed, theta, nodes, frames, fres, external_forces, potentials, tolerance,
                         max_iterations)
        nfev += r.nfev
        log.info("retried %d fibers alone: %s", failed.size, r.message)
        stops = [r.status]
        if r.success:
            messages = []
    residual = float(fres.max()) if nf else 0.0
    return _finish(residual, tolerance, messages, nit, nfev, energy, theta, nodes, frames, fres, t_start, history, 3,
                   stops=stops)


def _retry_alone(system: RodSystem, failed: NDArray[np.int64], theta: FloatArray, nodes: FloatArray,
                 frames: FloatArray, fres: FloatArray, external_forces: FloatArray | None,
                 potentials: Sequence[NodePotential], tolerance: float, max_iterations: int) -> EquilibriumResult:
    """Solve the fibers `failed` again on their own (scipy's L-BFGS-B) and write them back into the work arrays."""
    part = system.subset(failed)
    r = solve_subset(part, theta0=theta[part.joints],
                     external_forces=None if external_forces is None else external_forces[part.nodes],
                     potentials=potentials, tolerance=tolerance, max_iterations=max_iterations)
    theta[part.joints], nodes[part.nodes], frames[part.joints] = r.theta, r.nodes, r.frames
    fres[failed] = r.fiber_residual
    return r


def _equilibrium_per_fiber(
    system: RodSystem,
    external_forces: FloatArray | None,
    theta0: FloatArray | None,
    tolerance: float,
    max_iterations: int,
    barrier: BarrierGrid | None,
    potentials: Sequence[NodePotential],
    workers: int | None,
    progress: Callable[[int, int], None] | None,
    t_start: float,
) -> EquilibriumResult:
    """`solve_equilibrium` with ``method="fibers"`` (arguments validated there)."""
    nf = system.n_fibers
    pf = _solve_per_fiber(system, external_forces, theta0, tolerance, max_iterations, barrier, progress, workers)
    theta, nodes, frames, energies, fres = pf.theta, pf.nodes, pf.frames, pf.energy, pf.fiber_residual
    nits, nfevs, status = pf.nit, pf.nfev, pf.status
    nfev = int(nfevs.sum())
    failed = np.flatnonzero((fres > tolerance) | (status != _CONVERGED))
    log.info("per-fiber L-BFGS: %d fibers, iterations mean %.1f, max %d; %d missed the tolerance",
             nf, float(nits.mean()) if nf else 0.0, int(nits.max()) if nf else 0, failed.size)
    messages = []
    stops: list[str] = []
    if failed.size:
        why = ", ".join(f"{_STATUS_TEXT.get(int(c), 'residual above tolerance')} {int(n)}"
                        for c, n in zip(*np.unique(status[failed], return_counts=True), strict=True))
        messages.append(f"{failed.size} of {nf} fibers missed the tolerance ({why})")
        stops = [_STATUS_STOP.get(int(c), "tolerance") for c in np.unique(status[failed])]
        # a second chance with scipy's L-BFGS-B on those fibers alone
        r = _retry_alone(system, failed, theta, nodes, frames, fres, external_forces, potentials, tolerance,
                         max_iterations)
        nfev += r.nfev
        log.info("retried %d fibers with L-BFGS-B: %s", failed.size, r.message)
        stops = [r.status]
        kept = np.ones(nf, dtype=bool)
        kept[failed] = False
        energy = float(energies[kept].sum()) + r.energy
        if r.success:
            messages = []
    else:
        energy = float(energies.sum())
    residual = float(fres.max()) if nf else 0.0
    nit = int(nits.max()) if nf else 0
    return _finish(residual, tolerance, messages, nit, nfev, energy, theta, nodes, frames, fres, t_start, [], 4,
                   stops=stops, method="fibers", fiber_iterations=nits)


def _finish(residual: float, tolerance: float, messages: list[str], nit: int, nfev: int, energy: float,
            theta: FloatArray, nodes: FloatArray, frames: FloatArray, fres: FloatArray, t_start: float,
            history: list[float], stacklevel: int, *, stops: Sequence[str] = (), method: str = "chunks",
            fiber_iterations: NDArray[np.int64] | None = None) -> EquilibriumResult:
    """The result object; a ConvergenceWarning (at the caller of `solve_equilibrium`) when the tolerance was missed.

    Its status is "converged", or the first failing one of `stops` (`STOPS`).
    """
    if not (np.isfinite(energy) and np.isfinite(residual)):  # overflowed: never converged (issue 23)
        messages = [*messages, f"non-finite energy {energy:g} J or residual {residual:g}"]
    success = residual <= tolerance and not messages
    if success:
        message = f"converged: torque residual {residual:.2e} <= tolerance {tolerance:.1e}"
    else:
        message = "not converged: " + ("; ".join(messages) or f"torque residual {residual:.2e} > {tolerance:.1e}")
        warnings.warn(message, ConvergenceWarning, stacklevel=stacklevel)
    log.info("rod equilibrium: %s (%d iterations, %d evaluations)", message, nit, nfev)
    return EquilibriumResult(
        success=success, message=message, nit=nit, nfev=nfev, residual=residual, energy=energy,
        theta=theta, nodes=nodes, frames=frames, fiber_residual=fres, seconds=time.perf_counter() - t_start,
        history=history, method=method,
        fiber_iterations=np.zeros(0, dtype=np.int64) if fiber_iterations is None else fiber_iterations,
        status="converged" if success else _first_stop(stops),
    )


def solve_subset(
    part: RodSubset,
    *,
    theta0: FloatArray | None,
    external_forces: FloatArray | None = None,
    potentials: Sequence[NodePotential] = (),
    own_potentials: Sequence[NodePotential] = (),
    tolerance: float,
    max_iterations: int,
    solver: str = "lbfgsb",
    t_ref: FloatArray | None = None,
) -> EquilibriumResult:
    """Solve some fibers with the rest of the system held: the one place every caller does this.

    Parameters
    ----------
    part : RodSubset
        The fibers (`RodSystem.subset`).
    theta0 : (J_sub,) x 3 float64 or None
        Their starting joint rotations (None: the rest state).
    external_forces : (N_sub, 3) float64, optional
        Dead loads on their nodes, N (the held fibers' fields frozen into them).
    potentials : sequence of NodePotential
        Loads of the whole system, restricted here to the subset's nodes (separable ones).
    own_potentials : sequence of NodePotential
        Loads built for the subset itself (its own Coulomb or close pairs); they come first.
    tolerance, max_iterations
        As for `solve_equilibrium`.
    solver : {"lbfgsb", "equilibrium"}
        ``"lbfgsb"``: scipy's L-BFGS-B on all of them as one problem (`minimise`);
        ``"equilibrium"``: `solve_equilibrium` with its method choice, unchunked.
    t_ref : (K,) float64, optional
        Torque references of the residual (``"lbfgsb"`` only).

    Returns
    -------
    EquilibriumResult
        Of the subset alone; the caller writes it back with ``part.joints`` / ``part.nodes``.
    """
    pots = [*own_potentials, *(as_load(p).restrict(part.nodes) for p in potentials)]
    if solver == "lbfgsb":
        return minimise(part.system, external_forces, theta0, tolerance, max_iterations, pots, t_ref=t_ref)
    if solver == "equilibrium":
        return solve_equilibrium(part.system, external_forces=external_forces, theta0=theta0, tolerance=tolerance,
                                 max_iterations=max_iterations, potentials=pots, chunk=None)
    raise ValueError(f"solver = {solver!r}: expected 'lbfgsb' or 'equilibrium'")


def _potential_terms(potentials: Sequence[NodePotential], nodes: FloatArray,
                     x_root: FloatArray) -> tuple[float, FloatArray]:
    """Energy correction and gradient (N, 3) of the potentials at nodes (N, 3).

    The rod energy counts -sum F . (x - x_root) for the total node forces F = dead - gp;
    the correction E_pot + sum gp . (x - x_root) turns that into E_pot.
    """
    ep = 0.0
    gp = np.zeros_like(nodes)
    for pot in potentials:
        e_i, g_i = pot(nodes)
        ep += float(e_i)
        gp += g_i
    return ep - float(np.sum(gp * (nodes - x_root))), gp


def total_energy(
    system: RodSystem,
    theta: FloatArray,
    *,
    external_forces: FloatArray | None = None,
    potentials: Sequence[NodePotential] = (),
) -> float:
    """The energy `solve_equilibrium` minimises, at joint rotations theta (J, 3), J.

    Elastic energy, minus the work of gravity and of the dead loads external_forces
    (N, 3), plus the potentials (Coulomb, scalp), relative to the straight rest chain.
    For comparing states (two equilibria, a path between them).
    """
    forces = system.gravity_forces()
    if external_forces is not None:
        forces = forces + external_forces
    nodes, frames = system.positions(theta)
    corr, gp = _potential_terms(potentials, nodes, system.root_position[system.node_fiber])
    e, _ = system.energy_gradient_at(theta, nodes, frames, forces - gp)
    return float(e.sum()) + corr


def minimise(  # noqa: C901 - one closure-based objective
    system: RodSystem,
    ext: FloatArray | None,
    theta0: FloatArray | None,
    tolerance: float,
    max_iterations: int,
    potentials: Sequence[NodePotential] = (),
    t_ref: FloatArray | None = None,
) -> EquilibriumResult:
    """Minimise with scipy's L-BFGS-B, all fibers of `system` as one problem.

    t_ref (F,): torque references of the residual (default: from the loads at the start).
    """
    forces = system.gravity_forces()
    if ext is not None:
        forces = forces + ext
    k_over_l = system.stiffness_over_length
    u_ref = float(np.mean(system.stiffness.max(axis=1) / system.lengths))
    scale = np.sqrt(k_over_l / u_ref)  # (J, 3)
    rest = system.rest_theta
    x_root = system.root_position[system.node_fiber]
    state: dict[str, object] = {"nfev": 0}

    def total_forces(th: FloatArray) -> tuple[FloatArray, float, FloatArray]:
        """Dead loads plus -grad of the potentials at th; energy correction terms."""
        if not potentials:
            return forces, 0.0, np.zeros(0)
        nodes, frames = system.positions(th)
        state["chain"] = (th, nodes, frames)
        corr, gp = _potential_terms(potentials, nodes, x_root)
        return forces - gp, corr, gp

    if t_ref is None:
        t_ref = reference_torque(system, total_forces(rest if theta0 is None else theta0)[0])

    def fun(z: FloatArray) -> tuple[float, FloatArray]:
        th = rest + z.reshape(-1, 3) / scale
        ftot, corr, _ = total_forces(th)
        nodes: FloatArray
        frames: FloatArray
        if potentials:
            _, nodes, frames = state["chain"]  # type: ignore[misc]
            e, g = system.energy_gradient_at(th, nodes, frames, ftot, stiff_over_l=k_over_l)
        else:
            e, g, nodes, frames = system.energy_gradient(th, ftot, stiff_over_l=k_over_l)
        state["nfev"] = int(state["nfev"]) + 1  # type: ignore[call-overload]
        etot = float(e.sum()) + corr
        state["last"] = (z.copy(), g, e, nodes, frames, etot)
        return etot / u_ref, (g / (scale * u_ref)).ravel()

    def converged_at(z: FloatArray) -> bool:
        last = state.get("last")
        if last is None or not np.array_equal(last[0], z):  # type: ignore[index]
            fun(z)
        g = state["last"][1]  # type: ignore[index]
        return bool(fiber_residual(system, g, t_ref).max() <= tolerance)

    history: list[float] = []

    def callback(intermediate_result: object) -> None:
        history.append(float(intermediate_result.fun) * u_ref)  # type: ignore[attr-defined]
        if converged_at(intermediate_result.x):  # type: ignore[attr-defined]
            raise StopIteration

    z0 = np.zeros(rest.size) if theta0 is None else ((theta0 - rest) * scale).ravel()
    # L-BFGS-B's BLAS calls are level-1 on one vector: threads only add hand-off cost,
    # which on a loaded 2-core machine was measured at 150 ms per solve (against 1.6 ms).
    with _blas_controller().limit(limits=1, user_api="blas"):
        res: EquilibriumResult = _run_lbfgs(  # type: ignore[no-untyped-call]
            fun, converged_at, callback, z0, rest, scale, system, t_ref, state, max_iterations, tolerance)
    return dataclasses.replace(res, history=history)


def _run_lbfgs(fun, converged_at, callback, z0, rest, scale, system, t_ref, state, max_iterations, tolerance):  # type: ignore[no-untyped-def]
    from scipy.optimize import minimize

    status = 0
    nit = 0
    res_x, msg = z0, "initial guess is an equilibrium" if converged_at(z0) else "no iterations allowed"
    for restart in range(LBFGS_RESTARTS + 1):
        if converged_at(res_x) or nit >= max_iterations:
            break
        if restart:
            log.debug("L-BFGS-B stopped (%s) at residual %.2e: restart %d with fresh memory", msg,
                      float(fiber_residual(system, state["last"][1], t_ref).max()), restart)
        g_before = np.asarray(state["last"][1])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = minimize(
                fun, res_x, jac=True, method="L-BFGS-B", callback=callback,
                options={"maxiter": max_iterations - nit, "maxfun": 4 * (max_iterations - nit) + 20,
                         "maxcor": LBFGS_MEMORY, "ftol": 0.0, "gtol": 0.0},
            )
        res_x, msg, status = np.asarray(res.x), str(res.message), int(res.status)
        nit += int(res.nit)
        converged_at(res_x)
        if status == 1 or not np.isfinite(res.fun) or res.nit == 0:
            break  # a limit, or no step at all: a restart would not help
        if np.abs(state["last"][1]).max() >= np.abs(g_before).max():
            break
    z = np.asarray(res_x)
    converged_at(z)
    _, g, e, nodes, frames, etot = state["last"]
    fres = fiber_residual(system, g, t_ref)
    ok = bool(fres.max() <= tolerance) if fres.size else True
    # scipy's status 1: a limit (iterations or evaluations); else (2 = abnormal line search,
    # or 0 = "relative reduction of F" with ftol = 0) no step lowered the energy
    if ok:
        stop = "converged"
    elif not np.isfinite(fres).all():  # first, as in `STOPS`: whatever else stopped it
        stop = "not finite"
    elif nit >= max_iterations:
        stop = "max_iterations"
    elif status == 1:
        stop = "max_evaluations"
    else:
        stop = "no descent"
    return EquilibriumResult(
        success=ok, message="converged" if ok else f"stopped after {nit} iterations ({msg})",
        nit=nit, nfev=int(state["nfev"]), residual=float(fres.max()) if fres.size else 0.0,
        energy=float(etot), theta=rest + z.reshape(-1, 3) / scale, nodes=nodes, frames=frames, fiber_residual=fres,
        status=stop,
    )


#: scipy's L-BFGS-B is restarted with fresh memory at most this many times when it stops
#: short of the tolerance without hitting a limit, while the gradient falls. Why: with
#: ftol = 0 the C version (scipy >= 1.15) stops at the first iteration that does not
#: lower the energy (scipy issue #23161); with scipy 1.18.1 the staggered coupling of
#: test_charged's small tress stopped at a residual of 1.05e-8 against its tolerance
#: of 1e-8, and converges with the restarts (measured; docs/notes/environment.md)
LBFGS_RESTARTS = 3
#: scipy L-BFGS-B's memory (maxcor). The default tress (2026-12-24, `hairfield.run` without
#: FEM, twice each, noisy machine): 20: equilibrium 7.6-9.2 s in 7 outer iterations; 10:
#: 7.6-9.1 s, 7; 5: 6.5-7.0 s in 6 (mean |E| 1.7e-4 lower); 40: 9.3 s, 7. Not changed on
#: one scene's luck (5 needed one outer iteration fewer, not fewer iterations per solve)
LBFGS_MEMORY = 20


# ----------------------------------------------------------------------------- per-fiber L-BFGS
#: L-BFGS memory (pairs), as scipy's maxcor above
_MEMORY = 20
#: sufficient decrease and curvature constants of the weak Wolfe line search
_C1, _C2 = 1e-4, 0.9
#: energy rounding allowance of the approximate Wolfe test (Hager & Zhang 2005), relative
_EPS_ENERGY = 1e-12
#: trial steps per line search
_MAX_TRIALS = 40
#: fibers per work packet of the per-fiber solver's threads
PACKET = 64
#: per-fiber status codes
_CONVERGED, _MAX_ITER, _LINE_SEARCH, _NOT_FINITE = 0, 1, 2, 3
_STATUS_STOP = {_MAX_ITER: "max_iterations", _LINE_SEARCH: "no descent", _NOT_FINITE: "not finite"}
_STATUS_TEXT = {_MAX_ITER: "iteration limit", _LINE_SEARCH: "line search found no decrease",
                _NOT_FINITE: "non-finite energy"}


@numba.njit(cache=True)
def _fiber_eval(x, f, n0, rest, scale, stiff_over_l, u, h, root_pos, root_frame, loads, bar, near, th, nd, fr, forces,  # type: ignore[no-untyped-def]
                grad, g, work, tp):
    """Scaled energy U / u and gradient g = dU/dz / u of one fiber at z = x; returns (U / u, max |dU/dtheta|).

    loads = (node_mass, gravity, ext, has_ext, spring, anchor), bar (`BarrierGrid.args`) and
    near (`near_pairs_fiber`) as passed to `lbfgs_fibers`; f is the fiber, n0 its first node.
    Writes the fiber's theta, nodes and frames (th, nd, fr: views into the outputs), its
    tracer positions into tp (with near pairs) and its total dead loads plus barrier and
    near-pair forces into forces (n + 1, 3).
    """
    node_mass, gravity, ext, has_ext, spring, anchor = loads
    e33, loc, g3 = work
    nj = th.shape[0]
    for k in range(nj):
        for i in range(3):
            th[k, i] = rest[k, i] + x[3 * k + i] / scale[k, i]
    chain_fiber(th, h, root_pos, root_frame, nd, fr, e33)
    for m in range(nj + 1):
        for i in range(3):
            forces[m, i] = node_mass[n0 + m] * gravity[i] + (ext[n0 + m, i] if has_ext else 0.0)
    e_bar = 0.0
    w_bar = 0.0
    if bar[0] > 0.0:
        e_bar, w_bar = barrier_fiber(nd, forces, bar)
    if near[0]:
        e_near, w_near = near_pairs_fiber(f, n0, nd, forces, near, tp)
        e_bar += e_near
        w_bar += w_near
    if spring.shape[0] > 0:
        # proximal springs 1/2 k_m |x_m - a_m|^2 (the split coupling's damping, `hairfield.charged`)
        for m in range(nj + 1):
            km = spring[n0 + m]
            if km != 0.0:
                for i in range(3):
                    d = nd[m, i] - anchor[n0 + m, i]
                    e_bar += 0.5 * km * d * d
                    forces[m, i] -= km * d
                    w_bar += km * d * (nd[m, i] - nd[0, i])
    # grad_fiber counts -sum F.(x - x0) with F = dead - dU_pot/dx: undo the potentials' part, add U_pot
    e = grad_fiber(th, rest, stiff_over_l, forces, nd, fr, grad, loc, g3) - w_bar + e_bar
    gmax = 0.0
    for k in range(nj):
        for i in range(3):
            g[3 * k + i] = grad[k, i] / (scale[k, i] * u)
            gmax = max(gmax, abs(grad[k, i]))
    return e / u, gmax


@numba.njit(cache=True)
def _dot(a, b):  # type: ignore[no-untyped-def]
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


# numba's on-disk cache of the kernels below is keyed on this file only: after editing the
# compiled helpers they inline from other modules (rod.chain_fiber, rod.grad_fiber,
# loads.barrier.barrier_fiber, head.model.tricubic_at / ellipsoid_point, head.band.band_distance,
# closepairs.near_pairs_fiber), clear hairfield/rod/__pycache__/statics.*.nbi/nbc.
@numba.njit(cache=True, nogil=True)
def lbfgs_fibers(fibers, joint_off, h, root_pos, root_frame, stiffness, rest_theta, loads, bar, near, t_ref_in, tol,  # type: ignore[no-untyped-def]
                  max_iter, theta, nodes, frames, energy, fres, nit, nfev, status):
    """Minimise every fiber in `fibers` on its own: L-BFGS with its own memory and line search.

    loads = (node_mass (N,), gravity (3,), ext (N, 3) dead loads or a dummy, has_ext,
    spring (N,) or empty, anchor (N, 3) or empty): with a spring, node m also feels
    1/2 spring_m |x_m - anchor_m|^2;
    bar = `BarrierGrid.args()` of the head barrier (k = bar[0] = 0: none);
    near = the close tracer pairs of `near_pairs_fiber` (near[0] False: none); t_ref_in
    (F,) torque references to use instead of the start's (empty: the start's). With near
    pairs, the accepted tracer positions of every fiber are written into near's pos.

    theta holds the initial joint rotations on entry and the solution on return; nodes
    and frames the matching chain. Per fiber: energy (J), relative torque residual
    (max |dU/dtheta| / T_ref with T_ref from the loads at the start, as
    `reference_torque`), iterations, evaluations and status (_CONVERGED, ...). Compiled
    without the GIL: threads may run it on disjoint sets of fibers at once.
    """
    mh = _MEMORY
    for i in range(fibers.shape[0]):
        f = fibers[i]
        j0 = joint_off[f]
        j1 = joint_off[f + 1]
        nj = j1 - j0
        n0 = j0 + f
        n = 3 * nj
        th = theta[j0:j1]
        nd = nodes[n0 : j1 + f + 1]
        fr = frames[j0:j1]
        rest = rest_theta[j0:j1]
        # z = sqrt(C / (l_k u)) (theta - rest_theta): the elastic Hessian is the identity
        length = h[f] * nj
        u = max(stiffness[f, 0], max(stiffness[f, 1], stiffness[f, 2])) / length
        sol = np.empty((nj, 3))
        scale = np.empty((nj, 3))
        for k in range(nj):
            lk = 0.5 * h[f] if k == 0 else h[f]
            for ax in range(3):
                sol[k, ax] = stiffness[f, ax] / lk
                scale[k, ax] = np.sqrt(sol[k, ax] / u)
        x = np.empty(n)
        for k in range(nj):
            for ax in range(3):
                x[3 * k + ax] = (th[k, ax] - rest[k, ax]) * scale[k, ax]
        xt = np.empty(n)
        g = np.empty(n)
        gt = np.empty(n)
        d = np.empty(n)
        s_hist = np.empty((mh, n))
        y_hist = np.empty((mh, n))
        rho = np.empty(mh)
        alpha = np.empty(mh)
        forces = np.empty((nj + 1, 3))
        grad = np.empty((nj, 3))
        work = (np.empty((3, 3)), np.empty(3), np.empty(3))
        tp = np.empty((near[1][f + 1] - near[1][f] if near[0] else 0, 6))
        phi, gmax = _fiber_eval(x, f, n0, rest, scale, sol, u, h[f], root_pos[f], root_frame[f], loads, bar,
                                near, th, nd, fr, forces, grad, g, work, tp)
        evals = 1
        norms = np.empty(nj + 1)
        for m in range(nj + 1):
            norms[m] = np.sqrt(forces[m, 0] ** 2 + forces[m, 1] ** 2 + forces[m, 2] ** 2)
        t_ref = max(u, length * robust_load(norms)) if t_ref_in.shape[0] == 0 else t_ref_in[f]
        it = 0
        st = _MAX_ITER
        n_hist = 0
        newest = -1
        gamma = 1.0
        while True:
            if not (np.isfinite(phi) and np.isfinite(gmax) and np.isfinite(t_ref)):
                st = _NOT_FINITE
                break
            if gmax <= tol * t_ref:
                st = _CONVERGED
                break
            if it >= max_iter:
                break
            # search direction: the two-loop recursion over this fiber's pairs
            for j in range(n):
                d[j] = g[j]
            for q in range(n_hist):
                c = (newest - q) % mh
                alpha[c] = rho[c] * _dot(s_hist[c], d)
                for j in range(n):
                    d[j] -= alpha[c] * y_hist[c, j]
            for j in range(n):
                d[j] *= -gamma
            for q in range(n_hist - 1, -1, -1):
                c = (newest - q) % mh
                b = rho[c] * _dot(y_hist[c], d)
                for j in range(n):
                    d[j] -= s_hist[c, j] * (alpha[c] + b)
            dg = _dot(d, g)
            if not dg < 0.0:
                if n_hist == 0:
                    st = _LINE_SEARCH
                    break
                n_hist = 0  # lost descent: restart from steepest descent
                gamma = 1.0
                continue
            a = 1.0 if n_hist > 0 else min(1.0, 1.0 / np.sqrt(_dot(g, g)))
            # weak Wolfe line search by bracketing (Lewis & Overton): [lo, hi] around a
            lo = 0.0
            hi = np.inf
            ok = False
            phit = phi
            gmaxt = gmax
            for _ in range(_MAX_TRIALS):
                for j in range(n):
                    xt[j] = x[j] + a * d[j]
                phit, gmaxt = _fiber_eval(xt, f, n0, rest, scale, sol, u, h[f], root_pos[f], root_frame[f], loads,
                                          bar, near, th, nd, fr, forces, grad, gt, work, tp)
                evals += 1
                dgt = _dot(gt, d)
                armijo = phit <= phi + _C1 * a * dg
                # near the minimum the energy change drowns in rounding: approximate Wolfe
                approx = phit <= phi + _EPS_ENERGY * abs(phi) and dgt <= -(1.0 - 2.0 * _C1) * dg
                if np.isfinite(phit) and (armijo or approx):
                    if dgt >= _C2 * dg:
                        ok = True
                        break
                    lo = a
                else:
                    if hi == np.inf and lo == 0.0 and np.isfinite(phit):
                        # first failure: minimum of the interpolating quadratic, safeguarded
                        den = 2.0 * (phit - phi - dg * a)
                        aq = -dg * a * a / den if den > 0.0 else 0.5 * a
                        hi = a
                        a = min(max(aq, 0.1 * a), 0.5 * a)
                        continue
                    hi = a
                a = 0.5 * (lo + hi) if hi < np.inf else 2.0 * a
            if not ok:
                if n_hist > 0:
                    n_hist = 0  # a poor quasi-Newton model: restart from steepest descent
                    gamma = 1.0
                    continue
                st = _LINE_SEARCH
                break
            # new pair s = xt - x, y = gt - g (weak Wolfe keeps s.y > 0)
            sy = 0.0
            yy = 0.0
            for j in range(n):
                yj = gt[j] - g[j]
                sy += (xt[j] - x[j]) * yj
                yy += yj * yj
            if sy > 1e-16 * yy and yy > 0.0:
                nxt = (newest + 1) % mh
                for j in range(n):
                    s_hist[nxt, j] = xt[j] - x[j]
                    y_hist[nxt, j] = gt[j] - g[j]
                rho[nxt] = 1.0 / sy
                gamma = sy / yy
                newest = nxt
                n_hist = min(n_hist + 1, mh)
            for j in range(n):
                x[j] = xt[j]
                g[j] = gt[j]
            phi = phit
            gmax = gmaxt
            it += 1
        # the outputs hold the last trial point: evaluate at the accepted one
        phi, gmax = _fiber_eval(x, f, n0, rest, scale, sol, u, h[f], root_pos[f], root_frame[f], loads, bar,
                                near, th, nd, fr, forces, grad, g, work, tp)
        evals += 1
        if near[0]:
            pos = near[8]
            t0 = near[1][f]
            for i in range(tp.shape[0]):
                for c in range(3):
                    pos[t0 + i, c] = tp[i, c]
        energy[f] = phi * u
        fres[f] = gmax / t_ref
        nit[f] = it
        nfev[f] = evals
        status[f] = st if (st != _CONVERGED or gmax <= tol * t_ref) else _MAX_ITER


def _solve_per_fiber(
    system: RodSystem,
    ext: FloatArray | None,
    theta0: FloatArray | None,
    tolerance: float,
    max_iterations: int,
    barrier: BarrierGrid | None,
    progress: Callable[[int, int], None] | None,
    workers: int | None = None,
) -> PerFiberSolution:
    """Every fiber minimised on its own by the compiled `lbfgs_fibers`, in `workers` threads.

    Packets of `PACKET` fibers go to the threads as they free up (fibers differ by 4x in
    cost, and the cores are shared), so the result does not depend on the number of
    threads. workers=None: numba's thread count (NUMBA_NUM_THREADS, default the cores).
    """
    nf = system.n_fibers
    theta = np.array(system.rest_theta if theta0 is None else theta0, dtype=np.float64, order="C")
    nodes = np.empty((system.n_nodes, 3))
    frames = np.empty((system.n_joints, 3, 3))
    energy = np.empty(nf)
    fres = np.empty(nf)
    nit = np.zeros(nf, dtype=np.int64)
    nfev = np.zeros(nf, dtype=np.int64)
    status = np.zeros(nf, dtype=np.int64)
    has_ext = ext is not None
    ext_ = np.ascontiguousarray(ext, dtype=np.float64) if ext is not None else np.zeros((1, 3))
    args = (system.joint_offsets, system.segment_length, system.root_position, system.root_frame, system.stiffness,
            system.rest_theta, (system.node_mass, system.gravity, ext_, has_ext, *NO_SPRINGS),
            barrier_args(barrier),
            no_near_pairs(), np.zeros(0),
            float(tolerance), int(max_iterations), theta, nodes, frames, energy, fres, nit, nfev, status)
    run_packets(lbfgs_fibers, np.arange(nf, dtype=np.int64), args, workers, progress)  # type: ignore[no-untyped-call]
    return PerFiberSolution(theta=theta, nodes=nodes, frames=frames, energy=energy, fiber_residual=fres, nit=nit,
                            nfev=nfev, status=status)


@dataclass(frozen=True)
class PerFiberSolution:
    """What the compiled per-fiber L-BFGS left in its output arrays (`_solve_per_fiber`).

    Attributes
    ----------
    theta : (J, 3) float64
    nodes : (N, 3) float64
    frames : (J, 3, 3) float64
    energy, fiber_residual : (F,) float64
        Per fiber.
    nit, nfev, status : (F,) int64
        Per fiber: iterations, energy evaluations, the kernel's status code.
    """

    theta: FloatArray
    nodes: FloatArray
    frames: FloatArray
    energy: FloatArray
    fiber_residual: FloatArray
    nit: NDArray[np.int64]
    nfev: NDArray[np.int64]
    status: NDArray[np.int64]


#: the (spring, anchor) entries of `lbfgs_fibers`'s loads for no proximal springs
NO_SPRINGS = (np.zeros(0), np.zeros((0, 3)))


def barrier_args(barrier: BarrierGrid | None) -> tuple:  # type: ignore[type-arg]
    """The `bar` argument of `lbfgs_fibers` for a compiled head barrier (None: none).

    A tuple, not a dataclass: it is an argument pack for a compiled (numba nopython) kernel.
    """
    if barrier is None:
        return NO_BARRIER.args()
    return barrier.args()


#: `barrier_args(None)`: zero stiffness, and the dummies of every array (the same compiled signature)
NO_BARRIER = BarrierGrid(0.0, 0.0, 0.0, empty_geometry(GRID))


def run_packets(kernel, fibers, args, workers=None, progress=None):  # type: ignore[no-untyped-def]
    """Run kernel(packet, *args) over `fibers` in packets of `PACKET`, in `workers` threads.

    Packets go to the threads as they free up (fibers differ by 4x in cost, and the
    cores are shared); the kernel writes only its own fibers' rows, so the result does
    not depend on the number of threads. workers=None: numba's thread count.
    progress(done, total) after every packet.
    """
    from concurrent.futures import ThreadPoolExecutor, as_completed

    nf = len(fibers)
    packets = [fibers[f0:f0 + PACKET] for f0 in range(0, nf, PACKET)]
    n_workers = max(1, min(len(packets), numba.get_num_threads() if workers is None else int(workers)))
    done = 0
    if n_workers == 1:
        for p in packets:
            kernel(p, *args)
            done += len(p)
            if progress is not None:
                progress(done, nf)
        return
    with ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="hairfield-fibers") as pool:
        futures = {pool.submit(kernel, p, *args): len(p) for p in packets}
        for fut in as_completed(futures):
            fut.result()
            done += futures[fut]
            if progress is not None:
                progress(done, nf)


# ----------------------------------------------------------------------------- follower loads
@dataclass
class FollowerResult:
    """Result of a follower-load continuation (one entry per load step).

    Attributes
    ----------
    success : bool
        Whether every load step converged.
    message : str
    loads : (S,) float64
        Load magnitudes of the steps, N.
    theta : list of (J, 3) float64
        Joint rotations per step.
    nodes : list of (N, 3) float64
        Node positions per step, m.
    nit : int
        Newton iterations in total.
    residual : float
        Largest relative residual at the end of any step.
    """

    success: bool
    message: str
    loads: FloatArray
    theta: list[FloatArray]
    nodes: list[FloatArray]
    nit: int
    residual: float


def solve_follower(
    system: RodSystem,
    tip_load_material: FloatArray,
    loads: FloatArray,
    *,
    tolerance: float = 1e-10,
    max_newton: int = 30,
) -> FollowerResult:
    """Equilibria of one fiber under a follower tip load, by Newton with load continuation.

    The tip load is fixed in the material frame of the last segment,
    ``F_tip = P R_{n-1} tip_load_material`` (paper Fig. 3 left: perpendicular to the
    centre line when ``tip_load_material = (1, 0, 0)``). Such a load has no potential,
    and beyond a moderate load the equilibria are saddles of the frozen dead-load
    energy, so we solve the residual r(theta) = dU/dtheta (with the load evaluated at
    the current configuration) = 0 by Newton's method, with a finite-difference
    Jacobian, starting each load step from the previous solution.

    Parameters
    ----------
    system : RodSystem
        One fiber (gravity is included if set).
    tip_load_material : (3,) float64
        Load direction in the tip's material frame (normalised here).
    loads : (S,) float64
        Increasing load magnitudes P, N.
    tolerance : float
        Relative residual max|r| / T_ref at which a step has converged.
    max_newton : int
        Newton iterations per step.
    """
    if system.n_fibers != 1:
        raise ValueError(f"solve_follower takes one fiber; got {system.n_fibers}")
    d = np.asarray(tip_load_material, dtype=np.float64)
    if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) == 0:
        raise ValueError(f"tip_load_material = {tip_load_material!r}: expected a non-zero 3-vector")
    d = d / np.linalg.norm(d)
    loads = np.asarray(loads, dtype=np.float64)
    nj = system.n_joints
    k_over_l = system.stiffness_over_length
    grav = system.gravity_forces()
    theta = system.rest_theta.copy()

    def residual(th: FloatArray, p: float) -> FloatArray:
        nodes, frames = system.positions(th)
        forces = grav.copy()
        forces[-1] += p * frames[-1] @ d
        _, g, _, _ = system.energy_gradient(th, forces, stiff_over_l=k_over_l)
        return g.ravel()

    out_theta, out_nodes = [], []
    total = 0
    worst = 0.0
    ok_all = True
    message = "converged"
    for p in loads:
        length = system.lengths[0]
        t_ref = float(max(system.stiffness.max() / length, length * (abs(p) + np.abs(grav).sum())))
        x = theta.ravel().copy()
        r = residual(x.reshape(nj, 3), p)
        ok = False
        for _ in range(max_newton):
            rel = float(np.abs(r).max()) / t_ref
            if rel <= tolerance:
                ok = True
                break
            jac = np.empty((x.size, x.size))
            eps = 1e-7 * max(1.0, float(np.abs(x).max()))
            for i in range(x.size):
                xp = x.copy()
                xp[i] += eps
                xm = x.copy()
                xm[i] -= eps
                jac[:, i] = (residual(xp.reshape(nj, 3), p) - residual(xm.reshape(nj, 3), p)) / (2 * eps)
            dx = np.linalg.solve(jac, -r)
            # damped step: halve until the residual decreases
            lam = 1.0
            for _ in range(20):
                xn = x + lam * dx
                rn = residual(xn.reshape(nj, 3), p)
                if np.abs(rn).max() < np.abs(r).max() or lam < 1e-3:
                    break
                lam *= 0.5
            x, r = xn, rn
            total += 1
        rel = float(np.abs(r).max()) / t_ref
        worst = max(worst, rel)
        if not ok and rel > tolerance:
            ok_all = False
            message = f"Newton did not converge at load {p:g} N (residual {rel:.2e})"
        theta = x.reshape(nj, 3)
        out_theta.append(theta.copy())
        out_nodes.append(system.positions(theta)[0])
    if not ok_all:
        warnings.warn(message, ConvergenceWarning, stacklevel=2)
    return FollowerResult(ok_all, message, loads, out_theta, out_nodes, total, worst)
