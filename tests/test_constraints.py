"""constraints.txt pins what `make venv` installs, so a fresh clone gets the tested versions."""

import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()  # PEP 503


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep, f"constraints.txt: {line!r} is not 'name==version'"
            pins[_canonical(name)] = version
    return pins


def _requirements() -> list[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = re.search(r'pip install [^\n]*-e "\.\[([a-z,]+)\]"', (ROOT / "Makefile").read_text())
    assert extras, "Makefile: no 'pip install -e \".[extras]\"' line"
    reqs = list(project["dependencies"])
    for extra in extras.group(1).split(","):
        reqs += project["optional-dependencies"][extra]
    return [_canonical(re.match(r"[A-Za-z0-9_.-]+", r).group(0)) for r in reqs]


def test_every_requirement_that_make_venv_installs_is_pinned():
    pins = _pins()
    missing = [r for r in _requirements() if r not in pins]
    assert not missing, f"constraints.txt lacks pins for {missing} (run `make constraints`)"


@pytest.mark.skipif(Path(sys.prefix).resolve() != (ROOT / ".venv").resolve(),
                    reason="not the environment `make venv` builds (.venv): its versions are the user's choice")
def test_the_installed_versions_are_the_pinned_ones():
    # the environment `make venv` built: a mismatch means constraints.txt changed without
    # a reinstall, or the venv was changed by hand
    wrong = {}
    for name, version in _pins().items():
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue  # a platform-specific pin (e.g. tzdata) may be absent elsewhere
        if have != version:
            wrong[name] = (have, version)
    assert not wrong, f"installed versions differ from constraints.txt (installed, pinned): {wrong}"
