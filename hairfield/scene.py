"""Scene files: one TOML schema, validated in one place before any work starts.

Every section is a frozen dataclass whose fields carry their own parser in the field
metadata, so the schema, the defaults and the checks live side by side. Quantities may
carry units as strings ("30 cm"); they are converted to SI here (`hairfield.units`) and
nowhere else. Errors name the dotted key, the value and what is allowed
(`hairfield.errors.SceneError`).

The schema is documented in ``docs/scene.md``; keep the two in step.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hairfield.errors import NotImplementedYetError, SceneError
from hairfield.units import parse_quantity

Parser = Callable[[object, str, "_Context"], Any]

# Sections whose feature is not built yet: a scene that uses them is rejected with
# "not implemented yet" instead of being silently ignored. Feature work removes
# names from here as it lands.
NOT_IMPLEMENTED_SECTIONS: set[str] = set()


@dataclass
class _Context:
    base_dir: Path


# --------------------------------------------------------------------------- parsers
#: the dimension of each quantity and vector parser (`hairfield.units.DIMENSIONS`), for `schema_rows`
PARSER_DIMENSIONS: dict[Parser, str] = {}
def quantity(
    dimension: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> Parser:
    """Parser of a scalar quantity with a dimension and optional bounds (SI)."""

    def parse(value: object, key: str, ctx: _Context) -> float:
        x = parse_quantity(value, dimension, key=key)
        _check_bounds(x, value, key, gt=gt, ge=ge, lt=lt, le=le)
        return x

    PARSER_DIMENSIONS[parse] = dimension
    return parse


def _check_bounds(
    x: float,
    value: object,
    key: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> None:
    parts = []
    ok = True
    if gt is not None:
        parts.append(f"> {gt:g}")
        ok &= x > gt
    if ge is not None:
        parts.append(f">= {ge:g}")
        ok &= x >= ge
    if lt is not None:
        parts.append(f"< {lt:g}")
        ok &= x < lt
    if le is not None:
        parts.append(f"<= {le:g}")
        ok &= x <= le
    if not ok:
        raise SceneError(key, value, f"out of range: must be {' and '.join(parts)} (SI units)")


def integer(*, ge: int | None = None, le: int | None = None) -> Parser:
    """Parser of an integer with optional inclusive bounds."""

    def parse(value: object, key: str, ctx: _Context) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise SceneError(key, value, "expected an integer")
        assert isinstance(value, int)
        if (ge is not None and value < ge) or (le is not None and value > le):
            lo = "" if ge is None else f">= {ge}"
            hi = "" if le is None else f"<= {le}"
            raise SceneError(key, value, f"out of range: must be {' and '.join(p for p in (lo, hi) if p)}")
        return value

    return parse


def choice(*options: str, not_implemented: tuple[str, ...] = ()) -> Parser:
    """Parser of a string from a fixed set; some options may be 'not implemented yet'."""

    def parse(value: object, key: str, ctx: _Context) -> str:
        if not isinstance(value, str) or value not in options:
            raise SceneError(key, value, f"must be one of {', '.join(repr(o) for o in options)}")
        if value in not_implemented:
            raise NotImplementedYetError(key, value)
        return value

    return parse


def boolean() -> Parser:
    """Parser of a TOML boolean."""

    def parse(value: object, key: str, ctx: _Context) -> bool:
        if not isinstance(value, bool):
            raise SceneError(key, value, "expected true or false")
        return value

    return parse


def string() -> Parser:
    """Parser of a non-empty string."""

    def parse(value: object, key: str, ctx: _Context) -> str:
        if not isinstance(value, str) or not value:
            raise SceneError(key, value, "expected a non-empty string")
        return value

    return parse


def existing_path() -> Parser:
    """Parser of a path to an existing file, relative to the scene file's folder."""

    def parse(value: object, key: str, ctx: _Context) -> Path:
        if not isinstance(value, str) or not value:
            raise SceneError(key, value, "expected a file path")
        p = Path(value).expanduser()
        if not p.is_absolute():
            p = ctx.base_dir / p
        if not p.is_file():
            raise SceneError(key, value, f"file not found (looked for {p})")
        return p.resolve()

    return parse


