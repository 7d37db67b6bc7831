"""hairfield: static electricity on human hair.

Cosserat (Kirchhoff) fibers clamped at their roots, tracer charges along them, Coulomb
fields by direct sum or fast multipole method, a head with a signed distance field, and
an independent finite-element solve of the same field (after Sobottka & Weber,
"Computing Static Electricity on Human Hair", TPCG 2006).

The package root imports only light modules; numba, FMM3D, libigl, gmsh, DOLFINx and
matplotlib are imported by the functions that need them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hairfield.errors import ConvergenceWarning, HairfieldError, NotImplementedYetError, SceneError, StageError
from hairfield.scene import Scene, load_scene
from hairfield.version import __version__

if TYPE_CHECKING:
    from pathlib import Path

    from hairfield.pipeline.runner import RunResult

__all__ = [
    "ConvergenceWarning",
    "HairfieldError",
    "NotImplementedYetError",
    "Scene",
    "SceneError",
    "StageError",
    "__version__",
    "load_scene",
    "plan",
    "run",
]


def run(scene: Any = None, out: str | Path | None = None, **kwargs: Any) -> RunResult:
    """Run a scene and return its result (see `hairfield.pipeline.run`)."""
    from hairfield.pipeline.runner import run as _run

    return _run(scene, out, **kwargs)


def plan(scene: Any = None) -> Any:
    """The plan of a scene: stages, sizes and cost (see `hairfield.pipeline.plan`)."""
    from hairfield.pipeline.planning import plan as _plan

    return _plan(scene)
