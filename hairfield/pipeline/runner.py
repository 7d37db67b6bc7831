"""The run of a scene: the plan (which stages, why, how big) and its execution.

A stage runs only when the scene needs it: no head, no distance field; no charge, no
Coulomb; no probes or field maps, no FEM. `plan` says which stages run and why, with
sizes and a rough cost, before any work (``hairfield check``); `run` executes them and
returns a `RunResult` with the same figures as ``summary.json``.
"""

from __future__ import annotations

import logging
import platform
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.errors import ConvergenceWarning, SceneError
from hairfield.pipeline.planning import Plan, plan
from hairfield.scene import scene_to_dict
from hairfield.version import __version__

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: version of the summary.json layout (docs/outputs.md); bumped when a key changes meaning or goes
SCHEMA_VERSION = 2
#: the units of summary.json's quantities (SI throughout), written into its ``units`` block
SUMMARY_UNITS = {
    "length": "m", "position": "m", "field": "V/m", "potential": "V", "charge": "C", "line_density": "C/m",
    "energy": "J", "time": "s", "modulus": "Pa", "density": "kg/m^3", "linear_mass": "kg/m",
    "stiffness": "N m^2", "humidity": "1 (fraction)", "temperature": "K", "gravity": "m/s^2",
}
#: the paper's mean |E| at the tracers for its tress (Sobottka & Weber 2006, Sec. 4), V/m
PAPER_MEAN_FIELD = 13e3
#: the patent's fieldmeter readings, 12 cm from combed tresses (cited by the paper), V/m
PATENT_FIELDMETER_RANGE = (20e3, 120e3)


@dataclass
class RunResult:
    """Result of `run`: the figures of ``summary.json`` plus the arrays.

    Attributes
    ----------
    converged : bool
        Whether every stage that iterates converged.
    status : str
        ``"converged"`` or ``"not converged"``.
    message : str
    summary : dict
        Exactly what ``summary.json`` holds.
    nodes : (F, n+1, 3) float64
        Node positions, m, node 0 at the root.
    out : Path or None
        Output folder, when files were written.
    timings : dict
        Seconds per stage.
    theta : (J, 3) float64 or None
        The equilibrium's joint rotation vectors (exponential map), the state a solver
        can restart from (``run(scene, theta0=result.theta)``, a polish with exact forces).
    rest_nodes : (F, n+1, 3) float64 or None
        The uncharged equilibrium a charged run started from (split/auto coupling), m.
    tracers : CoulombStage or None
        Tracer positions, charges, potential and field of a charged run
        (`hairfield.pipeline.coulomb_stage.CoulombStage`).
    probes : dict
        The probe entries of ``summary.json`` (Coulomb, FEM, their difference).
    fem : FemStageResult or None
        The FEM solve, when the scene has ``[fem]``.
    """

    converged: bool
    status: str
    message: str
    summary: dict[str, Any]
    nodes: FloatArray
    out: Path | None = None
    timings: dict[str, float] = field(default_factory=dict)
    theta: FloatArray | None = None
    rest_nodes: FloatArray | None = None
    tracers: Any = None
    probes: dict[str, Any] = field(default_factory=dict)
    fem: Any = None

    def __getitem__(self, key: str) -> Any:
        return self.summary[key]


def tip_statistics(nodes: FloatArray, direction: FloatArray) -> dict[str, Any]:
    """Tip positions summary and the tress spread about its mean tip.

    ``spread`` is the RMS distance of the tips from their mean in the two directions
    across `direction` (e1, e2 as in `hairfield.pipeline.layouts.orthonormal_basis`), m.
    """
    from hairfield.pipeline.layouts import orthonormal_basis

    last = np.array([f[np.isfinite(f).all(axis=1)][-1] for f in nodes])
    e1, e2, a = orthonormal_basis(np.asarray(direction, dtype=float))
    d = last - last.mean(axis=0)
    return {
        "mean": last.mean(axis=0).tolist(),
        "min": last.min(axis=0).tolist(),
        "max": last.max(axis=0).tolist(),
        "spread": [float(np.sqrt(np.mean((d @ e1) ** 2))), float(np.sqrt(np.mean((d @ e2) ** 2)))],
        "spread_axes": [e1.tolist(), e2.tolist()],
    }


