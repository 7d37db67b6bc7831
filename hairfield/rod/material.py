"""Hair fiber material against relative humidity (paper Sec. 3.4, Fig. 3 centre).

The paper chooses the stiffness parameters and the weight of the fiber from isotherms
at 25 degC (after Robbins). We keep one data table, ``data/humidity.csv``, with the
source of every point, as factors of the values at the 65 % RH anchor, and interpolate
each quantity monotonically (PCHIP), so the anchors are reproduced exactly:

- Young's modulus E and torsion modulus G: tabulated factors.
- Water regain r(RH) (kg water per kg dry fiber): tabulated.
- Mass per length: proportional to 1 + r (the dry keratin is the same fiber).
- Diameter: radial swelling proportional to the regain, +15 % from dry to saturation
  (Robbins ch. 9): d / d_dry = 1 + 0.15 r / r_sat.

`[material]` keys override any of these; the rest still follow the humidity.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from hairfield.errors import SceneError

#: relative humidity of the anchor values (fraction)
ANCHOR_HUMIDITY = 0.65
#: Young's modulus at 65 % RH, Pa (Robbins, appendix: 3.89e10 dyn/cm^2)
ANCHOR_YOUNGS_MODULUS = 3.89e9
#: torsion modulus at 65 % RH, Pa (Robbins, appendix: 0.89e10 dyn/cm^2)
ANCHOR_SHEAR_MODULUS = 0.89e9
#: mean fiber diameter at 65 % RH, m (typical 60-70 um: Robbins via BioNumbers 116402)
ANCHOR_DIAMETER = 70e-6
#: mass density at 65 % RH, kg/m^3 (about 1.32 g/cm^3)
ANCHOR_DENSITY = 1320.0
#: diameter swelling from dry to saturated (+15 %, Robbins ch. 9)
SWELLING_AT_SATURATION = 0.15

_TABLE = Path(__file__).parents[1] / "data" / "humidity.csv"


@dataclass(frozen=True)
class TablePoint:
    """One row of the humidity table."""

    quantity: str
    humidity: float
    value: float
    source: str


@lru_cache(maxsize=1)
def table() -> tuple[TablePoint, ...]:
    """The humidity data table (humidity as a fraction), with a source per point."""
    rows = []
    with _TABLE.open(encoding="utf-8") as fh:
        lines = [line for line in fh if not line.startswith("#")]
    for row in csv.DictReader(lines):
        rows.append(TablePoint(row["quantity"], float(row["rh_percent"]) / 100.0, float(row["value"]), row["source"]))
    return tuple(rows)


@cache
def _interpolant(quantity: str):  # type: ignore[no-untyped-def]
    from scipy.interpolate import PchipInterpolator

    pts = sorted((p for p in table() if p.quantity == quantity), key=lambda p: p.humidity)
    x = np.array([p.humidity for p in pts])
    y = np.array([p.value for p in pts])
    return PchipInterpolator(x, y, extrapolate=False)


def _at(quantity: str, humidity: float) -> float:
    if not (0.0 <= humidity <= 1.0) or not math.isfinite(humidity):
        raise SceneError("environment.humidity", humidity, "must be between 0 and 1 (0 % to 100 %)")
    return float(_interpolant(quantity)(humidity))


def water_regain(humidity: float) -> float:
    """Water regain (kg water per kg dry fiber) at relative humidity `humidity` (0..1)."""
    return _at("water_regain", humidity)


def _swelling(humidity: float) -> float:
    r_sat = water_regain(1.0)
    return 1.0 + SWELLING_AT_SATURATION * water_regain(humidity) / r_sat


@dataclass(frozen=True)
class FiberMaterial:
    """Material and cross-section of one fiber, SI units.

    The cross-section is an ellipse of the same area as a circle of `diameter`,
    with major/minor axis ratio `ellipticity`; the major axis lies along the
    material director d1.
    """

    youngs_modulus: float
    shear_modulus: float
    diameter: float
    density: float
    ellipticity: float = 1.0

    @property
    def semi_axes(self) -> tuple[float, float]:
        """Semi-axes (a along d1, b along d2), m."""
        r = self.diameter / 2
        s = math.sqrt(self.ellipticity)
        return r * s, r / s

    @property
    def area(self) -> float:
        """Cross-section area, m^2."""
        return math.pi * self.diameter**2 / 4

    @property
    def linear_mass(self) -> float:
        """Mass per length, kg/m."""
        return self.density * self.area

    @property
    def stiffness(self) -> NDArray[np.float64]:
        """C = diag(E I1, E I2, G J), N m^2 (paper eq. 13), shape (3,).

        Ellipse with semi-axes a (along d1) and b: I1 = pi a b^3 / 4 (bending about d1),
        I2 = pi a^3 b / 4, torsion constant J = pi a^3 b^3 / (a^2 + b^2).
        """
        a, b = self.semi_axes
        i1 = math.pi * a * b**3 / 4
        i2 = math.pi * a**3 * b / 4
        j = math.pi * a**3 * b**3 / (a**2 + b**2)
        return np.array([self.youngs_modulus * i1, self.youngs_modulus * i2, self.shear_modulus * j])


def at_humidity(humidity: float, *, ellipticity: float = 1.0) -> FiberMaterial:
    """The humidity model at 25 degC, with no overrides.

    Parameters
    ----------
    humidity : float
        Relative humidity as a fraction, 0..1.
    ellipticity : float
        Major/minor axis ratio of the cross-section.
    """
    e = ANCHOR_YOUNGS_MODULUS * _at("youngs_modulus", humidity)
    g = ANCHOR_SHEAR_MODULUS * _at("shear_modulus", humidity)
    d = ANCHOR_DIAMETER * _swelling(humidity) / _swelling(ANCHOR_HUMIDITY)
    mass65 = ANCHOR_DENSITY * math.pi * ANCHOR_DIAMETER**2 / 4
    mass = mass65 * (1 + water_regain(humidity)) / (1 + water_regain(ANCHOR_HUMIDITY))
    density = mass / (math.pi * d**2 / 4)
    return FiberMaterial(e, g, d, density, ellipticity)


def from_scene(humidity: float, overrides: object) -> FiberMaterial:
    """The material of a scene: the humidity model with `[material]` overrides.

    Parameters
    ----------
    humidity : float
        Relative humidity (fraction).
    overrides : hairfield.scene.Material
        Overrides; ``None`` fields follow the humidity model.
    """
    base = at_humidity(humidity, ellipticity=getattr(overrides, "ellipticity", 1.0))
    e = getattr(overrides, "youngs_modulus", None) or base.youngs_modulus
    g = getattr(overrides, "shear_modulus", None) or base.shear_modulus
    d = getattr(overrides, "diameter", None) or base.diameter
    if getattr(overrides, "density", None):
        rho = float(overrides.density)  # type: ignore[attr-defined]
    else:
        # Keep the humidity model's mass per length when only the diameter changes?
        # No: a thicker fiber is heavier; keep the model's density instead.
        rho = base.density
    return FiberMaterial(float(e), float(g), float(d), rho, base.ellipticity)
