"""Cache entries that heal (issue 23): written atomically, checked when read.

Every entry is written to a temporary name and renamed into place
(`hairfield.io.atomic.atomic_write`), and carries a version key and a SHA-256
checksum of its content. An entry that cannot be read, or whose version or checksum
does not match, is deleted with a logged warning and the caller recomputes it, so a
truncated file from a killed run costs one recomputation, never a failed run.

* `write_arrays` / `read_arrays`: ``.npz`` entries of named float/int arrays.
* `write_json` / `read_json`: small ``.json`` entries (a dict).
* `file_digest`: the checksum of a file another program writes (gmsh's ``.msh``),
  kept in a ``.json`` entry beside it.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.io.atomic import atomic_write, remove_stale

log = logging.getLogger(__name__)

_VERSION = "_cache_version"
_CHECKSUM = "_cache_sha256"


def _digest_arrays(arrays: Mapping[str, NDArray[Any]]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def file_digest(path: Path) -> str:
    """SHA-256 of the file at `path` (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def discard(path: Path, reason: str) -> None:
    """Delete a bad cache entry, with a warning saying why (it will be recomputed)."""
    log.warning("discarding cache entry %s (%s); it will be recomputed", path, reason)
    try:
        Path(path).unlink(missing_ok=True)
    except OSError as err:
        log.warning("could not delete %s: %s", path, err)


def write_arrays(path: Path, arrays: Mapping[str, NDArray[Any]], *, version: str) -> bool:
    """Write an ``.npz`` entry atomically with `version` and a checksum; False if it failed.

    A cache that cannot be written (read-only, full disk) is logged, not fatal.
    """
    path = Path(path)
    data = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    digest = _digest_arrays(data)
    stored: dict[str, Any] = {**data, _VERSION: np.array(version), _CHECKSUM: np.array(digest)}
    try:
        if path.parent.is_dir():
            remove_stale(path.parent)
        atomic_write(path, lambda tmp: np.savez(tmp, **stored))
    except OSError as err:
        log.warning("could not write the cache entry %s (%s)", path, err)
        return False
    return True


def read_arrays(path: Path, *, version: str) -> dict[str, NDArray[Any]] | None:
    """The arrays of an entry of `write_arrays`, or None (missing, or bad and discarded)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.array(z[k]) for k in z.files}
    except Exception as err:  # noqa: BLE001 - BadZipFile, EOFError, zlib.error, OSError, ValueError...
        discard(path, f"unreadable: {type(err).__name__}: {err}")
        return None
    got_version = str(data.pop(_VERSION, np.array(""))[()])
    got_digest = str(data.pop(_CHECKSUM, np.array(""))[()])
    if got_version != version:
        discard(path, f"version {got_version!r}, expected {version!r}")
        return None
    if got_digest != _digest_arrays(data):
        discard(path, "checksum mismatch")
        return None
    return data


def write_json(path: Path, content: Mapping[str, Any], *, version: str) -> bool:
    """Write a ``.json`` entry atomically with `version` and a checksum; False if it failed."""
    path = Path(path)
    body = dict(content)
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    text = json.dumps({**body, _VERSION: version, _CHECKSUM: digest}, sort_keys=True)
    try:
        if path.parent.is_dir():
            remove_stale(path.parent)
        atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    except OSError as err:
        log.warning("could not write the cache entry %s (%s)", path, err)
        return False
    return True


def read_json(path: Path, *, version: str) -> dict[str, Any] | None:
    """The dict of an entry of `write_json`, or None (missing, or bad and discarded)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        body = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(body, dict):
            raise ValueError(f"a {type(body).__name__}, not an object")
    except Exception as err:  # noqa: BLE001 - UnicodeDecodeError, JSONDecodeError, OSError...
        discard(path, f"unreadable: {type(err).__name__}: {err}")
        return None
    got_version = body.pop(_VERSION, None)
    got_digest = body.pop(_CHECKSUM, None)
    if got_version != version:
        discard(path, f"version {got_version!r}, expected {version!r}")
        return None
    if got_digest != hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest():
        discard(path, "checksum mismatch")
        return None
    return body
