r"""The finite-element potential of point charges (issue 6, Sec. 2 and 3).

Solves, on the air volume of `hairfield.fem.mesh`,

.. math:: -\varepsilon_0 \nabla^2 \varphi = \sum_i q_i\, \delta(x - x_i)

with Lagrange elements of degree 1, 2 (default) or 3 (DOLFINx 0.11, petsc4py). The
weak form is scaled by :math:`1/\varepsilon_0` (stiffness matrix of order one, right-hand
side :math:`q_i/\varepsilon_0`).

Outer boundary (``boundary=``):

``"robin"`` (default)
    The Dirichlet-to-Neumann map of the exterior, exact for the monopole and the dipole
    about the centre c (``outer_order=2``, the default with a conductor head): :math:`\partial_r\varphi = -\varphi/R +
    (R/2)\,\Delta_S\varphi`, :math:`\Delta_S` the surface Laplacian of the sphere (a
    harmonic of order l decays as :math:`r^{-l-1}`, and :math:`\Delta_S Y_l = -l(l+1)
    Y_l/R^2`, so l = 0 and 1 are exact and l = 2 sees 1/R instead of 2/R of the
    first-order condition). Weakly: :math:`\int_S u v\,(n\cdot r)/|r|^2 + \int_S
    (n\cdot r)/2\;\nabla_S u\cdot\nabla_S v`, symmetric, local and as sparse as the
    first-order term. Why: the charge a conductor head takes sits elsewhere than the
    tracers, and its dipole about c came back from the first-order condition
    :math:`\partial_n\varphi + \varphi/R = 0` (``outer_order=1``) as a spurious uniform
    field (measured, a fiber 4 cm from a grounded 6 cm sphere, R = 0.57 m: worst
    \|E\| error 2.3e-2 behind the sphere with order 1, 4.9e-3 with order 2, the same
    as order 1 with R = 2 m). On the faceted (polyhedral) sphere of the mesh the
    monopole term is applied as :math:`\varphi\,(n\cdot r)/|r|^2` with r the vector
    from the centre, and :math:`\nabla_S` is the gradient less its part along r (not
    along the facet normal), so that the monopole stays exact on every facet
    (measured: the plain 1/R left a 1e-3 error of the potential on a coarse outer
    surface).
``"coulomb"``
    The same operator B with the data of the charges' own free-space potential
    :math:`\varphi_0` (Coulomb sum and field at the outer boundary dofs):
    :math:`B\varphi = B\varphi_0`. Exact for any charge distribution in free space, so
    only the discretisation error remains (the path to 1e-4 on E); with a conductor head
    the induced charges still see the condition of ``"robin"``. Not independent of the
    Coulomb engine at the boundary: the cross-check uses ``"robin"``.
``"dirichlet"``
    :math:`\varphi = 0` on the sphere. This shifts the potential by about
    :math:`-Q/(4\pi\varepsilon_0 R)` and bends the field; use it only for comparison.

Head (``head=``), when the mesh has a head surface:

``"transparent"``
    The head is air (no head surface in the mesh): the field is the free-space field,
    the cross-check against the Coulomb engine.
``"grounded"``
    A conductor at :math:`\varphi = 0`.
``"potential"``
    A conductor at a fixed potential ``head_potential`` (V), as on a Van de Graaff
    generator.
``"floating"``
    An isolated conductor carrying a total charge ``head_charge`` (C): its potential is
    whatever makes the charge come out. Solved by superposition of the grounded
    solution and the unit-potential (capacitance) solution; the head charge of each is
    the consistent flux :math:`\varepsilon_0 a(\varphi, w) - \sum_i q_i w(x_i)` with w
    the finite-element function that is 1 on the head and 0 elsewhere.

The head's flat facets: gmsh puts the vertices of the head's triangles on the surface,
so the P2 dofs at the edge midpoints lie a depth delta (the sagitta, about h^2/8R_head)
inside it, and imposing the head's value there makes the conductor smaller (measured:
the head charge 0.34 % low with 1 cm facets on a 6 cm sphere). With
``boundary_correction`` = k >= 1 (default 1) the solve is repeated k times with the
values of the exterior solution continued to those dofs,
:math:`\varphi_{dof} = V - \delta\,\partial_n\varphi`, the normal derivative from the
previous solve in the dof's cell (the boundary value correction of Bramble, Dupont and
Thomee, 1972; `hairfield.fem.mesh.HeadShape.depth` gives delta and n). This keeps the
mesh affine: DOLFINx 0.11 reads gmsh's second-order tetrahedra, but its XDMF writer then
refuses the P1 output functions of `hairfield.fem.io`, and point location would need a
Newton pull-back in every curved cell. Measured: head charge error -3.4e-3 -> 4e-5.

Point sources are assembled vectorised: every charge is located in a cell by a
barycentric test on the bounding-box-tree candidates (the most-inside candidate wins,
so points on faces and edges are placed consistently), the basis is tabulated at the
reference coordinates and the values are scatter-added, O(N) memory. In parallel the
owning rank of each point comes from DOLFINx's `determine_point_ownership`.

The split (``split=True``, the default with a conductor head): the solve is the
``correction`` one, for the harmonic :math:`\psi = \varphi - \varphi_0` with
:math:`\psi = V - \varphi_0` on the head (:math:`\varphi_0` the charges' Coulomb
potential), and `FemSolution.evaluate` adds :math:`\varphi_0` and :math:`E_0` exactly
(the Coulomb engine at 1e-9). P2 then has no point sources to resolve, whose error on
1 cm cells reached probes 5 cm away (measured, a fiber 4 cm from a grounded 6 cm sphere:
worst |E| 1.8e-3 unsplit, 3.7e-4 split, both with the ball means below). In free space
the point-source solve stays: there the FEM is the independent check of the Coulomb sum.

Probe values: :math:`\varphi` and :math:`E = -\nabla\varphi` as means over a ball
about the point (`BallRecovery`, exact for harmonic fields by the mean-value property;
radius 4 probe cells, smaller near charges, the head and the outer sphere), else in the
containing cell (``evaluate(..., recover=False)``). The ball cancels the cell-to-cell
part of the P2 gradient's error: measured 2.2e-3 in the probe's 2.5 mm cell, 4.3e-4 from
the ball (the fiber beside the grounded sphere, split); in free space on the tress's
patch 8.7e-4 -> 1.4e-4. P1 gives a piecewise-constant field and does not get below about
1 % on E in the cell.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.constants import EPSILON_0
from hairfield.errors import ConvergenceWarning
from hairfield.fem.mesh import HEAD, OUTER, MeshResult
from hairfield.optional import import_dolfinx, require

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: vacuum permittivity, F/m (`hairfield.constants`: the one definition)
EPS0 = EPSILON_0
BOUNDARIES = ("robin", "coulomb", "dirichlet")
HEADS = ("transparent", "grounded", "potential", "floating")
SOLVERS = ("cg", "direct")
#: tolerance of the barycentric inside test (reference-coordinate units)
INSIDE_TOL = 1e-9


@dataclass
class SolverResult:
    """Outcome of the linear solve(s).

    Attributes
    ----------
    success : bool
    nit : int
        Krylov iterations (sum over solves; 1 per solve for the direct solver).
    residual : float
        Final relative residual norm (largest over solves).
    status : int
        PETSc converged reason of the last solve (> 0 converged).
    message : str
    """

    success: bool
    nit: int
    residual: float
    status: int
    message: str


@dataclass
class Located:
    """Points located in the cells of this rank.

    Attributes
    ----------
    index : (m,) int64
        Indices (into the caller's point array) of the points this rank owns.
    cells : (m,) int32
        Local cell of each.
    ref : (m, 3) float64
        Reference coordinates in that cell.
    jinv : (m, 3, 3) float64
        Inverse Jacobian of the (affine) cell map.
    n_points : int
        Number of points asked for (on every rank).
    missing : (k,) int64
        Indices of points that no rank found inside the mesh (known on every rank).
    """

    index: IntArray
    cells: NDArray[np.int32]
    ref: FloatArray
    jinv: FloatArray
    n_points: int
    missing: IntArray


@dataclass
class FemSolution:
    """The solved potential and what it cost.

    Attributes
    ----------
    phi : dolfinx.fem.Function
        Potential, V (for the files: with the split, the harmonic part plus the
        interpolated free-space potential, as singular at the charges as a point-source
        solve; `evaluate` does not use it then).
    solver : SolverResult
    cells, dofs : int
        Global number of cells and of degrees of freedom.
    degree : int
    mesh_seconds, solve_seconds : float
        Meshing (0 if cached) and solve (assembly + linear solve) wall time, s.
    head_potential : float or None
        Potential of a conductor head, V.
    head_charge : float or None
        Charge on a conductor head (induced, or given for ``floating``), C.
    settings : dict
    psi : dolfinx.fem.Function or None
        With the split (``split=True``): the harmonic part psi = phi - phi_0, the
        potential of the head's induced charge (see `solve`).
    free : (positions, charges) or None
        With the split: the charges whose Coulomb potential phi_0 `evaluate` adds to psi.
    recovery : BallRecovery or None
        Where and how `evaluate` recovers the field by the mean-value property.
    """

    phi: Any
    solver: SolverResult
    cells: int
    dofs: int
    degree: int
    mesh_seconds: float
    solve_seconds: float
    head_potential: float | None = None
    head_charge: float | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    psi: Any = None
    free: tuple[FloatArray, FloatArray] | None = None
    recovery: BallRecovery | None = None

    def evaluate(self, points: FloatArray, *, recover: bool = True) -> tuple[FloatArray, FloatArray]:
        """Potential (n,) V and field E = -grad phi (n, 3) V/m at `points` (n, 3) m.

        With `recover` (default) phi and E at points whose ball of `BallRecovery`
        radius lies in the charge-free air are the ball's means (`BallRecovery`; the
        others, and all with ``recover=False``, from the containing cell). With the
        split the charges' Coulomb potential and field are added (direct or FMM sum at
        1e-9, bare 1/r). Collective in parallel; every rank gets all values. Points
        outside the mesh give NaN (with a warning).
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        fn = self.psi if self.free is not None else self.phi
        if recover and self.recovery is not None:
            pot, fld = self.recovery.evaluate(fn, pts)
        else:
            pot, fld = evaluate(fn, pts)
        if self.free is not None and len(pts) and len(self.free[1]):
            from hairfield.coulomb.engine import evaluate as coulomb_evaluate

            p0, e0 = coulomb_evaluate(self.free[0], self.free[1], pts, method="auto", tolerance=1e-9,
                                      regularisation=0.0)
            pot, fld = pot + p0, fld + e0
        return pot, fld

    def summary(self) -> dict[str, Any]:
        """The ``fem`` entry of ``summary.json``."""
        return {
            "cells": self.cells,
            "dofs": self.dofs,
            "degree": self.degree,
            "mesh_seconds": self.mesh_seconds,
            "solve_seconds": self.solve_seconds,
            "iterations": self.solver.nit,
            "residual": self.solver.residual,
            "converged": self.solver.success,
            "head_potential": self.head_potential,
            "head_charge": self.head_charge,
            **{k: v for k, v in self.settings.items() if k in ("boundary", "head", "outer_radius", "solver")},
        }


