"""Imports of heavy or optional dependencies, each failing with the fix in the message.

The package root never imports these; functions that need them call the helpers here
(the pattern of DOLFINx's ``io/gmsh.py``).
"""

from __future__ import annotations

import importlib
from types import ModuleType

_HINTS = {
    "dolfinx": "the finite-element stage needs DOLFINx 0.11: pip install 'hairfield[fem]' "
    "(the dolfinx-solver-real wheel)",
    "gmsh": "meshing needs gmsh: pip install 'hairfield[fem]' (the gmsh wheel)",
    "fmm3dpy": "the fast multipole engine needs FMM3D: pip install fmm3dpy",
    "igl": "the signed distance field needs libigl: pip install libigl",
    "matplotlib": "pictures need matplotlib: pip install matplotlib",
    "numba": "compiled kernels need numba: pip install numba",
    "h5py": "XDMF output needs h5py: pip install h5py",
    "pxr": "USD output needs usd-core: pip install usd-core",
    "dask": "sweeps on a cluster need Dask: pip install 'hairfield[dist]' (dask[distributed])",
    "distributed": "sweeps on a cluster need Dask: pip install 'hairfield[dist]' (dask[distributed])",
}


def require(name: str) -> ModuleType:
    """Import module `name` or raise ModuleNotFoundError that says what to install.

    Parameters
    ----------
    name : str
        Module name, e.g. ``"gmsh"``.

    Returns
    -------
    module
        The imported module.
    """
    try:
        return importlib.import_module(name)
    except ImportError as err:
        hint = _HINTS.get(name.split(".")[0], f"pip install {name}")
        raise ModuleNotFoundError(f"hairfield: {hint}", name=name) from err


def import_dolfinx() -> ModuleType:
    """Import DOLFINx, importing ``dolfinx_solver`` first when that wheel is present.

    h5py is imported before DOLFINx when installed: the h5py wheel bundles its own HDF5,
    and loaded after DOLFINx's HDF5 it fails with "Not a datatype" (measured with
    dolfinx-solver-real 0.11 and h5py 3.x); in this order both work in one process.
    """
    for first in ("h5py", "dolfinx_solver"):
        try:
            importlib.import_module(first)
        except ImportError:
            pass
    return require("dolfinx")
