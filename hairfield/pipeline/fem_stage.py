"""The FEM stage of a run: from a scene and its tracer charges to probe values and files.

`settings` resolves a scene's ``[fem]`` section (defaults filled in from the charges,
the probes and the head), `estimate` gives the mesh size and cost for the plan without
meshing, and `run_stage` meshes (cached), solves and evaluates the probes. The
pipeline calls these only when the scene has ``[fem]``; gmsh and DOLFINx are imported
inside them.

Defaults (measured with ``validation/fem_vs_coulomb.py``, the 300-fiber tress, probe
patch 12 cm away, P2): mesh size 1 cm at the charges, 2.5 mm at the probes and field-map
patches, grading 0.25, outer radius ``max(0.5 m, 3 x`` the farthest charge, probe or
head point from the centroid``)``, outer mesh size R/8.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.fem.mesh import HeadShape, HeadSurface, MeshResult, MeshSpec, Patch, build_mesh, estimate_cells

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


DEFAULT_MESH_SIZE = 0.01
DEFAULT_PROBE_MESH_SIZE = 0.0025
DEFAULT_MIN_OUTER_RADIUS = 0.5
DEFAULT_GRADING_STAGE = 0.25
#: measured wall time per cell of mesh + solve (2 cores), by degree, s; plus a fixed cost
SECONDS_PER_CELL = {1: 3e-5, 2: 1.2e-4, 3: 6e-4}
FIXED_SECONDS = 3.0


@dataclass(frozen=True)
class FemSettings:
    """A scene's ``[fem]`` section resolved against the charges, probes and head (SI)."""

    degree: int
    boundary: str
    head: str
    head_potential: float
    head_charge: float
    solver: str
    field_space: str
    spec: MeshSpec
    patch: Patch | None = None
    patch_resolution: int = 0
    head_shape: HeadShape | HeadSurface | None = None


@dataclass
class FemStageResult:
    """What the FEM stage produced.

    Attributes
    ----------
    summary : dict
        The ``fem`` entry of ``summary.json``.
    probes : dict
        name -> {"potential": V, "field": [Ex, Ey, Ez]} for every probe.
    patch : dict or None
        The field-map patch: points (n, 3), potential (n,), field (n, 3).
    solution : FemSolution
    files : dict
        Written files (empty when no output folder was given).
    """

    summary: dict[str, Any]
    probes: dict[str, dict[str, Any]]
    patch: dict[str, FloatArray] | None
    solution: Any
    files: dict[str, Path] = field(default_factory=dict)


def head_shape_of(scene: Any) -> HeadShape | HeadSurface | None:
    """The conductor head of a scene for the FEM (None: no head or ``[fem] head = transparent``)."""
    fem, head = scene.fem, scene.head
    if fem is None or fem.head == "transparent" or head is None:
        return None
    if head.mesh is not None:
        from hairfield.head.model import check_mesh, read_mesh

        v, f = read_mesh(head.mesh, units=head.units)
        v, f, _ = check_mesh(v + np.asarray(head.center, dtype=np.float64), f, name=str(head.mesh))
        return HeadSurface(v, f, name=str(head.mesh))
    if head.shape == "ellipsoid":
        return HeadShape.ellipsoid(head.center, head.semi_axes)
    if head.shape == "parametric":
        return HeadShape.parametric(head.center)
    return None


#: charges that the soft contact barrier let into a conductor head by at most this (m) are
#: moved out to `CHARGE_CLEARANCE` outside its surface before the FEM solve (measured: 3
#: tracers 0.012 mm deep on the tress against a grounded head at 35x the paper's charge);
#: deeper ones are an error
CHARGE_INSIDE_TOLERANCE = 5e-4
#: where those charges go: this far outside the surface, along its normal (m)
CHARGE_CLEARANCE = 1e-5


