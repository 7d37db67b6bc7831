"""Physical constants, SI: the one definition every module uses."""

from __future__ import annotations

import logging
import math

log = logging.getLogger(__name__)


#: vacuum permittivity, F/m (CODATA 2018)
EPSILON_0 = 8.8541878128e-12
#: Coulomb constant k = 1 / (4 pi eps0), N m^2 / C^2
K_COULOMB = 1.0 / (4.0 * math.pi * EPSILON_0)
