"""The Coulomb energy of tracer charges as a load on rod nodes (`hairfield.loads.NodePotential`)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.coulomb.engine import DEFAULT_REGULARISATION, evaluate

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



# -------------------------------------------------------------------------- energy of the tracers
class TracerCoulombPotential:
    """The Coulomb energy of the tracers as a function of the rod nodes.

    Implements `hairfield.statics.NodePotential` for the coupled equilibrium:

        U(nodes) = 1/2 sum_i q_i phi_i(W nodes),    dU/dnodes = -W^T (q E),

    with W the tracer map (`hairfield.tracers.TracerMap`) and phi, E from `evaluate`
    at the tracers (self term excluded). The ball kernel is symmetric, so -q E is the
    exact gradient of U for the ``direct`` engine and to the engine's accuracy for the
    others (tests/test_coulomb.py checks it by finite differences).

    Parameters
    ----------
    tracers : TracerMap
        Built once for the rod system.
    method, tolerance, regularisation, threads
        Passed to `evaluate`.
    """

    separable = False

    def __init__(
        self,
        tracers: Any,
        *,
        method: str = "auto",
        tolerance: float = 1e-6,
        regularisation: float = DEFAULT_REGULARISATION,
        threads: int | None = None,
    ) -> None:
        self.tracers = tracers
        self.options: dict[str, Any] = {
            "method": method,
            "tolerance": tolerance,
            "regularisation": regularisation,
            "threads": threads,
        }
        self.last_info: dict[str, Any] = {}

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and its gradient with respect to the nodes (N, 3), J/m."""
        x = self.tracers.positions(nodes)
        q = self.tracers.charges
        self.last_info = {}
        pot, e = evaluate(x, q, info=self.last_info, **self.options)
        energy = 0.5 * float(np.dot(q, pot))
        return energy, -self.tracers.to_nodes(q[:, None] * e)