#: the size range of a direction vector (its square must stay a normal float64)
MIN_DIRECTION_NORM, MAX_DIRECTION_NORM = 1e-100, 1e100


def vector(dimension: str, n: int = 3, *, nonzero: bool = False, positive: bool = False) -> Parser:
    """Parser of an n-vector of quantities ([x, y, z] with a unit per entry or bare SI)."""

    def parse(value: object, key: str, ctx: _Context) -> tuple[float, ...]:
        if not isinstance(value, list | tuple) or len(value) != n:
            raise SceneError(key, value, f"expected a list of {n} values")
        out = tuple(parse_quantity(v, dimension, key=f"{key}[{i}]") for i, v in enumerate(value))
        if nonzero and not any(out):
            raise SceneError(key, value, "must not be the zero vector")
        if nonzero:  # a direction: v / |v| and v . v must not underflow or overflow (issue 23)
            sq = math.fsum(v * v for v in out)
            if not (MIN_DIRECTION_NORM**2 <= sq <= MAX_DIRECTION_NORM**2):
                raise SceneError(key, value, f"cannot be normalised reliably (|v| = {math.sqrt(sq):.3g}); give a "
                                 f"direction with {MIN_DIRECTION_NORM:g} <= |v| <= {MAX_DIRECTION_NORM:g}, "
                                 "e.g. [0, 0, -1]")
        if positive and not all(v > 0 for v in out):
            raise SceneError(key, value, "every entry must be > 0")
        return out

    PARSER_DIMENSIONS[parse] = dimension
    return parse


def gravity_parser() -> Parser:
    """Gravity: a vector in m/s^2, or a magnitude acting along -z (0 switches it off)."""
    vec = vector("acceleration")

    def parse(value: object, key: str, ctx: _Context) -> tuple[float, float, float]:
        if isinstance(value, list | tuple):
            g = vec(value, key, ctx)
            return (g[0], g[1], g[2])
        mag = parse_quantity(value, "acceleration", key=key)
        if mag < 0:
            raise SceneError(key, value,
                             "a magnitude must be >= 0 (it acts along -z); give a vector for other directions")
        return (0.0, 0.0, -mag)

    PARSER_DIMENSIONS[parse] = "acceleration"
    return parse


def table(cls: type) -> Parser:
    """Parser of a nested table into the dataclass `cls`."""

    def parse(value: object, key: str, ctx: _Context) -> Any:
        if not isinstance(value, Mapping):
            raise SceneError(key, value, "expected a table, e.g. {radius = \"5 mm\", pitch = \"2 cm\"}")
        return _parse_dataclass(cls, value, key, ctx)

    return parse


def spec(parser: Parser, doc: str) -> dict[str, Any]:
    """Field metadata: the parser and a one-line description (used by docs and errors)."""
    return {"parse": parser, "doc": doc}


def _parse_dataclass(cls: type, raw: Mapping[str, Any], prefix: str, ctx: _Context) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls) if "parse" in f.metadata}
    unknown = [k for k in raw if k not in fields]
    if unknown:
        k = unknown[0]
        raise SceneError(f"{prefix}.{k}", raw[k], f"unknown key; allowed keys of [{prefix}]: {', '.join(fields)}")
    values = {}
    for name, f in fields.items():
        if name in raw:
            values[name] = f.metadata["parse"](raw[name], f"{prefix}.{name}", ctx)
    return cls(**values)


# --------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class Curl:
    """Helical rest shape of every fiber (paper Sec. 4: the curly tress)."""

    radius: float = field(default=5e-3, metadata=spec(quantity("length", gt=0), "helix radius"))
    pitch: float = field(
        default=2e-2, metadata=spec(quantity("length", gt=0), "rise per turn along the fiber direction")
    )
    handedness: str = field(default="right", metadata=spec(choice("right", "left"), "right- or left-handed helix"))


