"""What the machine offers a run: its memory (used by the plan's memory check and the solvers' choices)."""

from __future__ import annotations

import os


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