def charges_outside(scene: Any, positions: FloatArray) -> tuple[FloatArray, dict[str, float]]:
    """Positions (N, 3) with the charges inside a conductor head moved out, and what was moved.

    A grounded, fixed-potential or floating head is a conductor: a charge inside it has no
    meaning for the field outside. The contact barrier (`hairfield.loads.barrier`) is soft,
    so an equilibrium may leave nodes (and their tracers) a few micrometres inside; those
    within `CHARGE_INSIDE_TOLERANCE` go to `CHARGE_CLEARANCE` outside along the surface
    normal (`HeadShape.depth`). The others are left, for `settings` to refuse.

    Returns
    -------
    positions : (N, 3) float64
    moved : dict
        ``count`` and ``deepest`` (m) of the moved charges (0 and 0.0 when none).
    """
    pos = np.array(positions, dtype=np.float64).reshape(-1, 3)
    hs = head_shape_of(scene)
    if scene.fem is None or scene.fem.head == "transparent" or hs is None or not len(pos):
        return pos, {"count": 0, "deepest": 0.0}
    inside = hs.contains(pos)
    if not inside.any():
        return pos, {"count": 0, "deepest": 0.0}
    depth, normal = hs.depth(pos[inside])
    ok = (depth > 0) & (depth <= CHARGE_INSIDE_TOLERANCE) & (np.linalg.norm(normal, axis=1) > 0.5)
    idx = np.flatnonzero(inside)[ok]
    pos[idx] += (depth[ok] + CHARGE_CLEARANCE)[:, None] * normal[ok]
    moved = {"count": int(ok.sum()), "deepest": float(depth[ok].max()) if ok.any() else 0.0}
    if moved["count"]:
        log.warning("%d charge(s) lay inside the conductor head (deepest %.3g mm): moved %.3g mm outside its surface "
                    "for the FEM", moved["count"], 1e3 * moved["deepest"], 1e3 * CHARGE_CLEARANCE)
    return pos, moved


def settings(
    scene: Any,
    positions: FloatArray,
    probe_points: FloatArray | None = None,
    *,
    check_inside: bool = True,
) -> FemSettings:
    """Resolve ``[fem]`` of `scene` for charges at `positions` (N, 3) m and probes (m, 3) m."""
    from hairfield.errors import SceneError

    fem = scene.fem
    if fem is None:
        raise ValueError("the scene has no [fem] section")
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    probes = np.zeros((0, 3)) if probe_points is None else np.asarray(probe_points, dtype=np.float64).reshape(-1, 3)
    hs = head_shape_of(scene)
    if fem.correct_equilibrium and (fem.head == "transparent" or not scene.charged):
        raise SceneError(
            "fem.correct_equilibrium",
            True,
            "needs a conductor head ([fem] head = grounded | potential | floating) and charge",
        )
    if fem.head != "transparent" and hs is None:
        raise SceneError(
            "fem.head",
            fem.head,
            "a conductor head needs a [head] section (shape = 'ellipsoid' or 'parametric')",
        )
    if len(pos):
        center = pos.mean(axis=0)
    elif len(probes):
        center = probes.mean(axis=0)
    else:
        center = np.asarray(scene.hair.root, dtype=np.float64)
    patch = None
    nres = 0
    if getattr(fem, "plane", None) is not None:
        pl = fem.plane
        patch = Patch.centred(np.asarray(pl.center), np.asarray(pl.normal), pl.width)
        nres = pl.resolution
    h = fem.mesh_size if fem.mesh_size is not None else DEFAULT_MESH_SIZE
    hp = fem.probe_mesh_size if fem.probe_mesh_size is not None else DEFAULT_PROBE_MESH_SIZE
    fine = [probes]
    if patch is not None:
        side = max(np.linalg.norm(patch.u), np.linalg.norm(patch.v))
        fine.append(patch.grid(max(2, int(np.ceil(side / hp)) + 1)))
    fine_pts = np.concatenate(fine, axis=0)
    reach = [float(np.linalg.norm(a - center, axis=1).max()) for a in (pos, fine_pts) if len(a)]
    if hs is not None:
        lo, hi = hs.bounds()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        reach.append(float(np.linalg.norm(corners - center, axis=1).max()))
        inside = hs.contains(pos) if check_inside else np.zeros(len(pos), dtype=bool)
        if inside.any():
            depth, _ = hs.depth(pos[inside])
            raise SceneError("fem.head", fem.head, f"{int(inside.sum())} charge(s) lie inside the conductor head "
                             f"(deepest {1e3 * float(np.max(depth)):.3g} mm; up to "
                             f"{1e3 * CHARGE_INSIDE_TOLERANCE:g} mm are moved out, `charges_outside`)")
    R = (
        fem.outer_radius
        if fem.outer_radius is not None
        else max(DEFAULT_MIN_OUTER_RADIUS, 3.0 * max(reach, default=0.0))
    )
    if reach and R <= max(reach):
        raise SceneError(
            "fem.outer_radius",
            R,
            f"must exceed {max(reach):.3g} m (the farthest charge, probe or head point from the centre)",
        )
    grading = getattr(fem, "grading", None) or DEFAULT_GRADING_STAGE
    spec = MeshSpec(
        center=tuple(center.tolist()),
        outer_radius=float(R),
        charge_points=pos,
        mesh_size=h,
        probe_points=fine_pts,
        probe_mesh_size=hp,
        head=hs,
        head_mesh_size=max(hp, min(h, 0.01)),
        grading=grading,
        outer_size=R / 8,
    )
    return FemSettings(
        degree=fem.degree,
        boundary=getattr(fem, "boundary", "robin"),
        head=fem.head,
        head_potential=fem.head_potential,
        head_charge=fem.head_charge,
        solver=getattr(fem, "solver", "cg"),
        field_space=getattr(fem, "field_space", "P1"),
        spec=spec,
        patch=patch,
        patch_resolution=nres,
        head_shape=hs,
    )