@dataclass(frozen=True)
class Hair:
    """``[hair]``: where the fibers grow and their rest shape."""

    layout: str = field(
        default="tress",
        metadata=spec(choice("single", "tress", "scalp", "file"), "how roots are placed"),
    )
    count: int = field(default=300, metadata=spec(integer(ge=1, le=10_000_000), "number of fibers"))
    length: float = field(default=0.30, metadata=spec(quantity("length", gt=0, le=10.0), "fiber length"))
    segments: int | None = field(default=None, metadata=spec(integer(ge=2, le=100_000), "segments per fiber"))
    node_spacing: float | None = field(
        default=None, metadata=spec(quantity("length", gt=0), "node spacing (alternative to segments)")
    )
    root: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=spec(vector("length"), "root point (single) or tress centre")
    )
    direction: tuple[float, float, float] = field(
        default=(0.0, 0.0, -1.0), metadata=spec(vector("dimensionless", nonzero=True), "root direction (normalised)")
    )
    cross_section: tuple[float, float] = field(
        default=(5e-3, 2.5e-3), metadata=spec(vector("length", 2, positive=True), "tress cross-section semi-axes")
    )
    curl: Curl | None = field(default=None, metadata=spec(table(Curl), "helical rest shape; absent = straight"))
    seed: int = field(default=0, metadata=spec(integer(ge=0), "seed of the root layout and curl phases"))
    region: str = field(
        default="half",
        metadata=spec(choice("half", "full"),
                      "scalp region (layout = \"scalp\"): the paper's half scalp or a full hairline"),
    )
    comb_direction: tuple[float, float, float] | None = field(
        default=None,
        metadata=spec(vector("dimensionless", nonzero=True),
                      "scalp roots tilt towards this direction; absent = along the normal"),
    )
    comb_angle: float = field(
        default=math.radians(60.0),
        metadata=spec(quantity("dimensionless", ge=0, le=math.pi / 2),
                      "tilt of scalp roots from the normal, e.g. \"60 deg\""),
    )
    path: Path | None = field(
        default=None,
        metadata=spec(existing_path(), "strand file (layout = \"file\"): .hair, .data, .ply or USD (.usda/.usdc/.usd)")
    )
    units: str = field(default="m", metadata=spec(choice("m", "cm", "mm", "um"), "units of the strand file"))
    up_axis: str = field(
        default="z",
        metadata=spec(choice("z", "y"), "up axis of the strand file; \"y\" (y-up tools) is rotated to z up"),
    )
    scale: float = field(
        default=1.0,
        metadata=spec(quantity("dimensionless", gt=0, le=1e6), "multiplies the strand file's positions (after units)"),
    )

    @property
    def n_segments(self) -> int:
        """Number of segments per fiber (from `segments`, `node_spacing`, or about 3 per cm)."""
        if self.segments is not None:
            return self.segments
        spacing = self.node_spacing if self.node_spacing is not None else 1.0 / 300.0
        return max(2, int(round(self.length / spacing)))


@dataclass(frozen=True)
class Environment:
    """``[environment]``: relative humidity, temperature and gravity."""

    humidity: float = field(
        default=0.65, metadata=spec(quantity("dimensionless", ge=0, le=1), "relative humidity, 0..1 or \"65 %\"")
    )
    temperature: float = field(
        default=298.15,
        metadata=spec(quantity("temperature", ge=273.15, le=323.15),
                      "temperature (the material model is the 25 degC isotherm)"),
    )
    gravity: tuple[float, float, float] = field(
        default=(0.0, 0.0, -9.81), metadata=spec(gravity_parser(), "vector in m/s^2, or a magnitude along -z; 0 = off")
    )


