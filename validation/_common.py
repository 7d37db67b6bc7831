"""Shared helpers of the validation scripts: output folders and markdown tables."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
