"""The fibers as discrete Kirchhoff rods: the rod system, its statics, the material and elastica references.

`system` holds the discrete rod (exponential-map joints, clamped roots, paper Sec. 3),
`statics` its equilibrium under loads (energy minimisation, the per-fiber solver and
`solve_subset`, follower loads), `material` the humidity-dependent fiber properties and
`elastica` closed-form references the tests compare against.
"""
