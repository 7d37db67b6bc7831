"""``python -m hairfield.fem SCENE [-o OUT]``: the FEM of a scene, MPI-parallel under mpirun.

    mpirun -n 2 python -m hairfield.fem scene.toml -o out

Prints the probe values (rank 0) as JSON; exit status 0, 1 when the linear solve did not
converge, 2 for invalid input (as ``hairfield``).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    """Run the FEM of a scene; returns the exit status."""
    from ..errors import ConvergenceWarning, HairfieldError, SceneError

    ap = argparse.ArgumentParser(prog="hairfield fem", description="The FEM field solve of a scene (MPI-parallel).")
    ap.add_argument("scene", help="scene file (TOML) with a [fem] section")
    ap.add_argument("-o", "--out", help="output folder: OUT/fem/{summary.json, potential.xdmf, field.xdmf}")
    args = ap.parse_args(argv)
    from mpi4py import MPI

    from .stage import run_scene

    comm = MPI.COMM_WORLD
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            s = run_scene(args.scene, args.out, comm=comm)
    except SceneError as e:
        if comm.rank == 0:
            print(f"hairfield: invalid input: {e}", file=sys.stderr)
        return 2
    except HairfieldError as e:
        if comm.rank == 0:
            print(f"hairfield: {e}", file=sys.stderr)
        return 1
    if comm.rank == 0:
        print(json.dumps({"fem": s["fem"], "probes": s["probes"]}, indent=1, default=str))
    return 0 if s["fem"]["converged"] else 1


if __name__ == "__main__":
    sys.exit(main())
