"""Make the parametric adult head of hairfield: ``head.ply`` (metres, z up, face +y).

Cranium, face and neck (plus a nose) are OCC volumes fused with gmsh into one closed
surface, meshed with triangles of about 9 mm (a few thousand triangles). Dimensions
are those of an average adult (anthropometric means, rounded):

- head breadth (x)            15.2 cm   (cranium semi-axis 7.6 cm)
- head length, glabella-opisthocranion (y)  19.6 cm (cranium semi-axis 9.8 cm)
- vertex to chin (z)          23.5 cm
- neck circumference          36 cm     (radius 5.8 cm)

The origin is the centre of the cranium ellipsoid: the vertex is at z = +9.5 cm, the
chin at z = -14 cm, the neck ends at z = -25 cm (closed by a flat cap).

Run ``python meshes/make_head.py`` to rewrite ``meshes/head.ply`` and the copy the
package ships, ``hairfield/data/head.ply``.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PACKAGE_COPY = HERE.parent / "hairfield" / "data" / "head.ply"

#: (centre, semi-axes) of the ellipsoids, m
CRANIUM = ((0.0, 0.0, 0.0), (0.076, 0.098, 0.095))
FACE = ((0.0, 0.035, -0.055), (0.060, 0.066, 0.085))
NOSE = ((0.0, 0.097, -0.045), (0.011, 0.020, 0.026))
#: neck: axis point, radius, bottom and top z, m
NECK = ((0.0, -0.015), 0.058, -0.25, -0.04)


def build(mesh_size: float = 0.009) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (T, 3) of the fused head surface."""
    import gmsh

    gmsh.initialize(interruptible=False)  # keep Python's SIGINT handler (as the package does)
    try:
        gmsh.option.setNumber("General.Verbosity", 1)
        occ = gmsh.model.occ
        vols = []
        for (cx, cy, cz), (a, b, c) in (CRANIUM, FACE, NOSE):
            t = occ.addSphere(cx, cy, cz, 1.0)
            occ.dilate([(3, t)], cx, cy, cz, a, b, c)
            vols.append((3, t))
        (nx, ny), r, z0, z1 = NECK
        vols.append((3, occ.addCylinder(nx, ny, z0, 0.0, 0.0, z1 - z0, r)))
        occ.fuse(vols[:1], vols[1:])
        occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", mesh_size)
        gmsh.option.setNumber("Mesh.MeshSizeMin", mesh_size / 3)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 20)
        gmsh.model.mesh.generate(2)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        etypes, _, enodes = gmsh.model.mesh.getElements(2)
        tri = np.concatenate([n for t, n in zip(etypes, enodes, strict=True) if t == 2]).astype(
            np.int64
        )
    finally:
        gmsh.finalize()
    lut = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lut[tags.astype(np.int64)] = np.arange(len(tags))
    faces = lut[tri].reshape(-1, 3)
    used = np.unique(faces)
    remap = np.full(len(tags), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    vertices = xyz.reshape(-1, 3)[used]
    faces = remap[faces]
    # outward orientation
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        faces = faces[:, [0, 2, 1]]
    return vertices, faces


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=float, default=0.009, help="triangle size, m")
    p.add_argument("-o", "--output", type=Path, default=HERE / "head.ply")
    p.add_argument("--no-package-copy", action="store_true")
    args = p.parse_args(argv)
    import meshio

    v, f = build(args.size)
    meshio.write(args.output, meshio.Mesh(v, [("triangle", f.astype(np.int32))]), binary=True)
    if not args.no_package_copy:
        shutil.copyfile(args.output, PACKAGE_COPY)
    lo, hi = v.min(axis=0), v.max(axis=0)
    print(
        f"{args.output}: {len(v)} vertices, {len(f)} triangles, "
        f"box {np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
