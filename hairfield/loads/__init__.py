"""Loads on rod nodes that the equilibrium solvers call, and their compiled kernels.

`protocol.NodePotential` is what every load offers a solver (energy and node gradient);
`barrier` is the scalp repulsion (paper eq. 8) with its compiled per-fiber kernel;
`pairs` the compiled close-pair Coulomb kernel of the per-fiber solver.
"""

from hairfield.loads.protocol import NodePotential

__all__ = ["NodePotential"]
