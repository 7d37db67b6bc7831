"""The FEM head correction as a load on the charged equilibrium (issue 6, Sec. 5).

The paper (Sec. 2.5) neglects the head's influence on the field. With a conductor head
the charges induce charge on it, whose field at the tracers is E_corr = -grad psi,
psi = phi - phi_0 the head correction of `hairfield.fem.solve.solve` (``correction=True``).
`HeadCorrectionPotential` hands it to the equilibrium solver as a
`hairfield.loads.NodePotential` with psi frozen: energy sum_i q_i psi(x_i), gradient
W^T (-q E_corr) through the tracer map W. At the configuration where psi was computed
these are the exact image forces (reciprocity: d/dx_i of 1/2 sum q psi[x] is q_i E_corr);
a staggered loop (recompute psi on the new equilibrium, solve again) converges to the
coupled equilibrium, in a few rounds when the correction is a perturbation.

Pass it as ``potentials=[HeadCorrectionPotential(psi, tracers)]`` to
`hairfield.charged.equilibrium.solve_charged` or `hairfield.rod.statics.solve_equilibrium`.
"""

from __future__ import annotations

import logging
import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


class HeadCorrectionPotential:
    """Frozen FEM head correction as a separable node potential.

    Parameters
    ----------
    correction : FemSolution
        From ``solve(..., correction=True)``: psi in V.
    tracers : hairfield.charged.tracers.TracerMap
        Tracer charges and their map from the nodes.
    scale : float
        Charging fraction applied to the tracer charges (the correction itself is
        linear in the charge: pass the psi of the full charge and scale both).
    """

    separable = True  # each tracer feels a fixed external field: fibers are independent

    def __init__(self, correction: Any, tracers: Any, *, scale: float = 1.0) -> None:
        self.correction = correction
        self.tracers = tracers
        self.scale = float(scale)
        self.evaluations = 0

    def fields(self, nodes: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Tracer positions (M, 3) m, psi (M,) V and E_corr (M, 3) V/m at node positions (N, 3)."""
        pos = np.asarray(self.tracers.positions(nodes))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            # the cell values: a ball per tracer (`BallRecovery`) would cost ~70 evaluations each
            psi, e = self.correction.evaluate(pos, recover=False)
        bad = ~np.isfinite(psi)
        if bad.any():
            log.warning("%d tracer(s) outside the FEM mesh: no head correction there", int(bad.sum()))
            psi = np.where(bad, 0.0, psi)
            e = np.where(bad[:, None], 0.0, e)
        self.evaluations += 1
        return pos, psi, e

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy sum_i (scale q_i)^2/q_i psi_i (J) and its gradient (N, 3) J/m."""
        _, psi, e = self.fields(nodes)
        # psi was computed for the full charge q: at fraction s the induced charge is s psi
        q = np.asarray(self.tracers.charges) * self.scale
        s = self.scale
        energy = float(q @ (s * psi))
        grad = -np.asarray(self.tracers.to_nodes(q[:, None] * (s * e)))
        return energy, grad


def head_corrected_equilibrium(
    solve_equilibrium: Any,
    tracers: Any,
    mesh_spec_of: Any,
    *,
    head: str = "grounded",
    head_potential: float = 0.0,
    head_charge: float = 0.0,
    degree: int = 2,
    rounds: int = 2,
    cache_dir: Any = None,
) -> tuple[Any, dict[str, Any]]:
    """The charged equilibrium with the FEM head correction, staggered.

    Round 0 is the equilibrium without the correction; every further round computes
    psi on the last equilibrium's tracers and solves again with the frozen
    `HeadCorrectionPotential`.

    Parameters
    ----------
    solve_equilibrium : callable
        ``solve_equilibrium(potentials) -> ChargedResult`` (e.g. a closure over
        `hairfield.charged.equilibrium.solve_charged` with the scene's settings), given the extra
        node potentials.
    tracers : hairfield.charged.tracers.TracerMap
    mesh_spec_of : callable
        ``mesh_spec_of(tracer_positions) -> MeshSpec`` with the conductor head.
    head, head_potential, head_charge, degree
        As in `hairfield.fem.solve.solve`.
    rounds : int
        Correction rounds (>= 1).
    cache_dir : Path, optional
        Mesh cache.

    Returns
    -------
    result : ChargedResult
        The last equilibrium.
    info : dict
        ``rounds``, ``tip_shift`` (largest node move per round, m), ``head_charge``,
        ``head_potential``, ``fem_seconds``.
    """
    import time

    from hairfield.fem.mesh import build_mesh
    from hairfield.fem.solve import solve

    if rounds < 1:
        raise ValueError(f"rounds = {rounds!r}: must be >= 1")
    res = solve_equilibrium([])
    shifts: list[float] = []
    fem_seconds = 0.0
    corr = None
    for _ in range(rounds):
        nodes = res.equilibrium.nodes
        pos = np.asarray(tracers.positions(nodes))
        t = time.perf_counter()
        m = build_mesh(mesh_spec_of(pos), cache_dir=cache_dir)
        corr = solve(
            m,
            pos,
            np.asarray(tracers.charges),
            degree=degree,
            head=head,
            head_potential=head_potential,
            head_charge=head_charge,
            correction=True,
        )
        fem_seconds += time.perf_counter() - t
        new = solve_equilibrium([HeadCorrectionPotential(corr, tracers)])
        shifts.append(float(np.linalg.norm(new.equilibrium.nodes - nodes, axis=1).max()))
        res = new
        log.info("head correction round %d: largest node shift %.3g m", len(shifts), shifts[-1])
    assert corr is not None
    info = {
        "rounds": rounds,
        "node_shift": shifts,
        "head_charge": corr.head_charge,
        "head_potential": corr.head_potential,
        "fem_seconds": fem_seconds,
    }
    return res, info