# --------------------------------------------------------------------------- mesh
def load_mesh(mesh: MeshResult, comm: Any = None) -> Any:
    """Read a meshed air volume into DOLFINx (``dolfinx.io.gmsh.MeshData``), collective."""
    import_dolfinx()
    from dolfinx.io import gmsh as dgmsh
    from mpi4py import MPI

    comm = MPI.COMM_WORLD if comm is None else comm
    gmsh = require("gmsh")
    if comm.rank != 0:
        return dgmsh.model_to_mesh(gmsh.model, comm, 0, gdim=3)
    # as dolfinx.io.gmsh.read_from_msh, but quiet (library code does not print)
    was_init = gmsh.isInitialized()
    if not was_init:
        gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("hairfield-air")
        gmsh.merge(str(mesh.path))
        data = dgmsh.model_to_mesh(gmsh.model, comm, 0, gdim=3)
        gmsh.model.remove()
    finally:
        if not was_init:
            gmsh.finalize()
    return data


# --------------------------------------------------------------------------- location
def _geometry(msh: Any) -> tuple[FloatArray, NDArray[np.int32]]:
    g = msh.geometry
    dm = g.dofmaps[0] if hasattr(g, "dofmaps") else g.dofmap  # DOLFINx 0.11: dofmaps (list)
    return g.x, np.asarray(dm)


