"""Units at the boundary: scene values given as strings with units become SI floats.

Quantities may carry units as strings ("30 cm", "70 um", "65 %", "-7.7e-4 statC/cm");
bare numbers are taken as SI. Parsing uses pint. pint models the Gaussian statcoulomb
with its own (mass^1/2 length^3/2 / time) dimension, which does not convert to
coulombs; the paper's charge density is in statC/cm, so statcoulombs are rewritten to
their SI value in coulombs (1 statC = 3.33564e-10 C) before parsing.
"""

from __future__ import annotations

import logging
import math
import re
from functools import lru_cache
from typing import Any

from hairfield.errors import SceneError

log = logging.getLogger(__name__)

#: 1 statcoulomb in coulombs (= 0.1 C / c in SI, c in m/s).
STATCOULOMB = 1.0 / 2.99792458e9

_STAT_RE = re.compile(r"\b(statC|statcoulomb|statcoulombs|Fr|franklin|esu)\b")

#: dimension name -> pint dimensionality string ("" = dimensionless)
DIMENSIONS = {
    "dimensionless": "",
    "length": "[length]",
    "inverse_length": "1/[length]",
    "pressure": "[mass]/[length]/[time]**2",
    "density": "[mass]/[length]**3",
    "acceleration": "[length]/[time]**2",
    "temperature": "[temperature]",
    "charge": "[current]*[time]",
    "line_charge": "[current]*[time]/[length]",
    "force": "[mass]*[length]/[time]**2",
    "potential": "[mass]*[length]**2/[current]/[time]**3",
    "electric_field": "[mass]*[length]/[current]/[time]**3",
    "time": "[time]",
    "mass": "[mass]",
    "linear_mass": "[mass]/[length]",
    "stiffness": "[mass]/[time]**2",
}

#: an example unit for each dimension, used in error messages
EXAMPLES = {
    "dimensionless": "a number, e.g. 0.5 or \"50 %\"",
    "length": "a length, e.g. \"30 cm\" or 0.3 (metres)",
    "inverse_length": "a density per length, e.g. \"330 /m\" or 330",
    "pressure": "a modulus, e.g. \"3.89 GPa\" or 3.89e9 (Pa)",
    "density": "a density, e.g. \"1.32 g/cm^3\" or 1320 (kg/m^3)",
    "acceleration": "an acceleration, e.g. \"9.81 m/s^2\" or 9.81",
    "temperature": "a temperature, e.g. \"25 degC\" or 298.15 (K)",
    "charge": "a charge, e.g. \"1 nC\" or 1e-9 (C)",
    "line_charge": "a line charge density, e.g. \"-7.7e-4 statC/cm\" or -2.57e-11 (C/m)",
    "force": "a force, e.g. \"1 uN\" or 1e-6 (N)",
    "potential": "a potential, e.g. \"10 kV\" or 1e4 (V)",
    "electric_field": "an electric field, e.g. \"45 kV/m\" or 4.5e4 (V/m)",
    "time": "a time, e.g. \"1 s\"",
    "mass": "a mass, e.g. \"1 mg\"",
    "linear_mass": "a mass per length, e.g. \"50 ug/cm\" or 5e-6 (kg/m)",
    "stiffness": "a stiffness, e.g. \"0.2 mN/m\" or 2e-4 (N/m)",
}


#: longest unit string parsed (a scene value is a number and a unit, "-7.7e-4 statC/cm")
MAX_TEXT = 80
#: largest |exponent| of a power in a unit string ("m^3", "s**-2", "10**-9 C")
MAX_EXPONENT = 12
_POWER = re.compile(r"\*\*|\^")
_EXPONENT = re.compile(r"\s*\(?\s*[+-]?(\d{1,3})(?:\.\d*)?\s*\)?")


def check_bounded(text: str, *, key: str, value: object) -> None:
    """Refuse, at once, unit strings whose evaluation could cost more than a moment.

    pint evaluates a string as an expression: ``"9**9**9 cm"`` computes a power tower
    with a 370-million-digit integer. Allowed: at most `MAX_TEXT` characters, and every
    power (``**`` or ``^``) a literal exponent of magnitude at most `MAX_EXPONENT`,
    not itself raised to a power.

    Raises
    ------
    SceneError
    """
    if len(text) > MAX_TEXT:
        raise SceneError(key, value, f"is {len(text)} characters long; a quantity is at most {MAX_TEXT}")
    for m in _POWER.finditer(text):
        e = _EXPONENT.match(text, m.end())
        if e is None or int(e.group(1)) > MAX_EXPONENT:
            raise SceneError(key, value, f"powers must have a literal exponent of at most {MAX_EXPONENT} "
                             "(as in \"m^3\" or \"s**-2\")")
        if _POWER.match(text[e.end():].lstrip()):
            raise SceneError(key, value, "a power of a power is not allowed")


@lru_cache(maxsize=1)
def registry() -> Any:
    """Return the shared pint UnitRegistry (created on first use)."""
    import pint

    # pint parses its definitions file on every start (0.3 s of a 10 s run, measured);
    # its own disk cache (keyed by the file's content) holds the parsed form. Any trouble
    # with it (a folder we cannot write, another process writing the same file, which
    # flexcache does not do atomically) falls back to parsing.
    from hairfield.machine import cache_root

    root = cache_root() / "pint"
    try:
        ureg = pint.UnitRegistry(cache_folder=str(root))
    except Exception as exc:  # noqa: BLE001 - the cache is an optimisation only
        log.debug("pint's cache in %s not used (%s): parsing its definitions", root, exc)
        ureg = pint.UnitRegistry()
    ureg.define(f"statcoulomb_si = {STATCOULOMB!r} * coulomb")
    return ureg


def parse_quantity(value: object, dimension: str, *, key: str) -> float:
    """Convert a scene value to an SI float of the given dimension.

    Parameters
    ----------
    value : float, int or str
        A bare number (taken as SI) or a string with units ("30 cm").
    dimension : str
        One of `DIMENSIONS`.
    key : str
        Dotted scene key, used in error messages.

    Returns
    -------
    float
        The value in SI units (kelvin for temperatures).

    Raises
    ------
    SceneError
        For strings that do not parse, the wrong dimension, or non-finite values.
    """
    allowed = EXAMPLES[dimension]
    if isinstance(value, bool):
        raise SceneError(key, value, f"expected {allowed}")
    if isinstance(value, int | float):
        out = float(value)
    elif isinstance(value, str):
        check_bounded(value.strip(), key=key, value=value)  # before pint evaluates anything
        text = _STAT_RE.sub("statcoulomb_si", value.strip())
        ureg = registry()
        try:
            q = ureg.Quantity(text)
        except Exception as err:  # pint raises several unrelated types
            raise SceneError(key, value, f"cannot parse units; expected {allowed}") from err
        want = ureg.get_dimensionality(DIMENSIONS[dimension]) if DIMENSIONS[dimension] else {}
        if dict(q.dimensionality) != dict(want):
            raise SceneError(
                key, value, f"has dimension {q.dimensionality or 'dimensionless'}; expected {allowed}"
            )
        try:
            out = float(q.to_base_units().magnitude)
        except Exception as err:
            raise SceneError(key, value, f"cannot convert to SI; expected {allowed}") from err
    else:
        raise SceneError(key, value, f"expected {allowed}")
    if not math.isfinite(out):
        raise SceneError(key, value, "must be finite")
    return out
