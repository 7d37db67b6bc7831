"""Calibration: the charge whose charged equilibrium gives a measured probe reading.

A fieldmeter reads the field (or a voltmeter the potential) at a point near a charged
tress; which line charge density is on the hair? At a fixed shape the reading is linear
in the charge, but the charge moves the fibers (they repel and spread), so the answer
is a 1-D root find on ``[charge] line_density``, each evaluation a converged charged
equilibrium (`hairfield.pipeline.runner.run`):

* in u = ln|lambda| against g = ln(reading / target), where a fixed shape gives a
  straight line of slope 1: the first evaluation is at the linear estimate (the reading
  of the uncharged tress's tracers, scaled), so a response that stays linear is solved
  in one equilibrium;
* until the target is bracketed, secant steps on the last two points (slope 1 from one
  point), at most a factor `MAX_STEP` in the charge per step; a slope that falls to zero
  or below while the reading is under the target means the target is out of reach
  (the response saturates or turns over as the hair spreads);
* once bracketed, the secant of the last two points where it stays inside the bracket,
  else Illinois regula falsi on its ends, and bisection when the bracket has not halved
  in three steps;
* every equilibrium is warm-started from the solved one nearest in ln|lambda|
  (continuation in the charge; the uncharged one for the first).

The probe is read by the Coulomb engine of the scene (``[coulomb]``); a scene with
``[fem]`` has the answer's probe checked by the FEM in the final run.

Where the probe is (``probe_mode``):

* ``"fixed"`` (default): a fieldmeter fixed in the room. A ``from_surface`` probe is
  placed once, from the surface of the *uncharged* (hanging) tress, and stays there
  while the charge changes the shape. This is the patent's set-up as we read it: the
  tress is combed (charged) and then held up to a probe set 12 cm from where it hangs;
  the instrument does not follow the hair as it flies apart. It also makes the
  reading a function of the charge alone (no re-placing jumps), which the root find
  needs.
* ``"from_surface"``: the probe is re-placed at every equilibrium, `from_surface`
  beyond the charged tress's surface (the scene's own meaning of the probe).
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.errors import ConvergenceWarning, SceneError
from hairfield.units import STATCOULOMB, parse_quantity

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: what the probe reading is: |E| (V/m) or the potential (V)
QUANTITIES = ("field", "potential")
#: where the probe is while the charge changes (module docstring)
PROBE_MODES = ("fixed", "from_surface")
#: largest factor in the charge of one search step before the target is bracketed
MAX_STEP = 4.0
#: the answer's message says the hair reaches the probe when the nearest fiber node is
#: closer to it than this share of its distance on the uncharged tress
CLEARANCE_SHARE = 0.25
#: below this log-log slope (reading against charge) the reading is taken as saturated
MIN_SLOPE = 0.05
#: C/m per statC/cm
STATC_PER_CM = STATCOULOMB / 1e-2

# the root find's stop reasons (`RootSearch.status`, `CalibrationResult.status`)
CONVERGED = "converged"
BRACKET = "bracket"
UNREACHABLE = "unreachable"
NOT_CONVERGED = "equilibrium not converged"
MAX_EVALUATIONS = "max_evaluations"


# ---------------------------------------------------------------------------- the root find
@dataclass(frozen=True)
class RootSearch:
    """Result of `find_root` (SciPy-style).

    Attributes
    ----------
    success : bool
    status : str
        `CONVERGED` (the reading within `rtol` of the target), `BRACKET` (the bracket
        narrower than `xtol` in ln s), `UNREACHABLE`, `NOT_CONVERGED` (an evaluation
        failed), `MAX_EVALUATIONS`.
    message : str
    x : float
        The best charge magnitude found (the point nearest the target).
    ratio : float
        reading / target at `x`.
    nit : int
        Steps of the root find.
    nfev : int
        Evaluations.
    history : tuple of (s, ratio)
        Every evaluation in order; ratio None where it failed.
    """

    success: bool
    status: str
    message: str
    x: float
    ratio: float
    nit: int
    nfev: int
    history: tuple[tuple[float, float | None], ...]


def _g(ratio: float) -> float:
    return math.log(ratio) if ratio > 0 else -math.inf


def find_root(
    fun: Callable[[float], float | None],
    x0: float,
    *,
    rtol: float = 1e-3,
    xtol: float = 1e-6,
    max_evaluations: int = 12,
    x_max: float = math.inf,
) -> RootSearch:
    """Find s > 0 with ``fun(s) == 1``, where ``fun`` grows from 0 roughly like s.

    Parameters
    ----------
    fun : callable
        ``fun(s) -> reading / target`` (dimensionless), or None when it cannot be
        evaluated there (the equilibrium did not converge): the search stops.
    x0 : float
        First point, > 0 (the linear estimate).
    rtol : float
        Converged when ``|fun(s) - 1| <= rtol``.
    xtol : float
        Or when the bracket is narrower than this in ln s (relative width in s).
    max_evaluations : int
    x_max : float
        Largest s tried; a target above ``fun(x_max)`` is unreachable.

    Returns
    -------
    RootSearch
    """
    if not (x0 > 0 and math.isfinite(x0)):
        raise ValueError(f"x0 = {x0!r}: must be positive and finite")
    hist: list[tuple[float, float | None]] = []
    pts: list[tuple[float, float]] = []  # (u, g)
    lo: tuple[float, float] | None = None  # g < 0
    hi: tuple[float, float] | None = None  # g > 0
    kept = ""  # the bracket end the last step retained (Illinois)
    widths: list[float] = []  # of the bracket in u, after every bracketed step
    u_max = math.log(x_max) if math.isfinite(x_max) else math.inf
    u = min(math.log(x0), u_max)

    def done(status: str, message: str) -> RootSearch:
        best = min(pts, key=lambda p: abs(p[1])) if pts else (u, -math.inf)
        ok = status in (CONVERGED, BRACKET)
        return RootSearch(success=ok, status=status, message=message, x=math.exp(best[0]),
                          ratio=math.exp(best[1]), nit=len(pts), nfev=len(hist), history=tuple(hist))

    while True:
        if len(hist) >= max_evaluations:
            return done(MAX_EVALUATIONS, f"no answer within {max_evaluations} evaluations")
        r = fun(math.exp(u))
        hist.append((math.exp(u), r))
        if r is None:
            return done(NOT_CONVERGED, f"the evaluation at s = {math.exp(u):.6g} failed")
        g = _g(r)
        pts.append((u, g))
        if abs(r - 1.0) <= rtol:
            return done(CONVERGED, f"reading within {abs(r - 1.0):.1e} of the target (rtol {rtol:g})")
        if lo is not None and hi is not None:  # bracketed: the new point replaces the end of its sign
            if g < 0:
                lo = (u, g)
                if kept == "hi":  # Illinois: an end retained twice in a row has its value halved
                    hi = (hi[0], hi[1] / 2)
                kept = "hi"
            else:
                hi = (u, g)
                if kept == "lo":
                    lo = (lo[0], lo[1] / 2)
                kept = "lo"
        elif g < 0:
            lo = (u, g)
        else:
            hi = (u, g)
        if lo is not None and hi is not None:
            widths.append(abs(hi[0] - lo[0]))
            if widths[-1] <= xtol:
                return done(BRACKET, f"bracket narrower than {xtol:g} in ln s")
            slow = len(widths) > 3 and widths[-1] > 0.5 * widths[-4]  # not halved in three steps
            u = 0.5 * (lo[0] + hi[0]) if slow else _bracket_step(lo, hi, pts[-2:])
            continue
        step = _search_step(pts, u_max)
        if isinstance(step, str):
            return done(UNREACHABLE, step)
        u = step


def _bracket_step(lo: tuple[float, float], hi: tuple[float, float], last: list[tuple[float, float]]) -> float:
    """Inside the bracket: the secant of the last two points, else regula falsi on the ends, else bisection."""
    a, b = min(lo[0], hi[0]), max(lo[0], hi[0])
    for (ua, ga), (ub, gb) in (tuple(last), (lo, hi)):
        if math.isfinite(ga) and math.isfinite(gb) and gb != ga:
            un = ub - gb * (ub - ua) / (gb - ga)
            if a < un < b:
                return un
    return 0.5 * (a + b)


def _search_step(pts: list[tuple[float, float]], u_max: float) -> float | str:
    """Next u before the target is bracketed, or why the target is out of reach."""
    u, g = pts[-1]
    slope = 1.0  # a fixed shape: reading proportional to the charge
    if len(pts) >= 2 and math.isfinite(pts[-2][1]) and math.isfinite(g):
        u1, g1 = pts[-2]
        slope = (g - g1) / (u - u1)
        if g < 0 and u > u1:  # under the target, charge raised
            if slope <= 0:
                return (f"the reading turns over: {math.exp(g1):.4g} -> {math.exp(g):.4g} of the target as the "
                        f"charge grows by a factor {math.exp(u - u1):.3g}")
            if slope < MIN_SLOPE:
                return (f"the reading saturates: {math.exp(g1):.4g} -> {math.exp(g):.4g} of the target for a factor "
                        f"{math.exp(u - u1):.3g} in the charge (log-log slope {slope:.3f} < {MIN_SLOPE})")
        if slope < MIN_SLOPE:  # above the target and not falling with the charge: try the linear step
            slope = 1.0
    if not math.isfinite(g):
        step = math.log(MAX_STEP)
    else:
        step = max(-math.log(MAX_STEP), min(math.log(MAX_STEP), -g / slope))
    un = u + step
    if un > u_max:
        if u >= u_max - 1e-12:
            return (f"the largest charge allowed gives {math.exp(g):.4g} of the target; raise the limit "
                    "(max_line_density) or lower the target")
        un = u_max
    return un


# ------------------------------------------------------------------------------ the results
@dataclass(frozen=True)
class CalibrationPoint:
    """One evaluated charged equilibrium of a calibration.

    Attributes
    ----------
    line_density : float
        C/m.
    reading : float or None
        |E| (V/m) or potential (V) at the probe (of the last state where the equilibrium
        did not converge: see `converged`); None where there was no finite state.
    probe_field : (3,) list of float
        V/m.
    probe_potential : float
        V.
    probe_position : (3,) list of float
        m.
    converged : bool
    message : str
    tip_spread : (2,) list of float
        RMS tip distance from the mean tip, m (`tip_statistics`).
    mean_field_at_tracers : float
        V/m.
    iterations : int
    seconds : float
    warm_start : float or None
        Line density (C/m) of the equilibrium it started from (0 = the uncharged one).
    probe_clearance : float
        Distance from the probe to the nearest fiber node, m (NaN without a state).
    """

    line_density: float
    reading: float | None
    probe_field: list[float]
    probe_potential: float
    probe_position: list[float]
    converged: bool
    message: str
    tip_spread: list[float]
    mean_field_at_tracers: float
    iterations: int
    seconds: float
    warm_start: float | None
    probe_clearance: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form (line density also in statC/cm)."""
        d = dict(self.__dict__)
        d["line_density_statC_per_cm"] = self.line_density / STATC_PER_CM
        return d


