"""The command line: a thin layer over the library (meshio's ``_cli`` pattern).

    hairfield run [SCENE] [-o OUT]   run a scene (default: the paper's charged tress, fieldmeter, FEM)
    hairfield check SCENE            validate and print the plan
    hairfield keys                   list every scene key with its default
    hairfield fem SCENE [-o OUT]     the FEM solve alone (mpirun -n 2 hairfield fem SCENE)
    hairfield sweep SWEEP -o OUT     a grid of runs over scene keys, on Dask (--check: validate, price)
    hairfield calibrate SCENE --probe NAME --target "45 kV/m" [-o OUT]
                                     the charge whose charged equilibrium gives that probe reading
    hairfield --version

Exit status: 0 on success, 1 when a stage did not converge or failed at run time,
2 for invalid input (an unusable output folder included, refused before any work),
130 on SIGINT and 143 on SIGTERM (the output folder is left as it was).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from hairfield.errors import ConvergenceWarning, HairfieldError, SceneError
from hairfield.version import __version__

EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 2

EPILOG = """examples:
  hairfield run                          the paper's charged tress: |E| at the tracers and at the
                                         fieldmeter (Coulomb and FEM), pictures, files in out/
  hairfield run hairfield/scenes/tress_flyaway.toml -o out/flyaway
                                         30x the paper's charge: the tress flies apart
  hairfield check my_scene.toml          what a run would do, its cost and the files it writes
  hairfield keys                         every scene key, its default and units
  hairfield -q run scene.toml -o out/a   -v / -q before or after the subcommand

exit status: 0 success, 1 a stage did not converge or failed, 2 invalid input (refused before
any work), 130 SIGINT, 143 SIGTERM. The files of a run: docs/outputs.md.
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hairfield", description="Static electricity on human hair.", epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"hairfield {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress display")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scene (default: the paper's charged tress with the fieldmeter and FEM)")
    r.add_argument("scene", nargs="?", help="scene file (TOML); default: the built-in tress_charged")
    r.add_argument("-o", "--out", help="output folder (default: [output] directory)")
    c = sub.add_parser("check", help="validate a scene and print the plan")
    c.add_argument("scene", nargs="?", help="scene file (TOML); default: the built-in tress_charged")
    for sp in (r, c):
        sp.add_argument("--max-memory", metavar="SIZE",
                        help='refuse a scene whose memory estimate exceeds SIZE ("4GB"; default: the machine\'s)')
    sub.add_parser("keys", help="list every scene key with its default and units (\"25 degC\", \"60 deg\")")
    f = sub.add_parser("fem", help="the FEM field solve of a scene (MPI-parallel under mpirun)")
    f.add_argument("scene", help="scene file (TOML) with a [fem] section")
    f.add_argument("-o", "--out", help="output folder: OUT/fem/{summary.json, potential.xdmf, field.xdmf}")
    w = sub.add_parser("sweep", help="run a grid of scenes over scene keys (Dask when installed)")
    w.add_argument("sweep", help="sweep file (TOML): base scene, [axes], [collect] metrics")
    w.add_argument("-o", "--out", help="sweep folder: points/<key>/, sweep.csv, sweep.png, summary.json "
                   "(default: out/<sweep file name>)")
    w.add_argument("--check", action="store_true", help="validate, print the points and the estimated cost")
    w.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (default: a LocalCluster)")
    w.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: one per core; 0: in this process)")
    k = sub.add_parser("calibrate", help="the charge whose charged equilibrium gives a probe reading",
                       description="Find [charge] line_density whose charged equilibrium gives the reading at the "
                                   "probe (a root find in log charge, each step a converged equilibrium "
                                   "warm-started from the solved ones). The probe is read by the Coulomb sum, or "
                                   "by the FEM where the scene's head is a conductor ([fem] head = grounded, "
                                   "potential or floating). Exit 0: found; 1: not reachable (the curve so far is "
                                   "written); 2: bad input.")
    k.add_argument("scene", help="charged scene file (TOML) with the probe")
    k.add_argument("--probe", required=True, metavar="NAME", help="the [[probe]] whose reading is given")
    k.add_argument("--target", required=True, help='the reading: "45 kV/m" (field) or "-3 kV" (potential)')
    k.add_argument("--quantity", choices=("field", "potential"), default="field", help="|E| (default) or potential")
    k.add_argument("--probe-mode", choices=("fixed", "from_surface"), default="fixed",
                   help="fixed in the room where the uncharged tress puts it (default), or re-placed every time")
    k.add_argument("--max-line-density", metavar="LAMBDA", help='largest |charge| tried ("1 statC/cm")')
    k.add_argument("--rtol", type=float, default=1e-3, help="reading within this of the target (default 1e-3)")
    k.add_argument("--max-evaluations", type=int, default=12, help="charged equilibria at most (default 12)")
    k.add_argument("-o", "--out", help="folder: calibration.json, calibration.png, equilibrium/ "
                   "(default: [output] directory + '-calibration')")
    v = sub.add_parser("convert", help="convert a groom between .hair, .data, .ply and USD (.usda/.usdc/.usd)")
    v.add_argument("input", help="strand file to read")
    v.add_argument("output", help="strand file to write (format from its suffix; replaced whole)")
    v.add_argument("--units-in", default="m", choices=("m", "cm", "mm", "um"),
                   help="units of the input's coordinates (.hair/.data/.ply; USD gives its own)")
    v.add_argument("--units-out", default="m", choices=("m", "cm", "mm", "um"), help="units to write")
    for sp in sub.choices.values():  # -v / -q after the subcommand too (SUPPRESS keeps one given before)
        sp.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log more")
        sp.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress display")
    return p


