"""Exceptions and warnings of hairfield.

`SceneError` is raised for invalid input before any work starts (the CLI exits 2);
`ConvergenceWarning` is issued when a solver stops without meeting its criterion
(the CLI exits 1). Library code never calls ``sys.exit``.
"""

from __future__ import annotations


class HairfieldError(Exception):
    """Base class of hairfield's own errors."""


class SceneError(HairfieldError, ValueError):
    """Invalid scene input: names the key, the value and what is allowed.

    Parameters
    ----------
    key : str
        Dotted scene key, e.g. ``"hair.length"``.
    value : object
        The offending value as given.
    allowed : str
        What would have been accepted.
    """

    def __init__(self, key: str, value: object, allowed: str) -> None:
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{key} = {value!r}: {allowed}")


class NotImplementedYetError(SceneError):
    """A scene section or option whose feature is not built yet."""

    def __init__(self, key: str, value: object, what: str = "") -> None:
        extra = f" ({what})" if what else ""
        super().__init__(key, value, f"not implemented yet{extra}")


class StageError(HairfieldError, RuntimeError):
    """A pipeline stage failed at run time (the CLI exits 1)."""


class ConvergenceWarning(UserWarning):
    """A solver stopped before meeting its convergence criterion."""
