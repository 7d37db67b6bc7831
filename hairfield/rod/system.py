"""The discrete Kirchhoff rod (paper Sec. 3): kinematics, energy and its gradient.

Each fiber is inextensible and unshearable (v = (0, 0, 1), paper Sec. 3.1), clamped at
its root, and discretised into ``n`` segments of equal length ``h``. The unknowns are
the joint rotation vectors theta_k (3 per joint, material frame), chained by
exponential maps (paper Sec. 3.3):

    R_0 = R_root exp([theta_0]),   R_k = R_{k-1} exp([theta_k]),   k = 1..n-1
    x_0 = x_root,                  x_{k+1} = x_k + h R_k e3

``theta_k = l_k u_k`` with the curvature/twist vector u_k of joint k over the length
``l_k`` that joint stands for: the root joint is a *half-cell hinge* (l_0 = h/2, from
the clamp to the first segment's midpoint), every other joint a full cell (l_k = h).
The half-cell clamp is what makes the tip position converge as O(h^2); a ghost
segment with zero rotation converges only as O(h).

Energy (paper eq. 11-15), dead loads in the global frame:

    U = sum_k 1/2 l_k (u_k - rest_u_k)^T C (u_k - rest_u_k)  -  sum_m F_m . x_m
      = sum_k 1/2 (theta_k - rest_theta_k)^T (C / l_k) (theta_k - rest_theta_k) - sum_m F_m . x_m

with C = diag(E I1, E I2, G J) (paper eq. 13) and F_m the total dead load at node m
(gravity lumped to the nodes by the trapezoidal rule, plus external point loads).

The gradient is exact and O(n) per fiber: joint k rotates everything beyond node k
rigidly about x_k, so with the torque tau_k = sum_{m>k} (x_m - x_k) x F_m

    dU/dtheta_k = (C / l_k)(theta_k - rest_theta_k) - J_r(theta_k)^T R_k^T tau_k

(J_r is the right Jacobian of SO(3)). Suffix sums give every tau_k in one sweep.

Fibers are stored back to back (CSR layout) so a tress, a scalp and a file of strands
of different lengths are one vectorised problem. The kernels are compiled with numba
(no library offers a batched static rod, PyElastica only has damped dynamics).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]



# ----------------------------------------------------------------------------- SO(3)
@numba.njit(cache=True, inline="always")
def _expm(wx: float, wy: float, wz: float, out: FloatArray) -> None:
    """Rodrigues' formula: out = exp([w]x), a 3x3 rotation (paper Sec. 3.3)."""
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-8:
        # Taylor series, error O(t^4)
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        t = np.sqrt(t2)
        a = np.sin(t) / t
        b = (1.0 - np.cos(t)) / t2
    out[0, 0] = 1.0 - b * (wy * wy + wz * wz)
    out[1, 1] = 1.0 - b * (wx * wx + wz * wz)
    out[2, 2] = 1.0 - b * (wx * wx + wy * wy)
    out[0, 1] = -a * wz + b * wx * wy
    out[1, 0] = a * wz + b * wx * wy
    out[0, 2] = a * wy + b * wx * wz
    out[2, 0] = -a * wy + b * wx * wz
    out[1, 2] = -a * wx + b * wy * wz
    out[2, 1] = a * wx + b * wy * wz


@numba.njit(cache=True, inline="always")
def _jr_transpose_times(wx: float, wy: float, wz: float, v: FloatArray, out: FloatArray) -> None:
    """Out = J_r(w)^T v with the right Jacobian J_r(w) = I - b [w] + c [w]^2."""
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-8:
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    else:
        t = np.sqrt(t2)
        b = (1.0 - np.cos(t)) / t2
        c = (t - np.sin(t)) / (t2 * t)
    # J_r^T = I + b [w] + c [w]^2  (since [w]^T = -[w])
    cx = wy * v[2] - wz * v[1]
    cy = wz * v[0] - wx * v[2]
    cz = wx * v[1] - wy * v[0]
    ccx = wy * cz - wz * cy
    ccy = wz * cx - wx * cz
    ccz = wx * cy - wy * cx
    out[0] = v[0] + b * cx + c * ccx
    out[1] = v[1] + b * cy + c * ccy
    out[2] = v[2] + b * cz + c * ccz