def estimate(st: FemSettings) -> tuple[int, float]:
    """(estimated cells, estimated seconds) of the FEM stage, without meshing."""
    cells = estimate_cells(st.spec)
    return cells, FIXED_SECONDS + SECONDS_PER_CELL[st.degree] * cells


def run_stage(
    scene: Any,
    positions: FloatArray,
    charges: FloatArray,
    probes: dict[str, FloatArray] | None = None,
    *,
    out: Path | None = None,
    cache_dir: Path | None = None,
    comm: Any = None,
) -> FemStageResult:
    """Mesh, solve and evaluate the FEM stage of `scene`; collective under MPI.

    Parameters
    ----------
    scene : Scene
        Must have ``[fem]``.
    positions : (N, 3) float64
        Tracer positions, m.
    charges : (N,) float64
        Tracer charges, C.
    probes : dict name -> (3,) float64, optional
        Probe positions, m.
    out : Path, optional
        Folder for ``potential.xdmf``, ``field.xdmf`` (and ``potential.bp``).
    cache_dir : Path, optional
        Mesh cache (default `hairfield.fem.mesh.default_cache_dir`).
    comm : MPI communicator, optional

    Returns
    -------
    FemStageResult
    """
    from mpi4py import MPI

    from hairfield.fem.solve import solve

    comm = MPI.COMM_WORLD if comm is None else comm
    positions, moved = charges_outside(scene, positions)
    probes = dict(probes or {})
    names = list(probes)
    pp = np.array([probes[n] for n in names], dtype=np.float64).reshape(-1, 3)
    st = settings(scene, positions, pp)
    t0 = time.perf_counter()
    mres: MeshResult | None = None
    if comm.rank == 0:
        mres = build_mesh(st.spec, cache_dir=cache_dir)
    mres = comm.bcast(mres, root=0)
    assert mres is not None
    sol = solve(
        mres,
        positions,
        charges,
        degree=st.degree,
        boundary=st.boundary,
        head=st.head,
        head_potential=st.head_potential,
        head_charge=st.head_charge,
        solver=st.solver,
        comm=comm,
    )
    pot, fld = sol.evaluate(pp) if len(pp) else (np.zeros(0), np.zeros((0, 3)))
    probe_out = {n: {"potential": float(pot[i]), "field": fld[i].tolist()} for i, n in enumerate(names)}
    patch_out = None
    if st.patch is not None:
        g = st.patch.grid(st.patch_resolution)
        gp, gf = sol.evaluate(g)
        patch_out = {"points": g, "potential": gp, "field": gf}
    files: dict[str, Path] = {}
    if out is not None:
        from hairfield.fem.io import write_fem_files

        files = write_fem_files(Path(out), sol.phi, field_space=st.field_space, plane=patch_out)
    summary = sol.summary()
    summary["mesh_cached"] = mres.cached
    if moved["count"]:
        summary["charges_moved_out"] = moved
    summary["total_seconds"] = time.perf_counter() - t0
    summary["mesh_size"] = st.spec.mesh_size
    summary["probe_mesh_size"] = st.spec.probe_mesh_size
    summary["center"] = list(st.spec.center)
    return FemStageResult(summary, probe_out, patch_out, sol, files)


