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
from hairfield.pipeline.planning import plan
from hairfield.scene import scene_to_dict
from hairfield.version import __version__

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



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
        can restart from (for example a polish with exact forces).
    """

    converged: bool
    status: str
    message: str
    summary: dict[str, Any]
    nodes: FloatArray
    out: Path | None = None
    timings: dict[str, float] = field(default_factory=dict)
    theta: FloatArray | None = None

    def __getitem__(self, key: str) -> Any:
        return self.summary[key]


def tip_statistics(nodes: FloatArray, direction: FloatArray) -> dict[str, Any]:
    """Tip positions summary and the tress spread about its mean tip.

    ``spread`` is the RMS distance of the tips from their mean in the two directions
    across `direction` (e1, e2 as in `hairfield.layouts.orthonormal_basis`), m.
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
        None runs the built-in default (the paper's curly tress, 300 fibers, 65 % RH).
    out : path, optional
        Output folder for ``summary.json``, ``fibers.npz``, ``fibers.vtp``, ``fibers.png``.
        Nothing is written when None. Files appear only once all are complete.
    progress : callable, optional
        ``progress(stage, done, total)`` on long stages.
    theta0 : (J, 3) float64, optional
        Warm start: the equilibrium solve begins at these joint rotations
        (`RunResult.theta` of a run of the same fibers, e.g. at a nearby charge).

    Returns
    -------
    RunResult
        ``converged`` is False when a stage did not converge (a ConvergenceWarning is
        also issued); invalid input raises SceneError before any work.
    """
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.statics import solve_equilibrium

    p = plan(scene)  # validates everything first
    sc = p.scene
    if out is not None:
        from hairfield.io.atomic import check_output_folder

        check_output_folder(out)  # an unusable output location is refused before any work
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    mat = p.material
    head_model = None
    if p.stage("head").runs:
        from hairfield.head.model import from_scene as _head_from_scene

        head_model = _head_from_scene(sc.head)
        timings["head"] = time.perf_counter() - t0
    t = time.perf_counter()
    layout, system = system_for_scene(sc, mat, head=head_model)
    timings["layout"] = time.perf_counter() - t
    potentials = []
    if head_model is not None:
        from hairfield.pipeline.head_stage import head_potentials

        potentials = head_potentials(sc, system, head_model)

    t = time.perf_counter()
    charged_result = None
    fem_correction: dict[str, Any] | None = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        if sc.charged:
            from hairfield.charged.equilibrium import solve_charged
            from hairfield.charged.tracers import tracer_map_for_system

            assert sc.charge is not None
            tmap = tracer_map_for_system(system, line_density=sc.charge.line_density,
                                         tracer_density=sc.charge.tracer_density)
            def _solve_charged(extra: list[Any]) -> Any:
                assert sc.charge is not None
                return solve_charged(
                    system, tmap, coupling=sc.solver.coupling, steps=sc.charge.steps, tolerance=sc.solver.tolerance,
                    max_iterations=sc.solver.max_iterations, max_outer=sc.solver.max_outer,
                    relaxation=sc.solver.relaxation, near_radius=sc.solver.near_radius, method=sc.coulomb.method,
                    coulomb_tolerance=sc.coulomb.tolerance, regularisation=sc.coulomb.regularisation,
                    potentials=[*potentials, *extra], theta0=theta0,
                    progress=(lambda d, n: progress("charging", d, n)) if progress else None,
                )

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
    nodes = system.nodes_by_fiber(eq.nodes)
    if not np.all(np.isfinite(eq.nodes)):
        success, message = False, "non-finite node positions"

    if any(pr.relative for pr in sc.probes) and np.all(np.isfinite(eq.nodes)):
        sc = sc.replace(probes=resolve_probes(sc.probes, eq.nodes))
    coulomb_stage = None
    if sc.charged and np.all(np.isfinite(eq.nodes)):
        from hairfield.pipeline.coulomb_stage import coulomb_stage as _coulomb_stage

        t = time.perf_counter()
        coulomb_stage = _coulomb_stage(sc, system, eq.nodes,
                                       reuse=charged_result.fields if charged_result is not None else None)
        timings["coulomb"] = time.perf_counter() - t

    fem_stage = None
    if p.stage("fem").runs and np.all(np.isfinite(eq.nodes)):
        from hairfield.pipeline.fem_stage import pipeline_stage

        t = time.perf_counter()
        fem_stage = pipeline_stage(sc, coulomb_stage)
        timings["fem"] = time.perf_counter() - t

    converged = bool(success)
    if fem_stage is not None and not fem_stage.summary["converged"]:
        converged = False
        message = f"{message}; FEM linear solve did not converge"
    status = "converged" if converged else "not converged"
    summary: dict[str, Any] = {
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
            "method": ("L-BFGS per fiber (compiled, hairfield.rod.statics), scaled exponential-map coordinates"
                       if eq.method == "fibers"
                       else "L-BFGS-B (scipy), scaled exponential-map coordinates"),
            "tolerance": sc.solver.tolerance,
            "residual": residual,
            "iterations": eq.nit,
            "evaluations": eq.nfev,
            "criterion": "relative torque residual",
        },
        "energies": {"total": eq.energy},
        "tips": tip_statistics(nodes, np.asarray(sc.hair.direction)),
        "timings": timings,
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "scene": scene_to_dict(sc),
    }
    if head_model is not None and sc.head is not None:
        from hairfield.pipeline.head_stage import head_summary

        summary.update(head_summary(head_model, eq.nodes, system, sc.head.contact_layer))
    if coulomb_stage is not None:
        summary.update(coulomb_stage.summary())
        summary["energies"]["coulomb"] = 0.5 * float(coulomb_stage.charges @ coulomb_stage.potential)
    if charged_result is not None:
        cr = charged_result
        summary["solver"].update({
            "coupling": sc.solver.coupling, "criterion": cr.status, "iterations": cr.nit,
            "coulomb_evaluations": cr.coulomb_evaluations, "coulomb_seconds": cr.coulomb_seconds,
            "force_change": cr.force_change, "charging_steps": cr.steps,
        })
        if coulomb_stage is not None:
            fe = np.abs(coulomb_stage.charges) * np.linalg.norm(coulomb_stage.field, axis=1)
            weight = float(system.node_mass.sum() * np.linalg.norm(system.gravity))
            summary["electric_to_gravity"] = float(fe.sum() / weight) if weight > 0 else None
    if fem_stage is not None:
        from hairfield.pipeline.fem_stage import merge_summary

        merge_summary(summary, fem_stage)
    if fem_correction is not None:
        summary.setdefault("fem", {})["equilibrium_correction"] = fem_correction
    out_path: Path | None = None
    if out is not None:
        from hairfield.io.output import staged_directory, write_fibers_npz, write_summary
        from hairfield.io.vtk import write_vtp

        t = time.perf_counter()
        out_path = Path(out)
        with staged_directory(out_path) as tmp:
            write_fibers_npz(tmp / "fibers.npz", nodes, fiber_residual=eq.fiber_residual)
            if sc.output.vtp:
                counts = system.segments_per_fiber + 1
                fibers = [nodes[f, : counts[f]] for f in range(system.n_fibers)]
                arc = [np.arange(c) * h for c, h in zip(counts, system.segment_length, strict=True)]
                fid = [np.full(c, float(f)) for f, c in enumerate(counts)]
                fields = {"fiber": fid, "arc_length": arc}
                if coulomb_stage is not None and charged_result is not None:
                    # per node: the Coulomb force handed to it, and |E| averaged over its tracers
                    cs = coulomb_stage
                    w = tmap.matrix
                    f_node = np.asarray(tmap.to_nodes(cs.charges[:, None] * cs.field))
                    wsum = np.asarray(w.sum(axis=0)).ravel()
                    e_node = np.asarray(w.T @ np.linalg.norm(cs.field, axis=1)) / np.where(wsum > 0, wsum, 1.0)
                    off = system.node_offsets
                    fields["coulomb_force"] = [f_node[off[f]:off[f + 1]] for f in range(system.n_fibers)]
                    fields["E_magnitude"] = [e_node[off[f]:off[f + 1]] for f in range(system.n_fibers)]
                write_vtp(tmp / "fibers.vtp", fibers, fields)
                if coulomb_stage is not None:
                    from hairfield.io.vtk import write_points_vtp

                    cs = coulomb_stage
                    write_points_vtp(tmp / "tracers.vtp", cs.positions, {
                        "charge": cs.charges, "potential": cs.potential, "field": cs.field,
                        "E_magnitude": np.linalg.norm(cs.field, axis=1)})
            if sc.output.png:
                from hairfield.io.render import render_fibers

                render_fibers(tmp / "fibers.png", nodes, title=f"{Path(sc.source).name}: {status}, "
                              f"{sc.environment.humidity * 100:.0f} % RH")
            if head_model is not None and sc.output.vtp:
                head_model.write(tmp / "head.vtp")
            if coulomb_stage is not None:
                from hairfield.pipeline.coulomb_stage import write_coulomb_files

                write_coulomb_files(tmp, coulomb_stage, png=sc.output.png)
            if fem_stage is not None:
                from hairfield.fem.io import write_fem_files

                fem_stage.files = write_fem_files(tmp / "fem", fem_stage.solution.phi, plane=fem_stage.patch,
                                                  field_space=sc.fem.field_space if sc.fem else "P1")
            timings["write"] = time.perf_counter() - t
            timings["total"] = time.perf_counter() - t0
            write_summary(tmp / "summary.json", summary)
    else:
        timings["total"] = time.perf_counter() - t0
    if not converged:
        warnings.warn(f"equilibrium {status}: {message}", ConvergenceWarning, stacklevel=2)
    return RunResult(converged=converged, status=status, message=message, summary=summary, nodes=nodes, out=out_path,
                     timings=timings, theta=eq.theta)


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