# ----------------------------------------------------------------------------- kernels
@numba.njit(cache=True, inline="always")
def chain_fiber(theta, h, root_pos, root_frame, nodes, frames, e):  # type: ignore[no-untyped-def]
    """Frames (n, 3, 3) and nodes (n + 1, 3) of one fiber from its joint rotations theta (n, 3).

    All arguments are the fiber's own views; e is a (3, 3) work array.
    """
    for i in range(3):
        nodes[0, i] = root_pos[i]
    for k in range(theta.shape[0]):
        _expm(theta[k, 0], theta[k, 1], theta[k, 2], e)
        for i in range(3):
            for j in range(3):
                if k == 0:
                    acc = root_frame[i, 0] * e[0, j] + root_frame[i, 1] * e[1, j] + root_frame[i, 2] * e[2, j]
                else:
                    acc = frames[k - 1, i, 0] * e[0, j] + frames[k - 1, i, 1] * e[1, j] + frames[k - 1, i, 2] * e[2, j]
                frames[k, i, j] = acc
        for i in range(3):
            nodes[k + 1, i] = nodes[k, i] + h * frames[k, i, 2]


@numba.njit(cache=True, inline="always")
def grad_fiber(theta, rest_theta, stiff_over_l, forces, nodes, frames, grad, loc, g3):  # type: ignore[no-untyped-def]
    """Energy of one fiber (returned, J) and its gradient dU/dtheta into grad (n, 3).

    From its computed chain (nodes (n + 1, 3), frames (n, 3, 3)) and the dead loads at its
    nodes, forces (n + 1, 3); all are the fiber's own views, loc and g3 (3,) work arrays.
    """
    el = 0.0
    pot = 0.0
    sf0 = sf1 = sf2 = 0.0
    sm0 = sm1 = sm2 = 0.0
    x00 = nodes[0, 0]
    x01 = nodes[0, 1]
    x02 = nodes[0, 2]
    for k in range(theta.shape[0] - 1, -1, -1):
        m = k + 1  # node at the far end of segment k
        px = nodes[m, 0] - x00
        py = nodes[m, 1] - x01
        pz = nodes[m, 2] - x02
        fx = forces[m, 0]
        fy = forces[m, 1]
        fz = forces[m, 2]
        pot -= fx * px + fy * py + fz * pz
        sf0 += fx
        sf1 += fy
        sf2 += fz
        sm0 += py * fz - pz * fy
        sm1 += pz * fx - px * fz
        sm2 += px * fy - py * fx
        # torque about x_k (node at the near end of segment k)
        qx = nodes[k, 0] - x00
        qy = nodes[k, 1] - x01
        qz = nodes[k, 2] - x02
        t0 = sm0 - (qy * sf2 - qz * sf1)
        t1 = sm1 - (qz * sf0 - qx * sf2)
        t2 = sm2 - (qx * sf1 - qy * sf0)
        for i in range(3):
            loc[i] = frames[k, 0, i] * t0 + frames[k, 1, i] * t1 + frames[k, 2, i] * t2
        _jr_transpose_times(theta[k, 0], theta[k, 1], theta[k, 2], loc, g3)
        for i in range(3):
            d = theta[k, i] - rest_theta[k, i]
            el += 0.5 * stiff_over_l[k, i] * d * d
            grad[k, i] = stiff_over_l[k, i] * d - g3[i]
    return el + pot


def _chain_py(theta, joint_off, h, root_pos, root_frame, nodes, frames):  # type: ignore[no-untyped-def]
    """Frames and node positions of every fiber (see module docstring)."""
    nf = h.shape[0]
    for f in numba.prange(nf):
        j0 = joint_off[f]
        j1 = joint_off[f + 1]
        e = np.empty((3, 3))
        chain_fiber(theta[j0:j1], h[f], root_pos[f], root_frame[f], nodes[j0 + f : j1 + f + 1], frames[j0:j1], e)