def _barycentric(x: FloatArray, cells: NDArray[np.int32], msh: Any) -> tuple[FloatArray, FloatArray]:
    """Reference coordinates (m, 3) of points x (m, 3) in affine tets `cells`, and J^-1."""
    gx, dm = _geometry(msh)
    # each distinct cell once (the points of a recovery ball share their cells)
    uc, back = np.unique(cells, return_inverse=True)
    v = gx[dm[uc]][:, :4]  # (u, 4, 3)
    e1, e2, e3 = (v[:, i] - v[:, 0] for i in (1, 2, 3))  # J = [e1 e2 e3] (columns)
    # J^-1 by the adjugate: its rows are (e2 x e3, e3 x e1, e1 x e2) / det J
    rows = np.stack([np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)], axis=1)
    det = np.einsum("ui,ui->u", e1, rows[:, 0])
    jinv = (rows / det[:, None, None])[back]
    ref = np.einsum("mij,mj->mi", jinv, x - v[back, 0])
    return ref, jinv


def _best_cells(msh: Any, tree: Any, x: FloatArray) -> tuple[NDArray[np.int32], FloatArray]:
    """For points x (m, 3): the local cell that contains each most robustly, or -1."""
    geometry = require("dolfinx.geometry")
    n = len(x)
    if n == 0:
        return np.zeros(0, np.int32), np.zeros(0)
    coll = geometry.compute_collisions_points(tree, x)
    offs = np.asarray(coll.offsets)
    cand = np.asarray(coll.array, dtype=np.int32)
    counts = np.diff(offs)
    pid = np.repeat(np.arange(n), counts)
    best = np.full(n, -1, dtype=np.int32)
    score = np.full(n, -np.inf)
    if len(cand):
        # chunked to keep memory O(N)
        for s in range(0, len(cand), 500_000):
            c = cand[s : s + 500_000]
            p = pid[s : s + 500_000]
            ref, _ = _barycentric(x[p], c, msh)
            lam = np.concatenate([1.0 - ref.sum(axis=1, keepdims=True), ref], axis=1).min(axis=1)
            order = np.lexsort((-lam, p))
            first = np.ones(len(order), dtype=bool)
            first[1:] = p[order][1:] != p[order][:-1]
            sel = order[first]
            upd = lam[sel] > score[p[sel]]
            score[p[sel][upd]] = lam[sel][upd]
            best[p[sel][upd]] = c[sel][upd]
    best[score < -1e-6] = -1
    return best, score


def locate(msh: Any, points: FloatArray, *, tree: Any = None) -> Located:
    """Locate `points` (n, 3) m in the mesh; collective, every rank passes the same points.

    Each point is owned by exactly one rank (DOLFINx's point ownership in parallel),
    which places it by the barycentric test on its bounding-box-tree candidates.
    """
    import_dolfinx()
    geometry = require("dolfinx.geometry")
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    n = len(pts)
    comm = msh.comm
    if tree is None:
        tree = _cell_tree(msh)
    if comm.size == 1:
        cells, _ = _best_cells(msh, tree, pts)
        found = cells >= 0
        idx = np.flatnonzero(found).astype(np.int64)
        missing = np.flatnonzero(~found).astype(np.int64)
        ref, jinv = _barycentric(pts[idx], cells[idx], msh)
        return Located(idx, cells[idx], ref, jinv, n, missing)
    # parallel: rank 0 sends every point; DOLFINx assigns each an owner rank
    send = pts if comm.rank == 0 else np.zeros((0, 3))
    h = _min_cell_size(msh)
    own = geometry.determine_point_ownership(msh, send, 1e-6 * h)
    src = np.asarray(own.src_owner) if comm.rank == 0 else None
    src = comm.bcast(src, root=0)
    idx = np.flatnonzero(src == comm.rank).astype(np.int64)
    dest = np.asarray(own.dest_points).reshape(-1, 3)
    if len(dest) != len(idx) or not np.allclose(dest, pts[idx], rtol=0, atol=1e-12 * (1 + np.abs(pts).max())):
        # order not as expected: match by coordinates
        order = np.lexsort(pts[idx].T[::-1])
        dorder = np.lexsort(dest.T[::-1])
        if len(dest) != len(idx):
            raise RuntimeError("point ownership returned an unexpected number of points")
        idx = idx[order][np.argsort(dorder)]
    cells, _ = _best_cells(msh, tree, pts[idx])
    ok = cells >= 0
    idx, cells = idx[ok], cells[ok]
    ref, jinv = _barycentric(pts[idx], cells, msh)
    found = np.zeros(n, dtype=np.int64)
    found[idx] = 1
    found = comm.allreduce(found)
    missing = np.flatnonzero(found == 0).astype(np.int64)
    return Located(idx, cells, ref, jinv, n, missing)


def _min_cell_size(msh: Any) -> float:
    gx, dm = _geometry(msh)
    if len(dm) == 0:
        h = np.inf
    else:
        e = gx[dm[:, 1]] - gx[dm[:, 0]]
        h = float(np.linalg.norm(e, axis=1).min())
    from mpi4py import MPI

    return float(msh.comm.allreduce(h, op=MPI.MIN))


def _tabulate(V: Any, ref: FloatArray, nderiv: int) -> FloatArray:
    """Basis values (and reference derivatives) at reference points: (1+3*nd, m, ndofs)."""
    el = V.ufl_element().basix_element
    if V.element.needs_dof_transformations:
        raise NotImplementedError("point evaluation assumes a Lagrange space (no dof transformations)")
    tab = np.asarray(el.tabulate(nderiv, ref))
    return tab[..., 0] if tab.ndim == 4 else tab


# --------------------------------------------------------------------------- evaluation
def evaluate(phi: Any, points: FloatArray, located: Located | None = None) -> tuple[FloatArray, FloatArray]:
    """Phi (n,) V and E = -grad phi (n, 3) V/m of a DOLFINx function at points (n, 3) m.

    Collective; every rank returns all values. E is the gradient in the containing cell.
    """
    V = phi.function_space
    msh = V.mesh
    loc = located if located is not None else locate(msh, points)
    n = loc.n_points
    pot = np.zeros(n)
    fld = np.zeros((n, 3))
    if len(loc.index):
        pot[loc.index], grad = _cell_values(phi, loc.cells, loc.ref, loc.jinv)
        fld[loc.index] = -grad
    comm = msh.comm
    if comm.size > 1:
        from mpi4py import MPI

        pot = comm.allreduce(pot, op=MPI.SUM)
        fld = comm.allreduce(fld, op=MPI.SUM)
    if len(loc.missing):
        pot[loc.missing] = np.nan
        fld[loc.missing] = np.nan
        warnings.warn(f"{len(loc.missing)} point(s) outside the FEM mesh: NaN", RuntimeWarning, stacklevel=2)
    return pot, fld