@dataclass(frozen=True)
class Material:
    """``[material]``: overrides of the humidity model (absent keys follow the humidity)."""

    youngs_modulus: float | None = field(
        default=None, metadata=spec(quantity("pressure", gt=0, le=1e12), "Young's modulus E")
    )
    shear_modulus: float | None = field(
        default=None, metadata=spec(quantity("pressure", gt=0, le=1e12), "torsion (shear) modulus G")
    )
    density: float | None = field(
        default=None, metadata=spec(quantity("density", gt=0, le=1e5), "mass density (with absorbed water)")
    )
    diameter: float | None = field(
        default=None, metadata=spec(quantity("length", gt=0, le=1e-2), "mean fiber diameter")
    )
    ellipticity: float = field(
        default=1.0,
        metadata=spec(quantity("dimensionless", ge=1, le=5), "major/minor axis ratio of the fiber cross-section"),
    )


@dataclass(frozen=True)
class Charge:
    """``[charge]``: tracer charges along every fiber (paper Sec. 2.2)."""

    line_density: float = field(default=0.0, metadata=spec(quantity("line_charge"), "charge per length of fiber"))
    tracer_density: float = field(
        default=330.0, metadata=spec(quantity("inverse_length", gt=0, le=1e6), "tracers per metre of fiber")
    )
    steps: int = field(default=1, metadata=spec(integer(ge=1, le=1000), "charging steps"))


@dataclass(frozen=True)
class Head:
    """``[head]``: the head and its signed distance field (paper Sec. 2.4)."""

    shape: str = field(default="parametric", metadata=spec(choice("parametric", "ellipsoid", "none"), "head geometry"))
    semi_axes: tuple[float, float, float] = field(
        default=(0.075, 0.095, 0.115), metadata=spec(vector("length", positive=True), "ellipsoid semi-axes")
    )
    center: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata=spec(vector("length"), "head centre"))
    mesh: Path | None = field(default=None, metadata=spec(existing_path(), "triangle mesh file (meshio)"))
    units: str = field(default="m", metadata=spec(choice("m", "cm", "mm", "um"), "units of the mesh file"))
    surface_charge: float = field(default=0.0, metadata=spec(quantity("charge"), "scalp charge Q_S of eq. (8)"))
    sdf_resolution: int = field(default=128, metadata=spec(integer(ge=8, le=1024), "distance grid points per axis"))
    min_distance: float = field(
        default=1e-3, metadata=spec(quantity("length", gt=0), "eq. (8) is capped below this distance")
    )
    contact_layer: float = field(
        default=5e-3,
        metadata=spec(quantity("length", gt=0, le=0.05), "thickness of the contact barrier above the surface"),
    )
    contact_stiffness: float | None = field(
        default=None,
        metadata=spec(quantity("stiffness", gt=0), "barrier stiffness per node, N/m; absent = from the hair's weight"),
    )


@dataclass(frozen=True)
class Coulomb:
    """``[coulomb]``: which engine evaluates the Coulomb field, and how accurately."""

    method: str = field(
        default="auto", metadata=spec(choice("auto", "direct", "mixed", "tree", "fmm"), "Coulomb engine")
    )
    tolerance: float = field(default=1e-6, metadata=spec(quantity("dimensionless", gt=0, lt=1), "relative field error"))
    regularisation: float = field(
        default=5e-5,
        metadata=spec(quantity("length", ge=0, le=1e-2),
                      "radius of the charged ball each tracer stands for (0 = bare 1/r)"),
    )


@dataclass(frozen=True)
class Solver:
    """``[solver]``: the equilibrium minimisation."""

    tolerance: float = field(
        default=1e-7, metadata=spec(quantity("dimensionless", gt=0, lt=1), "relative torque residual at convergence")
    )
    max_iterations: int = field(default=2000, metadata=spec(integer(ge=1, le=10_000_000), "iteration limit"))
    method: str = field(default="lbfgs", metadata=spec(choice("lbfgs"), "minimiser"))
    coupling: str = field(
        default="auto",
        metadata=spec(choice("auto", "monolithic", "staggered", "split", "newton", "lbfgs"), "Coulomb-rod coupling"),
    )
    near_radius: float = field(
        default=2e-3,
        metadata=spec(quantity("length", gt=0, le=0.1), "split coupling: close pairs kept exact within this"),
    )
    max_outer: int = field(default=50, metadata=spec(integer(ge=1, le=10_000), "outer iterations (staggered, split)"))
    relaxation: float = field(
        default=1.0,
        metadata=spec(quantity("dimensionless", gt=0, le=1), "staggered: under-relaxation of the force update"),
    )


