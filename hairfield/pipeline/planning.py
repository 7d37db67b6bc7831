"""The plan of a scene: which stages run, why, their sizes and rough cost (`hairfield check`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from hairfield.machine import machine_memory
from hairfield.rod.material import FiberMaterial, from_scene
from hairfield.scene import Scene, builtin_scene_path, load_scene

log = logging.getLogger(__name__)


#: measured cost of one rod energy+gradient evaluation per joint (s), see validation/bench_rod.py
ROD_SECONDS_PER_JOINT_EVAL = 1.5e-7
#: typical number of evaluations of an L-BFGS equilibrium solve
ROD_TYPICAL_EVALS = 60
#: typical number of full Coulomb evaluations of a charged equilibrium (split coupling)
CHARGED_TYPICAL_EVALS = 8

# Memory per item, bytes (rough). The rod: measured, the 65,000-fiber half scalp peaked at
# 3.9 GB for 6.6 million nodes while writing fibers.vtp (docs/validation.md), 590 B a node.
# The others are counted from the float64 arrays each stage holds, not measured.
ROD_BYTES_PER_NODE = 600
#: the distance grid: values, grid points (3) and the distance/winding temporaries
SDF_BYTES_PER_POINT = 48
#: a tracer: position, charge, field, potential, tree/FMM work and its tracer-map entries
COULOMB_BYTES_PER_TRACER = 400
#: a field map point: position, potential, field
GRID_BYTES_PER_POINT = 56
#: a tetrahedron of the FEM mesh: gmsh's and DOLFINx's mesh, the P2 matrix and Krylov work
FEM_BYTES_PER_CELL = 4000
#: the scene keys that set each stage's size, named when a scene is refused for memory
MEMORY_KEYS = {
    "equilibrium": "hair.count, hair.segments or hair.node_spacing (or the groom file); solver.coupling",
    "head": "head.sdf_resolution",
    "coulomb": "hair.count, charge.tracer_density",
    "field map": "output.grid.resolution",
    "fem": "fem.mesh_size, fem.probe_mesh_size, fem.outer_radius",
}


@dataclass(frozen=True)
class Stage:
    """One stage of a run: whether it runs, why, and an estimated cost."""

    name: str
    runs: bool
    reason: str
    seconds: float = 0.0
    memory: float = 0.0  # estimated peak bytes (rough)


@dataclass(frozen=True)
class Plan:
    """What a run of a scene will do."""

    scene: Scene
    material: FiberMaterial
    stages: tuple[Stage, ...]
    sizes: dict[str, int]
    notes: tuple[str, ...] = ()
    #: what the plan found suspicious but not impossible (a head mesh at an implausible scale,
    #: mesh defects); ``summary.json`` ``warnings`` and the terminal repeat them
    warnings: tuple[str, ...] = ()

    @property
    def seconds(self) -> float:
        """Estimated total cost, s (rough)."""
        return sum(s.seconds for s in self.stages if s.runs)

    @property
    def memory(self) -> float:
        """Estimated peak memory, bytes (rough): every running stage's arrays held at once."""
        return sum(s.memory for s in self.stages if s.runs)

    def stage(self, name: str) -> Stage:
        """The stage called `name`."""
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(name)

    def format(self) -> str:
        """The plan as text (``hairfield check``)."""
        sc = self.scene
        m = self.material
        lines = [f"scene: {sc.source}", "", "sizes:"]
        for k, v in self.sizes.items():
            lines.append(f"  {k:<22} {v:,}")
        lines += [
            "",
            f"material at {sc.environment.humidity * 100:.0f} % RH, {sc.environment.temperature - 273.15:.0f} degC:",
            f"  E = {m.youngs_modulus / 1e9:.3g} GPa, G = {m.shear_modulus / 1e9:.3g} GPa, "
            f"d = {m.diameter * 1e6:.3g} um, mass = {m.linear_mass * 1e7:.3g} ug/cm",
            "",
            "stages:",
        ]
        for s in self.stages:
            mark = "run " if s.runs else "skip"
            cost = f"  ~{format_seconds(s.seconds)}" if s.runs and s.seconds > 0 else ""
            cost += f", ~{_fmt_bytes(s.memory)}" if s.runs and s.memory > 0 else ""
            lines.append(f"  [{mark}] {s.name:<14} {s.reason}{cost}")
        lines += ["", f"estimated cost: ~{format_seconds(self.seconds)} (rough, 2 cores), "
                  f"memory ~{_fmt_bytes(self.memory)}"]
        for n in self.notes:
            lines.append(f"note: {n}")
        for w in self.warnings:
            lines.append(f"warning: {w}")
        return "\n".join(lines)