#: the recovery ball's radius in probe mesh sizes (`BallRecovery`; measured on the fiber
#: beside a 6 cm sphere, split solve, 2.5 mm probe cells: worst |E| error 2.2e-3 in the
#: cell, 5.7e-4 at 2 sizes, 4.3e-4 at 4, 3.1e-4 at 8)
RECOVERY_CELLS = 4.0
#: the rule on the unit sphere: Gauss-Legendre nodes in cos(theta) x equispaced azimuths,
#: exact for spherical harmonics up to degree 11 (measured: a degree-7 rule gave the same
#: error to 10 %, degree 17 and 23 no better)
RECOVERY_RULE = (6, 12)


def sphere_rule(n_theta: int = RECOVERY_RULE[0], n_phi: int = RECOVERY_RULE[1]) -> tuple[FloatArray, FloatArray]:
    """Nodes (k, 3) on the unit sphere and weights (k,) summing to 1 (the mean over the sphere).

    Gauss-Legendre in cos(theta) times the trapezoidal rule in the azimuth: exact for
    spherical harmonics of degree < min(2 n_theta, n_phi).
    """
    t, wt = np.polynomial.legendre.leggauss(n_theta)
    az = 2.0 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    st = np.sqrt(1.0 - t**2)
    x = np.stack([np.outer(st, np.cos(az)), np.outer(st, np.sin(az)), np.outer(t, np.ones(n_phi))], axis=-1)
    w = np.outer(wt / 2.0, np.full(n_phi, 1.0 / n_phi))
    return x.reshape(-1, 3), w.ravel()