def relative_difference(fem: dict[str, Any], ref_potential: float, ref_field: FloatArray) -> dict[str, float]:
    """``fem_vs_coulomb`` of one probe: relative difference of the potential and of the field vector."""
    rf = np.asarray(ref_field, dtype=np.float64)
    dphi = abs(fem["potential"] - ref_potential) / abs(ref_potential) if ref_potential != 0 else float("nan")
    nf = float(np.linalg.norm(rf))
    de = float(np.linalg.norm(np.asarray(fem["field"]) - rf) / nf) if nf > 0 else float("nan")
    return {"potential": float(dphi), "field": de}


def point_from_surface(
    points: FloatArray, direction: FloatArray, distance: float, *, at: FloatArray | None = None
) -> FloatArray:
    """A probe `distance` m beyond the surface of a point cloud along `direction`.

    The point lies on the line through `at` (default: the centroid) along `direction`,
    `distance` beyond the cloud's farthest extent in that direction: "12 cm from the
    tress surface along +y", as the fieldmeter of the patent measurement.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    c = p.mean(axis=0) if at is None else np.asarray(at, dtype=np.float64)
    s = float(((p - c) @ d).max())
    return c + (s + distance) * d


# --------------------------------------------------------------------------- pipeline hooks
def _rough_charge_points(scene: Any) -> FloatArray:
    """Points spanning where the charges will be, for the plan (no equilibrium yet)."""
    hair = scene.hair
    hs = head_shape_of(scene) if scene.head is not None and scene.fem is not None else None
    if hair.layout == "scalp" and scene.head is not None:
        # roots on the head: a box around the head grown by the fiber length
        from hairfield.fem.mesh import HeadShape

        shape = hs or HeadShape.parametric(scene.head.center)
        lo, hi = shape.bounds()
        lo, hi = lo - 0.5 * hair.length, hi + 0.5 * hair.length
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    d = np.asarray(hair.direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    s = np.linspace(0.0, hair.length, 50)[:, None]
    a, b = hair.cross_section if hair.layout != "single" else (1e-3, 1e-3)
    e1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    root = np.asarray(hair.root, dtype=np.float64)
    pts = [root + s * d + sx * a * e1 + sy * b * e2 for sx in (-1, 1) for sy in (-1, 1)]
    return np.concatenate(pts, axis=0)


def _rough_roots(scene: Any) -> FloatArray:
    """(5, 3) m: a tress's root centre and the ends of its cross-section's axes (single: the root)."""
    hair = scene.hair
    root = np.asarray(hair.root, dtype=np.float64)
    if hair.layout == "single":
        return root[None, :]
    d = np.asarray(hair.direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    e1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    a, b = hair.cross_section
    return np.array([root, root + a * e1, root - a * e1, root + b * e2, root - b * e2])


def _refuse_roots_inside(scene: Any, st: FemSettings) -> None:
    """Refuse a charged tress rooted inside the FEM's conductor head (the run would fail after the equilibrium).

    The roots are clamped, so the barrier cannot move them out, and a charge inside a
    conductor has no field to solve for. Scalp and groom roots are not checked here
    (scalp roots lie on the surface by construction).
    """
    if st.head_shape is None or not scene.charged or scene.hair.layout not in ("tress", "single"):
        return
    roots = _rough_roots(scene)
    inside = st.head_shape.contains(roots)
    if inside.any():
        from hairfield.errors import SceneError

        where = "the root" if scene.hair.layout == "single" else (
            f"{int(inside.sum())} of the tress's root centre and its 4 cross-section ends")
        raise SceneError("hair.root", list(scene.hair.root),
                         f"{where} lie inside the conductor head ([fem] head = {scene.fem.head!r}, "
                         f"[head] {scene.head.mesh or scene.head.shape}): charges cannot sit inside a conductor; "
                         "move hair.root or [head] center, or use [fem] head = \"transparent\"")


def plan_stage(scene: Any) -> tuple[bool, str, float]:
    """(runs, reason, estimated seconds) of the FEM stage for ``hairfield check``."""
    fem = scene.fem
    if fem is None:
        return False, "no [fem] section: no gmsh, no DOLFINx", 0.0
    sources = (
        scene.charged
        or (fem.head == "potential" and fem.head_potential != 0)
        or (fem.head == "floating" and fem.head_charge != 0)
    )
    if not sources:
        return False, "[fem] but no charge and no charged head: the field is zero", 0.0
    pts = _rough_charge_points(scene) if scene.charged else np.zeros((0, 3))
    probes = np.array([p.position for p in scene.probes], dtype=np.float64).reshape(-1, 3)
    st = settings(scene, pts, probes, check_inside=False)
    _refuse_roots_inside(scene, st)
    cells, sec = estimate(st)
    sp = st.spec
    why = (
        f"P{st.degree}, {st.boundary} outer sphere R = {sp.outer_radius * 100:.0f} cm, head {st.head}; "
        f"mesh {sp.mesh_size * 1e3:.1f} mm at the charges, {sp.probe_mesh_size * 1e3:.1f} mm at "
        f"{len(probes)} probe(s){' and the plane' if st.patch is not None else ''}: ~{cells:,} cells"
    )
    return True, why, sec


def pipeline_stage(scene: Any, coulomb: Any | None, *, comm: Any = None) -> FemStageResult:
    """The FEM stage of `hairfield.pipeline.run`: the tracers and probes of the Coulomb stage."""
    if coulomb is not None:
        pos, q = np.asarray(coulomb.positions), np.asarray(coulomb.charges)
    else:
        pos, q = np.zeros((0, 3)), np.zeros(0)
    probes = {p.name: np.asarray(p.position, dtype=np.float64) for p in scene.probes}
    return run_stage(scene, pos, q, probes, comm=comm)


def merge_summary(summary: dict[str, Any], result: FemStageResult) -> None:
    """Add ``fem`` to `summary`, and ``fem`` / ``fem_vs_coulomb`` to every probe entry."""
    summary["fem"] = result.summary
    probes = summary.setdefault("probes", {})
    for name, val in result.probes.items():
        entry = probes.setdefault(name, {})
        entry["fem"] = val
        if "potential" in entry and "field" in entry:
            entry["fem_vs_coulomb"] = relative_difference(val, entry["potential"], np.asarray(entry["field"]))


def tracers_of(scene: Any, nodes: FloatArray, *, line_density: float | None = None) -> tuple[FloatArray, FloatArray]:
    """Tracer positions (M, 3) m and charges (M,) C of `scene` on fiber nodes (F, n+1, 3).

    `line_density` (C/m) overrides the scene's ``[charge] line_density``; without either
    there are no tracers.
    """
    from hairfield.charged.tracers import tracer_map_for_system
    from hairfield.pipeline.layouts import system_for_scene
    from hairfield.rod.material import from_scene

    lam = line_density if line_density is not None else (scene.charge.line_density if scene.charged else 0.0)
    if lam == 0.0:
        return np.zeros((0, 3)), np.zeros(0)
    rho = scene.charge.tracer_density if scene.charge is not None else 330.0
    _, system = system_for_scene(scene, from_scene(scene.environment.humidity, scene.material))
    counts = system.segments_per_fiber + 1
    flat = np.concatenate([np.asarray(nodes)[f, : counts[f]] for f in range(system.n_fibers)], axis=0)
    tm = tracer_map_for_system(system, line_density=lam, tracer_density=rho)
    return tm.positions(flat), tm.charges


def corrected_charged(scene: Any, solve_charged: Any, tracers: Any, *, rounds: int = 2) -> tuple[Any, dict[str, Any]]:
    """``[fem] correct_equilibrium``: the charged equilibrium with the head's image forces.

    `solve_charged(extra_potentials) -> ChargedResult` is the pipeline's charged solve;
    the correction psi is recomputed on each round's tracers
    (`hairfield.fem.coupling.head_corrected_equilibrium`).
    """
    from hairfield.fem.coupling import head_corrected_equilibrium

    fem = scene.fem
    probes = np.array([p.position for p in scene.probes], dtype=np.float64).reshape(-1, 3)

    def spec_of(pos: FloatArray) -> MeshSpec:
        return settings(scene, pos, probes).spec

    res, info = head_corrected_equilibrium(
        solve_charged,
        tracers,
        spec_of,
        head=fem.head,
        head_potential=fem.head_potential,
        head_charge=fem.head_charge,
        degree=fem.degree,
        rounds=rounds,
    )
    return res, info