@dataclass(frozen=True)
class CalibrationResult:
    """Result of `calibrate` (SciPy-style), the figures of ``calibration.json``.

    Attributes
    ----------
    success, status, message
        As `RootSearch`; ``status`` also `UNREACHABLE` when no charge within the
        limits reaches the target.
    line_density : float
        The answer (or the best point so far), C/m.
    reading : float
        The probe reading there: of the answer's final run when it ran, else of the
        best evaluation.
    target : float
        V/m or V.
    quantity, probe, probe_mode : str
    probe_position : (3,) tuple of float
        Where the probe was (fixed mode) or ended (from_surface), m.
    probe_clearance : float
        Distance from the probe to the nearest fiber node at the answer, m: where the
        charged hair reaches the probe (under `CLEARANCE_SHARE` of the uncharged
        distance) the message says so.
    linear_estimate : float
        The line density (C/m) the reading gives when the shape is held at the
        uncharged one.
    nit : int
        Steps of the root find.
    nfev : int
        Charged equilibria solved by the root find (the uncharged one and the final
        run with files not counted).
    residual : float
        reading / target - 1 at the answer.
    points : tuple of CalibrationPoint
        Every evaluation in order, the uncharged one first.
    run : RunResult or None
        The answer's final run (files in ``OUT/equilibrium``), when it converged.
    uncharged_nodes : (F, n+1, 3) float64
    fem : dict or None
        The FEM's probe values at the answer (scenes with ``[fem]``).
    seconds : float
    out : Path or None
    """

    success: bool
    status: str
    message: str
    line_density: float
    reading: float
    target: float
    quantity: str
    probe: str
    probe_mode: str
    probe_position: tuple[float, float, float]
    linear_estimate: float
    nit: int
    nfev: int
    residual: float
    points: tuple[CalibrationPoint, ...]
    run: Any = None
    uncharged_nodes: FloatArray | None = None
    fem: dict[str, Any] | None = None
    seconds: float = 0.0
    out: Path | None = None
    probe_field: list[float] = field(default_factory=list)
    probe_potential: float = math.nan
    probe_clearance: float = math.nan

    def summary(self) -> dict[str, Any]:
        """Return what ``calibration.json`` holds."""
        unit = "V/m" if self.quantity == "field" else "V"
        return {
            "success": self.success, "converged": self.success, "status": self.status, "message": self.message,
            "probe": self.probe, "quantity": self.quantity, "probe_mode": self.probe_mode,
            "probe_position": list(self.probe_position),
            "target": self.target, "target_unit": unit,
            "line_density": self.line_density, "line_density_statC_per_cm": self.line_density / STATC_PER_CM,
            "linear_estimate": self.linear_estimate,
            "linear_estimate_statC_per_cm": self.linear_estimate / STATC_PER_CM,
            "reading": self.reading, "residual": self.residual,
            "probe_field": self.probe_field, "probe_potential": self.probe_potential,
            "probe_clearance": self.probe_clearance,
            "fem": self.fem, "nit": self.nit, "evaluations": self.nfev, "seconds": self.seconds,
            "points": [p.to_dict() for p in self.points],
        }