@dataclass(frozen=True)
class Probe:
    """``[[probe]]``: a point where potential and field are reported."""

    name: str = field(default="", metadata=spec(string(), "probe name"))
    position: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=spec(vector("length"), "probe position")
    )
    from_surface: float | None = field(
        default=None,
        metadata=spec(quantity("length", ge=0), "instead of position: this far beyond the fibers along `along`"),
    )
    along: tuple[float, float, float] = field(
        default=(0.0, 1.0, 0.0),
        metadata=spec(vector("dimensionless", nonzero=True), "direction of a from_surface probe"),
    )

    @property
    def relative(self) -> bool:
        """Whether the position is placed relative to the fibers once they have settled."""
        return self.from_surface is not None


@dataclass(frozen=True)
class FemPlane:
    """``[fem] plane``: a square field-map patch of the FEM solve."""

    center: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata=spec(vector("length"), "patch centre"))
    normal: tuple[float, float, float] = field(
        default=(0.0, 1.0, 0.0), metadata=spec(vector("dimensionless", nonzero=True), "patch normal")
    )
    width: float = field(default=0.04, metadata=spec(quantity("length", gt=0), "side of the square patch"))
    resolution: int = field(default=9, metadata=spec(integer(ge=2, le=512), "grid points per side"))


@dataclass(frozen=True)
class Fem:
    """``[fem]``: the finite-element field solve (an empty section = on with defaults)."""

    degree: int = field(default=2, metadata=spec(integer(ge=1, le=3), "Lagrange degree"))
    outer_radius: float | None = field(
        default=None, metadata=spec(quantity("length", gt=0), "radius of the air sphere")
    )
    head: str = field(
        default="transparent",
        metadata=spec(choice("transparent", "grounded", "potential", "floating"), "head condition"),
    )
    head_potential: float = field(
        default=0.0, metadata=spec(quantity("potential"), "head potential (head = potential)")
    )
    head_charge: float = field(default=0.0, metadata=spec(quantity("charge"), "head total charge (head = floating)"))
    mesh_size: float | None = field(
        default=None, metadata=spec(quantity("length", gt=0), "mesh size near the charges (default 1 cm)")
    )
    probe_mesh_size: float | None = field(
        default=None,
        metadata=spec(quantity("length", gt=0), "mesh size at the probes and over the plane (default 2.5 mm)"),
    )
    grading: float | None = field(
        default=None,
        metadata=spec(quantity("dimensionless", gt=0, le=2),
                      "growth of the mesh size per metre from the fine regions (0.25)"),
    )
    boundary: str = field(
        default="robin",
        metadata=spec(choice("robin", "coulomb", "dirichlet"),
                      "outer boundary: robin (exact for a monopole), coulomb (Robin with the charges' free-space data) "
                      "or phi = 0"),
    )
    solver: str = field(default="cg", metadata=spec(choice("cg", "direct"), "linear solver: CG + GAMG, or LU"))
    field_space: str = field(default="P1", metadata=spec(choice("P1", "DG0"), "space of E in field.xdmf"))
    correct_equilibrium: bool = field(
        default=False,
        metadata=spec(boolean(), "add the conductor head's image forces (FEM correction) to the charged equilibrium"),
    )
    plane: FemPlane | None = field(
        default=None, metadata=spec(table(FemPlane), "a square field-map patch, meshed fine as a whole")
    )