def format_seconds(s: float) -> str:
    """A duration for people: ms below 1 s, s below 2 min, min below 2 h, else h."""
    if s < 1:
        return f"{s * 1000:.0f} ms"
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def _fmt_bytes(b: float) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= size:
            return f"{b / size:.3g} {unit}"
    return f"{b:.0f} B"


def parse_memory(text: str) -> float:
    """Bytes from ``"4GB"``, ``"512 MiB"``, ``"2e9"`` (``--max-memory``); SceneError if it does not parse."""
    import re

    from hairfield.errors import SceneError

    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?\d{1,3})?)\s*([kKMGT]?)(i?)B?\s*", str(text))
    if m is None:
        raise SceneError("--max-memory", text, 'expected a size such as "4GB", "512 MiB" or 2e9 (bytes)')
    power = " kMGT".index(m.group(2).upper() if m.group(2) else " ")
    value = float(m.group(1)) * (1024.0 if m.group(3) else 1000.0) ** power
    if not (value > 0 and value < 1e18):
        raise SceneError("--max-memory", text, "must be a positive size below 1 EB")
    return value


def _with_memory(stages: list[Stage], sc: Scene, sizes: dict[str, int]) -> list[Stage]:
    """The stages with their memory estimates (constants above; rough)."""
    import dataclasses
    import re

    blocks = 0
    if sc.charged and sc.solver.coupling in ("newton", "lbfgs", "auto"):
        from hairfield.charged.equilibrium import NEWTON_AUTO_MEMORY
        from hairfield.charged.newton import block_bytes
        from hairfield.machine import machine_memory

        blocks = block_bytes(sizes["fibers"], sizes["segments per fiber"])  # the coupled solver's Hessian blocks
        if sc.solver.coupling == "auto" and blocks > NEWTON_AUTO_MEMORY * machine_memory():
            blocks = 0  # auto finishes without them (equilibrium.newton_fits)
        if blocks:
            key = "block entries (if the split stalls)" if sc.solver.coupling == "auto" else "block entries"
            sizes[key] = blocks // 8
    mem = {
        "equilibrium": ROD_BYTES_PER_NODE * sizes["nodes"] + blocks,
        "head": SDF_BYTES_PER_POINT * sizes.get("distance grid points", 0),
        "coulomb": COULOMB_BYTES_PER_TRACER * sizes.get("tracers", 0),
        "field map": GRID_BYTES_PER_POINT * sizes.get("grid points", 0),
    }
    out = []
    for s in stages:
        b = float(mem.get(s.name, 0))
        if s.name == "fem" and s.runs:
            m = re.search(r"~([\d,]+) cells", s.reason)  # fem_stage.plan_stage states its estimate
            if m:
                sizes["FEM cells (estimate)"] = int(m.group(1).replace(",", ""))
                b = float(FEM_BYTES_PER_CELL * sizes["FEM cells (estimate)"])
        out.append(dataclasses.replace(s, memory=b))
    return out