# ------------------------------------------------------------------------------ the inputs
@dataclass(frozen=True)
class _Setup:
    scene: Any  # the validated Scene
    probe: Any  # its Probe
    sign: float  # of the charge
    target: float
    quantity: str
    probe_mode: str
    max_line_density: float


def parse_target(value: object, quantity: str = "field") -> float:
    """The target in SI (V/m for ``field``, V for ``potential``); SceneError naming ``--target``."""
    if quantity not in QUANTITIES:
        raise SceneError("--quantity", quantity, f"must be one of {', '.join(QUANTITIES)}")
    t = parse_quantity(value, "electric_field" if quantity == "field" else "potential", key="--target")
    if quantity == "field" and not t > 0:
        raise SceneError("--target", value, "a field magnitude must be > 0")
    if t == 0:
        raise SceneError("--target", value, "must be nonzero")
    return t


def check_inputs(scene: Any, *, probe: str, target: object, quantity: str = "field", probe_mode: str = "fixed",
                 max_line_density: object = None) -> _Setup:
    """Validate everything `calibrate` needs, before any work (SceneError names the argument)."""
    from hairfield.pipeline.planning import plan

    t = parse_target(target, quantity)
    if probe_mode not in PROBE_MODES:
        raise SceneError("--probe-mode", probe_mode, f"must be one of {', '.join(PROBE_MODES)}")
    sc = plan(scene).scene
    charge = sc.charge
    if not sc.charged or charge is None:
        raise SceneError("charge.line_density", 0.0 if charge is None else charge.line_density,
                         "calibrate needs a charged scene: a nonzero [charge] line_density (its sign is kept, "
                         "its size is what calibrate finds)")
    names = [p.name for p in sc.probes]
    if probe not in names:
        raise SceneError("--probe", probe, "no such probe in the scene; its probes: "
                         + (", ".join(names) if names else "none (add a [[probe]])"))
    pr = sc.probes[names.index(probe)]
    if probe_mode == "from_surface" and not pr.relative:
        raise SceneError("--probe-mode", probe_mode, f"probe {probe!r} has a position, not from_surface, so it "
                         "cannot be re-placed from the surface")
    sign = math.copysign(1.0, charge.line_density)
    if quantity == "potential" and t * sign < 0:
        raise SceneError("--target", target, f"a potential of the opposite sign to the scene's charge "
                         f"({charge.line_density:.3g} C/m); change the sign of [charge] line_density")
    lam_max = math.inf
    if max_line_density is not None:
        lam_max = abs(parse_quantity(max_line_density, "line_charge", key="--max-line-density"))
        if not lam_max > 0:
            raise SceneError("--max-line-density", max_line_density, "must be nonzero")
    return _Setup(scene=sc, probe=pr, sign=sign, target=t, quantity=quantity, probe_mode=probe_mode,
                  max_line_density=lam_max)


