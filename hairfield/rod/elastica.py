"""Reference solutions of the planar elastica, independent of the discrete rod.

Used by the tests and validation scripts to show the rod's accuracy:

- `cantilever_bvp`: a clamped, initially straight and horizontal rod under a uniform
  vertical load w (self-weight) and a dead vertical tip load P, solved as a two-point
  boundary value problem with scipy's `solve_bvp` (with continuation in the load):

      EI theta''(s) = (w (L - s) + P) cos theta(s),   theta(0) = 0,  theta'(L) = 0,
      x' = cos theta,  z' = sin theta   (theta measured from the horizontal, up > 0;
      loads act downward).

- `follower_quarter_turn_load`, `follower_half_turn_load`: a clamped rod under a tip
  load that stays perpendicular to the tip's centre line (paper Fig. 3 left). With
  beta the angle between tangent and load, EI beta'' = -P sin beta, beta(L) = pi/2;
  the tip turns 90 degrees when L sqrt(P/EI) = K(1/2) and 180 degrees at 2 K(1/2),
  K the complete elliptic integral of the first kind with parameter m = 1/2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]



@dataclass(frozen=True)
class ElasticaSolution:
    """A planar elastica: arc length, angle and centre line."""

    s: FloatArray
    theta: FloatArray
    x: FloatArray
    z: FloatArray

    @property
    def tip(self) -> tuple[float, float]:
        """(x, z) of the free end, m."""
        return float(self.x[-1]), float(self.z[-1])


def cantilever_bvp(
    length: float, bending_stiffness: float, *, weight_per_length: float = 0.0, tip_load: float = 0.0,
    steps: int = 12, tol: float = 1e-10,
) -> ElasticaSolution:
    """Large-deflection cantilever under self-weight and a dead tip load (downward).

    Parameters
    ----------
    length : float
        L, m.
    bending_stiffness : float
        EI, N m^2.
    weight_per_length : float
        w = rho A g, N/m (downward).
    tip_load : float
        P, N (downward).
    steps : int
        Continuation steps from the unloaded rod.
    tol : float
        solve_bvp tolerance.
    """
    from scipy.integrate import solve_bvp

    L, EI = float(length), float(bending_stiffness)
    s = np.linspace(0.0, L, 401)
    y = np.zeros((4, s.size))
    y[2] = s

    sol = None
    for lam in np.linspace(0.0, 1.0, steps + 1)[1:]:
        w, p = lam * weight_per_length, lam * tip_load

        def rhs(t: FloatArray, yy: FloatArray, w: float = w, p: float = p) -> FloatArray:
            th, dth = yy[0], yy[1]
            return np.vstack([dth, (w * (L - t) + p) * np.cos(th) / EI, np.cos(th), np.sin(th)])

        def bc(ya: FloatArray, yb: FloatArray) -> FloatArray:
            return np.array([ya[0], yb[1], ya[2], ya[3]])

        sol = solve_bvp(rhs, bc, s, y, tol=tol, max_nodes=200000)
        if not sol.success:
            raise RuntimeError(f"solve_bvp failed at load fraction {lam:.2f}: {sol.message}")
        s, y = sol.x, sol.y
    assert sol is not None
    ss = np.linspace(0, L, 2001)
    yy = sol.sol(ss)
    return ElasticaSolution(ss, yy[0], yy[2], yy[3])


def _k_half() -> float:
    from scipy.special import ellipk

    return float(ellipk(0.5))


def follower_quarter_turn_load(length: float, bending_stiffness: float) -> float:
    """Follower tip load (N) at which the tip has turned exactly 90 degrees: K(1/2)^2 EI / L^2."""
    return _k_half() ** 2 * bending_stiffness / length**2


def follower_half_turn_load(length: float, bending_stiffness: float) -> float:
    """Follower tip load (N) at which the tip has turned exactly 180 degrees: 4 K(1/2)^2 EI / L^2."""
    return 4 * _k_half() ** 2 * bending_stiffness / length**2