def check_memory(p: Plan, limit: float | None = None) -> None:
    """Refuse a plan whose memory estimate exceeds `limit` (default: `machine_memory`).

    Raises
    ------
    SceneError
        Naming the keys of the largest stage, its estimate and the limit.
    """
    from hairfield.errors import SceneError

    limit = machine_memory() if limit is None else float(limit)
    if p.memory <= limit:
        return
    big = max((s for s in p.stages if s.runs), key=lambda s: s.memory)
    raise SceneError(MEMORY_KEYS.get(big.name, big.name), f"~{_fmt_bytes(p.memory)}",
                     f"the run would need about {_fmt_bytes(p.memory)} of memory ({big.name} stage "
                     f"~{_fmt_bytes(big.memory)}), more than the {_fmt_bytes(limit)} "
                     "available (machine memory, or --max-memory); make these smaller")


#: the built-in scene of ``hairfield run`` with no SCENE (and ``make demo``): the paper's charged
#: curly tress, the patent's fieldmeter probe 12 cm from it, its FEM cross-check and a field map
DEFAULT_SCENE = "tress_charged"


def resolve_scene(scene: Any = None) -> Scene:
    """A Scene from None (the built-in default, `DEFAULT_SCENE`), a path, a mapping or a Scene."""
    if scene is None:
        return load_scene(builtin_scene_path(DEFAULT_SCENE))
    return load_scene(scene)


def output_files(sc: Scene, *, head: bool = False, fem: bool = False, fem_vtx: bool = True) -> list[str]:
    """The files a run of `sc` writes, relative to its output folder (docs/outputs.md).

    `head`, `fem`: those stages run (``head.vtp``, ``fem/``); `fem_vtx`: DOLFINx has ADIOS2 (the FEM's
    ``potential.bp`` at degree > 1). ``hairfield check`` lists these; the runner records
    the files it wrote in ``summary.json`` ``files``, and a test holds the two equal.
    """
    files = ["summary.json", "fibers.npz"]
    o = sc.output
    if o.vtp:
        files.append("fibers.vtp")
        if head:
            files.append("head.vtp")
    if o.png:
        files.append("fibers.png")
        if o.render_3d:
            from hairfield.io.render3d import offscreen_available  # pyvista only when it runs

            if offscreen_available()[0]:  # probed once per process; else the run skips it (logged)
                files.append("fibers_3d.png")
    if o.usd:
        files.append("fibers.usd")
    if sc.charged:
        files.append("tracers.npz")
        if o.vtp:
            files.append("tracers.vtp")
        if o.grid is not None:
            files.append("field.vti")
            if o.png:
                files.append("field_slice.png")
    if fem and sc.fem is not None:
        files += ["fem/potential.xdmf", "fem/potential.h5", "fem/field.xdmf", "fem/field.h5", "fem/fields.vtu"]
        if fem_vtx and sc.fem.degree > 1:
            files.append("fem/potential.bp")
        if sc.fem.plane is not None:
            files.append("fem/plane.npz")
    return sorted(files)


def check_optional_outputs(sc: Scene) -> None:
    """Refuse, before any work, an output whose optional package is missing (``[output] usd``: usd-core).

    Raises
    ------
    SceneError
        Naming the key, its value and what to install or set.
    """
    import importlib.util

    from hairfield.errors import SceneError

    if sc.output.usd and importlib.util.find_spec("pxr") is None:
        raise SceneError("output.usd", True, "needs usd-core, which is not installed: pip install 'hairfield[usd]', "
                         "or set usd = false")


#: the caps of generated hair (scene.Hair.count, scene.Hair.segments), which groom files obey too
MAX_FIBERS, MAX_SEGMENTS = 10_000_000, 100_000