_CONSOLES: dict[bool, Any] = {}


def _console(stderr: bool = False) -> Any:
    """The rich Console of stdout or stderr, one each: log lines and progress bars share stderr's.

    A Console given ``stderr=True`` writes to whatever ``sys.stderr`` is at the time.
    """
    if stderr not in _CONSOLES:
        from rich.console import Console

        _CONSOLES[stderr] = Console(stderr=stderr, highlight=False, soft_wrap=True)
    return _CONSOLES[stderr]


#: what the progress display says for each stage of `hairfield.pipeline.runner.run`
STAGE_LABELS = {
    "rest state": "uncharged rest state",
    "equilibrium": "equilibrium (fibers)",
    "charging": "charged equilibrium (outer iterations)",
    "coulomb": "field at the tracers and probes",
    "fem": "FEM field solve",
    "write": "writing files",
}


def _setup_logging(verbose: bool) -> None:
    """Log lines on stderr: rich's RichHandler on a terminal, plain one-line records otherwise.

    The RichHandler shares the Console of the progress display, so a log line never tears
    a bar. Like `logging.basicConfig`, nothing changes when the root logger already has handlers.
    """
    level = logging.INFO if verbose else logging.WARNING
    handler: logging.Handler
    if sys.stderr.isatty():
        from rich.highlighter import NullHighlighter
        from rich.logging import RichHandler

        handler = RichHandler(console=_console(stderr=True), show_path=False, show_time=False, markup=False,
                              rich_tracebacks=False, highlighter=NullHighlighter())
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
    else:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=level, handlers=[handler])


@contextmanager
def _progress_display(show: bool) -> Iterator[Any]:
    """A progress callback ``(stage, done, total)`` drawing one rich bar per stage, or None when not shown.

    Each line has a spinner and the elapsed time, so it moves while a stage without a count
    of its own (the uncharged rest state, the FEM) runs; a stage's bar goes when it is done.
    """
    if not show:
        yield None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TaskID,
        TextColumn,
        TimeElapsedColumn,
    )

    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=_console(stderr=True), transient=True) as prog:
        tasks: dict[str, TaskID] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = prog.add_task(STAGE_LABELS.get(stage, stage), total=total)
            prog.update(tasks[stage], completed=done, total=total)
            if done >= total:
                prog.update(tasks[stage], visible=False)

        yield progress


def _max_memory(args: argparse.Namespace) -> float | None:
    from hairfield.pipeline.planning import parse_memory

    return parse_memory(args.max_memory) if args.max_memory else None


def _cmd_check(args: argparse.Namespace) -> int:
    from hairfield.pipeline.planning import plan

    pl = plan(args.scene, max_memory=_max_memory(args))
    print(pl.format())
    return EXIT_OK


def _cmd_keys(args: argparse.Namespace) -> int:
    from hairfield.scene import schema_rows

    print(f"{'key':<28} {'default (as written in a scene)':<34} meaning")
    for key, default, doc in schema_rows():
        print(f"{key:<28} {default:<34} {doc}")
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    from hairfield.pipeline.planning import plan
    from hairfield.pipeline.runner import run

    pl = plan(args.scene, max_memory=_max_memory(args))  # invalid input fails here, before any work or file
    out = Path(args.out) if args.out else Path(pl.scene.output.directory)
    show = not args.quiet and sys.stderr.isatty()
    with warnings.catch_warnings(), _progress_display(show) as progress:
        warnings.simplefilter("ignore", ConvergenceWarning)
        result = run(pl.scene, out, progress=progress)
    for line in result_lines(result.summary, out):
        print(line)
    for w in result.summary.get("warnings", []):
        print(f"hairfield: warning: {w}", file=sys.stderr)
    return EXIT_OK if result.converged else EXIT_FAILED


