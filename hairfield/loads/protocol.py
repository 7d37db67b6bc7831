"""The load protocol: what a load on rod nodes offers the equilibrium solvers.

Every solver calls a load through `NodePotential` only: its energy and gradient, whether
it is `separable` (acts on each node alone, so fibers may be solved in independent
chunks), `restrict` (the same load on a subset of the nodes) and `grid_kernel` (a compiled
kernel the per-fiber solver can run in place of Python calls, or None). Loads of ours
derive from `NodeLoad`, which gives the defaults; `as_load` adapts any other callable
with a ``separable`` attribute (a user's load, a test's) once, at the solver's entry, so
that no solver probes a load with ``hasattr``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Nodes = slice | NDArray[np.int64]


@runtime_checkable
class NodePotential(Protocol):
    """A configuration-dependent conservative load: an energy of the node positions.

    Examples: the scalp repulsion and head barrier (separable: each node on its own),
    the Coulomb energy of the tracers (couples all fibers).
    """

    separable: bool

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and its gradient with respect to the node positions (N, 3), J/m."""
        ...

    def restrict(self, nodes: Nodes) -> NodePotential:
        """The same load on the nodes `nodes` of the system (a slice or an index array)."""
        ...

    def grid_kernel(self) -> Any | None:
        """A compiled kernel for the per-fiber solver (`hairfield.loads.barrier.BarrierGrid`), or None."""
        ...


class NodeLoad:
    """Base of our loads: the protocol's defaults (not separable, node-by-node restriction, no kernel)."""

    separable: bool = False

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and its gradient (N, 3), J/m: every load defines it."""
        raise NotImplementedError(f"{type(self).__name__} does not define its energy")

    def restrict(self, nodes: Nodes) -> NodeLoad:
        """A separable load acts node by node: on a subset of the nodes it is itself."""
        if not self.separable:
            raise ValueError(f"{type(self).__name__} couples all fibers: it cannot act on a subset of the nodes")
        return self

    def grid_kernel(self) -> Any | None:
        """No compiled kernel."""
        return None


class _Adapted(NodeLoad):
    """A callable with ``separable`` (and optionally ``restrict``/``grid_kernel``) as a `NodePotential`."""

    def __init__(self, load: Any) -> None:
        self.load = load
        self.separable = bool(getattr(load, "separable", False))

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        return self.load(nodes)  # type: ignore[no-any-return]

    def restrict(self, nodes: Nodes) -> NodeLoad:
        own = getattr(self.load, "restrict", None)
        return as_load(own(nodes)) if own is not None else super().restrict(nodes)

    def grid_kernel(self) -> Any | None:
        own = getattr(self.load, "grid_kernel", None)
        return own() if own is not None else None


def as_load(load: Any) -> NodeLoad:
    """`load` as the full protocol: a `NodeLoad` as it is, any other callable adapted once.

    Raises
    ------
    TypeError
        When `load` is not callable.
    """
    if isinstance(load, NodeLoad):
        return load
    if not callable(load):
        raise TypeError(f"a load must be callable (nodes -> energy, gradient); got {type(load).__name__}")
    return _Adapted(load)
