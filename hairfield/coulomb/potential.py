"""The Coulomb energy of tracer charges as a load on rod nodes (`hairfield.loads.NodePotential`)."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.coulomb.engine import evaluate
from hairfield.loads.protocol import NodeLoad

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]






class CoulombPotential(NodeLoad):
    """The Coulomb energy of the tracers as a load on the rod nodes (`hairfield.loads.NodePotential`).

        U(nodes) = 1/2 sum_i q_i phi_i(W nodes),    dU/dnodes = -W^T (q E),

    with W the tracer map (`hairfield.charged.tracers.TracerMap`) and phi, E from `evaluate`
    at the tracers (self term excluded). The ball kernel is symmetric, so -q E is the
    exact gradient of U for the ``direct`` engine and to the engine's accuracy for the
    others (tests/test_coulomb.py checks it by finite differences). Not separable: it
    couples all fibers. The one Coulomb load every solver uses.

    Parameters
    ----------
    tracers : TracerMap
        Built once for the rod system.
    scale : float
        Charging fraction: the tracer charges are ``scale * tracers.charges``.
    method, tolerance, regularisation, threads
        Passed to `evaluate` (regularisation None: its default).
    """

    separable = False

    def __init__(self, tracers: Any, *, scale: float = 1.0, method: str = "auto", tolerance: float = 1e-6,
                 regularisation: float | None = None, threads: int | None = None) -> None:
        self.tracers = tracers
        self.threads = threads
        self.scale = float(scale)
        self.method = method
        self.tolerance = tolerance
        self.regularisation = regularisation
        self.evaluations = 0
        self.seconds = 0.0
        self.last: dict[str, FloatArray] = {}
        #: what `evaluate` reported about the last evaluation (engine, close pairs, ...)
        self.last_info: dict[str, Any] = {}

    @property
    def charges(self) -> FloatArray:
        """(M,) tracer charges at the current charging fraction, C."""
        return np.asarray(self.tracers.charges) * self.scale

    def fields(self, nodes: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Tracer positions (M, 3), potential (M,) and field (M, 3) for node positions (N, 3)."""
        t = time.perf_counter()
        pos = self.tracers.positions(nodes)
        kw: dict[str, Any] = {"method": self.method, "tolerance": self.tolerance, "threads": self.threads}
        if self.regularisation is not None:
            kw["regularisation"] = self.regularisation
        info: dict[str, Any] = {}
        phi, e = evaluate(pos, self.charges, info=info, **kw)
        self.last_info = info
        self.evaluations += 1
        self.seconds += time.perf_counter() - t
        self.last = {"positions": pos, "charges": self.charges, "potential": phi, "field": e,
                     "method": info.get("method", self.method)}
        return pos, phi, e

    def node_forces(self, nodes: FloatArray) -> FloatArray:
        """(N, 3) Coulomb forces handed to the nodes, N."""
        _, _, e = self.fields(nodes)
        return np.asarray(self.tracers.to_nodes(self.charges[:, None] * e))

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Coulomb energy 1/2 q . phi (J) and its gradient with respect to the nodes (N, 3)."""
        _, phi, e = self.fields(nodes)
        q = self.charges
        energy = 0.5 * float(q @ phi)
        grad = -np.asarray(self.tracers.to_nodes(q[:, None] * e))
        return energy, grad
