"""A coupled trust-region Newton-CG solver for the charged equilibrium (issue 20).

The split coupling (`hairfield.charged.equilibrium`) freezes the far field between outer
iterations; on the charged half scalp it stalls (contraction 0.75-0.9 per outer
iteration). The spectrum measured at its stalled state (docs/notes/charged-half-scalp.md,
"Noise floor and spectrum") says why and what works instead: preconditioned by the
per-fiber blocks (rod, gravity, head loads, the Coulomb forces frozen as dead loads) the
Hessian of the total energy has its eigenvalues between about 0.08 and 6.4 with one or
two negative or small ones (the collective Coulomb modes no frozen field sees). So:

- **A consistent energy** (issue step 2): the Coulomb field comes from one octree kept
  fixed (`hairfield.coulomb.treecode.FixedTree`) while the positions stay within its
  skin, so the approximate energy is one smooth function whose gradient is exact and
  whose directional differences are Hessian-vector products; the float64 direct sum
  for scenes of up to `DIRECT_MAX` tracers.
- **Newton-CG in a trust region** (Steihaug 1983; Toint 1981): the Newton system
  H s = -g solved by preconditioned CG, stopped at the trust region's edge or along a
  direction of negative curvature, with Eisenstat & Walker's (1996, choice 2) forcing
  terms. The trust region is measured in the preconditioner's norm ||s||_P, so a
  fiber whose block is soft (a crown fiber far from its minimum) may take a long step
  while the stiff ones stay put: in that norm a trust-region step is a pseudo-transient
  step of the kind Kelley & Keyes (1998) describe, (H + M / dt) s = -g with M = P.
- **Matrix-free Hessian-vector products** (Knoll & Keyes 2004): a forward directional
  difference of the total gradient at fixed tree, (g(theta + eps v) - g(theta)) / eps,
  with eps such that no joint turns by more than `HVP_ROTATION`. It contains everything
  the gradient does: rods, gravity, head barrier and eq. 8, own and collective Coulomb
  terms, and the curvature of the map from joint rotations to tracer positions under the
  current forces. (The issue proposed a dipole FMM for the Coulomb part; the directional
  difference of the fixed-tree gradient is the Hessian of the same approximate energy
  to O(eps), costs one field evaluation as the dipole FMM would, and needs no new
  kernels; tests/test_newton.py checks it against the direct-sum Hessian.)
- **Preconditioner**: the per-fiber Hessian blocks of the separable part (rod, gravity,
  head loads, the current Coulomb forces as dead loads), by directional differences
  of the per-fiber gradient (all fibers at once, one joint component at a time), made
  positive definite by |lambda| (floored) and inverted per fiber.
- **Acceptance** by the ratio of the actual to the predicted decrease, the actual one
  from the trapezoidal rule on the gradients, 1/2 (g(theta) + g(theta + s)) . s, which
  is exact to O(|s|^3) and, unlike differences of FMM potentials, not swamped by the
  engine's rounding near the minimum.

Convergence: the largest per-fiber relative torque residual (`hairfield.rod.statics`)
at most `tolerance`, judged on a fresh tree; at the end the noise floor of that
residual is measured (the same state with the tree's root box moved) and a tolerance
below it is reported as not met.
"""

from __future__ import annotations

import functools
import logging
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from hairfield.constants import K_COULOMB
from hairfield.coulomb.engine import DEFAULT_REGULARISATION, close_pair_correction, evaluate
from hairfield.coulomb.treecode import FixedTree
from hairfield.errors import ConvergenceWarning
from hairfield.loads.protocol import NodeLoad, NodePotential
from hairfield.rod.statics import fiber_residual, reference_torque
from hairfield.rod.system import RodSystem

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: tracers up to which the Coulomb field is the float64 direct sum (exact, smooth)
DIRECT_MAX = 40_000
#: how far (m) a tracer may move before the fixed tree is rebuilt
TREE_SKIN = 1e-4
#: largest joint rotation (rad) of a Hessian-vector product's directional difference
HVP_ROTATION = 1e-6
#: CG iterations per Newton step at most
CG_MAX = 40
#: trust-region ratios: shrink below, grow above (at the edge)
RATIO_SHRINK = 0.25
RATIO_GROW = 0.75
#: a step is taken when the actual decrease is at least this share of the predicted one
RATIO_ACCEPT = 0.05
#: Eisenstat-Walker choice 2: eta_k = gamma (|g_k| / |g_k-1|)^alpha, capped at ETA_MAX
EW_GAMMA = 0.9
EW_ALPHA = 2.0
ETA_MAX = 0.5
ETA_MIN = 1e-4
#: how many times a state converged on a kept tree is judged again on a fresh one before
#: the solver says that the tolerance lies below the engine's noise floor
FRESH_CHECKS = 3
#: the blocks are computed again after this many Newton steps (they cost about 3 n
#: gradient evaluations of the separable part; measured to dominate a step otherwise)
BLOCK_REFRESH = 4
#: node displacement (m) of the central differences giving the potentials' Hessian
NODE_STEP = 1e-7
#: the largest per-fiber weight of the trust region's norm (`_fiber_weights`)
WEIGHT_MAX = 1e6
#: below this share of the energies' size a predicted change is compared with the gradient's trapezoid
ENERGY_ROUNDING = 1e-10
#: the polish at the end (`polish_worst`): this many fibers, to this residual
POLISH_FIBERS = 20
POLISH_TOLERANCE = 1e-9
#: fibers whose blocks are inverted together
INVERT_CHUNK = 256
#: block eigenvalues are floored at this share of the block's largest |lambda|
BLOCK_FLOOR = 1e-8
#: and every block's soft modes at this share of the median fiber's smallest eigenvalue,
#: 0 off (`BlockPreconditioner._floor_soft_modes`)
SOFT_FLOOR = 0.3
#: soft modes floored per block at most, the power iterations that find each, and the
#: blocks that give the median
SOFT_MODES = 3
SOFT_POWER_STEPS = 30
SOFT_SAMPLE = 64


