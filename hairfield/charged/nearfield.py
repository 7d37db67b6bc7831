"""Exact Coulomb energy of listed close tracer pairs (whole set or one group of fibers)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.constants import K_COULOMB
from hairfield.loads.pairs import pair_forces
from hairfield.loads.protocol import NodeLoad

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



class NearField(NodeLoad):
    """Exact Coulomb energy of a fixed list of close tracer pairs.

    E_near = k sum_(i<j in pairs) q_i q_j G_a(|p_i - p_j|), with the regularised kernel
    G_a of `hairfield.coulomb.kernels.regularised_kernel` (the same every engine applies), so
    near + far is the full Coulomb energy at the point where the far part was frozen.
    """

    separable = False

    def __init__(self, tracers: Any, pairs: NDArray[np.int64], charges: FloatArray, regularisation: float) -> None:
        self.tracers = tracers
        self.i = np.ascontiguousarray(pairs[:, 0], dtype=np.int64)
        self.j = np.ascontiguousarray(pairs[:, 1], dtype=np.int64)
        self.qq = charges[self.i] * charges[self.j]
        self.a = regularisation
        self.m = len(charges)

    def tracer_forces(self, pos: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and forces (M, 3) on the tracers from the listed pairs."""
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        e, f = pair_forces(pos, pos, self.i, self.j, self.qq, float(self.a), self.m, True)
        return K_COULOMB * float(e), K_COULOMB * f

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) of the listed pairs and its gradient with respect to the nodes (N, 3)."""
        e, f = self.tracer_forces(self.tracers.positions(nodes))
        return e, -np.asarray(self.tracers.to_nodes(f))


class GroupNear(NearField):
    """Close-pair energy of one group of fibers with the tracers outside it held fixed.

    E = k sum_(i<j, both in the group) q_i q_j G_a(|p_i - p_j|)
      + k sum_(i in the group, j outside) q_i q_j G_a(|p_i - p_j^fixed|),

    the group's part of `NearField` for a block Gauss-Seidel sweep over the groups.
    """

    def __init__(self, tracers: Any, pairs: NDArray[np.int64], charges: FloatArray, regularisation: float,
                 cross: NDArray[np.int64], cross_positions: FloatArray, cross_charges: FloatArray) -> None:
        super().__init__(tracers, pairs, charges, regularisation)
        self.ci = np.ascontiguousarray(cross, dtype=np.int64)
        self.cpos = np.ascontiguousarray(cross_positions, dtype=np.float64)
        self.cqq = charges[cross] * cross_charges
        self.cj = np.arange(len(self.ci), dtype=np.int64)

    def tracer_forces(self, pos: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and forces (M, 3) from the group's pairs and its pairs with the held tracers."""
        energy, f = super().tracer_forces(pos)
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        e_c, f_c = pair_forces(pos, self.cpos, self.ci, self.cj, self.cqq, float(self.a), self.m, False)
        return energy + K_COULOMB * float(e_c), f + K_COULOMB * f_c