def resolve_probes(probes: tuple[Any, ...], nodes: FloatArray) -> tuple[Any, ...]:
    """Place ``from_surface`` probes: `from_surface` beyond the settled fibers along `along`.

    The probe lies on the line through the centroid of the nodes (N, 3) along `along`,
    that far beyond the nodes' farthest extent in that direction: "12 cm from the tress
    surface along +y", as the fieldmeter of the patent measurement the paper cites.
    """
    import dataclasses

    from hairfield.pipeline.fem_stage import point_from_surface  # numpy only

    out = []
    for pr in probes:
        if pr.relative:
            pos = point_from_surface(nodes, np.asarray(pr.along), float(pr.from_surface))
            pr = dataclasses.replace(pr, position=tuple(float(v) for v in pos))
        out.append(pr)
    return tuple(out)


def run(
    scene: Any = None,
    out: str | Path | None = None,
    *,
    progress: Callable[[str, int, int], None] | None = None,
    theta0: FloatArray | None = None,
) -> RunResult:
    """Run a scene: every stage it needs, then (if `out` is given) its files.

    Parameters
    ----------
    scene : path, mapping, Scene or None
        None runs the built-in default (``tress_charged``: the paper's charged curly tress,
        300 fibers, 65 % RH, the fieldmeter probe and its FEM cross-check).
    out : path, optional
        Output folder; its files are docs/outputs.md (``summary.json``, ``fibers.npz``,
        ``fibers.vtp``, ``fibers.png``, tracers, field map, ``fem/``). Nothing is written
        when None. Files appear only once all are complete.
    progress : callable, optional
        ``progress(stage, done, total)`` as the run goes: ``"equilibrium"`` (fibers solved
        of all), ``"charging"`` (outer iterations of the charged solve, of at most
        ``max_outer`` per charging step; a step that converges sooner jumps to its end), and
        ``(0, 1)`` then ``(1, 1)`` around the steps without a count of their own:
        ``"rest state"`` (the uncharged start of a charged run), ``"coulomb"``, ``"fem"``,
        ``"write"``. Called from the run's thread; it must not raise.
    theta0 : (J, 3) float64, optional
        Warm start: the equilibrium solve begins at these joint rotations
        (`RunResult.theta` of a run of the same fibers, e.g. at a nearby charge).

    Returns
    -------
    RunResult
        ``converged`` is False when a stage did not converge (a ConvergenceWarning is
        also issued); invalid input raises SceneError before any work.
    """
    p = plan(scene)  # validates everything first
    sc = p.scene
    if out is not None:
        from hairfield.io.atomic import check_output_folder

        check_output_folder(out)  # an unusable output location is refused before any work
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    head_model, system, potentials = _fibers(p, timings)
    eqs = _equilibrium(sc, system, potentials, theta0, progress, timings)
    sc, coulomb_stage, fem_stage = _fields(p, sc, system, eqs, timings, progress)
    converged, message = eqs.success, eqs.message
    if fem_stage is not None and not fem_stage.summary["converged"]:
        converged = False
        message = f"{message}; FEM linear solve did not converge"
    status = "converged" if converged else "not converged"
    nodes = system.nodes_by_fiber(eqs.equilibrium.nodes)
    summary = _summary(p, sc, system, head_model, eqs, coulomb_stage, fem_stage, nodes, timings,
                       converged=converged, status=status, message=message)
    out_path: Path | None = None
    if out is not None:
        from hairfield.io.output import staged_directory, write_summary

        t = time.perf_counter()
        out_path = Path(out)
        with staged_directory(out_path) as tmp, _stage(progress, "write"):
            write_run_files(tmp, sc, system, nodes, eq=eqs.equilibrium, rest_nodes=eqs.rest_nodes,
                            coulomb=coulomb_stage, tracer_map=eqs.tracer_map if coulomb_stage is not None else None,
                            head=head_model, fem=fem_stage, summary=summary)
            timings["write"] = time.perf_counter() - t
            timings["total"] = time.perf_counter() - t0
            summary["files"] = sorted({*folder_listing(tmp), "summary.json"})
            write_summary(tmp / "summary.json", summary)
    else:
        timings["total"] = time.perf_counter() - t0
    if not converged:
        warnings.warn(f"equilibrium {status}: {message}", ConvergenceWarning, stacklevel=2)
    return RunResult(converged=converged, status=status, message=message, summary=summary, nodes=nodes, out=out_path,
                     timings=timings, theta=eqs.equilibrium.theta, rest_nodes=eqs.rest_nodes, tracers=coulomb_stage,
                     probes=summary.get("probes", {}), fem=fem_stage)