# ---------------------------------------------------------------------------- calibrate
def _reading(quantity: str, entry: dict[str, Any]) -> float:
    return float(np.linalg.norm(entry["field"])) if quantity == "field" else float(entry["potential"])


def conductor_head(scene: Any) -> bool:
    """Whether the probe must be read by the FEM: a head that is a conductor (grounded, at a potential, floating).

    Its induced charge is part of the field at the probe, which the free-space Coulomb
    sum does not hold (a grounded head behind the tress lowers the fieldmeter's |E| by
    41 %, docs/validation.md).
    """
    return scene.fem is not None and scene.head is not None and scene.fem.head != "transparent"


def _probe_values(setup: _Setup, entry: dict[str, Any]) -> dict[str, Any]:
    """The probe's field and potential the root find reads: the FEM's with a conductor head, else the Coulomb sum's."""
    if conductor_head(setup.scene):
        if "fem" not in entry:
            raise RuntimeError("a conductor head's probe has no FEM value")  # the FEM stage always adds it
        return dict(entry["fem"])
    return entry


def _eval_scene(setup: _Setup, probe: Any) -> Any:
    """The scene of the root find's equilibria: only this probe, no files, no grid; FEM with a conductor head."""
    sc = setup.scene
    fem = sc.fem if conductor_head(sc) else None
    return sc.replace(probes=(probe,), fem=fem, output=replace(sc.output, grid=None, png=False, vtp=False))


