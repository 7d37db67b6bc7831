"""Parameter sweeps: a base scene, axes over scene keys, every point a `hairfield.run` (issue 24).

A sweep file (TOML)::

    base = "tress_charged.toml"          # a scene file, relative to the sweep file
    [axes]                               # the grid is the product of the axes
    "charge.line_density" = ["-7.7e-4 statC/cm", "-7.7e-3 statC/cm"]
    "environment.humidity" = ["30 %", "65 %", "100 %"]
    [collect]                            # dotted paths into each point's summary.json
    metrics = ["tips.spread[0]", "mean_field_at_tracers", "probes.fieldmeter.potential"]

``base`` may instead be an inline scene (``[base.hair]``, ``[base.charge]``, ...). Every
axis key is a scene key (``hairfield keys``; ``probe[i].key`` for the i-th probe) and every
point's scene is validated by the scene schema (`hairfield.scene.load_scene`) when the
sweep is loaded, so a bad key or value fails before any point runs.

Each point runs `hairfield.run` into ``OUT/points/<key>/``, ``key`` a readable slug of its
axis values. A point that raises or does not converge is recorded with its message and
the others go on. A point whose folder already holds a complete run (a readable
``summary.json``; run folders appear whole, `hairfield.io.output.staged_directory`) is
not run again, so a rerun after an interruption runs only the missing points.

The points run on Dask distributed when it is installed (``pip install 'hairfield[dist]'``):
by default a `distributed.LocalCluster` of one single-threaded worker process per core
(numba, BLAS and OpenMP held to one thread each, so the cores are not oversubscribed),
or an existing cluster given by its scheduler address. Without Dask they run one after
another in this process.

Results: ``OUT/sweep.csv`` (and ``OUT/sweep.parquet`` when pyarrow is importable), one
row per point; ``OUT/sweep.png``, each metric against the first axis with one curve per
value of the other axes; ``OUT/summary.json`` for the sweep.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import logging
import math
import os
import re
import time
import tomllib
import typing
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hairfield.errors import ConvergenceWarning, SceneError, StageError
from hairfield.pipeline.planning import format_seconds
from hairfield.scene import Scene, builtin_scene_path, load_scene
from hairfield.version import __version__

log = logging.getLogger(__name__)

#: environment of the local cluster's worker processes: one thread per process everywhere
ONE_THREAD_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                  "OPENBLAS_NUM_THREADS": "1"}
#: the statuses of a point
CONVERGED, NOT_CONVERGED, FAILED = "converged", "not converged", "failed"
_TOP_KEYS = ("base", "axes", "collect")
_PROBE_KEY = re.compile(r"probe\[(\d+)\]\.(\w+)$")


# --------------------------------------------------------------------------- the sweep
@dataclass(frozen=True)
class Axis:
    """One axis of the grid: a scene key and its values as written in the sweep file."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Point:
    """One point of the grid: its folder name, its axis values and its validated scene.

    ``values`` holds the values as written (``"30 %"``), ``si`` the same in SI units as
    the scene holds them (0.3).
    """

    key: str
    values: dict[str, Any]
    si: dict[str, Any]
    scene: Scene