@dataclass(frozen=True)
class EquilibriumStage:
    """The equilibrium step of a run: the rod solve, the charged solve's verdict where there is one.

    Attributes
    ----------
    equilibrium : EquilibriumResult
        The last rod solve (nodes, theta, method, iterations).
    success, message, residual
        The verdict: the charged solve's (fresh Coulomb forces) when charged, else the rod solve's;
        never converged with non-finite nodes.
    charged : ChargedResult or None
    tracer_map : TracerMap or None
    fem_correction : dict or None
        ``[fem] correct_equilibrium``: the head's image-force rounds.
    rest_nodes : (F, n+1, 3) float64 or None
        The uncharged rest state the charged solve started from.
    """

    equilibrium: Any
    success: bool
    message: str
    residual: float
    charged: Any = None
    tracer_map: Any = None
    fem_correction: dict[str, Any] | None = None
    rest_nodes: FloatArray | None = None
    #: whether every node position is finite (the later stages need it)
    finite: bool = True


def _fibers(p: Plan, timings: dict[str, float]) -> tuple[Any, Any, list[Any]]:
    """Step 1: the head (when the scene has one), the fibers' rod system, the head's loads on them."""
    from hairfield.pipeline.layouts import system_for_scene

    sc = p.scene
    t0 = time.perf_counter()
    head_model = None
    if p.stage("head").runs:
        from hairfield.head.model import from_scene as _head_from_scene

        head_model = _head_from_scene(sc.head)
        timings["head"] = time.perf_counter() - t0
    t = time.perf_counter()
    _, system = system_for_scene(sc, p.material, head=head_model)
    timings["layout"] = time.perf_counter() - t
    if sc.hair.layout == "scalp":  # the plan checks the other layouts' rest state
        from hairfield.pipeline.planning import check_coincident_tracers

        check_coincident_tracers(sc, system)
    potentials: list[Any] = []
    if head_model is not None:
        from hairfield.pipeline.head_stage import head_potentials

        potentials = head_potentials(sc, system, head_model)
    return head_model, system, potentials