def _groom_sizes(hair: Any) -> tuple[int, int]:
    """(fibers, segments per fiber) of a groom file; a bad file or size is a SceneError naming ``hair.path``."""
    from hairfield.errors import SceneError
    from hairfield.io.groom import HairFileError, read

    try:
        strands = read(hair.path, units=hair.units, up_axis=hair.up_axis, scale=hair.scale)
    except HairFileError as err:
        raise SceneError("hair.path", str(hair.path), str(err)) from err
    longest = float(strands.lengths().max())
    if not longest > 0:
        raise SceneError("hair.path", str(hair.path), "every strand has zero length")
    spacing = hair.node_spacing if hair.node_spacing is not None else 1.0 / 300.0
    segs = hair.segments or max(2, int(round(longest / spacing)))
    if strands.n_strands > MAX_FIBERS:
        raise SceneError("hair.path", str(hair.path), f"{strands.n_strands:,} strands; at most {MAX_FIBERS:,}, "
                         "as for hair.count")
    if segs > MAX_SEGMENTS:
        raise SceneError("hair.node_spacing", spacing, f"gives {segs:,} segments for the longest strand "
                         f"({longest:g} m); at most {MAX_SEGMENTS:,}, as for hair.segments")
    return strands.n_strands, segs


def plan(scene: Any = None, *, max_memory: float | None = None) -> Plan:
    """Validate a scene and say what a run will do, without doing it.

    Parameters
    ----------
    scene : path, mapping, Scene or None
        None runs the built-in default (the paper's curly tress).
    max_memory : float, optional
        Bytes a run may use (default: the machine's memory, `machine_memory`); a scene
        whose estimate exceeds it is refused with a SceneError (`check_memory`).
    """
    sc = resolve_scene(scene)
    check_optional_outputs(sc)
    mat = from_scene(sc.environment.humidity, sc.material)
    hair = sc.hair
    fibers = 1 if hair.layout == "single" else hair.count
    segs = hair.n_segments
    if hair.layout == "file" and hair.path is not None:
        fibers, segs = _groom_sizes(hair)
    sizes = {"fibers": fibers, "segments per fiber": segs, "nodes": fibers * (segs + 1), "unknowns": fibers * segs * 3}
    notes = []
    if abs(sc.environment.temperature - 298.15) > 0.5:
        notes.append(
            f"temperature {sc.environment.temperature - 273.15:.1f} degC: the material model is the 25 degC "
            "isotherm; the temperature is recorded but does not change the material"
        )
    stages = [
        Stage("material", True, f"humidity model at {sc.environment.humidity * 100:.0f} % RH"
              + (" with [material] overrides"
                 if any(getattr(sc.material, k) for k in ("youngs_modulus", "shear_modulus", "density", "diameter"))
                 else "")),
        Stage("layout", True, f"layout = {hair.layout!r}: {fibers} fiber(s), {segs} segments, "
              f"{'helical' if hair.curl else 'straight'} rest shape"),
    ]
    from hairfield.pipeline.head_stage import plan_stage as _head_plan  # numpy only: no igl until the run

    stages.append(Stage("head", *_head_plan(sc)))
    warns = check_head_mesh(sc) if stages[-1].runs else []
    if stages[-1].runs and sc.head is not None:
        sizes["distance grid points"] = sc.head.sdf_resolution**3
    if sc.charged:
        assert sc.charge is not None
        ntr = int(fibers * max(1, round(sc.charge.tracer_density * hair.length)))
        sizes["tracers"] = ntr
        from hairfield.coulomb.engine import choose_method, estimate_seconds

        cl = sc.coulomb
        how = choose_method(ntr, ntr, cl.tolerance) if cl.method == "auto" else cl.method
        stages.append(Stage("coulomb", True, f"{ntr:,} tracer charges, field at the tracers by {how!r} "
                            f"(method = {cl.method!r}, tolerance {cl.tolerance:g}) on the final nodes",
                            estimate_seconds(ntr, ntr, cl.method, cl.tolerance)))
    else:
        why = "no [charge] section" if sc.charge is None else "charge.line_density = 0"
        stages.append(Stage("coulomb", False, f"{why}: no tracers, no Coulomb forces"))
    g = np.linalg.norm(sc.environment.gravity)
    eq_cost = ROD_SECONDS_PER_JOINT_EVAL * fibers * segs * ROD_TYPICAL_EVALS + 0.05
    eq_why = f"rods under gravity {g:.3g} m/s^2" if g else "rods, gravity off"
    if any(s.name == "head" and s.runs for s in stages):
        from hairfield.loads.barrier import CONTACT_EVALS

        eq_cost = ROD_SECONDS_PER_JOINT_EVAL * fibers * segs * CONTACT_EVALS + 0.05
        eq_why += ", head contact barrier"
    if sc.charged:
        assert sc.charge is not None
        from hairfield.coulomb.engine import choose_method, estimate_seconds

        ntr = sizes.get("tracers", fibers)
        how = choose_method(ntr, ntr, sc.coulomb.tolerance) if sc.coulomb.method == "auto" else sc.coulomb.method
        # the split coupling needs a handful of full evaluations at the paper's charge (charged.py)
        n_eval = CHARGED_TYPICAL_EVALS * sc.charge.steps
        eq_cost += n_eval * estimate_seconds(ntr, ntr, how)
        eq_why += (f", Coulomb forces ({sc.solver.coupling} coupling, about {n_eval} {how!r} evaluations"
                   + (f", {sc.charge.steps} charging steps)" if sc.charge.steps > 1 else ")"))
    stages.append(Stage("equilibrium", True, eq_why, eq_cost))
    stages.extend(_field_stages(sc, sizes))
    from hairfield.pipeline.fem_stage import plan_stage as _fem_plan  # numpy only: no gmsh, no DOLFINx

    stages.append(Stage("fem", *_fem_plan(sc)))
    runs = {s.name for s in stages if s.runs}
    stages.append(Stage("write", True, ", ".join(output_files(sc, head="head" in runs, fem="fem" in runs)),
                        0.01 * fibers * segs / 3e4))
    p = Plan(sc, mat, tuple(_with_memory(stages, sc, sizes)), sizes, tuple(notes), tuple(warns))
    check_memory(p, max_memory)
    if _bare_charges(sc) and hair.layout != "scalp":  # scalp roots need the head's field: checked in the run
        from hairfield.pipeline.layouts import system_for_scene

        check_coincident_tracers(sc, system_for_scene(sc, mat)[1])
    return p