@dataclass(frozen=True)
class BallRecovery:
    r"""Potential and field at a point from the means over a sphere about it.

    Where phi is harmonic in the ball B of radius rho about x (no charges, all air),
    the mean-value property gives phi(x) as the mean of phi over the sphere S = dB, and,
    since E is harmonic too and :math:`\int_B \nabla\varphi\,dV = \oint_S \varphi\,n\,dS`,

    .. math:: E(x) = -\frac{3}{\rho}\,\langle \varphi\,n \rangle_S ,

    exactly, with no truncation error (Evans, *Partial Differential Equations*, 2.2.2).
    Applied to the finite-element phi, the cell-to-cell part of its gradient error,
    O(h^2) in the probe's own cell, averages out over the sphere's many cells, and the
    field error is that of phi, O(h^3)/rho. Measured (fiber beside a 6 cm sphere, split
    solve, 2.5 mm probe cells): worst |E| error 2.2e-3 in the cell, 4.3e-4 from the ball.

    The ball's radius is ``radius``, or half the clearance where that is smaller: the
    distance to the nearest point where phi is singular (the charges of a point-source
    solve), to the head (to its facets' centroids, less the largest distance from a
    centroid to its facet's vertices) and to the outer sphere. Below ``min_radius`` the
    point keeps its cell's value and gradient.

    Attributes
    ----------
    radius, min_radius : float
        m (`RECOVERY_CELLS` and one probe mesh size).
    center : (3,) float64
        Centre of the outer sphere, m.
    outer_radius : float
        m.
    singular : (k, 3) float64
        Where phi is singular, m.
    boundary : (b, 3) float64
        Centroids of the head's facets (all ranks), m.
    boundary_gap : float
        Largest distance from a head facet's centroid to its vertices, m.
    """

    radius: float
    min_radius: float
    center: FloatArray
    outer_radius: float
    singular: FloatArray
    boundary: FloatArray
    boundary_gap: float

    @staticmethod
    def of(msh: Any, ft: Any, mesh: MeshResult, singular: FloatArray) -> BallRecovery:
        """The recovery of a solve on `msh` (facet tags `ft`) from `mesh`'s spec; collective."""
        dmesh = require("dolfinx.mesh")
        spec = mesh.spec
        fdim = msh.topology.dim - 1
        facets = ft.find(HEAD)
        verts = np.zeros((0, 3))
        gap = 0.0
        if len(facets):
            msh.topology.create_connectivity(fdim, 0)
            nodes = np.asarray(dmesh.entities_to_geometry(msh, fdim, facets))[:, :3]
            tri = msh.geometry.x[nodes]  # (f, 3, 3)
            verts = tri.mean(axis=1)  # centroids: a facet lies within `gap` of its own
            gap = float(np.linalg.norm(tri - verts[:, None], axis=2).max())
        comm = msh.comm
        if comm.size > 1:
            verts = np.concatenate(comm.allgather(verts), axis=0)
            gap = max(comm.allgather(gap))
        return BallRecovery(
            radius=RECOVERY_CELLS * spec.probe_mesh_size,
            min_radius=spec.probe_mesh_size,
            center=np.asarray(spec.center, dtype=np.float64),
            outer_radius=float(spec.outer_radius),
            singular=np.asarray(singular, dtype=np.float64).reshape(-1, 3),
            boundary=verts,
            boundary_gap=gap,
        )

    def radii(self, points: FloatArray) -> FloatArray:
        """The ball radius (n,) m at points (n, 3); 0 where the point keeps its cell's values."""
        from scipy.spatial import cKDTree

        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        clear = self.outer_radius - np.linalg.norm(p - self.center, axis=1)
        for pts, less in ((self.singular, 0.0), (self.boundary, self.boundary_gap)):
            if len(pts) and len(p):
                d, _ = cKDTree(pts).query(p)
                clear = np.minimum(clear, d - less)
        rho = np.minimum(self.radius, 0.5 * clear)
        return np.where(rho >= self.min_radius, rho, 0.0)

    def evaluate(self, phi: Any, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Potential (n,) V and field (n, 3) V/m of the finite-element `phi` at points (n, 3); collective."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rho = self.radii(p)
        ball = np.flatnonzero(rho > 0)
        x, w = sphere_rule()
        quad = (p[ball, None, :] + rho[ball, None, None] * x[None]).reshape(-1, 3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            pot_all, fld_all = evaluate(phi, np.concatenate([p, quad], axis=0))
        pot, fld = pot_all[: len(p)], fld_all[: len(p)]
        if len(ball):
            ps = pot_all[len(p):].reshape(len(ball), len(w))
            ok = np.isfinite(ps).all(axis=1)  # a ball that leaves the mesh keeps the cell's values
            b = ball[ok]
            pot[b] = ps[ok] @ w
            fld[b] = -(3.0 / rho[b, None]) * np.einsum("bk,k,ki->bi", ps[ok], w, x)
        missing = int((~np.isfinite(pot)).sum())
        if missing:
            warnings.warn(f"{missing} point(s) outside the FEM mesh: NaN", RuntimeWarning, stacklevel=2)
        return pot, fld


def point_source_vector(V: Any, loc: Located, weights: FloatArray) -> FloatArray:
    """Local (owned + ghost) array of sum_i w_i N_j(x_i) for the located points."""
    im = V.dofmap.index_map
    out = np.zeros((im.size_local + im.num_ghosts) * V.dofmap.index_map_bs)
    if len(loc.index):
        tab = _tabulate(V, loc.ref, 0)[0]  # (m, ndofs)
        dofs = np.asarray(V.dofmap.list)[loc.cells]
        np.add.at(out, dofs.ravel(), (tab * weights[loc.index, None]).ravel())
    return out


# --------------------------------------------------------------------------- solve
def solve(
    mesh: MeshResult,
    positions: FloatArray,
    charges: FloatArray,
    *,
    degree: int = 2,
    boundary: str = "robin",
    head: str = "transparent",
    head_potential: float = 0.0,
    head_charge: float = 0.0,
    solver: str = "cg",
    rtol: float = 1e-10,
    max_iterations: int = 2000,
    comm: Any = None,
    mesh_data: Any = None,
    correction: bool = False,
    outer_order: int | None = None,
    boundary_correction: int = 1,
    split: bool | None = None,
) -> FemSolution:
    """Solve for the potential of point charges on a meshed air volume.

    Parameters
    ----------
    mesh : MeshResult
        From `hairfield.fem.mesh.build_mesh`; its spec gives the sphere centre.
    positions : (N, 3) float64
        Charge positions, m.
    charges : (N,) float64
        Charges, C.
    degree : {1, 2, 3}
        Lagrange degree.
    boundary : {"robin", "dirichlet"}
        Outer boundary condition (see the module docstring).
    head : {"transparent", "grounded", "potential", "floating"}
        Head condition; anything but "transparent" needs a mesh with a head surface.
    head_potential : float
        V, for ``head="potential"``.
    head_charge : float
        C, for ``head="floating"``.
    solver : {"cg", "direct"}
        CG + GAMG (default), or a direct LU factorisation (PETSc's own, serial; MUMPS
        when the PETSc build has it).
    rtol : float
        Relative residual tolerance of CG.
    max_iterations : int
    comm : MPI communicator, optional
    mesh_data : dolfinx.io.gmsh.MeshData, optional
        Mesh already read with `load_mesh` (saves the read on re-solves).
    correction : bool
        Solve for the head's correction instead: the potential psi = phi - phi_0 of the
        charges induced on a conductor head, phi_0 the charges' free-space (Coulomb)
        potential. psi is harmonic in the air (no point sources, so it is smooth at
        the tracers and can be evaluated there): Laplace with psi = V_head - phi_0 on
        the head and the Robin condition outside. ``FemSolution.phi`` is then psi, and
        -grad psi is the field the head adds to the free-space field (paper Sec. 2.5
        neglects it).
    outer_order : {1, 2}, optional
        Order of the outer Robin condition (``boundary="robin"`` or ``"coulomb"``): 2 is
        exact for the monopole and the dipole about the centre, 1 for the monopole only
        (see the module docstring). Default: 2 with a conductor head, 1 without
        (measured: in free space order 2 gave 8.0e-4 on E at the tress patch of
        ``validation/fem_vs_coulomb.py`` against 6.0e-4, while phi improved 1.3e-4 -> 4.3e-5).
    boundary_correction : int
        Corrected re-solves of a conductor head's values on its flat facets (default 1;
        0: the facets as meshed, a slightly smaller head). See the module docstring.
    split : bool, optional
        Solve a conductor head as phi = phi_0 + psi: the charges' Coulomb potential
        phi_0, exact, plus the harmonic psi of the ``correction`` solve, which has no
        point sources to resolve (see the module docstring). Default: True with a
        conductor head (``boundary="coulomb"`` is then the same as ``"robin"``), False
        in free space, where the FEM is the check of the Coulomb sum.

    Returns
    -------
    FemSolution
        A ConvergenceWarning is issued when the linear solve did not converge.
    """
    pos = np.asarray(positions, dtype=np.float64)
    q = np.asarray(charges, dtype=np.float64).reshape(-1)
    _check_inputs(pos, q, degree, boundary, head, solver, head_potential, head_charge, mesh)
    if outer_order is None:
        # measured: order 2 for conductor heads (their dipole about the centre), order 1
        # in free space (validation/fem_vs_coulomb.py, E at the patch 6.0e-4 vs 8.0e-4)
        outer_order = 1 if head == "transparent" else 2
    if outer_order not in (1, 2):
        raise ValueError(f"outer_order = {outer_order!r}: must be 1 or 2")
    if not (isinstance(boundary_correction, int) and boundary_correction >= 0):
        raise ValueError(f"boundary_correction = {boundary_correction!r}: must be an integer >= 0")
    if split is None:
        split = head != "transparent" and not correction and boundary != "dirichlet"
    if split and (head == "transparent" or correction or boundary == "dirichlet"):
        raise ValueError(
            "split=True needs a conductor head, correction=False and boundary 'robin' or 'coulomb'"
        )
    if split:
        # B(phi) = B(phi_0) on the outer sphere is B(psi) = 0: the Robin condition on psi
        boundary = "robin"
    harmonic = correction or split  # solve for psi = phi - phi_0 (no point sources)
    import_dolfinx()
    import dolfinx.fem.petsc
    import ufl
    from petsc4py import PETSc

    t0 = time.perf_counter()
    data = mesh_data if mesh_data is not None else load_mesh(mesh, comm)
    msh, ft = data.mesh, data.facet_tags
    V = dolfinx.fem.functionspace(msh, ("Lagrange", degree))
    fdim = msh.topology.dim - 1
    head_facets = ft.find(HEAD)
    n_head = msh.comm.allreduce(len(head_facets))
    if head != "transparent" and n_head == 0:
        raise ValueError(f"head = {head!r} needs a mesh with a head surface (the mesh has none)")
    if correction and head == "transparent":
        raise ValueError("correction=True needs a conductor head (grounded, potential or floating)")
    if correction and boundary == "coulomb":
        raise ValueError("correction=True: use boundary='robin' (psi has no free-space part)")
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx
    bcs = []
    g_form = None
    if boundary in ("robin", "coulomb"):
        ds = ufl.Measure("ds", domain=msh, subdomain_data=ft)
        x = ufl.SpatialCoordinate(msh)
        c = dolfinx.fem.Constant(msh, np.asarray(mesh.spec.center, dtype=PETSc.ScalarType))
        # monopole-exact on the faceted sphere: d(phi)/dn = -phi (n.(x-c)) / |x-c|^2
        rr = x - c
        nrm = ufl.FacetNormal(msh)
        a = a + u * v * ufl.inner(nrm, rr) / ufl.inner(rr, rr) * ds(OUTER)
        if outer_order == 2:
            # exact for the dipole too: (|r| n.e_r / 2) grad_S u . grad_S v, see _surface_grad
            w2 = ufl.inner(nrm, rr) / 2.0
            a = a + w2 * ufl.inner(_surface_grad(ufl, ufl.grad(u), rr), _surface_grad(ufl, ufl.grad(v), rr)) * ds(OUTER)
        if boundary == "coulomb" and len(q):
            ps, gs = _free_space_on_outer(V, ft, pos, q)
            g = ufl.inner(gs, nrm) + ps * ufl.inner(nrm, rr) / ufl.inner(rr, rr)
            g_v = g * v
            if outer_order == 2:
                g_v = g_v + ufl.inner(nrm, rr) / 2.0 * ufl.inner(
                    _surface_grad(ufl, gs, rr), _surface_grad(ufl, ufl.grad(v), rr)
                )
            g_form = dolfinx.fem.form(g_v * ds(OUTER))
    else:
        odofs = dolfinx.fem.locate_dofs_topological(V, fdim, ft.find(OUTER))
        bcs.append(dolfinx.fem.dirichletbc(PETSc.ScalarType(0.0), odofs, V))  # type: ignore[operator]  # a scalar type, stubbed as a dtype
    head_dofs = dolfinx.fem.locate_dofs_topological(V, fdim, head_facets)
    head_bc_value = dolfinx.fem.Function(V)  # the head's Dirichlet values (at the head dofs)
    phi0_head = np.zeros(len(head_dofs))
    tree = _cell_tree(msh)
    rounds = boundary_correction if head != "transparent" else 0
    bvc = _BoundaryValueCorrection.of(V, mesh, head_dofs, tree, rounds=rounds)
    e0_head = np.zeros((len(bvc.index), 3))
    if harmonic and len(head_dofs) and len(q):
        from hairfield.coulomb.engine import evaluate as coulomb_evaluate

        xyz = V.tabulate_dof_coordinates()[head_dofs]
        phi0_head, e0 = coulomb_evaluate(pos, q, xyz, method="auto", tolerance=1e-9, regularisation=0.0)
        e0_head = e0[bvc.index]
    if head != "transparent":
        bcs.append(dolfinx.fem.dirichletbc(head_bc_value, head_dofs))
    a_form = dolfinx.fem.form(a)
    A = dolfinx.fem.petsc.assemble_matrix(a_form, bcs=bcs)
    A.assemble()

    loc = locate(msh, pos, tree=tree)
    if len(loc.missing):
        bad = pos[loc.missing[0]]
        raise ValueError(
            f"{len(loc.missing)} charge(s) lie outside the air volume (e.g. at {bad.tolist()} m): "
            "inside the head or beyond the outer sphere"
        )
    src = (
        point_source_vector(V, loc, q / EPS0)
        if not harmonic
        else np.zeros((V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts) * V.dofmap.index_map_bs)
    )
    if g_form is not None:
        gb = dolfinx.fem.petsc.assemble_vector(g_form)  # ghost contributions left for the reverse scatter
        with gb.localForm() as gl:
            src += gl.array
        gb.destroy()

    ksp = _ksp(msh.comm, A, solver, rtol, max_iterations)
    phi = dolfinx.fem.Function(V, name="potential")

    def run(rhs_local: FloatArray, bc_value: float, free: bool = True) -> tuple[int, float, int]:
        # free: subtract the free-space potential on the head (correction solves), whose
        # normal derivative then enters the boundary value correction as well
        base = bc_value - (phi0_head if (harmonic and free) else 0.0)
        shift = np.zeros(len(head_dofs))
        total_its, worst_res, worst_reason = 0, 0.0, 1
        xv = phi.x.petsc_vec
        xv.set(0.0)
        for k in range(bvc.rounds + 1):
            if k:
                # phi(x_dof) = phi(surface) - delta d(phi)/dn: the harmonic continuation of
                # the exterior solution to the dofs on the flat facets, delta below the surface
                shift[bvc.index] = bvc.depth * bvc.normal_derivative(phi, e0_head if (harmonic and free) else None)
            head_bc_value.x.array[head_dofs] = base - shift
            head_bc_value.x.scatter_forward()
            its, res, reason = solve_once(rhs_local, xv)
            total_its += its
            worst_res = max(worst_res, res)
            worst_reason = reason if reason <= 0 or worst_reason > 0 else worst_reason
        return total_its, worst_res, worst_reason

    def solve_once(rhs_local: FloatArray, xv: Any) -> tuple[int, float, int]:
        b = dolfinx.fem.petsc.create_vector(V)
        with b.localForm() as bl:
            bl.array[:] = rhs_local
        dolfinx.fem.petsc.apply_lifting(b, [a_form], bcs=[bcs])
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)  # type: ignore[arg-type]
        for bc in bcs:
            bc.set(b.array_w)
        ksp.solve(b, xv)  # from the previous round's solution (zero in the first)
        phi.x.scatter_forward()
        reason = ksp.getConvergedReason()
        bn = float(b.norm())  # type: ignore[arg-type]  # one norm here (the stub allows a pair)
        rn = float(ksp.getResidualNorm()) if solver == "cg" else _residual(A, xv, b)
        b.destroy()
        return ksp.getIterationNumber(), (rn / bn if bn > 0 else rn), reason

    its, res, reason = run(src, head_potential if head == "potential" else 0.0)
    iterations, residual, reasons = its, res, [reason]
    head_v: float | None = None
    head_q: float | None = None
    if head != "transparent":
        w = dolfinx.fem.Function(V)
        w.x.array[head_dofs] = 1.0
        w.x.scatter_forward()
        wsrc = 0.0 if harmonic else float(msh.comm.allreduce(_weighted(V, loc, q, w)))
        flux_form = dolfinx.fem.form(ufl.inner(ufl.grad(phi), ufl.grad(w)) * ufl.dx)

        def head_q_of() -> float:
            return EPS0 * float(msh.comm.allreduce(dolfinx.fem.assemble_scalar(flux_form)))

        if head == "floating":
            q0 = head_q_of() - wsrc
            u0 = phi.x.array.copy()
            its, res, reason = run(np.zeros_like(src), 1.0, free=False)
            iterations += its
            residual = max(residual, res)
            reasons.append(reason)
            cap = head_q_of()  # capacitance-like: charge at 1 V without sources
            if not cap > 0:
                raise RuntimeError(f"head capacitance came out {cap!r} F; expected > 0")
            head_v = (head_charge - q0) / cap
            phi.x.array[:] = u0 + head_v * phi.x.array
            head_q = head_charge
        else:
            head_v = head_potential if head == "potential" else 0.0
            head_q = head_q_of() - wsrc
    solve_seconds = time.perf_counter() - t0
    ok = all(r > 0 for r in reasons)
    msg = (f"{solver}: {'converged' if ok else 'did not converge'} (reason {reasons[-1]}), "
           f"{iterations} iterations, residual {residual:.2e}")
    result = SolverResult(success=ok, nit=int(iterations), residual=float(residual), status=int(reasons[-1]),
                          message=msg)
    if not ok:
        warnings.warn(f"FEM linear solve {msg}", ConvergenceWarning, stacklevel=2)
    ncells = msh.topology.index_map(msh.topology.dim).size_global
    ndofs = V.dofmap.index_map.size_global
    log.info("FEM P%d: %d cells, %d dofs, %s, %.2f s", degree, ncells, ndofs, msg, solve_seconds)
    ksp.destroy()
    A.destroy()
    settings = {
        "boundary": boundary,
        "head": head,
        "outer_radius": mesh.spec.outer_radius,
        "solver": solver,
        "rtol": rtol,
        "correction": correction,
        "split": split,
    }
    recovery = BallRecovery.of(msh, ft, mesh, pos if not harmonic else np.zeros((0, 3)))
    psi = None
    if split:
        psi, phi = phi, _with_free_space(phi, pos, q)
    solve_seconds = time.perf_counter() - t0
    return FemSolution(
        phi,
        result,
        int(ncells),
        int(ndofs),
        degree,
        mesh.seconds,
        solve_seconds,
        head_v,
        head_q,
        settings,
        psi=psi,
        free=(pos.copy(), q.copy()) if split else None,
        recovery=recovery,
    )


def _with_free_space(psi: Any, pos: FloatArray, q: FloatArray) -> Any:
    """The split solution's potential for the files: psi + phi_0 interpolated at the dofs of psi's space.

    phi_0 by `hairfield.coulomb.evaluate` at 1e-6 with its default regularisation (a
    dof on a charge stays finite); near the charges this is as coarse as a point-source
    solve, which the files showed before the split.
    """
    dolfinx = import_dolfinx()
    from hairfield.coulomb.engine import evaluate as coulomb_evaluate

    V = psi.function_space
    full = dolfinx.fem.Function(V, name="potential")
    full.x.array[:] = psi.x.array
    if len(q):
        xyz = V.tabulate_dof_coordinates()
        phi0, _ = coulomb_evaluate(pos, q, xyz, method="auto", tolerance=1e-6)
        full.x.array[: len(xyz)] += phi0
    full.x.scatter_forward()
    psi.name = "psi"
    return full


def _cell_tree(msh: Any) -> Any:
    """Bounding-box tree of this rank's cells (owned and ghost)."""
    geometry = require("dolfinx.geometry")
    tdim = msh.topology.dim
    ncl = msh.topology.index_map(tdim).size_local + msh.topology.index_map(tdim).num_ghosts
    return geometry.bb_tree(msh, tdim, entities=np.arange(ncl, dtype=np.int32), padding=1e-12)


@dataclass
class _BoundaryValueCorrection:
    """The head's dofs that lie below the true surface, and how to correct their values.

    The mesh's head is made of flat facets whose vertices lie on the surface; the P2 dofs
    at the edge midpoints lie a depth delta (sagitta, about h^2 / 8R) inside it. Imposing
    the head's value there shrinks the conductor (measured: head charge 0.34 % low with
    1 cm facets on a 6 cm sphere). The correction imposes instead the exterior solution
    continued to the dof, phi - delta d(phi)/dn (Bramble, Dupont and Thomee's boundary value
    correction), with d(phi)/dn from the previous solve's gradient in the dof's cell.

    Attributes
    ----------
    index : (k,) int64
        Positions in the head dof array of the dofs to correct (depth above 1e-9 x size).
    depth : (k,) float64
        Their depth below the surface, m.
    normal : (k, 3) float64
        Outward unit normal of the surface there.
    cells, ref, jinv
        The local cell of each, its reference coordinates and inverse Jacobian.
    rounds : int
        Number of corrected re-solves (0: the flat facets as meshed).
    """

    index: IntArray
    depth: FloatArray
    normal: FloatArray
    cells: NDArray[np.int32]
    ref: FloatArray
    jinv: FloatArray
    rounds: int

    @staticmethod
    def of(V: Any, mesh: MeshResult, head_dofs: Any, tree: Any, *, rounds: int) -> _BoundaryValueCorrection:
        empty = _BoundaryValueCorrection(
            np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int32),
            np.zeros((0, 3)), np.zeros((0, 3, 3)), 0,
        )
        shape = mesh.spec.head
        if rounds <= 0 or shape is None or not len(head_dofs):
            return empty
        xyz = V.tabulate_dof_coordinates()[head_dofs]
        depth, normal = shape.depth(xyz)
        idx = np.flatnonzero(depth > 1e-9 * mesh.spec.head_mesh_size).astype(np.int64)
        cells, _ = _best_cells(V.mesh, tree, xyz[idx])
        idx, cells = idx[cells >= 0], cells[cells >= 0]
        ref, jinv = _barycentric(xyz[idx], cells, V.mesh)
        return _BoundaryValueCorrection(idx, depth[idx], normal[idx], cells, ref, jinv, int(rounds))

    def normal_derivative(self, phi: Any, e0: FloatArray | None) -> FloatArray:
        """d(phi)/dn (k,) V/m at the corrected dofs, phi from its cell; plus that of -E0 if given."""
        if not len(self.index):
            return np.zeros(0)
        _, grad = _cell_values(phi, self.cells, self.ref, self.jinv)
        if e0 is not None:
            grad = grad - e0
        return np.asarray(np.einsum("ki,ki->k", grad, self.normal))