def _equilibrium(sc: Any, system: Any, potentials: list[Any], theta0: FloatArray | None,
                 progress: Callable[[str, int, int], None] | None, timings: dict[str, float]) -> EquilibriumStage:
    """Step 2: the equilibrium, charged (from the uncharged rest state) or not."""
    from hairfield.rod.statics import solve_equilibrium

    t = time.perf_counter()
    charged_result = None
    fem_correction: dict[str, Any] | None = None
    rest_nodes: FloatArray | None = None
    tmap = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        if sc.charged and theta0 is None and sc.solver.coupling in ("split", "auto"):
            with _stage(progress, "rest state"):
                theta0, rest_nodes = _uncharged_start(sc, system, potentials)
            timings["uncharged"] = time.perf_counter() - t
        if sc.charged:
            from hairfield.charged.equilibrium import solve_charged
            from hairfield.charged.tracers import tracer_map_for_system

            assert sc.charge is not None
            tmap = tracer_map_for_system(system, line_density=sc.charge.line_density,
                                         tracer_density=sc.charge.tracer_density)

            def _solve_charged(extra: list[Any]) -> Any:
                return solve_charged(
                    system, tmap, coupling=sc.solver.coupling, steps=sc.charge.steps, tolerance=sc.solver.tolerance,
                    max_iterations=sc.solver.max_iterations, max_outer=sc.solver.max_outer,
                    relaxation=sc.solver.relaxation, near_radius=sc.solver.near_radius, method=sc.coulomb.method,
                    coulomb_tolerance=sc.coulomb.tolerance, regularisation=sc.coulomb.regularisation,
                    potentials=[*potentials, *extra], theta0=theta0,
                    progress=(lambda d, n: progress("charging", d, n)) if progress else None,
                )

            if progress is not None:  # the charging bar from the start (solve_charged ticks after each outer iteration)
                per_step = 1 if sc.solver.coupling == "monolithic" else sc.solver.max_outer
                progress("charging", 0, sc.charge.steps * per_step)
            if sc.fem is not None and sc.fem.correct_equilibrium:
                from hairfield.pipeline.fem_stage import (
                    corrected_charged,  # [fem] correct_equilibrium: the head's image forces
                )

                charged_result, fem_correction = corrected_charged(sc, _solve_charged, tmap)
            else:
                charged_result = _solve_charged([])
            eq = charged_result.equilibrium
            # the charged solve judges the state (fresh Coulomb forces): its verdict, not the last rod solve's
            success, message, residual = charged_result.success, charged_result.message, charged_result.residual
        else:
            eq = solve_equilibrium(
                system,
                tolerance=sc.solver.tolerance,
                max_iterations=sc.solver.max_iterations,
                progress=(lambda d, n: progress("equilibrium", d, n)) if progress else None,
                potentials=potentials,
                theta0=theta0,
            )
            success, message, residual = eq.success, eq.message, eq.residual
    timings["equilibrium"] = time.perf_counter() - t
    finite = bool(np.all(np.isfinite(eq.nodes)))
    if not finite:
        success, message = False, "non-finite node positions"
    return EquilibriumStage(equilibrium=eq, success=success, message=message, residual=residual,
                            charged=charged_result, tracer_map=tmap, fem_correction=fem_correction,
                            rest_nodes=rest_nodes, finite=finite)


@contextmanager
def _stage(progress: Callable[[str, int, int], None] | None, name: str) -> Iterator[None]:
    """``progress(name, 0, 1)`` before a step without a count of its own and ``(name, 1, 1)`` after it."""
    if progress is not None:
        progress(name, 0, 1)
    yield
    if progress is not None:
        progress(name, 1, 1)


def _fields(p: Plan, sc: Any, system: Any, eqs: EquilibriumStage, timings: dict[str, float],
            progress: Callable[[str, int, int], None] | None = None) -> tuple[Any, Any, Any]:
    """Step 3: probes placed on the settled fibers, the Coulomb stage and the FEM stage (finite states only).

    Returns the scene with its probes resolved, the Coulomb stage and the FEM stage (None where they do not run).
    """
    nodes = eqs.equilibrium.nodes
    if any(pr.relative for pr in sc.probes) and eqs.finite:
        sc = sc.replace(probes=resolve_probes(sc.probes, nodes))
    coulomb_stage = None
    if sc.charged and eqs.finite:
        from hairfield.pipeline.coulomb_stage import coulomb_stage as _coulomb_stage

        t = time.perf_counter()
        with _stage(progress, "coulomb"):
            coulomb_stage = _coulomb_stage(sc, system, nodes,
                                           reuse=eqs.charged.fields if eqs.charged is not None else None)
        timings["coulomb"] = time.perf_counter() - t
    fem_stage = None
    if p.stage("fem").runs and eqs.finite:
        from hairfield.pipeline.fem_stage import pipeline_stage

        t = time.perf_counter()
        with _stage(progress, "fem"):
            fem_stage = pipeline_stage(sc, coulomb_stage)
        timings["fem"] = time.perf_counter() - t
    return sc, coulomb_stage, fem_stage