@dataclass(frozen=True)
class Sweep:
    """A validated sweep: the base scene, the axes, the metrics to collect and every point."""

    source: str
    base: str
    axes: tuple[Axis, ...]
    metrics: tuple[str, ...]
    points: tuple[Point, ...]

    def estimate(self) -> dict[str, Any]:
        """The plan of every point (`hairfield.pipeline.plan`): total and largest cost, largest sizes."""
        from hairfield.pipeline.planning import plan

        seconds = []
        largest: dict[str, int] = {}
        for p in self.points:
            pl = plan(p.scene)
            seconds.append(pl.seconds)
            for k, v in pl.sizes.items():
                largest[k] = max(largest.get(k, 0), v)
        return {"points": len(self.points), "seconds": sum(seconds), "largest_point_seconds": max(seconds),
                "largest_sizes": largest}

    def format(self, workers: int | None = None) -> str:
        """The sweep as text (``hairfield sweep --check``): axes, points and estimated cost."""
        est = self.estimate()
        lines = [f"sweep: {self.source}", f"base: {self.base}", "", "axes:"]
        for a in self.axes:
            lines.append(f"  {a.key:<28} {len(a.values)} values: {', '.join(str(v) for v in a.values)}")
        lines += ["", f"points: {est['points']:,}", "largest point:"]
        lines += [f"  {k:<22} {v:,}" for k, v in est["largest_sizes"].items()]
        lines += ["", "metrics: " + (", ".join(self.metrics) if self.metrics else "(none)"), ""]
        n = workers or os.cpu_count() or 1
        lines.append(f"estimated cost: ~{format_seconds(est['seconds'])} of point runs in all (rough, as "
                     f"`hairfield check`), ~{format_seconds(est['seconds'] / min(n, len(self.points)))} wall on "
                     f"{n} single-threaded worker(s); the largest point "
                     f"~{format_seconds(est['largest_point_seconds'])}")
        return "\n".join(lines)


def load_sweep(source: str | Path | Mapping[str, Any]) -> Sweep:
    """Read and validate a sweep file as a whole, before any point runs.

    Parameters
    ----------
    source : path or mapping
        The sweep file (TOML), or its parsed content (relative paths then from the
        current folder).

    Returns
    -------
    Sweep
        Every point with its validated scene.

    Raises
    ------
    SceneError
        A bad sweep file: an unknown top-level key, no axes, an axis key that is not a
        scene key, a value the scene schema refuses (naming the axis, the value and what
        is allowed), two points with the same folder name, metrics not a list of strings.
    """
    if isinstance(source, Mapping):
        raw, base_dir, name = dict(source), Path.cwd(), "<dict>"
    else:
        path = Path(source)
        if not path.is_file():
            raise SceneError("sweep", str(source), "file not found")
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise SceneError("sweep", str(source), f"not valid TOML: {err}") from err
        base_dir, name = path.resolve().parent, str(path)
    unknown = [k for k in raw if k not in _TOP_KEYS]
    if unknown:
        raise SceneError(unknown[0], raw[unknown[0]], f"unknown key of a sweep file; allowed: {', '.join(_TOP_KEYS)}")
    base_raw, base_name = _base(raw.get("base"), base_dir)
    axes = _axes(raw.get("axes"))
    metrics = _metrics(raw.get("collect", {}))
    points = _points(base_raw, base_name, axes, base_dir)
    log.info("sweep %s: %d axes, %d points", name, len(axes), len(points))
    return Sweep(name, base_name, axes, metrics, points)


def _base(value: object, base_dir: Path) -> tuple[dict[str, Any], str]:
    """The base scene as a mapping with absolute file paths, and its name."""
    if isinstance(value, str):
        p = Path(value).expanduser()
        p = p if p.is_absolute() else base_dir / p
        if not p.is_file() and not p.suffix:
            p = builtin_scene_path(value)
        if not p.is_file():
            raise SceneError("base", value, f"scene file not found (looked for {p}; paths are relative to the "
                             "sweep file)")
        scene = load_scene(p)
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
        name = str(p)
    elif isinstance(value, Mapping):
        raw = json.loads(json.dumps(value))  # a deep copy of plain TOML data
        scene = load_scene(_absolute_paths(raw, base_dir))
        name = "[base]"
    else:
        raise SceneError("base", value, "expected a scene file path or an inline scene table [base]")
    return _with_resolved_paths(raw, scene), name


