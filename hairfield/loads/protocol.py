"""The load protocol: what a load on rod nodes offers the equilibrium solvers."""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]



class NodePotential(Protocol):
    """A configuration-dependent conservative load: an energy of the node positions.

    Examples: the scalp repulsion and head barrier (separable: each node on its own),
    the Coulomb energy of the tracers (couples all fibers). ``separable`` tells the
    solver whether fibers may be minimised in independent chunks.
    """

    separable: bool

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and its gradient with respect to the node positions (N, 3), J/m."""
        ...