#: a head's largest extent outside this range (m) is implausible: a head is ~10-30 cm across
HEAD_EXTENT = (0.08, 0.5)


def check_head_mesh(sc: Scene) -> list[str]:
    """Read and check ``[head] mesh`` before any work; the warnings it deserves.

    Runs `hairfield.head.model.read_mesh` and `check_mesh` (milliseconds for a head mesh;
    no distance field). A file that cannot be read, is empty, has no triangles, only
    degenerate ones or encloses no volume is refused; a head whose largest extent is
    outside `HEAD_EXTENT` (a mesh in millimetres read as metres is 1000x too large) and the
    mesh's repaired or tolerated defects (`HeadMeshWarning`) are warnings.

    Raises
    ------
    SceneError
        On ``head.mesh``, naming the file and the problem.
    """
    import warnings

    from hairfield.errors import SceneError
    from hairfield.head.model import HeadMeshError, check_mesh, read_mesh

    hs = sc.head
    if hs is None or hs.mesh is None:
        return []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            v, f = read_mesh(hs.mesh, units=hs.units)
            v, f, report = check_mesh(v, f, name=str(hs.mesh))
        except HeadMeshError as err:
            raise SceneError("head.mesh", str(hs.mesh), str(err)) from err
    extent = float(np.ptp(v, axis=0).max())
    if not report.volume > 1e-6 * extent**3:
        raise SceneError("head.mesh", str(hs.mesh), f"the surface encloses no volume ({report.volume:.3g} m^3 "
                         f"for {extent:.3g} m across): flat or degenerate, not a head")
    out = [f"head.mesh: {w.message}" for w in caught if issubclass(w.category, UserWarning)]
    lo, hi = HEAD_EXTENT
    if not lo <= extent <= hi:
        out.append(f"head.mesh: the head is {extent:.3g} m across (largest extent, head.units = {hs.units!r}); "
                   f"a head is about 10-30 cm: are the file's units right?")
    return out