def _summary(p: Plan, sc: Any, system: Any, head_model: Any, eqs: EquilibriumStage, coulomb_stage: Any,
             fem_stage: Any, nodes: FloatArray, timings: dict[str, float], *, converged: bool, status: str,
             message: str) -> dict[str, Any]:
    """Step 4: what summary.json holds (docs/outputs.md)."""
    eq, mat = eqs.equilibrium, p.material
    summary: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "hairfield_version": __version__,
        "converged": converged,
        "status": status,
        "message": message,
        "stages": {s.name: {"runs": s.runs, "reason": s.reason} for s in p.stages},
        "counts": {
            "fibers": system.n_fibers,
            "segments_per_fiber": int(system.segments_per_fiber.max()),
            "nodes": system.n_nodes,
            "unknowns": system.n_joints * 3,
        },
        "material": {
            "humidity": sc.environment.humidity,
            "youngs_modulus": mat.youngs_modulus,
            "shear_modulus": mat.shear_modulus,
            "diameter": mat.diameter,
            "density": mat.density,
            "linear_mass": mat.linear_mass,
            "stiffness": mat.stiffness.tolist(),
        },
        "solver": {
            "method": SOLVER_METHODS.get(eq.method, "L-BFGS-B (scipy), scaled exponential-map coordinates"),
            "tolerance": sc.solver.tolerance,
            "residual": eqs.residual,
            "iterations": eq.nit,
            "evaluations": eq.nfev,
            "criterion": "relative torque residual",
        },
        "energies": {"total": eq.energy},
        "tips": tip_statistics(nodes, np.asarray(sc.hair.direction)),
        "timings": timings,
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "units": SUMMARY_UNITS,
        "scene": scene_to_dict(sc),
    }
    if head_model is not None and sc.head is not None:
        from hairfield.pipeline.head_stage import head_summary

        summary.update(head_summary(head_model, eq.nodes, system, sc.head.contact_layer))
    summary["warnings"] = _warnings(p, summary)
    if coulomb_stage is not None:
        summary.update(coulomb_stage.summary())
        summary["energies"]["coulomb"] = 0.5 * float(coulomb_stage.charges @ coulomb_stage.potential)
    if eqs.charged is not None:
        from hairfield.charged.newton import percentiles

        cr = eqs.charged
        summary["solver"].update({
            "coupling": sc.solver.coupling, "criterion": cr.status, "iterations": cr.nit,
            "coulomb_evaluations": cr.coulomb_evaluations, "coulomb_seconds": cr.coulomb_seconds,
            "force_change": cr.force_change, "charging_steps": cr.steps,
            # the convergence figures of issue 20 (step 4), the same for every coupling
            "residual_percentiles": percentiles(cr.equilibrium.fiber_residual),
            "noise_floor": cr.newton.get("noise_floor"),
            "newton": {k: v for k, v in cr.newton.items() if k != "message"} or None,
        })
        if coulomb_stage is not None:
            fe = np.abs(coulomb_stage.charges) * np.linalg.norm(coulomb_stage.field, axis=1)
            weight = float(system.node_mass.sum() * np.linalg.norm(system.gravity))
            summary["electric_to_gravity"] = float(fe.sum() / weight) if weight > 0 else None
    if fem_stage is not None:
        from hairfield.pipeline.fem_stage import merge_summary

        merge_summary(summary, fem_stage)
    if eqs.fem_correction is not None:
        summary.setdefault("fem", {})["equilibrium_correction"] = eqs.fem_correction
    if coulomb_stage is not None:
        summary["comparison"] = comparison(summary)
    return summary


#: ``summary.json`` ``solver.method`` by the method of the equilibrium that ended the run
SOLVER_METHODS = {
    "fibers": "L-BFGS per fiber (compiled, hairfield.rod.statics), scaled exponential-map coordinates",
    "newton": "trust-region Newton-CG on the coupled energy (hairfield.charged.newton)",
    "lbfgs": "block-preconditioned L-BFGS on the coupled energy (hairfield.charged.quasinewton)",
}


def _warnings(p: Plan, summary: dict[str, Any]) -> list[str]:
    """``summary.json`` ``warnings``: the plan's (head mesh scale and defects) and the run's (nodes inside the head)."""
    out = list(p.warnings)
    head = summary.get("head")
    if head and head.get("nodes_inside"):
        out.append(f"{head['nodes_inside']:,} free node(s) inside the head at equilibrium (deepest "
                   f"{-head['min_node_distance'] * 1e3:.3g} mm): the contact barrier did not hold them out; "
                   "check [head] contact_stiffness, the roots and the head's position")
    for w in out:
        log.warning("%s", w)
    return out