def _uncharged(setup: _Setup) -> tuple[Any, Any]:
    """The uncharged equilibrium and the probe placed from its surface (fixed mode: for good)."""
    from hairfield.pipeline.runner import resolve_probes, run

    sc = setup.scene
    r0 = run(sc.replace(charge=None, fem=None, probes=(), output=replace(sc.output, grid=None)))
    pr = setup.probe
    if setup.probe_mode == "fixed" and pr.relative:
        pr = replace(resolve_probes((pr,), _flat(r0.nodes))[0], from_surface=None)
    return r0, pr


def _flat(nodes: FloatArray) -> FloatArray:
    """(F, n+1, 3) with NaN padding -> (N, 3) of the nodes."""
    flat = np.asarray(nodes, dtype=np.float64).reshape(-1, 3)
    return flat[np.isfinite(flat).all(axis=1)]


def _linear_estimate(setup: _Setup, probe: Any, uncharged_nodes: FloatArray) -> tuple[float, float]:
    """(line density for the target, reading per C/m) at the uncharged shape (linear in the charge)."""
    from hairfield.coulomb.fieldmap import probe_values
    from hairfield.pipeline.fem_stage import tracers_of
    from hairfield.pipeline.runner import resolve_probes

    sc = setup.scene
    lam = sc.charge.line_density
    pos, q = tracers_of(sc, uncharged_nodes, line_density=lam)
    if probe.relative:  # from_surface mode: the first placement is the uncharged one's
        probe = resolve_probes((probe,), _flat(uncharged_nodes))[0]
    cl = sc.coulomb
    if conductor_head(sc):  # the head's induced charge is linear in the charges too: one FEM solve
        from hairfield.pipeline.fem_stage import run_stage

        pv = run_stage(sc, pos, q, {probe.name: np.asarray(probe.position, dtype=np.float64)}).probes[probe.name]
    else:
        pv = probe_values(pos, q, {probe.name: probe.position}, method=cl.method, tolerance=cl.tolerance,
                          regularisation=cl.regularisation)[probe.name]
    per = _reading(setup.quantity, pv) / abs(lam)
    return (setup.sign * setup.target / per if per * setup.target > 0 else math.nan), per


def clearance(nodes: FloatArray, position: Any) -> float:
    """Distance (m) from `position` (3,) to the nearest of the fiber nodes (..., 3)."""
    x = np.asarray(nodes, dtype=np.float64).reshape(-1, 3)
    if not len(x) or not np.all(np.isfinite(x)):
        return math.nan
    return float(np.sqrt(np.min(np.sum((x - np.asarray(position, dtype=np.float64)) ** 2, axis=1))))


def secant_start(solved: dict[float, Any], near: float, s: float) -> FloatArray:
    """The warm start (J, 3) for charge magnitude `s`: the secant predictor of continuation.

    The joint rotations of the solved charge `near` moved along the line through the
    other solved charge nearest to `s` (the uncharged state when it is the only other one):
    theta = theta_near + w (theta_other - theta_near), w = (s - near) / (other - near),
    clipped to [-1, 1] (one interval's step at most). Measured on the full tress at
    20 kV/m: see docs/notes/calibrate.md.
    """
    theta = np.asarray(solved[near].theta, dtype=np.float64)
    others = [k for k in solved if k != near]
    if not others or near == 0.0:
        return theta
    other = min(others, key=lambda k: abs(k - s))
    w = min(1.0, max(-1.0, (s - near) / (other - near)))
    out: FloatArray = theta + w * (np.asarray(solved[other].theta, dtype=np.float64) - theta)
    return out


