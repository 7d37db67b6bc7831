"""Tracer charges along the fibers (paper Sec. 2.2) and their map to and from the nodes.

The charge of a fiber is carried by point charges ("tracers") at a constant density
along arc length, independent of the rod's node discretisation. Fiber f of length
L_f gets ``n_f = max(1, round(rho * L_f))`` tracers (rho = ``[charge] tracer_density``)
at the cell centres

    s_j = (j + 1/2) L_f / n_f,        j = 0 .. n_f - 1,

each carrying ``q_f = lambda L_f / n_f`` (lambda = ``[charge] line_density``), which is
lambda / rho whenever rho L_f is an integer (the paper's tress: 330/m x 30 cm = 99) and
keeps the total charge lambda L_f exact otherwise.

The rod is inextensible (`hairfield.rod`): every segment keeps its length h_f, so the
arc length of a point is fixed by the segment it lies on and its fraction along it. A
tracer at s lies on segment k = floor(s / h) at fraction t = s / h - k,

    x_tracer = (1 - t) x_k + t x_{k+1},

a fixed linear map ``positions = W nodes`` with a (M, N) sparse W of two entries per
row, recomputed after every deformation by one sparse product. Its transpose hands
tracer forces back to the nodes, ``F_nodes = W^T F_tracers``, which does the same
virtual work for every node displacement: F_nodes . dx_nodes = F_tracers . (W dx_nodes).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]



@dataclass(frozen=True)
class TracerMap:
    """Tracer charges of a set of fibers and the linear map from node positions.

    Built once per rod system by `tracer_map`; `positions` and `to_nodes` are one
    sparse product each, cheap enough to call at every iteration of an equilibrium.

    Attributes
    ----------
    matrix : (M, N) scipy.sparse.csr_matrix
        Interpolation weights: tracer positions = ``matrix @ nodes``.
    charges : (M,) float64
        Charge of every tracer, C.
    fiber : (M,) int64
        Fiber index of every tracer.
    offsets : (F + 1,) int64
        Fiber f owns tracers ``offsets[f]:offsets[f+1]`` (CSR, like the rod's nodes).
    arc_length : (M,) float64
        Arc length of every tracer from its fiber's root, m.
    """

    matrix: sp.csr_matrix
    charges: FloatArray
    fiber: IntArray
    offsets: IntArray
    arc_length: FloatArray

    @property
    def n_tracers(self) -> int:
        """Number of tracers M."""
        return int(self.charges.shape[0])

    @property
    def n_nodes(self) -> int:
        """Number of rod nodes N the map expects."""
        return int(self.matrix.shape[1])

    def positions(self, nodes: FloatArray) -> FloatArray:
        """Tracer positions of a configuration.

        Parameters
        ----------
        nodes : (N, 3) float64
            Node positions of every fiber, back to back (`RodSystem.node_offsets`), m.

        Returns
        -------
        (M, 3) float64
            Tracer positions, m.
        """
        nodes = np.asarray(nodes, dtype=np.float64)
        if nodes.shape != (self.n_nodes, 3):
            raise ValueError(f"nodes has shape {nodes.shape}; expected ({self.n_nodes}, 3)")
        return np.asarray(self.matrix @ nodes)

    def subset(self, fibers: IntArray, nodes: IntArray) -> tuple[TracerMap, IntArray]:
        """The tracers of some fibers, mapped from those fibers' nodes alone.

        Parameters
        ----------
        fibers : (G,) int
            Fiber indices, in the order of the subset.
        nodes : (n,) int
            Node indices of those fibers, back to back in the same order (as
            `hairfield.rod.system.RodSystem.subset` returns them).

        Returns
        -------
        TracerMap
            The subset's map (tracer positions from the (n, 3) subset nodes).
        (m,) int64
            Indices of its tracers in this map.
        """
        fibers = np.asarray(fibers, dtype=np.int64)
        lo, hi = self.offsets[fibers], self.offsets[fibers + 1]
        index = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)]).astype(np.int64)
        count = hi - lo
        sub = TracerMap(
            matrix=self.matrix[index][:, np.asarray(nodes)].tocsr(),
            charges=self.charges[index],
            fiber=np.repeat(np.arange(len(fibers), dtype=np.int64), count),
            offsets=np.concatenate([[0], np.cumsum(count)]).astype(np.int64),
            arc_length=self.arc_length[index],
        )
        return sub, index

    def to_nodes(self, forces: FloatArray) -> FloatArray:
        """Hand tracer forces to the nodes with the same virtual work (the transpose map).

        Parameters
        ----------
        forces : (M, 3) float64
            Force on every tracer, N.

        Returns
        -------
        (N, 3) float64
            Equivalent nodal forces, N: ``F_nodes . dx == forces . (W dx)`` for every
            node displacement dx.
        """
        forces = np.asarray(forces, dtype=np.float64)
        if forces.shape != (self.n_tracers, 3):
            raise ValueError(f"forces has shape {forces.shape}; expected ({self.n_tracers}, 3)")
        return np.asarray(self.matrix.T @ forces)


def tracers_per_fiber(lengths: FloatArray, tracer_density: float) -> IntArray:
    """Tracer count of every fiber, ``max(1, round(tracer_density * length))``.

    Parameters
    ----------
    lengths : (F,) float64
        Fiber lengths, m.
    tracer_density : float
        Tracers per metre of fiber, 1/m.

    Returns
    -------
    (F,) int64
    """
    lengths = np.asarray(lengths, dtype=np.float64)
    return np.maximum(1, np.rint(tracer_density * lengths)).astype(np.int64)


def tracer_map(
    node_offsets: IntArray,
    segment_length: FloatArray,
    *,
    line_density: float,
    tracer_density: float,
) -> TracerMap:
    """Tracers at constant arc-length density on fibers stored back to back.

    Parameters
    ----------
    node_offsets : (F + 1,) int
        Fiber f owns nodes ``node_offsets[f]:node_offsets[f+1]`` (`RodSystem.node_offsets`).
    segment_length : (F,) float64
        Segment length h of every fiber, m (equal segments, inextensible rod).
    line_density : float
        Charge per length of fiber lambda, C/m.
    tracer_density : float
        Tracers per metre of fiber rho, 1/m (> 0).

    Returns
    -------
    TracerMap

    Raises
    ------
    ValueError
        If the offsets and segment lengths disagree, a fiber has no segment, or a
        density is not finite (tracer_density must be > 0).
    """
    noff = np.asarray(node_offsets, dtype=np.int64)
    h = np.asarray(segment_length, dtype=np.float64)
    if noff.ndim != 1 or noff.shape[0] != h.shape[0] + 1:
        raise ValueError(
            f"node_offsets has shape {noff.shape}; "
            f"expected ({h.shape[0] + 1},) for {h.shape[0]} fibers"
        )
    nseg = np.diff(noff) - 1
    if np.any(nseg < 1):
        raise ValueError("node_offsets: every fiber needs at least two nodes")
    if not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise ValueError("segment_length: every entry must be finite and > 0")
    if not np.isfinite(tracer_density) or tracer_density <= 0:
        raise ValueError(
            f"tracer_density = {tracer_density!r}: must be finite and > 0 (tracers per metre)"
        )
    if not np.isfinite(line_density):
        raise ValueError(f"line_density = {line_density!r}: must be finite (C/m)")
    lengths = h * nseg
    count = tracers_per_fiber(lengths, tracer_density)
    toff = np.concatenate([[0], np.cumsum(count)]).astype(np.int64)
    m = int(toff[-1])
    fiber = np.repeat(np.arange(h.shape[0], dtype=np.int64), count)
    j = np.arange(m, dtype=np.int64) - toff[fiber]
    s = (j + 0.5) * (lengths / count)[fiber]
    u = s / h[fiber]
    k = np.minimum(np.floor(u).astype(np.int64), nseg[fiber] - 1)
    t = u - k
    first = noff[fiber] + k
    rows = np.repeat(np.arange(m, dtype=np.int64), 2)
    cols = np.stack([first, first + 1], axis=1).ravel()
    vals = np.stack([1.0 - t, t], axis=1).ravel()
    w = sp.csr_matrix((vals, (rows, cols)), shape=(m, int(noff[-1])))
    charges = (line_density * lengths / count)[fiber]
    log.debug("tracer map: %d tracers on %d fibers", m, h.shape[0])
    return TracerMap(matrix=w, charges=charges, fiber=fiber, offsets=toff, arc_length=s)


def tracer_map_for_system(
    system: object, *, line_density: float, tracer_density: float
) -> TracerMap:
    """`tracer_map` of a `hairfield.rod.system.RodSystem`.

    Parameters
    ----------
    system : RodSystem
        The fibers (its ``node_offsets`` and ``segment_length`` are used).
    line_density : float
        C/m.
    tracer_density : float
        1/m.
    """
    return tracer_map(
        system.node_offsets,  # type: ignore[attr-defined]
        system.segment_length,  # type: ignore[attr-defined]
        line_density=line_density,
        tracer_density=tracer_density,
    )


__all__ = ["TracerMap", "tracer_map", "tracer_map_for_system", "tracers_per_fiber"]
