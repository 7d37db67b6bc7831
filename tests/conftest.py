"""Shared fixtures: small rods and scenes, the path of the shared sample data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
VALIDATION = REPO / "validation"
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    """The folder of real hair samples (../shared/data), or skip with the reason."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared sample data not found at {SHARED_DATA}")
    return SHARED_DATA


def horizontal_frame() -> np.ndarray:
    """Root frame with tangent d3 = +x, d1 = +z, d2 = d3 x d1 = -y... made right-handed."""
    d3 = np.array([1.0, 0.0, 0.0])
    d1 = np.array([0.0, 0.0, 1.0])
    d2 = np.cross(d3, d1)
    return np.column_stack([d1, d2, d3])


def vertical_frame() -> np.ndarray:
    """Root frame with tangent d3 = +z, d1 = +x, d2 = +y."""
    return np.eye(3)


def load_validation(name: str):
    """Import validation/<name>.py as a module (the scripts are not a package)."""
    import importlib.util
    import sys

    if str(VALIDATION) not in sys.path:
        sys.path.insert(0, str(VALIDATION))  # the scripts import their _common helper
    spec = importlib.util.spec_from_file_location(name, VALIDATION / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
