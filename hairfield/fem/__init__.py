"""The finite-element field solve (DOLFINx 0.11 + gmsh): mesh, solve, probes, files.

The package imports neither gmsh nor DOLFINx until a function needs them:

* `hairfield.fem.mesh`: the air volume (`MeshSpec`, `build_mesh`, cached).
* `hairfield.fem.solve`: the potential of point charges (`solve`, `FemSolution`).
* `hairfield.fem.io`: XDMF/HDF5 and VTX files for ParaView.
* `hairfield.pipeline.fem_stage`: the pipeline's FEM stage (scene -> mesh -> solve -> probes).
* `hairfield.fem.coupling`: the head correction as a load on the charged equilibrium.
"""

from __future__ import annotations

from hairfield.fem.mesh import HeadShape, HeadSurface, MeshResult, MeshSpec, Patch, build_mesh
from hairfield.fem.solve import EPS0, FemSolution, SolverResult, evaluate, solve

__all__ = [
    "EPS0",
    "HeadShape",
    "HeadSurface",
    "FemSolution",
    "MeshResult",
    "MeshSpec",
    "Patch",
    "SolverResult",
    "build_mesh",
    "evaluate",
    "solve",
]