def result_lines(s: dict[str, Any], out: Path) -> list[str]:
    """What ``hairfield run`` prints from a run's summary.

    Convergence, the field beside the paper's and the patent's, where the files are.
    """
    tips = s["tips"]
    lines = [str(s["message"]) if str(s["message"]).startswith(s["status"]) else f"{s['status']}: {s['message']}",
             f"  fibers {s['counts']['fibers']:,}, nodes {s['counts']['nodes']:,}, "
             f"iterations {s['solver']['iterations']}, residual {s['solver']['residual']:.2e}",
             f"  mean tip at ({', '.join(f'{v * 100:.2f}' for v in tips['mean'])}) cm, "
             f"spread {tips['spread'][0] * 100:.2f} x {tips['spread'][1] * 100:.2f} cm"]
    if "mean_field_at_tracers" in s:
        ratio = s.get("electric_to_gravity")
        lines.append(f"  mean |E| at the {s.get('tracers', 0):,} tracers {s['mean_field_at_tracers'] / 1e3:.1f} kV/m "
                     "(the paper: 13 kV/m)" + (f"; electric/gravity force {ratio:.3g}" if ratio is not None else ""))
    for name, pr in s.get("probes", {}).items():
        e = sum(v * v for v in pr["field"]) ** 0.5
        line = f"  probe {name}: |E| {e / 1e3:.3g} kV/m by the Coulomb sum"
        if "fem" in pr:
            e_fem = sum(v * v for v in pr["fem"]["field"]) ** 0.5
            line += f", {e_fem / 1e3:.3g} kV/m by the FEM (they differ by {pr['fem_vs_coulomb']['field']:.1e})"
        lines.append(line)
    cmp = s.get("comparison", {})
    if cmp.get("charge_factor"):
        lo, hi = cmp["patent_fieldmeter_range"]
        f_lo, f_hi = cmp["charge_factor"]
        lines.append(f"  the patent's fieldmeter reads {lo / 1e3:.0f}-{hi / 1e3:.0f} kV/m at 12 cm: "
                     f"{f_lo:.0f}-{f_hi:.0f}x this charge (at this shape)")
    files = s.get("files") or (sorted(p.name for p in out.iterdir()) if out.is_dir() else [])
    pictures = [f for f in files if f.endswith(".png")]
    lines.append(f"  time {s['timings']['total']:.1f} s; {len(files)} files in {out}/"
                 + (f"; pictures: {', '.join(pictures)}" if pictures else "")
                 + " (docs/outputs.md)")
    return lines


def _cmd_fem(args: argparse.Namespace) -> int:
    """The FEM of a scene, MPI-parallel under ``mpirun -n N hairfield fem SCENE``.

    Prints the probe values as JSON (rank 0); errors are mapped to exit codes by `main`.
    """
    import json

    from mpi4py import MPI

    from hairfield.pipeline.runner import run_scene

    comm = MPI.COMM_WORLD
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        s = run_scene(args.scene, args.out, comm=comm)
    if comm.rank == 0:
        print(json.dumps({"fem": s["fem"], "probes": s["probes"]}, indent=1, default=str))
    return EXIT_OK if s["fem"]["converged"] else EXIT_FAILED


