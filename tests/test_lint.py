"""The code base passes its own linter (`make lint`), so CI keeps it that way."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _ruff() -> str:
    # the dev extra installs ruff next to the interpreter running the tests
    exe = Path(sys.executable).with_name("ruff")
    found = str(exe) if exe.exists() else shutil.which("ruff")
    assert found, "ruff not found: install the dev extra (pip install -e '.[dev]', or make venv)"
    return found


def test_ruff_check_passes():
    r = subprocess.run([_ruff(), "check", "hairfield", "tests", "validation"], cwd=ROOT, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stdout + r.stderr
