"""Files and folders that appear whole or not at all (issue 23).

* `check_output_folder`: the output location is usable, checked before any work.
* `staging_folder` / `commit_folder` / `discard_folder`: a run writes into a hidden
  folder beside its output folder, which then replaces the output folder as a whole
  by rename; the previous run's folder is kept until the swap has succeeded.
* `atomic_write`: a file written to a temporary name beside it and renamed into
  place (POSIX ``rename`` is atomic within a filesystem), for cache entries.
* `remove_stale`: temporary files and folders left by killed processes (their names
  carry the writer's process id) are removed at the next run.

A temporary name is ``.<name>.<kind>-<pid>-<random>``; one whose process is still
alive is never touched, so concurrent runs into neighbouring folders stay safe.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from hairfield.errors import SceneError

log = logging.getLogger(__name__)

#: files of which a folder must hold one to be replaced as a previous output folder
#: (``summary.json`` of `run` and `fem`; ``potential.xdmf`` of the ``fem/`` of a run;
#: ``calibration.json`` of `calibrate`)
OUTPUT_MARKERS = ("summary.json", "potential.xdmf", "calibration.json")
#: temporaries of earlier versions (``air-KEY.PID.tmp.msh``, ``KEY.PID.tmp.npz``)
_LEGACY_TEMP = re.compile(r"^(?P<name>[^.].*)\.(?P<pid>\d+)\.tmp\.(?:msh|npz|json)$")
_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<kind>partial|old|tmp)-(?P<pid>\d+)-[a-z0-9_]+(?:\.[A-Za-z0-9]+)?$")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def _temp_name(target: Path, kind: str) -> str:
    return f".{target.name}.{kind}-{os.getpid()}-"


def remove_stale(folder: Path, name: str | None = None) -> list[Path]:
    """Remove the temporaries of dead processes in `folder` (only those of `name` if given).

    A leftover ``.<name>.old-*`` folder whose ``<name>`` is missing is the previous
    output of a run killed in the middle of its swap: it is put back, not deleted.

    Returns
    -------
    list of Path
        What was removed or restored.
    """
    folder = Path(folder)
    done: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return done
    for p in entries:
        m = _TEMP.match(p.name) or _LEGACY_TEMP.match(p.name)
        if m is None or (name is not None and m["name"] != name) or _pid_alive(int(m["pid"])):
            continue
        target = folder / m["name"]
        try:
            if m.groupdict().get("kind") == "old" and not target.exists():
                os.replace(p, target)
                log.warning("restored %s from an interrupted swap", target)
            elif p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
                log.info("removed %s, left by a killed run", p)
            else:
                p.unlink()
                log.info("removed %s, left by a killed run", p)
        except OSError as err:
            log.warning("could not remove %s: %s", p, err)
            continue
        done.append(p)
    return done


def check_output_folder(out: Path | str, *, key: str = "output.directory") -> Path:
    """Check, before any work, that `out` can become this run's output folder.

    Refused: `out` (or a folder above it) is an existing file; `out` is a folder that
    holds files but no ``summary.json`` (not an output folder: replacing it would delete
    files that are not ours); the nearest existing folder cannot be written to.

    Raises
    ------
    SceneError
        Naming `key`, the path and the problem (the CLI exits 2).
    """
    out = Path(out).absolute()
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise SceneError(key, str(out), "exists and is not a folder; give a folder to write the run into")
        try:
            names = {p.name for p in out.iterdir()}
        except OSError as err:
            raise SceneError(key, str(out), f"cannot be read ({err.strerror})") from err
        if names and not names & set(OUTPUT_MARKERS):
            raise SceneError(key, str(out), f"is a folder with files but no {OUTPUT_MARKERS[0]}, so not a "
                             "hairfield output folder, and a run replaces its output folder as a whole; "
                             "give a new or empty folder")
    anc = out.parent
    while not anc.exists():
        if anc.is_symlink():
            raise SceneError(key, str(out), f"{anc} is a broken link")
        anc = anc.parent
    if not anc.is_dir():
        raise SceneError(key, str(out), f"{anc} is a file, so no folder can be made under it")
    try:  # os.access is not enough: root passes it on read-only filesystems
        probe = tempfile.mkdtemp(prefix=_temp_name(out, "tmp"), dir=anc)
        os.rmdir(probe)
    except OSError as err:
        raise SceneError(key, str(out), f"cannot write into {anc} ({err.strerror or err})") from err
    return out


def staging_folder(out: Path) -> Path:
    """A new empty hidden folder beside `out` to write a run into; stale ones are removed first."""
    out = Path(out).absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(out.parent, out.name)
    return Path(tempfile.mkdtemp(prefix=_temp_name(out, "partial"), dir=out.parent))


def commit_folder(tmp: Path, out: Path) -> None:
    """Make the complete folder `tmp` the output folder `out`, replacing it as a whole.

    The previous `out` is renamed aside, `tmp` renamed to `out`, then the previous
    folder deleted; if the second rename fails the previous folder is put back and the
    error raised, so `out` always holds one complete run.
    """
    out = Path(out).absolute()
    old: Path | None = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=_temp_name(out, "old"), dir=out.parent))
        os.replace(out, old)  # onto the empty folder just made: rename(2) allows it
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def discard_folder(tmp: Path) -> None:
    """Delete a staging folder (the run failed or was interrupted)."""
    shutil.rmtree(tmp, ignore_errors=True)


def atomic_write(path: Path, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary name beside `path`, then rename it to `path`.

    Readers see the old file or the complete new one, never a partial one. The
    temporary name keeps `path`'s suffix, for writers that choose the format by it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=_temp_name(path, "tmp"), suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