def _uncharged_start(sc: Any, system: Any, potentials: list[Any]) -> tuple[FloatArray, FloatArray | None]:
    """The uncharged equilibrium a charged solve starts from, and its nodes (F, n+1, 3) m.

    The split coupling's own warm start (`hairfield.charged.equilibrium.uncharged_start`:
    gravity and the head's contact barrier, tolerance 1e-4), made here so the run keeps
    the rest state for its picture (``fibers.png``) and ``fibers.npz``.
    """
    from hairfield.charged.equilibrium import uncharged_start

    eq0 = uncharged_start(system, potentials, tolerance=sc.solver.tolerance, max_iterations=sc.solver.max_iterations)
    if not np.all(np.isfinite(eq0.theta)):
        return system.rest_theta.copy(), None
    return eq0.theta, system.nodes_by_fiber(eq0.nodes)


def comparison(summary: dict[str, Any]) -> dict[str, Any]:
    """The run beside the paper and the patent (``summary.json`` ``comparison``).

    ``mean_field_ratio`` is our mean |E| at the tracers over the paper's 13 kV/m. The
    field is linear in the charge at a fixed shape, so the patent's 20-120 kV/m at the
    fieldmeter (12 cm from the tress) imply ``charge_factor`` = reading / our probe |E|
    times this run's charge (a lower bound on the shape change at that charge).
    """
    out: dict[str, Any] = {"paper_mean_field_at_tracers": PAPER_MEAN_FIELD,
                           "mean_field_ratio": summary["mean_field_at_tracers"] / PAPER_MEAN_FIELD,
                           "patent_fieldmeter_range": list(PATENT_FIELDMETER_RANGE)}
    probe = summary.get("probes", {}).get("fieldmeter")
    if probe is not None:
        e = float(np.linalg.norm(probe["field"]))
        out["fieldmeter_field"] = e
        if "fem" in probe:
            out["fieldmeter_field_fem"] = float(np.linalg.norm(probe["fem"]["field"]))
        out["charge_factor"] = [r / e for r in PATENT_FIELDMETER_RANGE] if e > 0 else None
    return out


def write_run_files(
    folder: Path, sc: Any, system: Any, nodes: FloatArray, *, eq: Any, rest_nodes: FloatArray | None,
    coulomb: Any, tracer_map: Any, head: Any, fem: Any, summary: dict[str, Any],
) -> None:
    """Every file of a run but ``summary.json`` into `folder` (the contract: docs/outputs.md)."""
    from hairfield.io.output import write_fibers_npz

    counts = np.asarray(system.segments_per_fiber + 1, dtype=np.int64)
    extra: dict[str, Any] = {"fiber_residual": eq.fiber_residual}
    if rest_nodes is not None:
        extra["rest_nodes"] = rest_nodes
    write_fibers_npz(folder / "fibers.npz", nodes, node_counts=counts, **extra)
    e_node = None
    if coulomb is not None and tracer_map is not None:
        # per node: |E| averaged over its tracers (weights of the tracer map), V/m
        w = tracer_map.matrix
        wsum = np.asarray(w.sum(axis=0)).ravel()
        e_flat = np.asarray(w.T @ np.linalg.norm(coulomb.field, axis=1)) / np.where(wsum > 0, wsum, 1.0)
        e_node = np.full(nodes.shape[:2], np.nan)
        off = system.node_offsets
        for f in range(system.n_fibers):
            e_node[f, : counts[f]] = e_flat[off[f]:off[f + 1]]
    if sc.output.vtp:
        _write_fibers_vtp(folder / "fibers.vtp", system, nodes, counts, coulomb, tracer_map, e_node)
        if head is not None:
            head.write(folder / "head.vtp")
    if sc.output.usd:
        _write_fibers_usd(folder / "fibers.usd", system, nodes, counts, e_node,
                          width=float(summary["material"]["diameter"]))
    if sc.output.png:
        from hairfield.io.render import render_fibers

        render_fibers(folder / "fibers.png", nodes, title=picture_title(sc, summary), values=e_node,
                      rest_nodes=rest_nodes, head=(head.vertices, head.faces) if head is not None else None)
        if sc.output.render_3d:
            from hairfield.io.render3d import render_fibers_3d

            render_fibers_3d(folder / "fibers_3d.png", nodes, values=e_node, title=picture_title(sc, summary),
                             head=(head.vertices, head.faces) if head is not None else None)
    if coulomb is not None:
        from hairfield.pipeline.coulomb_stage import write_coulomb_files

        write_coulomb_files(folder, coulomb, png=sc.output.png, vtp=sc.output.vtp,
                            title=picture_title(sc, summary, short=True))
    if fem is not None:
        from hairfield.fem.io import write_fem_files

        fem.files = write_fem_files(folder / "fem", fem.solution.phi, plane=fem.patch,
                                    field_space=sc.fem.field_space if sc.fem else "P1")


