"""What the machine offers a run: its memory (the plan's memory check, the solvers' choices) and its cache folder."""

from __future__ import annotations

import os
from pathlib import Path

#: environment variable naming the cache folder (default ~/.cache/hairfield)
CACHE_ENV = "HAIRFIELD_CACHE"


def cache_root() -> Path:
    """``$HAIRFIELD_CACHE`` or ``~/.cache/hairfield``: the head's distance fields, FEM meshes and pint's units."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "hairfield"


def machine_memory() -> float:
    """Memory this process may use, bytes: the physical memory, or the cgroup limit if lower."""
    total = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    for p in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(p) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, float(text))
    return total


__all__ = ["machine_memory"]