class _Terminated(KeyboardInterrupt):
    """SIGTERM turned into an exception, so staged output folders are cleaned up."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


@contextmanager
def _signals_as_interrupts() -> Iterator[None]:
    """SIGTERM raises `_Terminated` and SIGINT KeyboardInterrupt while the command runs.

    Python's own SIGINT handler is put back for the command's duration: a library loaded
    earlier in the process may have replaced it (``gmsh.initialize()`` with its default
    ``interruptible=True`` leaves SIGINT at the C default), and then Ctrl-C would not end
    the run with 130 and the previous output folder kept. Both are restored afterwards.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum: int, frame: object) -> None:
        raise _Terminated(signum)

    previous = signal.signal(signal.SIGTERM, _raise)
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int if previous_int is not None else signal.default_int_handler)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from hairfield.pipeline.sweep import CONVERGED, load_sweep, run_sweep

    sw = load_sweep(args.sweep)  # the whole sweep validated before any point runs
    if args.check:
        print(sw.format(workers=args.workers))
        return EXIT_OK
    out = Path(args.out) if args.out else Path("out") / Path(args.sweep).stem
    kw = {"scheduler": args.scheduler, "workers": args.workers}
    if not args.quiet and sys.stderr.isatty():
        from rich.progress import Progress

        with Progress(console=_console(stderr=True), transient=True) as prog:
            task = prog.add_task("points", total=len(sw.points))
            result = run_sweep(sw, out, **kw, progress=lambda done, n, r: prog.update(task, completed=done))
    else:
        result = run_sweep(sw, out, **kw)
    print(result.message)
    print(f"  on {result.executor}; time {result.summary['timings']['total']:.1f} s")
    for r in result.points:
        if r.status != CONVERGED:
            print(f"  {r.key}: {r.status}: {r.message}")
    print(f"  files in {result.out}/: {', '.join(result.summary['files'])}, points/")
    return EXIT_OK if result.success else EXIT_FAILED


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from hairfield.pipeline.calibrate import STATC_PER_CM, CalibrationPoint, calibrate, check_inputs

    setup = check_inputs(args.scene, probe=args.probe, target=args.target, quantity=args.quantity,
                         probe_mode=args.probe_mode, max_line_density=args.max_line_density)  # exit 2 before work
    out = Path(args.out) if args.out else Path(f"{setup.scene.output.directory}-calibration")
    unit = "kV/m" if args.quantity == "field" else "kV"

    def show(p: CalibrationPoint) -> None:
        val = "failed" if p.reading is None else f"{p.reading / 1e3:.5g} {unit}"
        print(f"  {p.line_density / STATC_PER_CM:11.5g} statC/cm: {val}, tip spread "
              f"{p.tip_spread[0] * 100:.2f} x {p.tip_spread[1] * 100:.2f} cm, {p.seconds:.1f} s", flush=True)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        res = calibrate(setup.scene, probe=args.probe, target=args.target, quantity=args.quantity,
                        probe_mode=args.probe_mode, max_line_density=args.max_line_density, rtol=args.rtol,
                        max_evaluations=args.max_evaluations, out=out, callback=show)
    print(res.message)
    print(f"  linear estimate {res.linear_estimate / STATC_PER_CM:.5g} statC/cm; {res.seconds:.1f} s; "
          f"files in {out}/: {', '.join(sorted(p.name for p in out.iterdir()))}")
    return EXIT_OK if res.success else EXIT_FAILED


def _cmd_convert(args: argparse.Namespace) -> int:
    """`hairfield convert IN OUT`: read any strand format, write another (via a temporary file, then rename)."""
    import os

    from hairfield.io.groom import FORMATS, HairFileError, read, write

    out = Path(args.output)
    if out.suffix.lower() not in FORMATS:
        raise SceneError("output", str(out), f"unknown strand format {out.suffix!r}; known: {', '.join(FORMATS)}")
    if out.is_dir() or not out.parent.is_dir():
        raise SceneError("output", str(out), "must be a file in an existing folder")
    try:
        strands = read(args.input, units=args.units_in)
    except HairFileError as e:
        raise SceneError("input", str(args.input), str(e)) from e
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp{out.suffix}")
    try:
        write(tmp, strands, units=args.units_out)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"{strands.n_strands:,} strands, {len(strands.points):,} points: {args.input} -> {out}")
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (never calls sys.exit)."""
    args = _parser().parse_args(argv)
    _setup_logging(args.verbose)
    handlers = {"run": _cmd_run, "check": _cmd_check, "keys": _cmd_keys, "fem": _cmd_fem, "sweep": _cmd_sweep,
                "calibrate": _cmd_calibrate, "convert": _cmd_convert}
    try:
        with _signals_as_interrupts():
            return handlers[args.command](args)
    except KeyboardInterrupt as e:  # SIGINT, or SIGTERM through _signals_as_interrupts
        signum = int(getattr(e, "signum", signal.SIGINT))
        print(f"hairfield: interrupted by {signal.Signals(signum).name}; output folders left as they were",
              file=sys.stderr)
        return 128 + signum
    except SceneError as e:
        print(f"hairfield: invalid input: {e}", file=sys.stderr)
        return EXIT_INVALID
    except HairfieldError as e:
        print(f"hairfield: {e}", file=sys.stderr)
        return EXIT_FAILED
