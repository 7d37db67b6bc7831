"""The head stage of a run: barrier loads for a scene, the head's summary and plan entry."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from hairfield.head.model import HeadModel
from hairfield.loads.barrier import HeadBarrier, ScalpRepulsion, barrier_stiffness

if TYPE_CHECKING:
    from hairfield.loads.protocol import NodePotential
    from hairfield.rod.system import RodSystem
    from hairfield.scene import Scene

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



# ----------------------------------------------------------------------------- pipeline
def node_charges(system: RodSystem, line_density: float) -> FloatArray:
    """(N,) fiber charge lumped to the nodes (trapezoidal, root nodes 0), C."""
    h = np.repeat(system.segment_length, system.segments_per_fiber + 1)
    q = line_density * h
    off = system.node_offsets
    q[off[:-1]] = 0.0  # clamped roots: their force does no work
    q[off[1:] - 1] *= 0.5
    return q


def head_potentials(scene: Scene, system: RodSystem, head: HeadModel) -> list[NodePotential]:
    """Make the head's node potentials: the barrier, and eq. (8) when both are charged.

    The barrier stiffness is ``[head] contact_stiffness`` or `barrier_stiffness` from the
    material's weight (per fiber); the repulsion runs when ``[head] surface_charge`` and
    ``[charge] line_density`` are both non-zero.
    """
    hs = scene.head
    assert hs is not None
    # The barrier's stiffness is a scalar (the compiled per-fiber solver needs one, see
    # `HeadBarrier.grid_kernel`). The clamped roots need no exclusion: their forces do no
    # work and their energy is a constant.
    if hs.contact_stiffness is not None:
        k = float(hs.contact_stiffness)
    else:
        lo, hi = head.bounds
        radius = 0.25 * float((hi - lo)[:2].sum())  # mean half-width of the head, m
        g = float(np.linalg.norm(scene.environment.gravity))
        lin = float(system.node_mass.sum()) / max(float(system.lengths.sum()), 1e-300)
        k = barrier_stiffness(
            lin,
            float(system.lengths.mean()),
            g,
            float(system.segment_length.mean()),
            thickness=hs.contact_layer,
            radius=radius,
        )
    pots: list[NodePotential] = [HeadBarrier(head, k, thickness=hs.contact_layer)]
    if scene.charged and hs.surface_charge != 0.0:
        assert scene.charge is not None
        # the fiber charge lumped to the nodes for eq. (8): lambda h, half at the tip (the
        # trapezoidal rule; a full share there made the bent fiber converge at first order,
        # tip +3.2 % at 20 segments). Per-node charges are sliced by `restrict` in chunks.
        q = node_charges(system, scene.charge.line_density)
        pots.append(ScalpRepulsion(head, q, hs.surface_charge, min_distance=hs.min_distance))
    return pots


def head_summary(
    head: HeadModel, nodes: FloatArray, system: RodSystem, thickness: float
) -> dict[str, object]:
    """Figures of the head stage for ``summary.json`` (grid, mesh checks, contact)."""
    free = np.ones(system.n_nodes, dtype=bool)
    free[system.node_offsets[:-1]] = False
    d, _ = head.signed_distance(nodes[free]) if free.any() else (np.zeros(0), None)
    r = head.report
    return {
        "head": {
            "name": head.name,
            "vertices": r.n_vertices,
            "triangles": r.n_faces,
            "closed": r.closed,
            "holes": r.holes,
            "area": r.area,
            "volume": r.volume,
            "sdf_grid": list(head.field.shape),
            "sdf_seconds": head.field.seconds,
            "sdf_cached": head.field.seconds == 0.0,
            "min_node_distance": float(d.min()) if d.size else None,
            "nodes_inside": int((d < 0).sum()),
            "nodes_in_contact_layer": int((d < thickness).sum()),
        }
    }


def plan_stage(scene: Scene) -> tuple[bool, str, float]:
    """Say whether the head stage runs: (runs, reason, estimated seconds), for the plan."""
    hs = scene.head
    if hs is None:
        return False, "no [head] section: no distance field, no scalp repulsion", 0.0
    if hs.mesh is None and hs.shape == "none":
        return False, '[head] shape = "none": no distance field, no scalp repulsion', 0.0
    from hairfield.head.model import SDF_SECONDS_PER_POINT

    n = hs.sdf_resolution
    what = hs.mesh.name if hs.mesh is not None else hs.shape
    rep = (
        "eq. (8) repulsion"
        if (scene.charged and hs.surface_charge != 0.0)
        else "no repulsion (no surface charge)"
    )
    reason = (
        f"{what} head, distance grid {n}^3 = {n**3:,} points (cached on disk after the first run), "
        f"contact barrier {hs.contact_layer * 1e3:.3g} mm, {rep}"
    )
    return True, reason, SDF_SECONDS_PER_POINT * n**3