def _grad_py(theta, rest_theta, stiff_over_l, joint_off, h, forces, nodes, frames, grad, energy):  # type: ignore[no-untyped-def]
    """Energy per fiber and gradient in theta from a computed chain (nodes, frames) and dead loads."""
    nf = h.shape[0]
    for f in numba.prange(nf):
        j0 = joint_off[f]
        j1 = joint_off[f + 1]
        n0 = j0 + f
        loc = np.empty(3)
        g3 = np.empty(3)
        energy[f] = grad_fiber(theta[j0:j1], rest_theta[j0:j1], stiff_over_l[j0:j1], forces[n0 : j1 + f + 1],
                               nodes[n0 : j1 + f + 1], frames[j0:j1], grad[j0:j1], loc, g3)


# Two compiled variants of each kernel: the parallel one pays a thread wake-up of several
# milliseconds per call after the optimiser has run in between (measured: 6 ms against
# 0.08 ms for one 100-segment fiber), so small problems use the serial one. The chain and
# the gradient are separate kernels so that position-dependent loads (potentials) can be
# evaluated between them without computing the chain twice.
_chain_serial = numba.njit(cache=True)(_chain_py)
_chain_parallel = numba.njit(cache=True, parallel=True)(_chain_py)
_grad_serial = numba.njit(cache=True)(_grad_py)
_grad_parallel = numba.njit(cache=True, parallel=True)(_grad_py)
#: fibers from which the parallel kernel is used
PARALLEL_MIN_FIBERS = 64


# ----------------------------------------------------------------------------- system
class EnergyGradient(NamedTuple):
    """`RodSystem.energy_gradient`: energy (F,), J; grad (J, 3), N m; nodes (N, 3), m; frames (J, 3, 3)."""

    energy: FloatArray
    grad: FloatArray
    nodes: FloatArray
    frames: FloatArray