def calibrate(
    scene: Any,
    *,
    probe: str,
    target: float | str,
    quantity: str = "field",
    probe_mode: str = "fixed",
    out: str | Path | None = None,
    rtol: float = 1e-3,
    xtol: float = 1e-6,
    max_evaluations: int = 12,
    max_line_density: float | str | None = None,
    callback: Callable[[CalibrationPoint], None] | None = None,
) -> CalibrationResult:
    """Find the line charge density whose charged equilibrium reads `target` at `probe`.

    Parameters
    ----------
    scene : path, mapping or Scene
        A charged scene (``[charge] line_density`` nonzero: its sign is kept) with the
        probe.
    probe : str
        Name of a ``[[probe]]``.
    target : float or str
        The reading: V/m (``"45 kV/m"``) or V (``"-3 kV"``).
    quantity : {"field", "potential"}
        |E| or the potential at the probe.
    probe_mode : {"fixed", "from_surface"}
        Fixed in the room at its place by the uncharged tress, or re-placed from the
        surface at every equilibrium (module docstring).
    out : path, optional
        Folder for ``calibration.json``, ``calibration.png`` and ``equilibrium/`` (a
        run folder of the answer), replaced as a whole.
    rtol, xtol, max_evaluations
        `find_root`'s: the reading within `rtol` of the target; the charge bracket
        narrower than `xtol` (relative); at most this many charged equilibria.
    max_line_density : float or str, optional
        Largest |line density| tried (C/m or a unit string); none by default.
    callback : callable, optional
        ``callback(point)`` after every equilibrium.

    Returns
    -------
    CalibrationResult
        ``success`` False (and a ConvergenceWarning) when the target cannot be reached
        or an equilibrium did not converge; invalid input raises SceneError before any
        work.
    """
    from hairfield.pipeline.runner import resolve_probes, run

    setup = check_inputs(scene, probe=probe, target=target, quantity=quantity, probe_mode=probe_mode,
                         max_line_density=max_line_density)
    if out is not None:
        from hairfield.io.atomic import check_output_folder

        check_output_folder(out, key="--out")
    t0 = time.perf_counter()
    r0, pr = _uncharged(setup)
    lam_lin, per = _linear_estimate(setup, pr, r0.nodes)
    log.info("linear estimate %.4g C/m (%.4g statC/cm)", lam_lin, lam_lin / STATC_PER_CM)
    at0 = resolve_probes((pr,), _flat(r0.nodes))[0].position  # where the uncharged tress puts it
    points = [CalibrationPoint(line_density=0.0, reading=0.0, probe_field=[0.0, 0.0, 0.0], probe_potential=0.0,
                               probe_position=list(at0), converged=r0.converged, message=r0.message,
                               tip_spread=r0.summary["tips"]["spread"], mean_field_at_tracers=0.0,
                               iterations=int(r0.summary["solver"]["iterations"]), seconds=r0.timings["total"],
                               warm_start=None, probe_clearance=clearance(r0.nodes, at0))]
    solved: dict[float, Any] = {0.0: r0}  # |lambda| -> RunResult
    ev_scene = _eval_scene(setup, pr)

    def evaluate(s: float) -> float | None:
        charged = [k for k in solved if k > 0]  # warm start: the solved charge nearest in ln|lambda|
        near = min(charged, key=lambda k: abs(math.log(s / k))) if charged else 0.0
        lam = setup.sign * s
        t = time.perf_counter()
        sc = ev_scene.replace(charge=replace(ev_scene.charge, line_density=lam))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            r = run(sc, theta0=secant_start(solved, near, s))
        entry = r.summary.get("probes", {}).get(pr.name)
        vals = _probe_values(setup, entry) if entry else None
        reading = _reading(setup.quantity, vals) if vals else None
        p = CalibrationPoint(
            line_density=lam, reading=reading, probe_field=list(vals["field"]) if vals else [],
            probe_potential=float(vals["potential"]) if vals else math.nan,
            probe_position=list(entry["position"]) if entry else [], converged=r.converged, message=r.message,
            tip_spread=r.summary["tips"]["spread"], mean_field_at_tracers=float(r.summary.get("mean_field_at_tracers",
                                                                                              math.nan)),
            iterations=int(r.summary["solver"]["iterations"]), seconds=time.perf_counter() - t,
            warm_start=setup.sign * near,
            probe_clearance=clearance(r.nodes, entry["position"]) if entry else math.nan)
        points.append(p)
        log.info("line density %.4g C/m: reading %s, %s (%.1f s)", lam, reading, r.message, p.seconds)
        if callback is not None:
            callback(p)
        if reading is None or not r.converged:
            return None
        solved[s] = r
        return reading / setup.target

    if not math.isfinite(lam_lin):
        search = RootSearch(success=False, status=UNREACHABLE, message="the probe reads nothing of the target's "
                            "sign at the uncharged shape", x=math.nan, ratio=math.nan, nit=0, nfev=0, history=())
    else:
        search = find_root(evaluate, abs(lam_lin), rtol=rtol, xtol=xtol, max_evaluations=max_evaluations,
                           x_max=setup.max_line_density)
    return _finish(setup, search, pr, points, solved, r0, lam_lin, out, t0)