def _write_fibers_vtp(path: Path, system: Any, nodes: FloatArray, counts: NDArray[np.int64], coulomb: Any,
                      tracer_map: Any, e_node: FloatArray | None) -> None:
    """``fibers.vtp``: views into `nodes` per fiber, integer fiber index, arc length, |E| and force."""
    from hairfield.io.vtk import write_vtp

    nf = system.n_fibers
    fibers = [nodes[f, : counts[f]] for f in range(nf)]
    h = np.asarray(system.segment_length, dtype=float)
    point_data: dict[str, Any] = {
        "fiber": np.repeat(np.arange(nf, dtype=np.int32), counts),
        "arc_length": [np.arange(c) * hf for c, hf in zip(counts, h, strict=True)],
    }
    if coulomb is not None and tracer_map is not None and e_node is not None:
        point_data["E_magnitude"] = [e_node[f, : counts[f]] for f in range(nf)]
        # the Coulomb force handed to each node, N
        point_data["coulomb_force"] = np.asarray(tracer_map.to_nodes(coulomb.charges[:, None] * coulomb.field))
    write_vtp(path, fibers, point_data, cell_data={"fiber": np.arange(nf, dtype=np.int32),
                                                   "node_count": counts.astype(np.int32)})


def _write_fibers_usd(path: Path, system: Any, nodes: FloatArray, counts: NDArray[np.int64],
                      e_node: FloatArray | None, *, width: float) -> None:
    """``fibers.usd``: USD BasisCurves (m, z up), the fiber diameter as width, arc length and |E| as primvars.

    `nodes` (F, n+1, 3) m, NaN-padded after ``counts[f]`` nodes; `e_node` (F, n+1) V/m or None.
    """
    from hairfield.io.groom import Strands, write_usd

    ok = np.arange(nodes.shape[1])[None, :] < counts[:, None]  # (F, n+1): the real nodes, fiber by fiber
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    h = np.asarray(system.segment_length, dtype=float)
    arc = np.arange(nodes.shape[1], dtype=np.float64)[None, :] * h[:, None]  # (F, n+1), m
    primvars: dict[str, FloatArray] = {"arc_length": arc[ok]}
    if e_node is not None:
        primvars["E_magnitude"] = e_node[ok]
    write_usd(path, Strands(nodes[ok], offsets), width=width, primvars=primvars)


def folder_listing(folder: Path) -> list[str]:
    """The files under `folder`, relative, ``/``-separated; an ADIOS2 ``*.bp`` folder counts as one file."""
    out = set()
    for p in Path(folder).rglob("*"):
        parts = p.relative_to(folder).parts
        bp = next((i for i, q in enumerate(parts) if q.endswith(".bp")), None)
        if bp is not None:
            out.add("/".join(parts[: bp + 1]))
        elif p.is_file():
            out.add("/".join(parts))
    return sorted(out)