def _absolute_paths(raw: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """Inline base: relative file paths (hair.path, head.mesh) taken from the sweep file's folder."""
    for section, key in _path_keys():
        body = raw.get(section)
        if isinstance(body, dict) and isinstance(body.get(key), str) and not Path(body[key]).is_absolute():
            body[key] = str(base_dir / body[key])
    return raw


def _with_resolved_paths(raw: dict[str, Any], scene: Scene) -> dict[str, Any]:
    """The raw base with each file path replaced by the absolute one the scene resolved."""
    for section, key in _path_keys():
        sec = getattr(scene, section)
        if sec is not None and getattr(sec, key) is not None and isinstance(raw.get(section), dict):
            raw[section][key] = str(getattr(sec, key))
    return raw


def _path_keys() -> list[tuple[str, str]]:
    """(section, key) of every scene key that holds a file path."""
    out = []
    for name, hint in typing.get_type_hints(Scene).items():
        cls = _dataclass_of(hint)
        if cls is None:
            continue
        for fname, fhint in typing.get_type_hints(cls).items():
            if Path in typing.get_args(fhint) or fhint is Path:
                out.append((name, fname))
    return out


def _dataclass_of(hint: Any) -> type | None:
    """The dataclass in a type hint (``Charge | None`` -> Charge, ``tuple[Probe, ...]`` -> Probe)."""
    for t in (hint, *typing.get_args(hint)):
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            return t
    return None


def _scene_field(key: str) -> tuple[list[str | int], Any]:
    """The path of `key` in a scene mapping and its field's type hint; SceneError if not a scene key."""
    m = _PROBE_KEY.match(key)
    parts: list[str | int]
    if m:
        parts, names = ["probe", int(m.group(1)), m.group(2)], ["probes", m.group(2)]
    else:
        parts = list(key.split("."))
        names = [str(p) for p in parts]
    cls: type | None = Scene
    hint: Any = None
    for i, n in enumerate(names):
        hints = typing.get_type_hints(cls) if cls is not None else {}
        if n not in hints or n == "source" or (i == 0 and n == "probes" and not m):
            raise SceneError(f"axes.{key}", key, "not a scene key (see `hairfield keys`; the i-th probe's keys "
                             "are probe[i].name, probe[i].position, ...)")
        hint = hints[n]
        cls = _dataclass_of(hint)
    if cls is not None and not m:
        raise SceneError(f"axes.{key}", key, "is a whole table; sweep one of its keys instead")
    return parts, hint


def _axes(value: object) -> tuple[Axis, ...]:
    if not isinstance(value, Mapping) or not value:
        raise SceneError("axes", value, "expected a table [axes] of at least one scene key = [values, ...]")
    axes = []
    for key, vals in value.items():
        _scene_field(key)
        if isinstance(vals, Mapping):
            raise SceneError(f"axes.{key}", "{...}",
                             "a table is not an axis; quote dotted keys: \"charge.line_density\" = [...]")
        if not isinstance(vals, list) or not vals:
            raise SceneError(f"axes.{key}", vals, "expected a non-empty list of values")
        axes.append(Axis(key, tuple(vals)))
    return tuple(axes)


def _metrics(value: object) -> tuple[str, ...]:
    if not isinstance(value, Mapping):
        raise SceneError("collect", value, "expected a table [collect] with metrics = [...]")
    unknown = [k for k in value if k != "metrics"]
    if unknown:
        raise SceneError(f"collect.{unknown[0]}", value[unknown[0]], "unknown key; allowed: metrics")
    metrics = value.get("metrics", [])
    if not isinstance(metrics, list) or not all(isinstance(m, str) and m for m in metrics):
        raise SceneError("collect.metrics", metrics, "expected a list of dotted paths into summary.json, "
                         "e.g. [\"tips.spread[0]\", \"mean_field_at_tracers\"]")
    return tuple(metrics)


def _points(base_raw: dict[str, Any], base_name: str, axes: tuple[Axis, ...], base_dir: Path) -> tuple[Point, ...]:
    names = _short_names([a.key for a in axes])
    path_keys = {f"{sec}.{key}" for sec, key in _path_keys()}
    points: list[Point] = []
    seen: dict[str, dict[str, Any]] = {}
    for combo in itertools.product(*(a.values for a in axes)):
        values = {a.key: v for a, v in zip(axes, combo, strict=True)}
        key = point_key(values, names)
        if key in seen:
            raise SceneError("axes", values, f"gives the same point folder {key!r} as {seen[key]}; "
                             "an axis lists one value twice")
        seen[key] = values
        raw = json.loads(json.dumps(base_raw))
        for k, v in values.items():
            if k in path_keys and isinstance(v, str) and not Path(v).expanduser().is_absolute():
                v = str(base_dir / v)  # file paths relative to the sweep file, as in a scene file
            _set(raw, k, v)
        try:
            scene = load_scene(raw)
        except SceneError as err:
            if err.key in values:
                raise SceneError(f"axes.{err.key}", err.value, err.allowed) from err
            raise SceneError(f"point {key}: {err.key}", err.value, err.allowed) from err
        scene = scene.replace(source=f"{base_name} @ {key}")
        points.append(Point(key, values, {k: _get_scene_value(scene, k) for k in values}, scene))
    return tuple(points)


def _set(raw: dict[str, Any], key: str, value: Any) -> None:
    parts, _ = _scene_field(key)
    node: Any = raw
    for i, p in enumerate(parts[:-1]):
        if isinstance(p, int):
            if not isinstance(node, list) or p >= len(node):
                raise SceneError(f"axes.{key}", value, f"the base scene has no probe[{p}]")
            node = node[p]
            continue
        nxt = node.get(p)
        if nxt is None:
            nxt = node[p] = {}
        if not isinstance(nxt, dict | list):
            raise SceneError(f"axes.{key}", value, f"the base scene's {'.'.join(map(str, parts[:i + 1]))} "
                             "is not a table")
        node = nxt
    node[parts[-1]] = value


def _get_scene_value(scene: Scene, key: str) -> Any:
    parts, _ = _scene_field(key)
    node: Any = scene
    for p in parts:
        if isinstance(p, int):
            node = node[p]
        else:
            node = getattr(node, "probes" if p == "probe" else p)
    return list(node) if isinstance(node, tuple) else (str(node) if isinstance(node, Path) else node)


def _short_names(keys: Sequence[str]) -> dict[str, str]:
    """The last part of each axis key where that is unique, else the whole key."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (s if last.count(s) == 1 else k) for k, s in zip(keys, last, strict=True)}


def _slug(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "_".join(_slug(v) for v in value)
    s = str(value).strip().replace("%", "pct").replace("/", "_per_").replace(" ", "")
    return re.sub(r"[^A-Za-z0-9.+_-]", "_", s)


def point_key(values: Mapping[str, Any], names: Mapping[str, str] | None = None) -> str:
    """The folder name of a point: ``name=value`` per axis, joined by ``__``.

    For example ``line_density=-7.7e-4statC_per_cm__humidity=30pct``; the same values
    give the same name on every run (resume depends on it).
    """
    names = names or _short_names(list(values))
    return "__".join(f"{names[k]}={_slug(v)}" for k, v in values.items())


# --------------------------------------------------------------------------- one point
@dataclass(frozen=True)
class PointResult:
    """What a point gave: its status and message, its timings and its collected metrics.

    ``status`` is ``"converged"``, ``"not converged"`` or ``"failed"`` (it raised; no run
    folder); ``resumed`` is True when the run was found complete from an earlier sweep;
    ``seconds`` is the wall time of the point where it ran (s), ``run_seconds`` the run's
    own total from its summary.json.
    """

    key: str
    status: str
    message: str
    seconds: float
    run_seconds: float | None
    metrics: dict[str, Any]
    resumed: bool = False
    worker: str = ""


def run_point(scene: Scene, out: Path, metrics: Sequence[str], *, threads: int | None = None) -> PointResult:
    """Run one point into `out` and collect its metrics; never raises for a failing run.

    Parameters
    ----------
    scene : Scene
        The point's validated scene.
    out : path
        Its run folder, ``OUT/points/<key>``.
    metrics : sequence of str
        Dotted paths into summary.json.
    threads : int, optional
        Hold numba and the BLAS/OpenMP pools to this many threads for the run (Dask
        workers: 1, one point per core); None leaves them as they are.
    """
    from contextlib import ExitStack

    from hairfield.pipeline.runner import run

    key = Path(out).name
    worker = f"{os.uname().nodename}:{os.getpid()}"
    t = time.perf_counter()
    with ExitStack() as stack:
        if threads is not None:
            from threadpoolctl import threadpool_limits

            from hairfield.coulomb.kernels import numba_threads

            stack.enter_context(threadpool_limits(limits=threads))
            stack.enter_context(numba_threads(threads))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                result = run(scene, out)
        except Exception as err:  # a failing point is recorded; the sweep goes on
            log.warning("point %s failed: %s: %s", key, type(err).__name__, err)
            return PointResult(key, FAILED, f"{type(err).__name__}: {err}", time.perf_counter() - t, None, {},
                               worker=worker)
    s = result.summary
    return PointResult(key, result.status, result.message, time.perf_counter() - t,
                       s.get("timings", {}).get("total"), collect(s, metrics), worker=worker)


def complete_run(folder: Path) -> dict[str, Any] | None:
    """The summary of the complete run in `folder`, or None (no readable summary.json)."""
    try:
        s = json.loads((Path(folder) / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) else None


def _resumed(key: str, summary: Mapping[str, Any], metrics: Sequence[str]) -> PointResult:
    status = str(summary.get("status", CONVERGED if summary.get("converged") else NOT_CONVERGED))
    total = summary.get("timings", {}).get("total")
    return PointResult(key, status, str(summary.get("message", "")), 0.0, total, collect(summary, metrics),
                       resumed=True)


def lookup(summary: Mapping[str, Any], path: str) -> Any:
    """The value at a dotted path (``"tips.spread[0]"``) in a summary, or None where absent."""
    node: Any = summary
    for part in path.split("."):
        m = re.fullmatch(r"([^\[\]]+)((?:\[\d+\])*)", part)
        if m is None or not isinstance(node, Mapping) or m.group(1) not in node:
            return None
        node = node[m.group(1)]
        for idx in re.findall(r"\[(\d+)\]", m.group(2)):
            if not isinstance(node, list) or int(idx) >= len(node):
                return None
            node = node[int(idx)]
    return node


def collect(summary: Mapping[str, Any], metrics: Sequence[str]) -> dict[str, Any]:
    """The metrics of one summary: scalars as they are, a list of scalars as ``path[i]`` entries.

    A metric absent from the summary is absent from the result (an empty cell, not an error).
    """
    out: dict[str, Any] = {}
    for m in metrics:
        v = lookup(summary, m)
        if isinstance(v, list) and all(isinstance(x, int | float | None) for x in v):
            out.update({f"{m}[{i}]": x for i, x in enumerate(v)})
        elif isinstance(v, Mapping | list):
            out[m] = json.dumps(v)
        elif v is not None:
            out[m] = v
    return out


# --------------------------------------------------------------------------- the sweep's run
@dataclass(frozen=True)
class SweepResult:
    """Result of `run_sweep`.

    Attributes
    ----------
    success : bool
        Whether every point converged.
    status : str
        ``"converged"`` (every point), or ``"incomplete"`` (a point failed or did not converge).
    message : str
        Counts of points by status.
    points : tuple of PointResult
        In the order of `Sweep.points`.
    executor : str
        Where the points ran, e.g. ``"dask LocalCluster, 2 workers x 1 thread"``.
    out : Path
        The sweep's folder.
    summary : dict
        What ``OUT/summary.json`` holds.
    rows : list of dict
        The rows of ``sweep.csv``.
    """

    success: bool
    status: str
    message: str
    points: tuple[PointResult, ...]
    executor: str
    out: Path
    summary: dict[str, Any] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)


Progress = Callable[[int, int, PointResult], None]


def run_sweep(
    sweep: Sweep | str | Path,
    out: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
) -> SweepResult:
    """Run every point of a sweep that has no complete run yet, then write the results.

    Parameters
    ----------
    sweep : Sweep or path
        A sweep (`load_sweep`) or its file.
    out : path
        The sweep's folder: ``points/<key>/`` (one run each), ``sweep.csv``,
        ``sweep.parquet`` (with pyarrow), ``sweep.png``, ``summary.json``.
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:8786``); None starts a
        LocalCluster, or runs in this process when Dask is not installed.
    workers : int, optional
        Worker processes of the LocalCluster (default: one per core); 0 runs the points
        one after another in this process, as without Dask.
    progress : callable, optional
        ``progress(done, total, point_result)`` after each point (resumed ones included).

    Returns
    -------
    SweepResult
        ``success`` is False when a point failed or did not converge.

    Raises
    ------
    SceneError
        Invalid sweep, or an output folder that cannot be one, before any point runs.
    """
    t0 = time.perf_counter()
    sw = sweep if isinstance(sweep, Sweep) else load_sweep(sweep)
    if scheduler is not None and workers is not None:
        raise SceneError("--workers", workers, "sets the local cluster's size; an existing cluster (--scheduler) "
                         "has its own workers")
    if workers is not None and workers < 0:
        raise SceneError("--workers", workers, "must be >= 0 (0: one point after another in this process)")
    root = _sweep_folder(out)
    results: dict[str, PointResult] = {}
    pending = []
    for p in sw.points:
        s = complete_run(root / "points" / p.key)
        if s is None:
            pending.append(p)
        else:
            results[p.key] = _resumed(p.key, s, sw.metrics)
    n = len(sw.points)
    log.info("sweep %s: %d points, %d complete from an earlier run, %d to run", sw.source, n, len(results),
             len(pending))
    done = 0
    for r in results.values():
        done += 1
        if progress:
            progress(done, n, r)
    timings: dict[str, float] = {}
    executor = "no worker (every point was complete)"
    if pending:
        executor, stream = _executor(pending, root, sw.metrics, scheduler, workers, timings)
        log.info("sweep: running %d points on %s", len(pending), executor)
        for r in stream:
            results[r.key] = r
            done += 1
            log.info("point %d/%d %s: %s in %.1f s%s", done, n, r.key, r.status, r.seconds,
                     "" if r.status == CONVERGED else f" ({r.message})")
            if progress:
                progress(done, n, r)
    ordered = tuple(results[p.key] for p in sw.points)
    timings["total"] = time.perf_counter() - t0
    timings["points"] = sum(r.seconds for r in ordered if not r.resumed)
    return _finish(sw, root, ordered, executor, timings)


def _sweep_folder(out: str | Path) -> Path:
    root = Path(out).absolute()
    if root.exists() and not root.is_dir():
        raise SceneError("out", str(out), "exists and is not a folder; give a folder for the sweep")
    if (root / "summary.json").is_file() and not (root / "points").is_dir():
        raise SceneError("out", str(out), "is the folder of a single run; give a new folder for the sweep")
    (root / "points").mkdir(parents=True, exist_ok=True)
    return root


def _executor(pending: Sequence[Point], root: Path, metrics: Sequence[str], scheduler: str | None,
              workers: int | None, timings: dict[str, float]) -> tuple[str, Iterator[PointResult]]:
    """Where the pending points run, and the stream of their results (in order of completion)."""
    if workers == 0:
        return "this process, one point after another (workers = 0)", _serial(pending, root, metrics)
    if scheduler is None:
        try:
            from hairfield.optional import require

            require("distributed")
        except ModuleNotFoundError as err:
            log.warning("%s; running the %d points one after another in this process", err, len(pending))
            return "this process, one point after another (Dask not installed)", _serial(pending, root, metrics)
    n = workers or os.cpu_count() or 1
    where = (f"dask cluster at {scheduler}" if scheduler is not None
             else f"dask LocalCluster, {n} worker process(es) x 1 thread")
    return where, _dask(pending, root, metrics, scheduler, n, timings)


def _serial(pending: Sequence[Point], root: Path, metrics: Sequence[str]) -> Iterator[PointResult]:
    for p in pending:
        yield run_point(p.scene, root / "points" / p.key, metrics)


def _dask(pending: Sequence[Point], root: Path, metrics: Sequence[str], scheduler: str | None, n: int,
          timings: dict[str, float]) -> Iterator[PointResult]:
    """Submit every pending point to a Dask cluster; yield results as they complete."""
    from contextlib import ExitStack

    from hairfield.optional import require

    distributed = require("distributed")
    t = time.perf_counter()
    with ExitStack() as stack:
        if scheduler is None:
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0", env=ONE_THREAD_ENV))
            client = stack.enter_context(distributed.Client(cluster))
            log.info("sweep: LocalCluster of %d workers, dashboard %s", n, cluster.dashboard_link)
        else:
            try:
                client = stack.enter_context(distributed.Client(scheduler))
            except (OSError, ValueError) as err:  # no scheduler there (a timeout is an OSError)
                raise StageError(f"cannot reach the Dask scheduler at {scheduler!r}: {err}") from err
        timings["cluster_start"] = time.perf_counter() - t
        futures = {client.submit(run_point, p.scene, root / "points" / p.key, tuple(metrics), threads=1,
                                 key=f"hairfield-point-{p.key}", pure=False): p for p in pending}
        for fut in distributed.as_completed(futures):
            p = futures[fut]
            try:
                yield fut.result()
            except Exception as err:  # the worker died (memory, a crash): recorded like a failing run
                yield PointResult(p.key, FAILED, f"{type(err).__name__}: {err}", math.nan, None, {})
        t = time.perf_counter()
    timings["cluster_stop"] = time.perf_counter() - t


# --------------------------------------------------------------------------- results
def _finish(sw: Sweep, root: Path, results: tuple[PointResult, ...], executor: str,
            timings: dict[str, float]) -> SweepResult:
    rows = result_rows(sw, results)
    counts = {s: sum(r.status == s for r in results) for s in (CONVERGED, NOT_CONVERGED, FAILED)}
    counts["resumed"] = sum(r.resumed for r in results)
    missing = [m for m in sw.metrics if not any(k == m or k.startswith(f"{m}[") for r in results for k in r.metrics)]
    if missing:
        log.warning("sweep: metric(s) %s absent from every point's summary.json", ", ".join(missing))
    success = counts[CONVERGED] == len(results)
    message = (f"{counts[CONVERGED]} of {len(results)} points converged"
               + (f", {counts[NOT_CONVERGED]} not converged" if counts[NOT_CONVERGED] else "")
               + (f", {counts[FAILED]} failed" if counts[FAILED] else "")
               + (f" ({counts['resumed']} from an earlier run)" if counts["resumed"] else ""))
    files = write_table(root, rows)
    try:
        files.append(plot_sweep(root / "sweep.png", sw, rows))
    except Exception as err:  # a picture never costs the results
        log.warning("sweep: no sweep.png: %s", err)
    summary: dict[str, Any] = {
        "hairfield_version": __version__,
        "sweep": sw.source,
        "base": sw.base,
        "axes": {a.key: list(a.values) for a in sw.axes},
        "metrics": list(sw.metrics),
        "success": success,
        "status": CONVERGED if success else "incomplete",
        "message": message,
        "counts": {"points": len(results), **counts},
        "executor": executor,
        "timings": timings,
        "files": [f.name for f in files],
        "points": rows,
    }
    from hairfield.io.output import write_summary

    write_summary(root / "summary.json", summary)
    return SweepResult(success, summary["status"], message, results, executor, root, summary, rows)


def result_rows(sw: Sweep, results: Sequence[PointResult]) -> list[dict[str, Any]]:
    """One row per point: its key, axis values (SI), status, message, timings and metrics."""
    rows = []
    for p, r in zip(sw.points, results, strict=True):
        row: dict[str, Any] = {"point": p.key}
        row.update(p.si)
        row.update({"status": r.status, "message": r.message, "seconds": r.seconds, "run_seconds": r.run_seconds,
                    "resumed": r.resumed, "worker": r.worker})
        row.update(r.metrics)
        rows.append(row)
    return rows


def _columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    return cols


def write_table(root: Path, rows: Sequence[Mapping[str, Any]]) -> list[Path]:
    """Write ``sweep.csv`` (and ``sweep.parquet`` when pyarrow is importable); return the files."""
    cols = _columns(rows)

    def cell(v: Any) -> Any:
        if isinstance(v, list):
            return json.dumps(v)
        if isinstance(v, float) and not math.isfinite(v):
            return ""
        return "" if v is None else v

    path = root / "sweep.csv"
    tmp = root / ".sweep.csv.tmp"
    with tmp.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({c: cell(r.get(c)) for c in cols})
    tmp.replace(path)
    files = [path]
    try:
        import pyarrow as pa  # optional: Parquet only where pyarrow is already installed
        import pyarrow.parquet as pq
    except ImportError:
        log.info("sweep: pyarrow not installed, no sweep.parquet")
        return files
    table = pa.table({c: [None if cell(r.get(c)) == "" else cell(r.get(c)) for r in rows] for c in cols})
    pq.write_table(table, root / "sweep.parquet")
    files.append(root / "sweep.parquet")
    return files


def read_table(path: Path) -> list[dict[str, str]]:
    """The rows of a ``sweep.csv`` (every cell a string; empty where a metric was absent)."""
    with Path(path).open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _numeric(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(v) else None


def plot_sweep(path: Path, sw: Sweep, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Each numeric metric against the first axis, one curve per value of the other axes (PNG).

    The first axis is drawn on a log scale of its magnitude when its values share a sign
    and span more than a factor 20 (a charge sweep).
    """
    from hairfield.optional import require

    mpl = require("matplotlib")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    x_axis, others = sw.axes[0], sw.axes[1:]
    metric_cols = [c for c in _columns(rows) if c not in ("point", "status", "message", "seconds", "run_seconds",
                                                           "resumed", "worker", *(a.key for a in sw.axes))]
    metric_cols = [c for c in metric_cols if any(_numeric(r.get(c)) is not None for r in rows)][:6] or ["seconds"]
    xs = [_numeric(p.si[x_axis.key]) for p in sw.points]
    finite = [x for x in xs if x is not None]
    log_x = bool(finite) and (all(x > 0 for x in finite) or all(x < 0 for x in finite)) and \
        max(map(abs, finite)) > 20 * min(map(abs, finite))
    ncol = min(3, len(metric_cols))
    nrow = math.ceil(len(metric_cols) / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.3 * nrow), squeeze=False)
    groups: dict[tuple[Any, ...], list[int]] = {}
    for i, p in enumerate(sw.points):
        groups.setdefault(tuple(json.dumps(p.values[a.key]) for a in others), []).append(i)
    for ax, col in zip(axs.flat, metric_cols, strict=False):
        for g, idx in groups.items():
            pts = [(abs(xs[i]) if log_x else xs[i], _numeric(rows[i].get(col))) for i in idx]  # type: ignore[arg-type]
            pts = sorted((x, y) for x, y in pts if x is not None and y is not None)
            if not pts:
                continue
            label = ", ".join(f"{a.key.rsplit('.', 1)[-1]} = {json.loads(v)}" for a, v in zip(others, g, strict=True))
            ax.plot([x for x, _ in pts], [y for _, y in pts], "o-", label=label or None)
        if log_x:
            from matplotlib.ticker import NullFormatter

            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())  # labels on the decades only
        ax.set_xlabel(f"|{x_axis.key}| (SI)" if log_x else f"{x_axis.key} (SI)")
        ax.set_title(col, fontsize=9)
        if others and ax is axs.flat[0] and ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    for ax in list(axs.flat)[len(metric_cols):]:
        ax.set_visible(False)
    fig.suptitle(f"{Path(sw.source).name}: {len(sw.points)} points", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["Axis", "Point", "PointResult", "Sweep", "SweepResult", "collect", "complete_run", "load_sweep",
           "lookup", "point_key", "read_table", "result_rows", "run_point", "run_sweep", "write_table"]
