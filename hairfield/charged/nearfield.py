"""Exact Coulomb energy of listed close tracer pairs (whole set or one group of fibers)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.loads.protocol import NodeLoad

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



def _pair_terms(d: FloatArray, qq: FloatArray, a: float) -> tuple[float, FloatArray]:
    """Energy (J) of pairs, and the force on the first of each pair from the second (P, 3), N.

    Pairs at separations d (P, 3) with charge products qq (P,), under the regularised kernel of
    `hairfield.coulomb.kernels.regularised_kernel` (repulsive for like charges).
    """
    from hairfield.constants import K_COULOMB
    from hairfield.coulomb.engine import regularised_kernel

    if len(d) == 0:
        return 0.0, np.zeros((0, 3))
    big_g, small_g = regularised_kernel(np.sqrt(np.einsum("ij,ij->i", d, d)), a)
    return K_COULOMB * float(qq @ big_g), (K_COULOMB * qq * small_g)[:, None] * d


def _gather(index: NDArray[np.int64], f: FloatArray, m: int) -> FloatArray:
    """(m, 3) sums of the rows of f (P, 3) by their target index (P,)."""
    return np.stack([np.bincount(index, weights=f[:, c], minlength=m) for c in range(3)], axis=1)


class NearField(NodeLoad):
    """Exact Coulomb energy of a fixed list of close tracer pairs.

    E_near = k sum_(i<j in pairs) q_i q_j G_a(|p_i - p_j|), with the regularised kernel
    G_a of `hairfield.coulomb.kernels.regularised_kernel` (the same every engine applies), so
    near + far is the full Coulomb energy at the point where the far part was frozen.
    """

    separable = False

    def __init__(self, tracers: Any, pairs: NDArray[np.int64], charges: FloatArray, regularisation: float) -> None:
        self.tracers = tracers
        self.i = np.ascontiguousarray(pairs[:, 0])
        self.j = np.ascontiguousarray(pairs[:, 1])
        self.qq = charges[self.i] * charges[self.j]
        self.a = regularisation
        self.m = len(charges)

    def tracer_forces(self, pos: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and forces (M, 3) on the tracers from the listed pairs."""
        energy, fij = _pair_terms(pos[self.i] - pos[self.j], self.qq, self.a)
        return energy, _gather(self.i, fij, self.m) - _gather(self.j, fij, self.m)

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
        self.ci, self.cpos, self.cqq = cross, cross_positions, charges[cross] * cross_charges

    def tracer_forces(self, pos: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and forces (M, 3) from the group's pairs and its pairs with the held tracers."""
        energy, f = super().tracer_forces(pos)
        e_c, f_c = _pair_terms(pos[self.ci] - self.cpos, self.cqq, self.a)
        return energy + e_c, f + _gather(self.ci, f_c, self.m)
