"""The Coulomb stage of a run: field at the tracers, probes and field map, and its files."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.coulomb.fieldmap import FieldMap, field_map, probe_values, write_vti
from hairfield.io.render import render_slice

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



# ----------------------------------------------------------------------------- pipeline stage
@dataclass
class CoulombStage:
    """What the Coulomb stage of a charged run computed (`coulomb_stage`).

    Attributes
    ----------
    positions : (M, 3) float64
        Tracer positions, m.
    charges : (M,) float64
        C.
    potential : (M,) float64
        V, self term excluded.
    field : (M, 3) float64
        V/m at the tracers.
    method : str
        Engine used at the tracers.
    probes : dict
        `probe_values` of the scene's probes.
    fmap : FieldMap or None
        The grid, when ``[output] grid`` asks for one.
    seconds : dict
        Wall time per part, s.
    fiber : (M,) int64
        The fiber each tracer belongs to.
    arc_length : (M,) float64
        The tracer's arc length from its fiber's root, m.
    """

    positions: FloatArray
    charges: FloatArray
    potential: FloatArray
    field: FloatArray
    method: str
    probes: dict[str, dict[str, Any]]
    fmap: FieldMap | None
    seconds: dict[str, float]
    fiber: NDArray[np.int64]
    arc_length: FloatArray

    def summary(self) -> dict[str, Any]:
        """Return the figures ``summary.json`` gains for a charged scene."""
        mag = np.linalg.norm(self.field, axis=1)
        return {
            "mean_field_at_tracers": float(mag.mean()),
            "max_field_at_tracers": float(mag.max()),
            "tracers": int(self.charges.shape[0]),
            "total_charge": float(self.charges.sum()),
            "coulomb_method": self.method,
            "probes": self.probes,
        }


def coulomb_stage(scene: Any, system: Any, nodes: FloatArray, *, reuse: dict[str, Any] | None = None) -> CoulombStage:
    """Tracers on the final nodes, the field at the tracers, the probes and the grid.

    Parameters
    ----------
    scene : Scene
        A charged scene (``scene.charged``).
    system : RodSystem
        The fibers.
    nodes : (N, 3) float64
        Node positions, m, back to back.
    reuse : dict, optional
        A Coulomb evaluation already made (`hairfield.charged.ChargedResult.fields`):
        used for the tracers when its positions and charges are exactly those of
        `nodes`, which saves one evaluation (a minute for the half scalp).

    Returns
    -------
    CoulombStage
    """
    import time

    from hairfield.charged.tracers import tracer_map_for_system
    from hairfield.coulomb.engine import evaluate

    ch = scene.charge
    cl = scene.coulomb
    opts = {"method": cl.method, "tolerance": cl.tolerance, "regularisation": cl.regularisation}
    sec: dict[str, float] = {}
    t = time.perf_counter()
    tm = tracer_map_for_system(
        system, line_density=ch.line_density, tracer_density=ch.tracer_density
    )
    x = tm.positions(nodes)
    info: dict[str, Any] = {}
    if (reuse and reuse.get("positions") is not None and np.array_equal(reuse["positions"], x)
            and np.array_equal(reuse["charges"], tm.charges)):
        pot, e, info["method"] = reuse["potential"], reuse["field"], reuse["method"]
        log.debug("tracer field reused from the equilibrium's last Coulomb evaluation")
    else:
        pot, e = evaluate(x, tm.charges, info=info, **opts)
    sec["tracers"] = time.perf_counter() - t
    t = time.perf_counter()
    probes = probe_values(x, tm.charges, {p.name: p.position for p in scene.probes}, **opts)
    sec["probes"] = time.perf_counter() - t
    fmap = None
    grid = scene.output.grid
    if grid is not None:
        t = time.perf_counter()
        fmap = field_map(x, tm.charges, resolution=grid.resolution, padding=grid.padding, **opts)
        sec["field_map"] = time.perf_counter() - t
    return CoulombStage(x, tm.charges, pot, e, str(info["method"]), probes, fmap, sec,
                        fiber=np.asarray(tm.fiber, dtype=np.int64), arc_length=np.asarray(tm.arc_length, dtype=float))


def write_coulomb_files(out: Path, stage: CoulombStage, *, png: bool = True, vtp: bool = True,
                        title: str = "") -> None:
    """Write ``tracers.npz``, ``tracers.vtp`` and, with a grid, ``field.vti`` and ``field_slice.png``.

    The contract of these files is docs/outputs.md.
    """
    from hairfield.io.vtk import write_points_vtp

    out = Path(out)
    mag = np.linalg.norm(stage.field, axis=1)
    np.savez_compressed(
        out / "tracers.npz",
        positions=stage.positions,
        charges=stage.charges,
        potential=stage.potential,
        field=stage.field,
        fiber=stage.fiber,
        arc_length=stage.arc_length,
    )
    if vtp:
        write_points_vtp(out / "tracers.vtp", stage.positions, {
            "fiber": stage.fiber.astype(np.int32), "arc_length": stage.arc_length, "charge": stage.charges,
            "potential": stage.potential, "field": stage.field, "E_magnitude": mag})
    if stage.fmap is not None:
        write_vti(out / "field.vti", stage.fmap)
        if png:
            probes = {f"{n}: |E| {np.linalg.norm(p['field']) / 1e3:.3g} kV/m": np.asarray(p["position"])
                      for n, p in stage.probes.items()}
            render_slice(out / "field_slice.png", stage.fmap, charges_at=stage.positions, probes=probes,
                         title=title)
