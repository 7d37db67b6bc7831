"""Shared helpers of the validation scripts: output folders and markdown tables."""

from __future__ import annotations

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