@dataclass(frozen=True)
class Grid:
    """``[output] grid``: a field map on a regular grid around the fibers."""

    resolution: int = field(default=64, metadata=spec(integer(ge=2, le=512), "grid points per axis"))
    padding: float = field(default=0.02, metadata=spec(quantity("length", ge=0), "margin around the fibers"))


@dataclass(frozen=True)
class Output:
    """``[output]``: where and what to write."""

    directory: str = field(default="out", metadata=spec(string(), "output folder (CLI -o overrides)"))
    vtp: bool = field(default=True, metadata=spec(boolean(), "write fibers.vtp for ParaView"))
    png: bool = field(default=True, metadata=spec(boolean(), "write a PNG picture of the fibers"))
    usd: bool = field(
        default=False, metadata=spec(boolean(), "write fibers.usd: USD BasisCurves with widths, arc length and |E|")
    )
    render_3d: bool = field(
        default=False,
        metadata=spec(boolean(), "with png: also fibers_3d.png, a pyvista off-screen render (about 2-3.5 s; "
                      "skipped, and logged, without pyvista or an off-screen OpenGL)"),
    )
    grid: Grid | None = field(default=None, metadata=spec(table(Grid), "field map on a grid"))


@dataclass(frozen=True)
class Scene:
    """A validated scene: every section, SI units, defaults filled in.

    ``charge``, ``head``, ``coulomb`` and ``fem`` are ``None`` when the scene has no
    such section, so stages that the scene does not need are skipped.
    """

    hair: Hair = field(default_factory=Hair)
    environment: Environment = field(default_factory=Environment)
    material: Material = field(default_factory=Material)
    charge: Charge | None = None
    head: Head | None = None
    coulomb: Coulomb = field(default_factory=Coulomb)
    solver: Solver = field(default_factory=Solver)
    probes: tuple[Probe, ...] = ()
    fem: Fem | None = None
    output: Output = field(default_factory=Output)
    source: str = "<dict>"

    @property
    def charged(self) -> bool:
        """Whether the fibers carry charge (so the Coulomb stage runs)."""
        return self.charge is not None and self.charge.line_density != 0.0

    def replace(self, **changes: Any) -> Scene:
        """Return a copy with some sections replaced."""
        return dataclasses.replace(self, **changes)


_SECTIONS: dict[str, type] = {
    "hair": Hair,
    "environment": Environment,
    "material": Material,
    "charge": Charge,
    "head": Head,
    "coulomb": Coulomb,
    "solver": Solver,
    "fem": Fem,
    "output": Output,
}


def builtin_scene_path(name: str = "tress") -> Path:
    """Path of a scene file shipped with the package (``tress`` is the default)."""
    p = Path(__file__).parent / "scenes" / f"{name}.toml"
    if not p.is_file():
        names = sorted(q.stem for q in p.parent.glob("*.toml"))
        raise SceneError("scene", name, f"no such built-in scene; built-in: {', '.join(names)}")
    return p


def load_scene(source: str | Path | Mapping[str, Any] | Scene) -> Scene:
    """Read and validate a scene.

    Parameters
    ----------
    source : path, mapping or Scene
        A TOML file, an already-parsed mapping (same structure as the file), or a
        Scene (returned as is).

    Returns
    -------
    Scene
        The validated scene, SI units throughout.

    Raises
    ------
    SceneError
        On any invalid input: the message names the key, the value and what is allowed.
    """
    if isinstance(source, Scene):
        return source
    if isinstance(source, Mapping):
        return _from_mapping(source, _Context(Path.cwd()), "<dict>")
    path = Path(source)
    if not path.is_file():
        raise SceneError("scene", str(source), "file not found")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise SceneError("scene", str(source), f"not valid TOML: {err}") from err
    return _from_mapping(raw, _Context(path.resolve().parent), str(path))


