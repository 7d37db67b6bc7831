"""The charged equilibrium: tracer charges on the fibers and the coupled rod + Coulomb solve.

`tracers` maps rod nodes to tracer charges along arc length; `equilibrium.solve_charged`
is the coupled equilibrium (charging in steps); `closepairs` and `nearfield` hold its
exact close-pair part and the coloured fiber sweeps.
"""
