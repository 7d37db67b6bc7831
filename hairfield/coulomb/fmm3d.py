"""Adapter to the FMM3D wheel (``method="fmm"``): its kernel constant, layout and sign in one place."""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import NDArray

from hairfield.optional import require

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: tolerance -> FMM3D eps = FMM_EPS_FACTOR x tolerance. FMM3D's eps holds in the relative
#: L2 sense; the contract of `hairfield.coulomb.evaluate` is pointwise (largest error over
#: the RMS field). Measured on six clusters of 6,000 sources with 3,000 scattered targets
#: (long-double direct reference, seeds 0-2, issue 21): at eps = tolerance the pointwise
#: error reached 0.83x / 1.24x / 0.56x the tolerance at 1e-3 / 1e-6 / 1e-9; at 0.3 x it
#: stays below 0.01x (FMM3D steps to its next expansion order), at about the same time.
#: Pinned per engine in tests/test_coulomb_contract.py.
FMM_EPS_FACTOR = 0.3


# ----------------------------------------------------------------------------- FMM3D adapter
def fmm_raw(
    sources: FloatArray, charges: FloatArray, targets: FloatArray | None, eps: float
) -> tuple[FloatArray, FloatArray]:
    """FMM3D's Laplace FMM, returned in the convention of `direct_raw`.

    fmm3dpy.lfmm3d takes (3, n) arrays and sums c_j / (4 pi r) (pinned in
    tests/test_coulomb.py against a hand computation); its ``grad`` is the gradient of
    that potential with respect to the target, so sum q (x - y) / r^3 = -4 pi grad.
    Pairs closer than its box-size-relative threshold (~1e-16 of the box) are skipped,
    which excludes the self term. A nonzero ``ier`` raises RuntimeError.
    """
    fmm3dpy = require("fmm3dpy")
    src = np.ascontiguousarray(sources.T)
    q = np.ascontiguousarray(charges, dtype=np.float64)
    if targets is None:
        out = fmm3dpy.lfmm3d(eps=eps, sources=src, charges=q, pg=2)
        pot, grad = out.pot, out.grad
    else:
        out = fmm3dpy.lfmm3d(eps=eps, sources=src, charges=q, targets=np.ascontiguousarray(targets.T), pgt=2)
        pot, grad = out.pottarg, out.gradtarg
    ier = int(getattr(out, "ier", 0) or 0)
    if ier != 0:
        raise RuntimeError(f"fmm3dpy.lfmm3d failed with ier = {ier} (eps = {eps:g}, {len(q)} sources)")
    if not (np.all(np.isfinite(pot)) and np.all(np.isfinite(grad))):
        raise RuntimeError(f"fmm3dpy.lfmm3d returned non-finite values (eps = {eps:g}, {len(q)} sources)")
    four_pi = 4.0 * math.pi
    return np.asarray(pot) * four_pi, np.ascontiguousarray(np.asarray(grad).T) * (-four_pi)