def _from_mapping(raw: Mapping[str, Any], ctx: _Context, source: str) -> Scene:
    allowed = [*_SECTIONS, "probe"]
    values: dict[str, Any] = {}
    for name, body in raw.items():
        if name not in allowed:
            raise SceneError(name, body if not isinstance(body, Mapping) else "[...]",
                             "unknown section; allowed: "
                             f"{', '.join('[[probe]]' if a == 'probe' else f'[{a}]' for a in allowed)}")
        if name in NOT_IMPLEMENTED_SECTIONS:
            raise NotImplementedYetError(f"[{name}]", "section", "remove the section to run without it")
        if name == "probe":
            if not isinstance(body, list) or not all(isinstance(b, Mapping) for b in body):
                raise SceneError("probe", body, "expected an array of tables: [[probe]] name = ..., position = [...]")
            probes = []
            for i, b in enumerate(body):
                if ("position" in b) == ("from_surface" in b):
                    raise SceneError(f"probe[{i}].position", b.get("position"),
                                     "give exactly one of position = [x, y, z] or from_surface = \"12 cm\" "
                                     "(with along = [0, 1, 0])")
                p = _parse_dataclass(Probe, b, f"probe[{i}]", ctx)
                if not p.name:
                    p = dataclasses.replace(p, name=f"probe{i}")
                probes.append(p)
            names = [p.name for p in probes]
            dup = {n for n in names if names.count(n) > 1}
            if dup:
                raise SceneError("probe.name", sorted(dup)[0], "probe names must be unique")
            values["probes"] = tuple(probes)
            continue
        if not isinstance(body, Mapping):
            raise SceneError(name, body, f"expected a table [{name}]")
        values[name] = _parse_dataclass(_SECTIONS[name], body, name, ctx)
    scene = Scene(source=source, **values)
    _cross_checks(scene, raw)
    return scene