@dataclass(frozen=True)
class Evaluation:
    """The total gradient at one state.

    Attributes
    ----------
    theta : (J, 3) float64
    grad : (J, 3) float64
        dU/dtheta of the total energy, N m.
    nodes : (N, 3) float64
    coulomb_node_forces : (N, 3) float64
    forces : (N, 3) float64
        Total node forces (gravity, Coulomb, minus the potentials' gradients), N.
    field : (M, 3) float64
        Electric field at the tracers, V/m.
    potential : (M,) float64
        Potential at the tracers, V.
    t_ref : (F,) float64
        Torque references, N m.
    fiber_residual : (F,) float64
    separable_energy : float
        Rod + gravity + potentials energy, J (the Coulomb energy is not in it: see
        `CoupledEnergy.change`).
    """

    theta: FloatArray
    grad: FloatArray
    nodes: FloatArray
    coulomb_node_forces: FloatArray
    forces: FloatArray
    field: FloatArray
    potential: FloatArray
    t_ref: FloatArray
    fiber_residual: FloatArray
    separable_energy: float = math.nan

    @property
    def residual(self) -> float:
        """Largest fiber residual."""
        return float(self.fiber_residual.max())


class CoupledEnergy:
    """The total energy's gradient (rods, gravity, potentials, Coulomb) at a consistent Coulomb engine.

    Parameters
    ----------
    system : RodSystem
    tracers : hairfield.charged.tracers.TracerMap
    potentials : sequence of NodePotential
        Separable loads (head barrier, eq. 8).
    scale : float
        Charging fraction (tracer charges ``scale * tracers.charges``).
    tolerance : float
        The FMM's relative field tolerance.
    regularisation : float, optional
        Ball radius, m (default `DEFAULT_REGULARISATION`).
    method : {"auto", "direct", "tree"}
        ``auto``: direct up to `DIRECT_MAX` tracers, else the fixed tree.
    skin : float
        `FixedTree` skin, m.
    """

    def __init__(self, system: RodSystem, tracers: Any, potentials: Sequence[NodePotential] = (), *,
                 scale: float = 1.0, tolerance: float = 1e-3, regularisation: float | None = None,
                 method: str = "auto", skin: float = TREE_SKIN) -> None:
        if method not in ("auto", "direct", "tree"):
            raise ValueError(f"method = {method!r}: must be 'auto', 'direct' or 'tree'")
        self.system = system
        self.tracers = tracers
        self.potentials = list(potentials)
        self.scale = float(scale)
        self.charges = np.asarray(tracers.charges, dtype=np.float64) * self.scale
        self.tolerance = float(tolerance)
        self.regularisation = DEFAULT_REGULARISATION if regularisation is None else float(regularisation)
        self.method = ("direct" if len(self.charges) <= DIRECT_MAX else "tree") if method == "auto" else method
        self.skin = float(skin)
        self.gravity = system.gravity_forces()
        self.tree: FixedTree | None = None
        self.box: tuple[FloatArray, float] | None = None
        self.evaluations = 0
        self.rebuilds = 0
        self.seconds = 0.0

    def field(self, pos: FloatArray, *, rebuild: bool = False) -> tuple[FloatArray, FloatArray]:
        """Potential (M,) and field (M, 3) at the tracers (self excluded), SI."""
        t = time.perf_counter()
        self.evaluations += 1
        if self.method == "direct":
            phi, e = evaluate(pos, self.charges, method="direct", regularisation=self.regularisation)
            self.seconds += time.perf_counter() - t
            return phi, e
        if rebuild or self.tree is None or not self.tree.holds(pos):
            self.tree = self.tree_at(pos, self._box_for(pos))
            self.rebuilds += 1
        phi, e = self.field_on(self.tree, pos)
        self.seconds += time.perf_counter() - t
        return phi, e

    def tree_at(self, pos: FloatArray, box: tuple[FloatArray, float] | None) -> FixedTree:
        """A `FixedTree` of the tracers at pos (M, 3) with this energy's charges, tolerance and skin."""
        return FixedTree(pos, self.charges, self.tolerance, self.regularisation, skin=self.skin, box=box)

    def field_on(self, tree: FixedTree, pos: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Potential (M,) and field (M, 3) at the tracers from `tree`, the ball kernel applied, SI."""
        pot, fld, regularised = tree.evaluate(pos)
        if not regularised:
            close_pair_correction(pos, self.charges, None, self.regularisation, pot, fld)
        return pot * K_COULOMB, fld * K_COULOMB

    def _box_for(self, pos: FloatArray) -> tuple[FloatArray, float] | None:
        """The root box: kept while it encloses the tracers (one tree root for the solve)."""
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        if self.box is not None and np.all(lo >= self.box[0]) and np.all(hi < self.box[0] + self.box[1]):
            return self.box
        size = float(np.max(hi - lo))
        margin = 0.1 * size + 2 * self.skin
        self.box = (lo - margin, size + 2 * margin)
        return self.box

    def separable_forces(self, nodes: FloatArray, frozen: FloatArray,
                         potentials: Sequence[NodePotential] | None = None) -> FloatArray:
        """Node forces (N, 3): `frozen` dead loads minus the potentials' gradients."""
        return self._separable(nodes, frozen, potentials)[0]

    def _separable(self, nodes: FloatArray, frozen: FloatArray,
                   potentials: Sequence[NodePotential] | None = None) -> tuple[FloatArray, float]:
        f = frozen.copy()
        energy = 0.0
        for p in self.potentials if potentials is None else potentials:
            e, g = p(nodes)
            f -= g
            energy += float(e)
        return f, energy

    @staticmethod
    def change(a: Evaluation, b: Evaluation) -> float:
        """Energy change U(b) - U(a), J: the separable part exactly, the Coulomb part by the trapezoidal rule.

        The Coulomb energy from the FMM's potentials carries the engine's error (about
        the tolerance times the energy), far larger than the changes near a minimum; the
        trapezoidal rule on its forces, -1/2 (F_a + F_b) . (x_b - x_a), is exact to
        O(|x_b - x_a|^3) and carries the error of the forces only.
        """
        work = 0.5 * float(np.vdot(a.coulomb_node_forces + b.coulomb_node_forces, b.nodes - a.nodes))
        return b.separable_energy - a.separable_energy - work

    @staticmethod
    def model_change(a: Evaluation, b: Evaluation, predicted: float) -> float:
        """The energy change to compare with a predicted one: `change`, or near a minimum the trapezoid.

        When the predicted change is within `ENERGY_ROUNDING` of the energies' size, their
        difference is rounding; the trapezoidal rule on the whole gradient,
        1/2 (g_a + g_b) . (theta_b - theta_a), has no such cancellation (exact to O(|s|^3)).
        """
        size = abs(a.separable_energy) + abs(b.separable_energy)
        if abs(predicted) > ENERGY_ROUNDING * size:
            return CoupledEnergy.change(a, b)
        return 0.5 * float(np.vdot(a.grad + b.grad, b.theta - a.theta))

    def gradient(self, theta: FloatArray, *, rebuild: bool = False) -> Evaluation:
        """The total gradient at theta (J, 3) with its energy and fiber residuals; `rebuild`: a new tree first."""
        system = self.system
        nodes, frames = system.positions(theta)
        phi, e, fc, forces, e_pot, grad = self._total_gradient(theta, nodes, frames, rebuild)
        e_rod = float(system.energy_gradient_at(theta, nodes, frames, self.gravity)[0].sum())  # elastic + gravity
        t_ref = reference_torque(system, forces)
        return Evaluation(theta=theta, grad=grad, nodes=nodes, coulomb_node_forces=fc, forces=forces, field=e,
                          potential=phi, t_ref=t_ref, fiber_residual=fiber_residual(system, grad, t_ref),
                          separable_energy=e_rod + e_pot)

    def _total_gradient(self, theta: FloatArray, nodes: FloatArray, frames: FloatArray, rebuild: bool = False
                        ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float, FloatArray]:
        """Potential, field, Coulomb node forces, total node forces, potentials' energy and dU/dtheta at theta."""
        pos = self.tracers.positions(nodes)
        phi, e = self.field(pos, rebuild=rebuild)
        fc = np.asarray(self.tracers.to_nodes(self.charges[:, None] * e))
        forces, e_pot = self._separable(nodes, self.gravity + fc)
        return phi, e, fc, forces, e_pot, self.system.energy_gradient_at(theta, nodes, frames, forces)[1]

    def hvp(self, ev: Evaluation, v: FloatArray, rotation: float = HVP_ROTATION) -> FloatArray:
        """Hessian-vector product H v (J, 3) at `ev` by a forward difference of the gradient at a fixed tree."""
        vmax = float(np.abs(v).max())
        if vmax == 0.0:
            return np.zeros_like(v)
        eps = rotation / vmax
        theta = ev.theta + eps * v
        nodes, frames = self.system.positions(theta)
        # the gradient alone: a product needs no energy, torque references or residuals (CG's hot path)
        g1 = self._total_gradient(theta, nodes, frames)[-1]
        return (g1 - ev.grad) / eps


class BlockPreconditioner:
    """Per-fiber Hessian blocks of the separable energy, made positive definite and inverted.

    The blocks (3 n, 3 n) of rod + gravity + potentials with the Coulomb node forces of
    `ev` as dead loads (their geometric stiffness is in the blocks), by forward
    differences of the gradient: column k of every fiber's block at once (the blocks are
    separable). The separable potentials enter linearised, -grad V(x0) - K (x - x0) with
    K their per-node Hessian (six evaluations in all, instead of two per column: they
    cost 4x the rod's gradient). Fibers shorter than the longest are padded with the
    identity.
    """

    def __init__(self, energy: CoupledEnergy, ev: Evaluation, rotation: float = 1e-6, *,
                 coulomb_loads: bool = True) -> None:
        system = energy.system
        jo = system.joint_offsets
        nj = np.diff(jo)
        n = 3 * int(nj.max())
        nf = system.n_fibers
        frozen = energy.gravity + ev.coulomb_node_forces if coulomb_loads else energy.gravity
        theta = ev.theta

        nodes0, frames0 = system.positions(theta)
        zero = np.zeros_like(nodes0)
        f_pot = energy.separable_forces(nodes0, zero)  # -grad V of the (separable) potentials
        # their Hessian, one (3, 3) block per node: separable, so one coordinate of every node
        # is perturbed at once (3 evaluations)
        hx = NODE_STEP
        k_nodes = np.empty((system.n_nodes, 3, 3))
        for c in range(3):  # forward differences: the distance field costs 4x the rod gradient (measured)
            dx = np.zeros_like(nodes0)
            dx[:, c] = hx
            k_nodes[:, :, c] = -(energy.separable_forces(nodes0 + dx, zero) - f_pot) / hx
        k_nodes = 0.5 * (k_nodes + k_nodes.transpose(0, 2, 1))
        f0 = frozen + f_pot

        def grad(th: FloatArray) -> FloatArray:
            # the potentials linearised about the nodes at theta: -grad V(x0) - K (x - x0)
            nodes, frames = system.positions(th)
            f = f0 - np.einsum("nij,nj->ni", k_nodes, nodes - nodes0)
            return system.energy_gradient_at(th, nodes, frames, f)[1]

        g0 = system.energy_gradient_at(theta, nodes0, frames0, f0)[1]
        blocks = np.zeros((nf, n, n))
        # the flat index of (fiber f, local unknown k) in theta.ravel(), -1 where the fiber is shorter
        kk = np.arange(n)
        local_index = np.where(kk[None, :] < 3 * nj[:, None], 3 * jo[:-1, None] + kk[None, :], -1)
        valid = local_index >= 0
        self.index = local_index
        for k in range(n):
            j, c = divmod(k, 3)
            has = nj > j
            idx = 3 * (jo[:-1][has] + j) + c
            dv = np.zeros(theta.size)
            dv[idx] = rotation
            col = ((grad(theta + dv.reshape(theta.shape)) - g0) / rotation).ravel()
            blocks[:, :, k] = np.where(valid, col[np.maximum(local_index, 0)], 0.0)
        blocks = 0.5 * (blocks + blocks.transpose(0, 2, 1))
        pad = self.index < 0
        for f in np.flatnonzero(pad.any(axis=1)):
            d = np.flatnonzero(pad[f])
            blocks[f, d, d] = 1.0
        # positive definite blocks (nearly all) are inverted directly, the others through
        # their eigenvalues, |lambda| floored at BLOCK_FLOOR of the largest. On one BLAS
        # thread: 1,024 blocks of 150 x 150 take 0.7 s to invert (73 s with OpenBLAS's
        # threads beside numba's on 2 cores)
        self.shape = theta.shape
        self.valid = ~pad
        with threadpool_limits(1):  # many small LAPACK calls: measured 100x faster on one BLAS thread
            self._invert(blocks, nf)

    def _invert(self, blocks: FloatArray, nf: int) -> None:
        """Invert the blocks in place, `INVERT_CHUNK` fibers at a time (peak memory: the blocks once)."""
        self.negative = 0
        self.indefinite = 0
        for a in range(0, nf, INVERT_CHUNK):
            chunk = blocks[a : a + INVERT_CHUNK]
            definite = np.ones(len(chunk), dtype=bool)
            try:
                np.linalg.cholesky(chunk)  # all at once; block by block only when one fails
            except np.linalg.LinAlgError:
                for f in range(len(chunk)):
                    try:
                        np.linalg.cholesky(chunk[f])
                    except np.linalg.LinAlgError:
                        definite[f] = False
            indefinite = np.flatnonzero(~definite)
            if indefinite.size:
                w, vecs = np.linalg.eigh(chunk[indefinite])
                self.negative += int((w < 0).sum())
                aw = np.abs(w)
                aw = np.maximum(aw, BLOCK_FLOOR * aw.max(axis=1, keepdims=True))
                chunk[indefinite] = np.matmul(vecs / aw[:, None, :], vecs.transpose(0, 2, 1))
            if definite.any():
                chunk[definite] = np.linalg.inv(chunk[definite])
            self.indefinite += int(indefinite.size)
        self.inverse = blocks
        floored = self._floor_soft_modes(SOFT_FLOOR) if SOFT_FLOOR > 0 else 0
        log.debug("blocks: %d indefinite, %d soft modes floored", self.indefinite, floored)

    def _floor_soft_modes(self, share: float) -> int:
        """Raise each block's eigenvalues below `share` x the median fiber's smallest to that floor; return how many.

        A fiber whose own block is nearly singular (a compressive Coulomb load almost
        cancelling its bending stiffness, or a fiber balanced on the scalp) is held by its
        neighbours' charge, which no block carries (the plasma stiffness of
        `hairfield.charged.equilibrium`). Left as it is, its part of -P^-1 g is 3-10x
        the next fiber's and 30-100x the median's, and sets the rotation cap and the
        backtracks of every L-BFGS step (measured on 256 x 30 at 30x,
        docs/notes/charged-half-scalp.md). The median comes from power iteration on
        `SOFT_SAMPLE` of the inverses; trace(B^-1) >= 1 / lambda_min picks the candidate
        blocks, and in each the dominant eigenpair (mu, v) of B^-1 (power iteration) is
        deflated to the floor, B^-1 -= (mu - 1/floor) v v^T, up to `SOFT_MODES` modes.
        Measured with an exact eigenvalue floor, which this reproduces cheaply: 256 x 30
        at 30x converged in 209 L-BFGS iterations against 235; 1,024 x 50 at 30x: median
        residual 1.05e-3 after 120 against 3.65e-3.
        """
        inv = self.inverse
        tr = np.trace(inv, axis1=1, axis2=2)
        ok = np.isfinite(tr) & (tr > 0)
        if not ok.any():
            return 0
        rng = np.random.default_rng(0)
        # the median fiber's smallest eigenvalue: power iteration on a sample of the inverses
        sample = np.flatnonzero(ok)
        if sample.size > SOFT_SAMPLE:
            sample = rng.choice(sample, SOFT_SAMPLE, replace=False)
        v = rng.standard_normal((sample.size, inv.shape[1], 1))
        for _ in range(SOFT_POWER_STEPS):
            w = np.matmul(inv[sample], v)
            v = w / np.linalg.norm(w, axis=1, keepdims=True)
        mus = np.sum(v * np.matmul(inv[sample], v), axis=(1, 2))
        floor = share * float(np.median(1.0 / mus))
        count = 0
        # trace(B^-1) >= 1 / lambda_min: every block with a mode below the floor is a candidate
        for f in np.flatnonzero(ok & (tr > 1.0 / floor)):
            b = inv[f]
            for _ in range(SOFT_MODES):
                v = rng.standard_normal(b.shape[0])
                v /= np.linalg.norm(v)
                for _ in range(SOFT_POWER_STEPS):
                    w = b @ v
                    v = w / np.linalg.norm(w)
                top = float(v @ b @ v)
                if top * floor <= 1.0 + 1e-6:  # (a mode floored already comes back at 1/floor)
                    break
                b -= (top - 1.0 / floor) * np.outer(v, v)
                count += 1
        return count

    def apply(self, r: FloatArray, weights: FloatArray | None = None) -> FloatArray:
        """(W P)^-1 r for r (J, 3), W = diag(weights) (F,) by fiber (default 1)."""
        flat = r.ravel()
        loc = np.where(self.valid, flat[np.maximum(self.index, 0)], 0.0)
        z = np.matmul(self.inverse, loc[:, :, None])[:, :, 0]
        if weights is not None:
            z = z / weights[:, None]
        out = np.zeros(flat.size)
        out[self.index[self.valid]] = z[self.valid]
        return out.reshape(self.shape)


@dataclass(frozen=True)
class CGStep:
    """One Steihaug-Toint CG solve: the step (J, 3), its model decrease, why it stopped, H step (J, 3)."""

    step: FloatArray
    predicted: float
    iterations: int
    stop: str
    norm_p: float
    hs: FloatArray


def steihaug(g: FloatArray, hvp: Callable[[FloatArray], FloatArray], precond: Callable[[FloatArray], FloatArray],
             radius: float, eta: float, max_iterations: int = CG_MAX) -> CGStep:
    """Preconditioned CG on H s = -g inside ||s||_P <= radius (Steihaug 1983; Nocedal & Wright Alg. 7.2).

    Stops at the edge, on negative curvature (then at the edge along it), or when
    ||r||_{P^-1} <= eta ||g||_{P^-1}. The norms ||.||_P follow from the CG recurrences
    (Gould, Lucidi, Roma & Toint 1999), so P itself is never applied. The model value
    m(s) = g.s + 1/2 s.H s is returned as `predicted` (negative: a decrease).
    """
    z = np.zeros_like(g)
    r = g.copy()
    y = precond(r)
    d = -y
    ry = float(np.vdot(r, y))
    g_norm = math.sqrt(max(ry, 0.0))
    zz = 0.0  # ||z||_P^2
    zd = 0.0  # z . P d
    dd = ry  # ||d||_P^2
    hz_r = r.copy()  # g + H z
    stop = "max_iterations"
    it = 0
    while it < max_iterations:
        it += 1
        hd = hvp(d)
        kappa = float(np.vdot(d, hd))
        if kappa <= 0.0:
            tau = _to_edge(zz, zd, dd, radius)
            z = z + tau * d
            hz_r = hz_r + tau * hd
            stop = "negative curvature"
            break
        alpha = ry / kappa
        zz_next = zz + 2 * alpha * zd + alpha * alpha * dd
        if zz_next >= radius * radius:
            tau = _to_edge(zz, zd, dd, radius)
            z = z + tau * d
            hz_r = hz_r + tau * hd
            stop = "trust region"
            break
        z = z + alpha * d
        r = r + alpha * hd
        hz_r = r
        zz = zz_next
        zd_ = zd + alpha * dd
        y = precond(r)
        ry_next = float(np.vdot(r, y))
        if math.sqrt(max(ry_next, 0.0)) <= eta * g_norm:
            stop = "forcing"
            break
        beta = ry_next / ry
        ry = ry_next
        d = -y + beta * d
        zd = beta * zd_
        dd = ry + beta * beta * dd
    predicted = 0.5 * float(np.vdot(z, g + hz_r))
    zz_final = zz if stop in ("forcing", "max_iterations") else radius * radius
    return CGStep(step=z, predicted=predicted, iterations=it, stop=stop, norm_p=math.sqrt(max(zz_final, 0.0)),
                  hs=hz_r - g)


def _to_edge(zz: float, zd: float, dd: float, radius: float) -> float:
    """The step length tau >= 0 with ||z + tau d||_P = radius."""
    disc = zd * zd + dd * (radius * radius - zz)
    return (-zd + math.sqrt(max(disc, 0.0))) / dd


def _fiber_weights(system: RodSystem, weights: FloatArray, ev: Evaluation, trial: Evaluation,
                   cg: CGStep) -> FloatArray:
    """Per-fiber weights of the trust region's norm, from each fiber's own ratio of actual to predicted decrease.

    A fiber whose quadratic model failed (its ratio below `RATIO_SHRINK`: a node that
    entered or left the head's contact layer, a large rotation) gets 4x the weight, so
    the next steps shrink there and not everywhere; one whose model held (ratio above
    `RATIO_GROW`) halves it, down to 1. The actual change per fiber is the trapezoidal
    rule on its own gradient, 1/2 (g + g_trial) . s; the predicted g . s + 1/2 s . H s.
    """
    jf = system.joint_fiber
    s = cg.step
    pred = np.zeros(system.n_fibers)
    act = np.zeros(system.n_fibers)
    np.add.at(pred, jf, np.sum(ev.grad * s + 0.5 * s * cg.hs, axis=1))
    np.add.at(act, jf, np.sum(0.5 * (ev.grad + trial.grad) * s, axis=1))
    scale = np.abs(pred).max()
    meaningful = (pred < 0) & (np.abs(pred) > 1e-3 * scale)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(meaningful, act / pred, 1.0)
    bad = meaningful & ~(rho >= RATIO_SHRINK)
    good = meaningful & (rho > RATIO_GROW)
    out = weights.copy()
    out[bad] *= 4.0
    out[good] = np.maximum(1.0, out[good] / 2.0)
    return np.minimum(out, WEIGHT_MAX)


def _hvp_at(energy: CoupledEnergy, ev: Evaluation, v: FloatArray) -> FloatArray:
    return energy.hvp(ev, v)


@dataclass(frozen=True)
class NewtonResult:
    """Result of `solve_newton` (SciPy vocabulary).

    Attributes
    ----------
    success : bool
    status : str
        ``"converged"``, ``"max_iterations"``, ``"trust region collapsed"``, ``"not finite"``,
        ``"below noise floor"`` (the residual met the tolerance on each tree but never on
        a fresh one `FRESH_CHECKS` times, or the tolerance lies below the noise floor
        measured at the end).
    message : str
    nit : int
        Newton steps taken (accepted or not).
    nfev : int
        Gradient evaluations (each one Coulomb field evaluation), HVPs included.
    cg_iterations : int
    theta : (J, 3) float64
    evaluation : Evaluation
        The final state's gradient.
    residual : float
        Largest fiber residual.
    percentiles : dict
        ``p50``, ``p99``, ``p100`` of the fiber residuals.
    noise_floor : float
        Largest change of a fiber residual when the tree's root box moves (NaN: direct sum, no noise).
    history : list of dict
        Per Newton step: residual, median, CG iterations, stop, ratio, radius, accepted, seconds.
    polish : Polish or None
        The exact-force polish of the worst fibers at the end (`polish_worst`), when asked for.
    """

    success: bool
    status: str
    message: str
    nit: int
    nfev: int
    cg_iterations: int
    theta: FloatArray
    evaluation: Evaluation
    residual: float
    percentiles: dict[str, float]
    noise_floor: float
    seconds: float
    history: list[dict[str, Any]] = field(default_factory=list)
    polish: Polish | None = None


def block_bytes(fibers: int, segments: int) -> int:
    """Bytes of the per-fiber Hessian blocks (`BlockPreconditioner`): float64 (3 n)^2 a fiber."""
    return 8 * int(fibers) * (3 * int(segments)) ** 2


def percentiles(fr: FloatArray) -> dict[str, float]:
    """The 50th, 99th and 100th percentiles of fiber residuals (F,)."""
    return {"p50": float(np.percentile(fr, 50)), "p99": float(np.percentile(fr, 99)), "p100": float(fr.max())}


def noise_floor(energy: CoupledEnergy, ev: Evaluation) -> float:
    """Largest change of a fiber residual at `ev` when the tree's root box grows by 13.7 % and moves.

    0-like for the direct sum (returned as NaN: nothing to measure).
    """
    if energy.method == "direct":
        return math.nan
    pos = energy.tracers.positions(ev.nodes)
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    size = float(np.max(hi - lo))
    box = (lo - 0.137 * size - 2 * energy.skin, 1.3 * size + 4 * energy.skin)
    _, e = energy.field_on(energy.tree_at(pos, box), pos)
    system = energy.system
    fc = np.asarray(energy.tracers.to_nodes(energy.charges[:, None] * e))
    forces = energy.separable_forces(ev.nodes, energy.gravity + fc)
    g = system.energy_gradient(ev.theta, forces).grad
    return float(np.abs(fiber_residual(system, g, ev.t_ref) - ev.fiber_residual).max())


@dataclass(frozen=True)
class Polish:
    """An exact-force polish of the worst fibers, each alone with the rest held (`polish_worst`).

    Attributes
    ----------
    fibers : (K,) int64
        The fibers polished (the K largest residuals).
    tip_moves : (K,) float64
        How far each one's tip moved, m.
    largest_tip_move : float
        m.
    residual_before : (K,) float64
        Their residuals with the exact (direct-sum) field before the polish.
    seconds : float
    """

    fibers: NDArray[np.int64]
    tip_moves: FloatArray
    largest_tip_move: float
    residual_before: FloatArray
    seconds: float


class _HeldField(NodeLoad):
    """The held tracers' field on one fiber's tracers as a load: U = sum_i q_i phi_held(x_i), J.

    phi_held and its field by the float64 direct sum over all held tracers, following the
    fiber's tracers as they move. Not dead loads, and not a field linearised beyond a
    radius: on 1,024 x 50 at 30x a fiber relaxed under the field frozen at its start, or
    under the field of the tracers beyond 2 cm linearised there, ended with a residual of
    0.26 in the full energy (4e-2 along the L-BFGS path) against 6e-9 with this
    (docs/notes/charged-half-scalp.md): the far field's gradient is part of its stiffness.
    """

    separable = False

    def __init__(self, sub_map: Any, charges: FloatArray, sources: FloatArray, source_charges: FloatArray,
                 regularisation: float) -> None:
        self.map, self.q, self.a = sub_map, charges, regularisation
        self.src, self.sq = np.ascontiguousarray(sources), np.ascontiguousarray(source_charges)

    def __call__(self, nodes: FloatArray) -> tuple[float, FloatArray]:
        """Energy (J) and its gradient with respect to the fiber's nodes (n, 3)."""
        pos = self.map.positions(nodes)
        phi, e = evaluate(self.src, self.sq, pos, method="direct", regularisation=self.a)
        return float(self.q @ phi), -np.asarray(self.map.to_nodes(self.q[:, None] * e))


@dataclass(frozen=True)
class _Alone:
    """One fiber re-solved alone (`_solve_alone`): where it sits in the system and where it went.

    Attributes
    ----------
    joints, nodes : slice or int arrays
        The fiber's joints and nodes in the system (as `RodSystem.subset` gives them).
    tracers : int array
        Its tracers' indices.
    theta : (j, 3) float64
        Its joint rotations after the solve.
    new_nodes : (n, 3) float64
    new_tracers : (t, 3) float64
        Its node and tracer positions after the solve.
    before : float
        Its residual before the solve (dead-load model; NaN with the held field, where
        nobody reads it).
    """

    joints: slice | IntArray
    nodes: slice | IntArray
    tracers: IntArray
    theta: FloatArray
    new_nodes: FloatArray
    new_tracers: FloatArray
    before: float


def _solve_alone(energy: CoupledEnergy, theta: FloatArray, nodes: FloatArray, pos: FloatArray, f: int,
                 tolerance: float, held: bool = False) -> _Alone:
    """Fiber `f` re-solved alone with exact forces, the rest held, from theta (J, 3), nodes (N, 3), tracers pos (M, 3).

    Its own Coulomb energy is exact (float64 direct sum over its tracers), the field of
    all other tracers at its tracers the float64 direct sum at `pos`: frozen as dead
    loads (and its residual before the solve measured with them), or with `held` a
    `_HeldField` that follows the fiber; rod, gravity and the potentials those of the solve.
    """
    from hairfield.coulomb.potential import CoulombPotential
    from hairfield.rod.statics import solve_subset

    system, tm = energy.system, energy.tracers
    q = energy.charges
    part = system.subset(np.array([f], dtype=np.int64))
    js, ns = part.joints, part.nodes
    sub_map, tr = tm.subset(np.array([f], dtype=np.int64), np.arange(system.n_nodes)[ns])
    others = np.ones(len(q), dtype=bool)
    others[tr] = False
    own = CoulombPotential(sub_map, scale=energy.scale, method="direct", regularisation=energy.regularisation)
    loads: list[NodeLoad] = [own]
    dead: FloatArray | None = None
    before = math.nan
    if held:
        loads.append(_HeldField(sub_map, q[tr], pos[others], q[others], energy.regularisation))
    else:
        e_ext = evaluate(pos[others], q[others], pos[tr], method="direct", regularisation=energy.regularisation)[1]
        dead = np.asarray(sub_map.to_nodes(q[tr][:, None] * e_ext))
        sub_nodes = nodes[ns]
        forces = part.system.gravity_forces() + dead - own(sub_nodes)[1]
        for p in energy.potentials:
            forces = forces - p.restrict(ns)(sub_nodes)[1]
        g = part.system.energy_gradient(theta[js], forces).grad
        before = float(fiber_residual(part.system, g, reference_torque(part.system, forces)).max())
    with warnings.catch_warnings():  # a measurement or a relaxation: one that ends on its line search still counts
        warnings.simplefilter("ignore", ConvergenceWarning)
        r = solve_subset(part, theta0=theta[js], external_forces=dead, potentials=energy.potentials,
                         own_potentials=loads, tolerance=tolerance, max_iterations=2000, solver="equilibrium")
    log.debug("fiber %d alone: %s after %d iterations, residual %.2e (before %.2e), %.2f s", f, r.status, r.nit,
              r.residual, before, r.seconds)
    return _Alone(joints=js, nodes=ns, tracers=np.asarray(tr), theta=r.theta,
                  new_nodes=r.nodes, new_tracers=np.asarray(sub_map.positions(r.nodes)), before=before)


def polish_worst(energy: CoupledEnergy, ev: Evaluation, count: int = POLISH_FIBERS,
                 tolerance: float = POLISH_TOLERANCE) -> Polish:
    """Re-solve the `count` worst fibers of `ev` one at a time with exact forces, the rest held.

    Each fiber as in `_solve_alone` (dead loads). How far its tip moves says how far the
    state the solver returned is from the exact minimum (issue 20: at most 0.1 mm).
    """
    t0 = time.perf_counter()
    count = min(int(count), energy.system.n_fibers)
    worst = np.argsort(ev.fiber_residual)[::-1][:count].astype(np.int64)
    pos = energy.tracers.positions(ev.nodes)
    moves = np.zeros(count)
    before = np.zeros(count)
    for k, f in enumerate(worst):
        a = _solve_alone(energy, ev.theta, ev.nodes, pos, int(f), tolerance)
        before[k] = a.before
        moves[k] = float(np.linalg.norm(a.new_nodes[-1] - ev.nodes[a.nodes][-1]))
    return Polish(fibers=worst, tip_moves=moves, largest_tip_move=float(moves.max()) if count else 0.0,
                  residual_before=before, seconds=time.perf_counter() - t0)


def relax_fibers(energy: CoupledEnergy, theta: FloatArray, fibers: IntArray, tolerance: float = POLISH_TOLERANCE
                 ) -> FloatArray:
    """Joint rotations (J, 3): `theta` with `fibers` (K,) re-solved one after the other, each alone, the rest held.

    Each fiber as in `_solve_alone` with the held tracers' field following it
    (`_HeldField`), so that it ends at the minimum of the full energy over its own joints
    (Gauss-Seidel over `fibers`: the later ones see the earlier ones moved). The
    nonlinear elimination of `hairfield.charged.quasinewton.solve_lbfgs` calls it at every
    evaluation.
    """
    theta = np.array(theta, dtype=np.float64)
    nodes, _ = energy.system.positions(theta)
    pos = energy.tracers.positions(nodes)
    for f in fibers:
        a = _solve_alone(energy, theta, nodes, pos, int(f), tolerance, held=True)
        theta[a.joints] = a.theta
        nodes[a.nodes] = a.new_nodes  # only this fiber moved: the next one sees it there
        pos[a.tracers] = a.new_tracers
    return theta


def judge_fresh(energy: CoupledEnergy, ev: Evaluation, tolerance: float, checks: int,
                ok: bool) -> tuple[Evaluation, int, bool, str | None]:
    """A state whose residual is within `tolerance`, judged again on a tree built at it.

    A tree kept from earlier states is another (equally accurate) approximation, whose
    minimum may lie elsewhere; the direct sum needs no second look. Returns the
    evaluation to go on from, the fresh checks so far, whether the last one passed, and
    the status to stop with (None: go on; at most `FRESH_CHECKS` checks).
    """
    if energy.method == "direct" or checks >= FRESH_CHECKS:
        return ev, checks, ok, "converged" if energy.method == "direct" or ok else "below noise floor"
    ev = energy.gradient(ev.theta, rebuild=True)
    ok = ev.residual <= tolerance
    if not ok:
        log.info("residual %.2e on a fresh tree, going on", ev.residual)
    return ev, checks + 1, ok, "converged" if ok else None


def solve_newton(energy: CoupledEnergy, theta0: FloatArray, *, tolerance: float = 1e-7, max_iterations: int = 100,
                 radius: float | None = None, check_noise: bool = True, polish: int = POLISH_FIBERS,
                 progress: Callable[[int, int], None] | None = None) -> NewtonResult:
    """Minimise the total energy from theta0 (J, 3) by trust-region Newton-CG (module docstring).

    Parameters
    ----------
    energy : CoupledEnergy
    theta0 : (J, 3) float64
        Start (the uncharged equilibrium, or an equilibrium at a nearby charge).
    tolerance : float
        Largest relative fiber torque residual at convergence (> 0).
    max_iterations : int
        Newton steps at most.
    radius : float, optional
        Initial trust radius in the preconditioner's norm (default: the first
        preconditioned gradient's norm, i.e. about one Newton step of the blocks).
    check_noise : bool
        Measure the noise floor at the end (one more field evaluation).
    polish : int
        Polish this many of the worst fibers with exact forces at the end and report
        their largest tip move (`polish_worst`; 0: none). The state returned is the
        solver's, not the polished one.
    progress : callable, optional
        ``progress(step, max_iterations)`` after every Newton step.
    """
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance = {tolerance!r}: must be a finite number > 0")
    if max_iterations < 1:
        raise ValueError(f"max_iterations = {max_iterations!r}: must be >= 1")
    t_start = time.perf_counter()
    theta = np.array(theta0, dtype=np.float64)
    if theta.shape != (energy.system.n_joints, 3):
        raise ValueError(f"theta0 has shape {theta.shape}; expected ({energy.system.n_joints}, 3)")
    ev = energy.gradient(theta, rebuild=True)
    history: list[dict[str, Any]] = []
    cg_total = 0
    status = "max_iterations"
    eta = ETA_MAX
    g_prev: float | None = None
    delta = radius
    nit = 0
    fresh_checks = 0
    fresh_ok = False
    pre: BlockPreconditioner | None = None
    since_blocks = 0
    weights = np.ones(energy.system.n_fibers)
    for nit in range(1, max_iterations + 1):
        if not np.all(np.isfinite(ev.grad)):
            status = "not finite"
            break
        if ev.residual <= tolerance:
            ev, fresh_checks, fresh_ok, stop = judge_fresh(energy, ev, tolerance, fresh_checks, fresh_ok)
            if stop is not None:
                status = stop
                nit -= 1
                break
        t0 = time.perf_counter()
        if pre is None or since_blocks >= BLOCK_REFRESH:
            pre = BlockPreconditioner(energy, ev)
            since_blocks = 0
        since_blocks += 1
        t_pre = time.perf_counter() - t0
        g_norm = math.sqrt(max(float(np.vdot(ev.grad, pre.apply(ev.grad))), 0.0))
        if delta is None:
            delta = g_norm
        if g_prev is not None:  # Eisenstat-Walker choice 2 with its safeguard
            e_new = EW_GAMMA * (g_norm / g_prev) ** EW_ALPHA
            safe = EW_GAMMA * eta**EW_ALPHA
            eta = min(ETA_MAX, max(e_new, safe if safe > 0.1 else 0.0, ETA_MIN))
        cg = steihaug(ev.grad, functools.partial(_hvp_at, energy, ev), functools.partial(pre.apply, weights=weights),
                      delta, eta)
        cg_total += cg.iterations
        trial = energy.gradient(theta + cg.step)
        actual = energy.model_change(ev, trial, cg.predicted)
        ratio = actual / cg.predicted if cg.predicted < 0 else -math.inf
        accepted = bool(np.all(np.isfinite(trial.grad)) and ratio >= RATIO_ACCEPT)
        weights = _fiber_weights(energy.system, weights, ev, trial, cg)
        if ratio < RATIO_SHRINK or not np.isfinite(ratio):
            delta = 0.25 * (cg.norm_p if cg.norm_p > 0 else delta)
        elif ratio > RATIO_GROW and cg.stop in ("trust region", "negative curvature"):
            delta = 2.0 * delta
        row = {"step": nit, "weighted": int((weights > 1).sum()),
               "residual": ev.residual, "median": float(np.median(ev.fiber_residual)),
               "cg": cg.iterations, "stop": cg.stop, "eta": eta, "ratio": ratio, "radius": delta,
               "accepted": accepted, "block_negative": pre.negative, "seconds_blocks": t_pre,
               "seconds": time.perf_counter() - t0}
        history.append(row)
        log.info("newton %d: residual %.2e (median %.2e), CG %d (%s, eta %.2g), ratio %.3f, radius %.3g "
                 "(|g|_P %.3g, %d fibers weighted), %s, %.1f s (blocks %.1f s)", nit, ev.residual, row["median"],
                 cg.iterations, cg.stop, eta, ratio, delta, g_norm, row["weighted"],
                 "accepted" if accepted else "rejected", row["seconds"], t_pre)
        if accepted:
            theta = theta + cg.step
            ev = trial
            g_prev = g_norm
        if progress is not None:
            progress(nit, max_iterations)
        if delta < 1e-14 * max(1.0, g_norm):
            status = "trust region collapsed"
            break
    else:
        if ev.residual <= tolerance:
            # judged on a tree built at the final state
            if energy.method != "direct":
                ev = energy.gradient(ev.theta, rebuild=True)
            status = "converged" if ev.residual <= tolerance else "max_iterations"
    return finish(energy, ev, status, tolerance=tolerance, nit=nit, cg_iterations=cg_total, history=history,
                  t_start=t_start, check_noise=check_noise, polish=polish, steps="Newton steps")


def finish(energy: CoupledEnergy, ev: Evaluation, status: str, *, tolerance: float, nit: int, cg_iterations: int,
           history: list[dict[str, Any]], t_start: float, check_noise: bool, polish: int,
           steps: str) -> NewtonResult:
    """The end of a coupled solve (`solve_newton`, `quasinewton.solve_lbfgs`): noise floor, polish, message, result.

    A run that reached its tolerance below the noise floor measured at its final state
    is not converged (status ``"below noise floor"``); `steps` names the iterations in
    the message ("Newton steps", "L-BFGS iterations").
    """
    floor = noise_floor(energy, ev) if check_noise else math.nan
    success = status == "converged"
    if success and math.isfinite(floor) and floor > tolerance:
        success = False
        status = "below noise floor"
    pct = percentiles(ev.fiber_residual)
    pol = polish_worst(energy, ev, polish) if polish > 0 and np.all(np.isfinite(ev.nodes)) else None
    if pol is not None:
        log.info("exact-force polish of the %d worst fibers moves a tip by at most %.3g mm (%.1f s)",
                 len(pol.fibers), 1e3 * pol.largest_tip_move, pol.seconds)
    if success:
        message = f"converged: largest fiber residual {ev.residual:.2e} <= {tolerance:.1e} after {nit} {steps}"
    elif status == "below noise floor":
        message = (f"not converged: the tolerance {tolerance:.1e} is below the Coulomb engine's noise floor "
                   f"{floor:.1e} at tolerance {energy.tolerance:g} (tighten [coulomb] tolerance)")
    else:
        message = f"not converged ({status}): largest fiber residual {ev.residual:.2e} > {tolerance:.1e}"
        if math.isfinite(floor) and floor > tolerance:
            message += (f"; the tolerance is below the Coulomb engine's noise floor {floor:.1e} at tolerance "
                        f"{energy.tolerance:g} (tighten [coulomb] tolerance)")
    return NewtonResult(success=success, status=status, message=message, nit=nit, nfev=energy.evaluations,
                        cg_iterations=cg_iterations, theta=ev.theta, evaluation=ev, residual=ev.residual,
                        percentiles=pct, noise_floor=floor, seconds=time.perf_counter() - t_start, history=history,
                        polish=pol)


__all__ = ["BlockPreconditioner", "CGStep", "block_bytes", "CoupledEnergy", "Evaluation", "NewtonResult", "finish",
           "judge_fresh", "noise_floor", "percentiles", "relax_fibers", "solve_newton", "steihaug"]