def _finish(setup: _Setup, search: RootSearch, pr: Any, points: list[CalibrationPoint], solved: dict[float, Any],
            r0: Any, lam_lin: float, out: str | Path | None, t0: float) -> CalibrationResult:
    """The answer's final run (files, FEM check), the result and ``OUT``."""
    from hairfield.pipeline.runner import run

    unit = "V/m" if setup.quantity == "field" else "V"
    lam = setup.sign * search.x
    final = None
    fem = None
    reading = search.ratio * setup.target
    best = min((p for p in points[1:] if p.reading is not None and p.converged), default=None,
               key=lambda p: abs(p.line_density - lam))
    field_, potential = (best.probe_field, best.probe_potential) if best is not None else ([], math.nan)
    ctx = _staged(out)
    with ctx as tmp:
        if search.success:
            # the answer again, from its own equilibrium, with the scene's files and its FEM check
            sc = setup.scene.replace(probes=tuple(pr if p.name == pr.name else p for p in setup.scene.probes),
                                     charge=replace(setup.scene.charge, line_density=lam))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                final = run(sc, None if tmp is None else tmp / "equilibrium", theta0=solved[search.x].theta)
            if not final.converged:
                search = replace(search, success=False, status=NOT_CONVERGED,
                                 message=f"the answer's final run did not converge: {final.message}")
            entry = final.summary["probes"][pr.name]
            vals = _probe_values(setup, entry)
            reading = _reading(setup.quantity, vals)
            field_, potential = list(vals["field"]), float(vals["potential"])
            pr_pos = tuple(entry["position"])
            gap = clearance(final.nodes, pr_pos)
            if "fem" in entry:
                fem = {"probe": entry["fem"], "fem_vs_coulomb": entry.get("fem_vs_coulomb")}
        else:
            pr_pos = tuple(best.probe_position) if best is not None and best.probe_position else pr.position
            gap = best.probe_clearance if best is not None else math.nan
        msg = _message(setup, search, lam, reading, unit, points[-1] if len(points) > 1 else None)
        gap0 = points[0].probe_clearance
        if gap < CLEARANCE_SHARE * gap0:
            msg += (f"; the hair reaches the probe: the nearest fiber is {gap * 100:.2g} cm from it ({gap0 * 100:.3g} "
                    "cm on the uncharged tress), so the reading is taken among the fibers")
            log.warning("calibrate: the charged hair reaches the probe (nearest fiber %.3g m, uncharged %.3g m)",
                        gap, gap0)
        res = CalibrationResult(
            success=search.success, status=search.status, message=msg, line_density=lam, reading=reading,
            target=setup.target, quantity=setup.quantity, probe=pr.name, probe_mode=setup.probe_mode,
            probe_position=pr_pos, linear_estimate=lam_lin, nit=search.nit, nfev=search.nfev,
            residual=reading / setup.target - 1.0, points=tuple(points), run=final, uncharged_nodes=r0.nodes,
            fem=fem, seconds=time.perf_counter() - t0, out=None if out is None else Path(out),
            probe_field=field_, probe_potential=potential, probe_clearance=gap)
        if tmp is not None:
            from hairfield.io.output import write_summary

            write_summary(tmp / "calibration.json", res.summary())
            if setup.scene.output.png:
                plot_calibration(tmp / "calibration.png", res)
    if not res.success:
        warnings.warn(f"calibrate: {msg}", ConvergenceWarning, stacklevel=3)
    return res


class _NoFolder:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _staged(out: str | Path | None) -> Any:
    if out is None:
        return _NoFolder()
    from hairfield.io.output import staged_directory

    return staged_directory(Path(out))


def _message(setup: _Setup, search: RootSearch, lam: float, reading: float, unit: str,
             last: CalibrationPoint | None = None) -> str:
    what = "|E|" if setup.quantity == "field" else "potential"
    if search.success:
        return (f"{what} = {reading:.6g} {unit} at the probe (target {setup.target:.6g} {unit}) for line density "
                f"{lam:.5g} C/m = {lam / STATC_PER_CM:.5g} statC/cm: {search.message}, {search.nfev} equilibria")
    if search.status == NOT_CONVERGED and last is not None and not last.converged:
        seen = "" if last.reading is None else (f"; its last state reads {what} = {last.reading:.6g} {unit}, tip "
                                                f"spread {last.tip_spread[0] * 100:.1f} cm")
        best = "" if search.nit == 0 else (f"; best converged: {what} {reading:.6g} {unit} at {lam:.5g} C/m = "
                                           f"{lam / STATC_PER_CM:.5g} statC/cm")
        return (f"the equilibrium stopped converging at {last.line_density:.5g} C/m = "
                f"{last.line_density / STATC_PER_CM:.5g} statC/cm ({last.message}){seen}; target "
                f"{setup.target:.6g} {unit}{best}; {search.nfev} equilibria")
    head = {UNREACHABLE: "the model cannot reach the target", NOT_CONVERGED: "the equilibrium stopped converging",
            MAX_EVALUATIONS: "not converged"}.get(search.status, search.status)
    return (f"{head}: {search.message}; target {setup.target:.6g} {unit}, best {what} {reading:.6g} {unit} at "
            f"{lam:.5g} C/m = {lam / STATC_PER_CM:.5g} statC/cm after {search.nfev} equilibria")