@dataclass(frozen=True)
class RodSystem:
    """A set of clamped fibers stored back to back.

    Attributes
    ----------
    joint_offsets : (F + 1,) int64
        Fiber f owns joints (= segments) ``joint_offsets[f]:joint_offsets[f+1]``;
        its nodes are ``node_offsets[f]:node_offsets[f+1]`` (one more than joints).
    segment_length : (F,) float64
        h per fiber, m.
    root_position : (F, 3) float64
        Clamped root points, m.
    root_frame : (F, 3, 3) float64
        Clamped root frames, columns (d1, d2, d3), d3 the root tangent.
    stiffness : (F, 3) float64
        C = diag(E I1, E I2, G J) per fiber, N m^2.
    rest_theta : (J, 3) float64
        Rest joint rotations l_k * rest_u_k (rad).
    node_mass : (N,) float64
        Lumped node masses (trapezoidal rule), kg. The root node's is unused.
    gravity : (3,) float64
        Gravitational acceleration, m/s^2.
    """

    joint_offsets: IntArray
    segment_length: FloatArray
    root_position: FloatArray
    root_frame: FloatArray
    stiffness: FloatArray
    rest_theta: FloatArray
    node_mass: FloatArray
    gravity: FloatArray

    @property
    def n_fibers(self) -> int:
        """Number of fibers F."""
        return int(self.segment_length.shape[0])

    def subset(self, fibers: slice | IntArray) -> RodSubset:
        """Some fibers as a system of their own, with their joint and node indices in this one.

        Parameters
        ----------
        fibers : slice or (K,) int64
            A range of fibers (joints and nodes then come as slices, no copy of the
            index), or any fibers in any order.
        """
        jo, no = self.joint_offsets, self.node_offsets
        if isinstance(fibers, slice):
            f0, f1, _ = fibers.indices(self.n_fibers)
            js: slice | IntArray = slice(int(jo[f0]), int(jo[f1]))
            ns: slice | IntArray = slice(int(no[f0]), int(no[f1]))
            joint_offsets = jo[f0 : f1 + 1] - jo[f0]
            picked: slice | IntArray = slice(f0, f1)
            fiber_ids = np.arange(f0, f1, dtype=np.int64)
        else:
            fiber_ids = np.asarray(fibers, dtype=np.int64)
            picked = fiber_ids
            js = np.concatenate([np.arange(jo[f], jo[f + 1]) for f in fiber_ids])
            ns = np.concatenate([np.arange(no[f], no[f + 1]) for f in fiber_ids])
            joint_offsets = np.concatenate([[0], np.cumsum(self.segments_per_fiber[fiber_ids])]).astype(np.int64)
        sub = RodSystem(
            joint_offsets=joint_offsets,
            segment_length=self.segment_length[picked],
            root_position=np.ascontiguousarray(self.root_position[picked]),
            root_frame=np.ascontiguousarray(self.root_frame[picked]),
            stiffness=np.ascontiguousarray(self.stiffness[picked]),
            rest_theta=np.ascontiguousarray(self.rest_theta[js]),
            node_mass=self.node_mass[ns],
            gravity=self.gravity,
        )
        return RodSubset(system=sub, fibers=fiber_ids, joints=js, nodes=ns)

    @property
    def n_joints(self) -> int:
        """Total number of joints J (= segments)."""
        return int(self.joint_offsets[-1])

    @property
    def n_nodes(self) -> int:
        """Total number of nodes N = J + F."""
        return self.n_joints + self.n_fibers

    @property
    def node_offsets(self) -> IntArray:
        """(F + 1,) offsets of each fiber's nodes."""
        return self.joint_offsets + np.arange(self.n_fibers + 1)

    @property
    def segments_per_fiber(self) -> IntArray:
        """(F,) segment count per fiber."""
        return np.diff(self.joint_offsets)

    @property
    def joint_length(self) -> FloatArray:
        """(J,) length l_k each joint stands for: h/2 at the root hinge, else h."""
        h = np.repeat(self.segment_length, self.segments_per_fiber)
        lk = h.copy()
        lk[self.joint_offsets[:-1]] *= 0.5
        return lk

    @property
    def joint_fiber(self) -> IntArray:
        """(J,) fiber index of each joint."""
        return np.repeat(np.arange(self.n_fibers), self.segments_per_fiber)

    @property
    def node_fiber(self) -> IntArray:
        """(N,) fiber index of each node."""
        return np.repeat(np.arange(self.n_fibers), self.segments_per_fiber + 1)

    @property
    def stiffness_over_length(self) -> FloatArray:
        """(J, 3) C / l_k, the elastic Hessian diagonal in theta."""
        return self.stiffness[self.joint_fiber] / self.joint_length[:, None]

    @property
    def lengths(self) -> FloatArray:
        """(F,) fiber lengths, m."""
        return self.segment_length * self.segments_per_fiber

    def gravity_forces(self) -> FloatArray:
        """(N, 3) nodal gravity loads m_i g, N."""
        return self.node_mass[:, None] * self.gravity[None, :]

    def positions(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Node positions (N, 3) and segment frames (J, 3, 3) for joint rotations theta (J, 3)."""
        nodes = np.empty((self.n_nodes, 3))
        frames = np.empty((self.n_joints, 3, 3))
        kernel = _chain_parallel if self.n_fibers >= PARALLEL_MIN_FIBERS else _chain_serial
        kernel(_c(theta), self.joint_offsets, self.segment_length, self.root_position, self.root_frame, nodes, frames)
        return nodes, frames

    def energy_gradient_at(
        self, theta: FloatArray, nodes: FloatArray, frames: FloatArray, forces: FloatArray,
        *, stiff_over_l: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Energy per fiber (F,) and gradient (J, 3) from a chain already computed by `positions`.

        Saves the chain when the loads depend on the node positions (potentials).
        """
        if stiff_over_l is None:
            stiff_over_l = self.stiffness_over_length
        grad = np.empty((self.n_joints, 3))
        energy = np.empty(self.n_fibers)
        kernel = _grad_parallel if self.n_fibers >= PARALLEL_MIN_FIBERS else _grad_serial
        kernel(_c(theta), self.rest_theta, stiff_over_l, self.joint_offsets, self.segment_length, _c(forces),
               nodes, frames, grad, energy)
        return energy, grad

    def energy_gradient(
        self, theta: FloatArray, forces: FloatArray, *, stiff_over_l: FloatArray | None = None
    ) -> EnergyGradient:
        """Energy per fiber and its gradient for total dead nodal loads (an `EnergyGradient`).

        Parameters
        ----------
        theta : (J, 3) float64
            Joint rotation vectors.
        forces : (N, 3) float64
            Total dead load at every node (gravity included by the caller), N.
        stiff_over_l : (J, 3) float64, optional
            Precomputed `stiffness_over_length`.

        Returns
        -------
        energy : (F,) float64
            Elastic energy minus the work of the loads, J (relative to the root).
        grad : (J, 3) float64
            dU/dtheta, N m (the torque imbalance at every joint).
        nodes : (N, 3) float64
        frames : (J, 3, 3) float64
        """
        nodes, frames = self.positions(theta)
        energy, grad = self.energy_gradient_at(theta, nodes, frames, forces, stiff_over_l=stiff_over_l)
        return EnergyGradient(energy=energy, grad=grad, nodes=nodes, frames=frames)

    def nodes_by_fiber(self, nodes: FloatArray) -> FloatArray:
        """Reshape (N, 3) nodes to (F, n+1, 3); NaN-padded when fibers differ in length."""
        counts = self.segments_per_fiber + 1
        nmax = int(counts.max())
        if np.all(counts == nmax):
            return nodes.reshape(self.n_fibers, nmax, 3)
        out = np.full((self.n_fibers, nmax, 3), np.nan)
        off = self.node_offsets
        for f in range(self.n_fibers):
            out[f, : counts[f]] = nodes[off[f] : off[f + 1]]
        return out


def _c(a: FloatArray) -> FloatArray:
    return np.ascontiguousarray(a, dtype=np.float64)


def make_system(
    *,
    segments: IntArray,
    segment_length: FloatArray,
    root_position: FloatArray,
    root_frame: FloatArray,
    stiffness: FloatArray,
    linear_mass: FloatArray,
    gravity: FloatArray,
    rest_u: FloatArray | None = None,
) -> RodSystem:
    """Build a RodSystem from per-fiber data.

    Parameters
    ----------
    segments : (F,) int
        Segments per fiber.
    segment_length : (F,) float
        h per fiber, m.
    root_position : (F, 3) float
    root_frame : (F, 3, 3) float
        Orthonormal, right-handed, columns (d1, d2, d3).
    stiffness : (F, 3) float
        C = diag(E I1, E I2, G J), N m^2.
    linear_mass : (F,) float
        Mass per length, kg/m.
    gravity : (3,) float
    rest_u : (J, 3) float, optional
        Rest curvature/twist per joint (1/m, material frame); zero = straight.
    """
    segments = np.asarray(segments, dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(segments)]).astype(np.int64)
    h = np.asarray(segment_length, dtype=np.float64)
    nj = int(off[-1])
    lk = np.repeat(h, segments)
    lk[off[:-1]] *= 0.5
    if rest_u is None:
        rest_theta = np.zeros((nj, 3))
    else:
        rest_theta = np.asarray(rest_u, dtype=np.float64) * lk[:, None]
    # trapezoidal lumping of the mass: h/2 at both ends of every segment
    nf = len(segments)
    mass = np.repeat(np.asarray(linear_mass, float) * h, segments + 1)
    noff = off + np.arange(nf + 1)
    mass[noff[:-1]] *= 0.5
    mass[noff[1:] - 1] *= 0.5
    return RodSystem(
        joint_offsets=off,
        segment_length=h,
        root_position=_c(np.asarray(root_position).reshape(nf, 3)),
        root_frame=_c(np.asarray(root_frame).reshape(nf, 3, 3)),
        stiffness=_c(np.asarray(stiffness).reshape(nf, 3)),
        rest_theta=_c(rest_theta),
        node_mass=mass,
        gravity=_c(np.asarray(gravity, float).reshape(3)),
    )


@dataclass(frozen=True)
class RodSubset:
    """Fibers of a `RodSystem` as a system of their own (`RodSystem.subset`).

    Attributes
    ----------
    system : RodSystem
        The fibers alone, in the order asked for.
    fibers : (K,) int64
        Their indices in the whole system.
    joints, nodes : slice or int64 arrays
        Their joints (J_sub,) and nodes (N_sub,) in the whole system, so that
        ``theta[subset.joints]`` and ``nodes[subset.nodes]`` are the subset's.
    """

    system: RodSystem
    fibers: IntArray
    joints: slice | IntArray
    nodes: slice | IntArray
