"""Files of the FEM solve for ParaView (issue 6, Sec. 6).

* ``potential.xdmf`` (+ ``.h5``): the potential interpolated to P1, V.
* ``field.xdmf`` (+ ``.h5``): E = -grad phi, as a P1 vector (interpolated at the
  vertices) or DG0 (one vector per cell, the gradient at the cell midpoint), V/m.
* ``potential.bp`` (VTX, ADIOS2) when the potential is of degree > 1: the P2/P3
  function as it is, for ParaView's ADIOS2VTXReader.

One function per XDMF file: meshio's ``xdmf.TimeSeriesReader`` reads only the first
function of a file, and ParaView's Xdmf3 reader handles one file per field best. Open
the files with absolute paths (the Xdmf3 reader mis-resolves relative HDF5 paths when
ParaView's working folder differs).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.optional import import_dolfinx

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
FIELD_SPACES = ("P1", "DG0")


def field_function(phi: Any, space: str = "P1") -> Any:
    """E = -grad phi interpolated into a P1 or DG0 vector space (a DOLFINx Function)."""
    if space not in FIELD_SPACES:
        raise ValueError(f"space = {space!r}: must be one of {', '.join(map(repr, FIELD_SPACES))}")
    dolfinx = import_dolfinx()
    import ufl

    msh = phi.function_space.mesh
    fam, deg = ("Lagrange", 1) if space == "P1" else ("DG", 0)
    W = dolfinx.fem.functionspace(msh, (fam, deg, (msh.geometry.dim,)))
    e = dolfinx.fem.Function(W, name="field")
    expr = dolfinx.fem.Expression(-ufl.grad(phi), W.element.interpolation_points)
    e.interpolate(expr)
    return e


def potential_p1(phi: Any) -> Any:
    """The potential interpolated to P1 (itself when it is P1)."""
    dolfinx = import_dolfinx()
    V = phi.function_space
    if V.ufl_element().basix_element.degree == 1:
        return phi
    V1 = dolfinx.fem.functionspace(V.mesh, ("Lagrange", 1))
    p = dolfinx.fem.Function(V1, name="potential")
    p.interpolate(phi)
    return p


def write_xdmf(path: Path | str, function: Any, *, name: str | None = None) -> Path:
    """Write one function (P1 or DG0) and its mesh to ``path`` (.xdmf + .h5); collective."""
    dolfinx = import_dolfinx()
    path = Path(path)
    if path.suffix != ".xdmf":
        raise ValueError(f"{path}: expected a .xdmf file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    if name is not None:
        function.name = name
    msh = function.function_space.mesh
    with dolfinx.io.XDMFFile(msh.comm, str(path), "w") as f:
        f.write_mesh(msh)
        f.write_function(function, 0.0)
    return path


def write_fem_files(
    folder: Path | str,
    phi: Any,
    *,
    field_space: str = "P1",
    vtx: bool = True,
    plane: dict[str, FloatArray] | None = None,
) -> dict[str, Path]:
    """Write ``potential.xdmf``, ``field.xdmf`` and (P2/P3) ``potential.bp`` into `folder`.

    Parameters
    ----------
    folder : Path
    phi : dolfinx.fem.Function
        The solved potential, V.
    field_space : {"P1", "DG0"}
        Space of the written field E.
    vtx : bool
        Also write the high-order potential as VTX when DOLFINx has ADIOS2.
    plane : dict, optional
        The ``[fem] plane`` field map (points (n, 3) m, potential (n,) V, field (n, 3)
        V/m), written to ``plane.npz`` (rank 0).

    Returns
    -------
    dict
        ``{"potential": path, "field": path[, "potential_vtx": path]}``.
    """
    dolfinx = import_dolfinx()
    folder = Path(folder)
    out = {
        "potential": write_xdmf(folder / "potential.xdmf", potential_p1(phi), name="potential"),
        "field": write_xdmf(folder / "field.xdmf", field_function(phi, field_space), name="field"),
    }
    deg = phi.function_space.ufl_element().basix_element.degree
    if vtx and deg > 1 and dolfinx.common.has_adios2:
        from dolfinx.io import VTXWriter

        p = folder / "potential.bp"
        with VTXWriter(phi.function_space.mesh.comm, str(p), [phi], engine="BP4") as w:
            w.write(0.0)
        out["potential_vtx"] = p
    if plane is not None:
        p = folder / "plane.npz"
        if phi.function_space.mesh.comm.rank == 0:
            np.savez_compressed(p, **{k: np.asarray(v) for k, v in plane.items()})  # type: ignore[arg-type]
        out["plane"] = p
    log.info("FEM files: %s", ", ".join(str(p) for p in out.values()))
    return out


def read_xdmf(path: Path | str) -> tuple[FloatArray, dict[str, FloatArray], dict[str, FloatArray]]:
    """Read a file of `write_xdmf` with meshio: (points (n, 3), point_data, cell_data)."""
    import meshio

    with meshio.xdmf.TimeSeriesReader(str(path)) as r:
        points, _cells = r.read_points_cells()
        _t, point_data, cell_data = r.read_data(0)
    cd = {k: np.concatenate([np.asarray(b) for b in v]) for k, v in cell_data.items()}
    return (
        np.asarray(points, dtype=np.float64),
        {k: np.asarray(v) for k, v in point_data.items()},
        cd,
    )