# ------------------------------------------------------------------------------ the picture
def plot_calibration(path: Path, res: CalibrationResult) -> None:
    """Write ``calibration.png``: reading against charge, and the tress at the answer beside the uncharged one."""
    from hairfield.optional import require

    mpl = require("matplotlib")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    scale = 1e3  # kV/m or kV
    unit = "kV/m" if res.quantity == "field" else "kV"
    pts = [p for p in res.points[1:] if p.reading is not None and p.converged]
    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(14, 4.6), gridspec_kw={"width_ratios": [1.4, 1, 1]})
    bx.sharex(cx)
    bx.sharey(cx)
    x = np.array([abs(p.line_density) / STATC_PER_CM for p in pts])
    y = np.array([abs(p.reading) / scale for p in pts if p.reading is not None])
    order = np.argsort(x)
    if len(pts):
        ax.plot(x[order], y[order], "-", color="C0", lw=1, alpha=0.6)
        ax.scatter(x, y, color="C0", zorder=3, label="charged equilibria")
        for i, (xi, yi) in enumerate(zip(x, y, strict=True), start=1):
            ax.annotate(str(i), (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    xs = np.array([v for v in (*x, abs(res.linear_estimate) / STATC_PER_CM) if np.isfinite(v) and v > 0])
    if xs.size and np.isfinite(res.linear_estimate):
        grid = np.geomspace(xs.min() / 1.5, xs.max() * 1.5, 50)
        ax.plot(grid, abs(res.target) / scale * grid / (abs(res.linear_estimate) / STATC_PER_CM), "--", color="0.5",
                label="linear estimate (uncharged shape)")
    ax.axhline(abs(res.target) / scale, color="C3", lw=1, label=f"target {abs(res.target) / scale:.4g} {unit}")
    if res.success:
        ax.scatter([abs(res.line_density) / STATC_PER_CM], [abs(res.reading) / scale], marker="*", s=160,
                   color="C3", zorder=4, label="answer")
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import LogFormatter

    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(LogFormatter(labelOnlyBase=False))
        axis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(2, 0.5)))
    ax.set_xlabel("|line charge density|, statC/cm")
    ax.set_ylabel(f"{'|E|' if res.quantity == 'field' else '|potential|'} at probe {res.probe!r}, {unit}")
    ax.set_title(f"{res.status}: {len(pts)} equilibria, probe {res.probe_mode}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(True, which="both", alpha=0.2)
    # the tress seen from the side (y-z: the probe along +y), uncharged beside the answer
    ans = res.run.nodes if res.run is not None else None
    gap0 = res.points[0].probe_clearance if res.points else math.nan
    for axis, nodes, colour, title, gap in ((bx, res.uncharged_nodes, "0.45", "uncharged", gap0),
                                            (cx, ans, "C0", "at the answer", res.probe_clearance)):
        if nodes is not None:
            for f in nodes:
                axis.plot(f[:, 1] * 100, f[:, 2] * 100, color=colour, lw=0.3)
        else:
            axis.text(0.5, 0.5, "no answer", transform=axis.transAxes, ha="center")
        axis.plot([res.probe_position[1] * 100], [res.probe_position[2] * 100], "v", color="C3", ms=8)
        axis.set_aspect("equal", adjustable="box")
        axis.set_xlabel("y, cm")
        near = f"\nnearest fiber {gap * 100:.3g} cm from the probe" if np.isfinite(gap) and nodes is not None else ""
        axis.set_title(f"side view, {title}{near}", fontsize=9)
    bx.set_ylabel("z, cm")
    fig.suptitle(f"calibrate: {abs(res.line_density) / STATC_PER_CM:.4g} statC/cm "
                 f"(linear estimate {abs(res.linear_estimate) / STATC_PER_CM:.4g})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["CalibrationPoint", "CalibrationResult", "PROBE_MODES", "QUANTITIES", "RootSearch", "calibrate",
           "check_inputs", "find_root", "parse_target", "plot_calibration"]