def _cross_checks(scene: Scene, raw: Mapping[str, Any]) -> None:
    """Checks that involve more than one key."""
    hair = scene.hair
    raw_hair = raw.get("hair", {})
    if "segments" in raw_hair and "node_spacing" in raw_hair:
        raise SceneError("hair.node_spacing", raw_hair["node_spacing"],
                         "give either segments or node_spacing, not both")
    if hair.layout == "single" and "count" in raw_hair and hair.count != 1:
        raise SceneError("hair.count", hair.count, "layout = \"single\" has exactly one fiber (use layout = \"tress\")")
    if hair.node_spacing is not None and hair.node_spacing > hair.length / 2:
        raise SceneError("hair.node_spacing", hair.node_spacing,
                         f"must be at most half the fiber length ({hair.length / 2:g} m)")
    if hair.curl is not None:
        c = hair.curl
        if c.radius > hair.length:
            raise SceneError("hair.curl.radius", c.radius, f"must not exceed the fiber length ({hair.length:g} m)")
    if hair.layout == "scalp" and (scene.head is None or (scene.head.shape == "none" and scene.head.mesh is None)):
        raise SceneError("hair.layout", "scalp",
                         "grows hair on the head: add a [head] section (an empty one gives the parametric head)")
    if hair.layout == "file" and hair.path is None:
        raise SceneError("hair.path", None,
                         "required with layout = \"file\": a .hair, .data, .ply or USD strand file")
    for key in ("up_axis", "scale"):
        if key in raw_hair and hair.layout != "file":
            raise SceneError(f"hair.{key}", raw_hair[key],
                             f"applies to the strand file of layout = \"file\" only (layout = {hair.layout!r})")
    if hair.up_axis != "z" and hair.path is not None and hair.path.suffix.lower() in (".usd", ".usda", ".usdc"):
        raise SceneError("hair.up_axis", hair.up_axis,
                         "a USD file gives its own up axis (upAxis, honoured when read); allowed with USD: \"z\" "
                         "(up_axis = \"y\" is for .hair, .data and .ply)")
    if scene.charge is not None and scene.charge.tracer_density * hair.length < 1:
        raise SceneError(
            "charge.tracer_density", scene.charge.tracer_density,
            f"gives less than one tracer per fiber of {hair.length:g} m",
        )
    if scene.output.grid is not None and "output.grid" in NOT_IMPLEMENTED_SECTIONS:
        raise NotImplementedYetError("output.grid", "{...}", "field maps come with the Coulomb stage")
    if not all(math.isfinite(v) for v in scene.environment.gravity):
        raise SceneError("environment.gravity", scene.environment.gravity, "must be finite")


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """A JSON-friendly dict of the validated scene (SI units), for ``summary.json``."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    out = conv(scene)
    assert isinstance(out, dict)
    return out


#: the unit a default is shown in (`hairfield keys`), by dimension: SI factor and name, or None to
#: pick the length unit by size
DISPLAY_UNITS: dict[str, tuple[float, str] | None] = {
    "length": None,
    "inverse_length": (1.0, "/m"),
    "pressure": (1e9, "GPa"),
    "density": (1.0, "kg/m^3"),
    "acceleration": (1.0, "m/s^2"),
    "charge": (1.0, "C"),
    "line_charge": (3.33564095198152e-10 / 1e-2, "statC/cm"),
    "potential": (1.0, "V"),
    "stiffness": (1.0, "N/m"),
}
#: dimensionless keys shown in a unit of their own
KEY_UNITS: dict[str, tuple[float, str]] = {
    "environment.humidity": (0.01, "%"),
    "hair.comb_angle": (math.pi / 180.0, "deg"),
}
_LENGTHS = ((1.0, "m"), (1e-2, "cm"), (1e-3, "mm"), (1e-6, "um"))


def _number(x: float) -> str:
    return f"{x:.6g}".replace("e-0", "e-").replace("e+0", "e+")


def default_text(key: str, value: object, dimension: str | None) -> str:
    """A default as a person writes it in a scene: ``"25 degC"``, ``"60 deg"``, ``"30 cm"``, ``absent``.

    `value` is the SI default; `dimension` the parser's (None for strings, integers, booleans).
    Lengths are shown in m, cm, mm or um by the largest entry; a scalar's text parses back to the
    default (vectors are written ``[x, y, z] unit``, one unit for all entries).
    """
    if value is None:
        return "absent"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, int) or dimension is None:
        return str(value)
    vals = [float(v) for v in value] if isinstance(value, tuple | list) else [float(value)]  # type: ignore[arg-type]
    if dimension == "temperature":
        scale, unit = 1.0, "degC"
        vals = [v - 273.15 for v in vals]
    elif key in KEY_UNITS:
        scale, unit = KEY_UNITS[key]
    elif dimension == "length":
        big = max(abs(v) for v in vals)
        scale, unit = next(((f, u) for f, u in _LENGTHS if big >= f * (1 - 1e-12)), _LENGTHS[-1]) if big else (1.0, "m")
    elif dimension in DISPLAY_UNITS:
        scale, unit = DISPLAY_UNITS[dimension] or (1.0, "")
    else:
        scale, unit = 1.0, ""
    text = ", ".join(_number(v / scale + 0.0) for v in vals)
    if isinstance(value, tuple | list):
        text = f"[{text}]"
    return f"{text} {unit}" if unit else text


def schema_rows() -> list[tuple[str, str, str]]:
    """(key, default with its unit, description) for every scene key, for documentation and `hairfield keys`."""
    rows: list[tuple[str, str, str]] = []

    def walk(cls: type, prefix: str) -> None:
        for f in dataclasses.fields(cls):
            if "parse" not in f.metadata:
                continue
            default = f.default if f.default is not dataclasses.MISSING else None
            key = f"{prefix}.{f.name}"
            rows.append((key, default_text(key, default, PARSER_DIMENSIONS.get(f.metadata["parse"])),
                         f.metadata["doc"]))

    for name, cls in _SECTIONS.items():
        walk(cls, name)
    walk(Probe, "probe")
    walk(Curl, "hair.curl")
    walk(Grid, "output.grid")
    walk(FemPlane, "fem.plane")
    return rows
