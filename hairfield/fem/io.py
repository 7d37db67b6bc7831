"""Files of the FEM solve for ParaView (issue 6, Sec. 6).

* ``potential.xdmf`` (+ ``.h5``): the potential interpolated to P1, V.
* ``field.xdmf`` (+ ``.h5``): E = -grad phi, as a P1 vector (interpolated at the
  vertices) or DG0 (one vector per cell, the gradient at the cell midpoint), V/m.
* ``potential.bp`` (VTX, ADIOS2) when the potential is of degree > 1: the P2/P3
  function as it is, for ParaView's ADIOS2VTXReader.
* ``fields.vtu``: the same potential (P1, point data) and field (P1 point data, or DG0
  cell data) on the linear tetrahedra, as VTK UnstructuredGrid (`hairfield.io.vtk`, the
  package's one VTK writer), for vtk and pyvista, whose XDMF reader fails on these files.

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


def vtu_arrays(potential: Any, field: Any) -> dict[str, Any]:
    """The local rank's part of ``fields.vtu``: its owned cells on the P1 nodes, the potential and the field.

    Parameters
    ----------
    potential : dolfinx.fem.Function
        P1 scalar, V.
    field : dolfinx.fem.Function
        P1 or DG0 vector (3 components), V/m.

    Returns
    -------
    dict
        ``points`` (n, 3) m (the P1 nodes, ghosts included), ``cells`` (c, 4) int64 (the
        owned cells, indices into ``points``), ``potential`` (n,) V, and ``field``: (n, 3)
        V/m at the nodes (P1) or (c, 3) per cell (DG0), with ``field_on`` = ``"points"`` /
        ``"cells"``.
    """
    dolfinx = import_dolfinx()
    V = potential.function_space
    msh = V.mesh
    top, _types, x = dolfinx.plot.vtk_mesh(V)
    top = np.asarray(top, dtype=np.int64)
    k = int(top[0]) if len(top) else msh.topology.cell_type.value  # nodes per cell (VTK's count prefix)
    cells = top.reshape(-1, k + 1)[:, 1:]
    n_owned = len(cells)
    W = field.function_space
    values = np.asarray(field.x.array).reshape(-1, 3)
    if W.ufl_element().basix_element.degree == 0:  # DG0: one vector per cell
        on, fv = "cells", values[np.asarray(W.dofmap.list)[:n_owned, 0]]
    else:  # P1: the vector dofs of each cell in the order of the scalar ones (same element, same local order)
        to_w = np.empty(len(x), dtype=np.int64)
        to_w[np.asarray(V.dofmap.list).ravel()] = np.asarray(W.dofmap.list).ravel()
        on, fv = "points", values[to_w]
    return {"points": np.asarray(x, dtype=np.float64).reshape(-1, 3), "cells": cells,
            "potential": np.asarray(potential.x.array, dtype=np.float64)[: len(x)], "field": fv, "field_on": on}


def write_vtu(path: Path | str, potential: Any, field: Any) -> Path:
    """Write ``fields.vtu`` (potential and field on the linear tetrahedra); collective, rank 0 writes.

    Each rank's owned cells are gathered on rank 0 (`vtu_arrays`); the nodes on a partition
    boundary appear once per rank (same values), as in a parallel VTK file read whole.
    """
    from hairfield.io.vtk import write_vtu as _write

    path = Path(path)
    comm = potential.function_space.mesh.comm
    parts = comm.gather(vtu_arrays(potential, field), root=0)
    if comm.rank == 0:
        assert parts is not None
        shift = np.cumsum([0] + [len(q["points"]) for q in parts[:-1]])
        pts = np.concatenate([q["points"] for q in parts])
        cells = np.concatenate([q["cells"] + s for q, s in zip(parts, shift, strict=True)])
        pot = np.concatenate([q["potential"] for q in parts])
        fld = np.concatenate([q["field"] for q in parts])
        on_points = parts[0]["field_on"] == "points"
        _write(path, pts, cells, point_data={"potential": pot, **({"field": fld} if on_points else {})},
               cell_data={} if on_points else {"field": fld})
    comm.Barrier()
    return path


def write_fem_files(
    folder: Path | str,
    phi: Any,
    *,
    field_space: str = "P1",
    vtx: bool = True,
    plane: dict[str, FloatArray] | None = None,
) -> dict[str, Path]:
    """Write ``potential.xdmf``, ``field.xdmf``, ``fields.vtu`` and (P2/P3) ``potential.bp`` into `folder`.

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
        ``{"potential": path, "field": path, "vtu": path[, "potential_vtx": path][, "plane": path]}``.
    """
    dolfinx = import_dolfinx()
    folder = Path(folder)
    p1, e = potential_p1(phi), field_function(phi, field_space)
    out = {
        "potential": write_xdmf(folder / "potential.xdmf", p1, name="potential"),
        "field": write_xdmf(folder / "field.xdmf", e, name="field"),
        "vtu": write_vtu(folder / "fields.vtu", p1, e),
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