def picture_title(sc: Any, summary: dict[str, Any], *, short: bool = False) -> str:
    """The title of a run's pictures: scene, charge, humidity, mean |E| and the verdict (`short`: two lines)."""
    from hairfield.units import STATCOULOMB

    statc_per_cm = STATCOULOMB / 0.01  # C/m
    parts = [Path(str(sc.source)).name if sc.source else "scene"]
    lam = sc.charge.line_density if sc.charge is not None else 0.0
    if lam:
        parts.append(f"charge {lam / statc_per_cm:.1e} statC/cm per fiber")
    else:
        parts.append("uncharged")
    parts.append(f"{sc.environment.humidity * 100:.0f} % RH")
    if "mean_field_at_tracers" in summary:
        parts.append(f"mean |E| at the tracers {summary['mean_field_at_tracers'] / 1e3:.1f} kV/m "
                     f"(paper: {PAPER_MEAN_FIELD / 1e3:.0f})")
    if short:
        return f"{parts[0]}: {', '.join(parts[1:3])}\n" + ", ".join(parts[3:])
    return ", ".join(parts) + f"; {summary['status']}"


__all__ = [ "RunResult", "SceneError", "plan", "run"]



def run_scene(scene: Any, out: Path | None = None, *, comm: Any = None) -> dict[str, Any]:
    """The FEM of a scene on its own, collective under MPI (``hairfield fem SCENE``).

    Every rank computes the same rod equilibrium and tracer charges (serial, cheap next
    to the FEM); the mesh is read on rank 0 and distributed; the probe values come back
    on every rank. Rank 0 writes ``OUT/fem/summary.json``; the XDMF files are written
    collectively.

    Returns
    -------
    dict
        ``{"fem": ..., "probes": {name: {"position", "fem", "coulomb", "fem_vs_coulomb"}}}``.
    """
    from mpi4py import MPI

    from hairfield.pipeline.fem_stage import relative_difference, run_stage, tracers_of

    comm = MPI.COMM_WORLD if comm is None else comm
    p = plan(scene)
    sc = p.scene
    if sc.fem is None:
        from hairfield.errors import SceneError

        raise SceneError("fem", None, "the scene has no [fem] section")
    fem_out = None if out is None else Path(out) / "fem"
    if fem_out is not None and comm.rank == 0:
        from hairfield.io.atomic import check_output_folder

        check_output_folder(fem_out)  # before any work
    base = run(sc.replace(fem=None))
    pos, q = tracers_of(sc, base.nodes)
    # probes placed relative to the hair (from_surface) are placed at its equilibrium, as `run` does
    flat = base.nodes.reshape(-1, 3)
    sc = sc.replace(probes=resolve_probes(sc.probes, flat[np.all(np.isfinite(flat), axis=1)]))
    probes = {pr.name: np.asarray(pr.position, dtype=np.float64) for pr in sc.probes}
    with _staged_on_rank0(fem_out, comm) as tmp:
        res = run_stage(sc, pos, q, probes, out=tmp, comm=comm)
        summary: dict[str, Any] = {"fem": {**res.summary, "ranks": comm.size}, "probes": {}}
        coul = base.summary.get("probes", {})
        for name, val in res.probes.items():
            entry: dict[str, Any] = {"position": probes[name].tolist(), "fem": val}
            if name in coul:
                entry["coulomb"] = {"potential": coul[name]["potential"], "field": coul[name]["field"]}
                entry["fem_vs_coulomb"] = relative_difference(val, coul[name]["potential"],
                                                              np.asarray(coul[name]["field"]))
            summary["probes"][name] = entry
        if tmp is not None and comm.rank == 0:
            from hairfield.io.output import write_summary

            write_summary(tmp / "summary.json", summary)
    return summary


@contextmanager
def _staged_on_rank0(out: Path | None, comm: Any) -> Iterator[Path | None]:
    """`hairfield.io.output.staged_directory` for a collective writer.

    Rank 0 makes the hidden folder and tells the other ranks its name; every rank
    writes into it; after a barrier rank 0 swaps it in for `out` (``OUT/fem`` replaced as
    a whole, so a kill never leaves a new ``potential.h5`` beside an old ``field.h5``).
    """
    if out is None:
        yield None
        return
    from hairfield.io.atomic import commit_folder, discard_folder, staging_folder

    tmp = staging_folder(out) if comm.rank == 0 else None
    tmp = comm.bcast(tmp, root=0)
    assert tmp is not None
    try:
        yield tmp
        comm.Barrier()
        if comm.rank == 0:
            commit_folder(tmp, out)
    except BaseException:
        if comm.rank == 0:
            discard_folder(tmp)
        raise