#: tracers closer than this (m) with bare 1/r (``[coulomb] regularisation = 0``) are refused
COINCIDENT_DISTANCE = 1e-9


def _bare_charges(sc: Scene) -> bool:
    return sc.charged and sc.coulomb.regularisation == 0.0


def check_coincident_tracers(sc: Scene, system: Any) -> None:
    """Refuse bare 1/r charges that coincide: two tracers of the rest state closer than `COINCIDENT_DISTANCE`.

    With ``[coulomb] regularisation = 0`` the pair's force is unbounded (1e-12 m apart:
    a field of 1e12 V/m) and dominates every residual. Identical fibers, fibers a
    nanometre apart, a groom file with a strand twice. The plan checks the rest state
    of generated and groom hair; the run checks scalp hair once its roots are placed.

    Raises
    ------
    SceneError
        On ``coulomb.regularisation``, with the distance and the fibers.
    """
    if not _bare_charges(sc):
        return
    assert sc.charge is not None
    from scipy.spatial import cKDTree

    from hairfield.charged.tracers import tracer_map_for_system
    from hairfield.errors import SceneError

    nodes, _ = system.positions(system.rest_theta)
    tm = tracer_map_for_system(system, line_density=sc.charge.line_density, tracer_density=sc.charge.tracer_density)
    pos = tm.positions(nodes)
    pairs = cKDTree(pos).query_pairs(COINCIDENT_DISTANCE, output_type="ndarray")
    if len(pairs):
        i, j = pairs[0]
        d = float(np.linalg.norm(pos[i] - pos[j]))
        raise SceneError("coulomb.regularisation", 0.0,
                         f"{len(pairs):,} tracer pair(s) closer than {COINCIDENT_DISTANCE:g} m in the rest state "
                         f"(fibers {int(tm.fiber[i])} and {int(tm.fiber[j])}: {d:.3g} m apart): bare 1/r is "
                         "singular there; set a regularisation (default 5e-5 m) or separate the fibers")


def _field_stages(sc: Scene, sizes: dict[str, int]) -> list[Stage]:
    """The probes and field map stages of the plan (they need charge to run)."""
    from hairfield.coulomb.engine import choose_method, estimate_seconds

    cl = sc.coulomb
    ntr = sizes.get("tracers", 0)
    out = []
    if not sc.probes:
        out.append(Stage("probes", False, "no [[probe]] points"))
    elif not sc.charged:
        out.append(Stage("probes", False, f"{len(sc.probes)} probe(s) but no charge: the field is zero"))
    else:
        how = choose_method(ntr, len(sc.probes), cl.tolerance, targets=True) if cl.method == "auto" else cl.method
        out.append(Stage("probes", True, f"{len(sc.probes)} probe(s) by {how!r}",
                         estimate_seconds(ntr, len(sc.probes), cl.method, cl.tolerance, targets=True)))
    grid = sc.output.grid
    if grid is None:
        out.append(Stage("field map", False, "no [output] grid"))
    elif not sc.charged:
        out.append(Stage("field map", False, "[output] grid but no charge: the field is zero"))
    else:
        npts = grid.resolution**3
        sizes["grid points"] = npts
        how = choose_method(ntr, npts, cl.tolerance, targets=True) if cl.method == "auto" else cl.method
        out.append(Stage("field map", True, f"{grid.resolution}^3 = {npts:,} grid points by {how!r}: "
                         "field.vti, field_slice.png",
                         estimate_seconds(ntr, npts, cl.method, cl.tolerance, targets=True)))
    return out