def _cell_values(
    phi: Any, cells: NDArray[np.int32], ref: FloatArray, jinv: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Values (m,) and gradients (m, 3) of a Lagrange function at points given in local cells."""
    V = phi.function_space
    tab = _tabulate(V, ref, 1)  # (4, m, ndofs)
    coef = phi.x.array[np.asarray(V.dofmap.list)[cells]]  # (m, ndofs)
    val = np.einsum("md,md->m", tab[0], coef)
    gref = np.einsum("kmd,md->mk", tab[1:4], coef)
    return val, np.einsum("mji,mj->mi", jinv, gref)  # grad_x = J^-T grad_X


def _surface_grad(ufl: Any, g: Any, rr: Any) -> Any:
    """The part of a gradient `g` tangential to the sphere about the centre: g - (g.e_r) e_r.

    Projected on the radial direction e_r = r/|r|, not on the facet normal, so that it
    vanishes for the monopole on every facet of the faceted sphere (as the Robin term's
    (n.r)/|r|^2 keeps the monopole exact there).
    """
    return g - ufl.inner(g, rr) / ufl.inner(rr, rr) * rr


def _free_space_on_outer(V: Any, ft: Any, pos: FloatArray, q: FloatArray) -> tuple[Any, Any]:
    """Free-space potential (scaled by 1/eps0) and its gradient at the outer boundary dofs.

    For ``boundary="coulomb"``: Robin data g = d(phi_0)/dn + phi_0 (n.r)/|r|^2 of the
    charges' own Coulomb potential phi_0, so the condition is exact for the charges in
    free space (a conductor head's induced charges still see the plain Robin condition).
    """
    dolfinx = import_dolfinx()
    from hairfield.coulomb.engine import evaluate as coulomb_evaluate

    msh = V.mesh
    fdim = msh.topology.dim - 1
    dofs = dolfinx.fem.locate_dofs_topological(V, fdim, ft.find(OUTER))
    xyz = V.tabulate_dof_coordinates()[dofs]
    ps = dolfinx.fem.Function(V)
    W = dolfinx.fem.functionspace(msh, ("Lagrange", V.ufl_element().basix_element.degree, (3,)))
    gs = dolfinx.fem.Function(W)
    if len(dofs):
        pot, e = coulomb_evaluate(pos, q, xyz, method="auto", tolerance=1e-9, regularisation=0.0)
        ps.x.array[dofs] = pot  # V; the boundary data are not scaled (only the sources are, by 1/eps0)
        g = gs.x.array.reshape(-1, 3)
        g[dofs] = -e  # grad phi_0 = -E_0
    ps.x.scatter_forward()
    gs.x.scatter_forward()
    return ps, gs


def _weighted(V: Any, loc: Located, q: FloatArray, w: Any) -> float:
    """sum_i q_i w(x_i) over the charges owned by this rank."""
    if not len(loc.index):
        return 0.0
    tab = _tabulate(V, loc.ref, 0)[0]
    dofs = np.asarray(V.dofmap.list)[loc.cells]
    return float(np.sum(q[loc.index] * np.einsum("md,md->m", tab, w.x.array[dofs])))


def _residual(A: Any, x: Any, b: Any) -> float:
    r = b.duplicate()
    A.mult(x, r)
    r.axpy(-1.0, b)
    n = r.norm()
    r.destroy()
    return float(n)


def _ksp(comm: Any, A: Any, solver: str, rtol: float, max_iterations: int) -> Any:
    from petsc4py import PETSc

    ksp = PETSc.KSP().create(comm)
    ksp.setOperators(A)
    prefix = f"hairfield_fem_{id(ksp)}_"
    ksp.setOptionsPrefix(prefix)
    opts = PETSc.Options()
    if solver == "cg":
        opts.setValue(f"{prefix}ksp_type", "cg")
        opts.setValue(f"{prefix}pc_type", "gamg")
        opts.setValue(f"{prefix}ksp_rtol", rtol)
        opts.setValue(f"{prefix}ksp_atol", 1e-50)
        opts.setValue(f"{prefix}ksp_max_it", max_iterations)
        opts.setValue(f"{prefix}ksp_norm_type", "unpreconditioned")
        opts.setValue(f"{prefix}ksp_initial_guess_nonzero", True)
    else:
        opts.setValue(f"{prefix}ksp_type", "preonly")
        opts.setValue(f"{prefix}pc_type", "lu")
        if "mumps" in _solver_types():
            opts.setValue(f"{prefix}pc_factor_mat_solver_type", "mumps")
        elif comm.size > 1:
            raise ValueError("solver = 'direct' in parallel needs PETSc with MUMPS; use solver = 'cg'")
    ksp.setFromOptions()
    for k in list(opts.getAll()):
        if k.startswith(prefix):
            opts.delValue(k)
    return ksp


def _solver_types() -> set[str]:
    try:
        from petsc4py import PETSc

        return {"mumps"} if PETSc.Sys.hasExternalPackage("mumps") else set()
    except Exception:  # noqa: BLE001 - an old petsc4py without hasExternalPackage
        return set()


def _check_inputs(
    pos: FloatArray,
    q: FloatArray,
    degree: int,
    boundary: str,
    head: str,
    solver: str,
    head_potential: float,
    head_charge: float,
    mesh: MeshResult,
) -> None:
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions has shape {pos.shape}; expected (N, 3) in m")
    if q.shape != (len(pos),):
        raise ValueError(f"charges has shape {q.shape}; expected ({len(pos)},) to match positions")
    if not (np.isfinite(pos).all() and np.isfinite(q).all()):
        raise ValueError("positions and charges must be finite")
    if degree not in (1, 2, 3):
        raise ValueError(f"degree = {degree!r}: must be 1, 2 or 3")
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary = {boundary!r}: must be one of {', '.join(map(repr, BOUNDARIES))}")
    if head not in HEADS:
        raise ValueError(f"head = {head!r}: must be one of {', '.join(map(repr, HEADS))}")
    if solver not in SOLVERS:
        raise ValueError(f"solver = {solver!r}: must be one of {', '.join(map(repr, SOLVERS))}")
    if not (np.isfinite(head_potential) and np.isfinite(head_charge)):
        raise ValueError("head_potential and head_charge must be finite")
    if not isinstance(mesh, MeshResult):
        raise TypeError(f"mesh must be a MeshResult from build_mesh, got {type(mesh).__name__}")
