"""The package type-checks with mypy under the strict settings of pyproject.toml ([tool.mypy])."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_the_package_type_checks_strictly(tmp_path, monkeypatch):
    api = pytest.importorskip("mypy.api", reason="mypy comes with the dev extra (`make venv` installs it)")
    monkeypatch.chdir(ROOT)  # [tool.mypy] packages = ["hairfield"] is relative to the repository root
    out, err, status = api.run(["--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(tmp_path)])
    assert status == 0, f"mypy found type errors (run `make lint`):\n{out}{err}"
    assert "Success" in out
