"""Shared helpers of the validation scripts: output folders, markdown tables and run pictures."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent


def output_dir(name: str) -> Path:
    """validation/output/<name>/, created."""
    d = ROOT / "output" / name
    d.mkdir(parents=True, exist_ok=True)
    return d


def md_table(header: list[str], rows: list[list[Any]]) -> str:
    """A markdown table."""
    def f(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(f(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def timed(fn: Callable[[], Any], repeat: int = 1) -> tuple[float, Any]:
    """Best wall time of `repeat` calls of fn, and the result of the last call."""
    best = float("inf")
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


PAPER_MEAN_FIELD_KV_M = 13.0  # the paper's mean |E| at the tracers on the charged tress


def run_title(summary: dict[str, Any], name: str) -> str:
    """A picture's title from a run's ``summary.json``: `name`, charge, humidity, mean |E| and the verdict."""
    sc = summary.get("scene", {})
    lam = (sc.get("charge") or {}).get("line_density") or 0.0
    parts = [name]
    parts.append(f"charge {lam / (3.3356409519815204e-10 / 0.01):.1e} statC/cm per fiber" if lam else "uncharged")
    parts.append(f"{summary['material']['humidity'] * 100:.0f} % RH")
    g = (sc.get("environment") or {}).get("gravity")
    if g is not None and not np.any(g):
        parts.append("no gravity")
    if "mean_field_at_tracers" in summary:
        parts.append(f"mean |E| at the tracers {summary['mean_field_at_tracers'] / 1e3:.1f} kV/m "
                     f"(paper: {PAPER_MEAN_FIELD_KV_M:.0f})")
    return ", ".join(parts) + f"; {summary['status']}"


def run_picture_data(folder: Path) -> dict[str, Any]:
    """A run folder's arrays for its picture: ``summary``, ``nodes``, ``values`` (|E| per node, V/m, or None),
    ``rest_nodes`` and ``head`` (vertices, faces) where the run has them. |E| needs ``fibers.vtp``."""
    from hairfield.io.vtk import read_polydata, read_vtp

    folder = Path(folder)
    out: dict[str, Any] = {"summary": json.loads((folder / "summary.json").read_text()), "values": None,
                           "head": None}
    with np.load(folder / "fibers.npz") as f:
        out["nodes"] = nodes = f["nodes"]
        counts = f["node_counts"]
        out["rest_nodes"] = f["rest_nodes"] if "rest_nodes" in f.files else None
    if (folder / "fibers.vtp").exists():
        _, point_data = read_vtp(folder / "fibers.vtp")
        if "E_magnitude" in point_data:
            values = np.full(nodes.shape[:2], np.nan)
            values[np.arange(nodes.shape[1])[None, :] < counts[:, None]] = point_data["E_magnitude"]
            out["values"] = values
    if (folder / "head.vtp").exists():
        d = read_polydata(folder / "head.vtp")
        out["head"] = (d["points"], d["polys"][0].reshape(-1, 3))
    return out


def value_limits(runs: list[dict[str, Any]]) -> tuple[float, float] | None:
    """One |E| colour scale (V/m) for several runs' pictures: the 1st and 99.5th percentile of all their nodes."""
    v = np.concatenate([r["values"].ravel() for r in runs if r["values"] is not None] or [np.zeros(0)])
    v = v[np.isfinite(v) & (v > 0)]
    return (float(np.percentile(v, 1)), float(np.percentile(v, 99.5))) if v.size else None


def draw_run(path: Path, folder: Path | dict[str, Any], *, title: str | None = None, name: str = "",
             limits: tuple[Any, Any] | None = None, values_range: tuple[float, float] | None = None) -> Path:
    """Draw a run folder's fibers as the run's own ``fibers.png`` (`hairfield.io.render.render_fibers`).

    |E| at the nodes from ``fibers.vtp`` (log colour scale, colour bar in kV/m) where the
    run is charged, the uncharged rest state from ``fibers.npz`` and the head from
    ``head.vtp`` where the run has them; front, side and from-below views. `folder` is a
    run folder or its `run_picture_data`. `title` defaults to `run_title` (`name`,
    charge, humidity, mean |E|); `limits` (lower and upper corners, m) fixes one camera
    and `values_range` (V/m, `value_limits`) one colour scale for several runs. The run
    needs ``vtp = true`` for |E|.
    """
    from hairfield.io.render import render_fibers

    d = folder if isinstance(folder, dict) else run_picture_data(Path(folder))
    render_fibers(path, d["nodes"], title=title if title is not None else run_title(d["summary"], name),
                  values=d["values"], rest_nodes=d["rest_nodes"], head=d["head"], limits=limits,
                  value_limits=values_range)
    return Path(path)
