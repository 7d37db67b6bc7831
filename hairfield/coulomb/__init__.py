"""Coulomb fields of point charges: one `evaluate` over every engine, field maps and probes.

Engines, one module each: `direct` (float64 direct sum, the reference), `mixed` (mixed
precision), `treecode` (our Cartesian FMM, ``method="tree"``), `fmm3d` (the FMM3D wheel).
`engine` holds `evaluate`, the cost model and the engine choice; `potential` the Coulomb
energy of tracers as a load on rod nodes; `particlemesh` a free-space FFT field;
`fieldmap` field maps on grids and probes.
"""

from hairfield.coulomb.engine import DEFAULT_REGULARISATION, METHODS, choose_method, estimate_seconds, evaluate

__all__ = ["DEFAULT_REGULARISATION", "METHODS", "choose_method", "estimate_seconds", "evaluate"]
