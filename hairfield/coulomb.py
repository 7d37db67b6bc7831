"""Coulomb potential and field of point charges: one interface, several engines.

`evaluate` is the contract the rest of hairfield relies on (paper Sec. 2.2, eq. 1-2):

    phi(x) = k sum_j q_j G(|x - x_j|),   E(x) = -grad phi(x),   k = 1 / (4 pi eps0),

SI units (m, C, V, V/m), at given targets or, when no targets are given, at the charges
themselves with the self term excluded. Engines (``method=``):

- ``"direct"``: the exact O(N M) sum, compiled with numba, parallel over target blocks,
  blocked over sources so that memory stays O(N + M) and the source block stays in
  cache. Float64 throughout: it is the reference every other engine is tested against
  (the pairing of FMM3D's ``lfmm3d`` with ``l3ddir``).
- ``"fmm"``: the fast multipole method of FMM3D (`fmm3dpy.lfmm3d`), wrapped in one
  adapter, `_fmm_raw`, that handles its (3, n) layout, its 1/(4 pi r) kernel, the sign
  of its gradient and its error code.
- ``"auto"`` (default): ``direct`` while the pair count N M is below a crossover
  measured on this machine (`AUTO_DIRECT_MAX_PAIRS`, see validation/bench_coulomb.py),
  or when the tolerance is below what the FMM reaches reliably; ``fmm`` otherwise.

Close pairs (`regularisation`). A tracer stands for a piece of fiber (3 mm at the
paper's 330 tracers per metre) whose charge sits on a cylinder about 70 um across, but
tracers of neighbouring fibers can come within a few micrometres of each other, where
the point-charge field is unphysical (in the 300-fiber tress the largest unsoftened
field is about 1,000 times the mean). We treat every *source* tracer as a uniformly
charged ball of radius a (default `DEFAULT_REGULARISATION` = 50 um, about the fiber
diameter: two fibers cannot come closer than one diameter axis to axis, so charge
closer than that is a modelling artefact). Its potential and field at distance r are

    G(r) = 1/r,                      E ~ r_vec / r^3        for r >= a,
    G(r) = (3 a^2 - r^2) / (2 a^3),  E ~ r_vec / a^3        for r <  a,

continuous with its first derivative at r = a, finite at r = 0, and exactly Coulomb
beyond a: the field away from the fibers (farther than a from every tracer) is not
changed at all, unlike Plummer softening 1/sqrt(r^2 + a^2), whose long tail changes a
quarter of the forces in a tress by more than 1 %. The kernel is symmetric in the two
points, so forces obey Newton's third law and derive from the energy
1/2 sum_i q_i phi_i (what the coupled equilibrium needs).

Every engine computes the plain 1/r sum (pairs at zero distance skipped, which is how
the self term is excluded); `_close_pair_correction` then replaces 1/r by G for the
few pairs closer than a, found with scipy's cKDTree. The correction is the same code
for every engine, so the engines agree to their own accuracy whatever a is.
``regularisation=0`` gives the bare Coulomb sum.

Threads: the direct engine runs on numba's thread pool (``numba.set_num_threads``;
default all cores, override with the ``threads`` argument or NUMBA_NUM_THREADS). The
fmm3dpy wheel is single-threaded (built without OpenMP), so it ignores ``threads``.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._optional import require

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: vacuum permittivity, F/m (CODATA 2018)
EPSILON_0 = 8.8541878128e-12
#: Coulomb constant k = 1 / (4 pi eps0), N m^2 / C^2
K_COULOMB = 1.0 / (4.0 * math.pi * EPSILON_0)
#: default radius a of the charged ball each source tracer stands for, m (about the fiber diameter)
DEFAULT_REGULARISATION = 5.0e-5
#: "auto" uses the direct sum up to this many source-target pairs. Measured on the
#: 2-core development machine (validation/bench_coulomb.py): direct float64 runs at
#: about 1.1e9 pairs/s, the fmm3dpy wheel at eps = 1e-6 at about 1.2e5 points/s, so
#: the two meet near N = 1.5e4 for a sources-only evaluation (2.3e8 pairs).
AUTO_DIRECT_MAX_PAIRS = 2.5e8
#: "auto" uses the direct sum at tolerances below this (the FMM's eps floor we trust)
AUTO_FMM_MIN_TOLERANCE = 1e-12
#: tolerance -> FMM3D eps: FMM3D's eps bounds the error relative to the sum of |terms|,
#: which for hair (charges of one sign) is close to the relative field error; measured
#: field errors at eps = tolerance stay below the tolerance (tests/test_coulomb.py).
FMM_EPS_FACTOR = 1.0

METHODS = ("auto", "direct", "fmm")


# ----------------------------------------------------------------------------- direct sum
_TARGET_BLOCK = 32
_SOURCE_BLOCK = 4096


def _direct_kernel_py(sx, sy, sz, q, tx, ty, tz, pot, ex, ey, ez):  # type: ignore[no-untyped-def]
    """Raw sums sum_j q_j / r and sum_j q_j (x - x_j) / r^3, pairs at r = 0 skipped.

    Target blocks are spread over the threads; each block walks the sources in chunks
    of `_SOURCE_BLOCK` (4 arrays x 4096 x 8 B = 128 kB, stays in L2) so that a million
    sources are not streamed from memory once per target.
    """
    nt = tx.shape[0]
    ns = sx.shape[0]
    nb = (nt + _TARGET_BLOCK - 1) // _TARGET_BLOCK
    for b in numba.prange(nb):
        t0 = b * _TARGET_BLOCK
        t1 = min(nt, t0 + _TARGET_BLOCK)
        acc = np.zeros((_TARGET_BLOCK, 4))
        for s0 in range(0, ns, _SOURCE_BLOCK):
            s1 = min(ns, s0 + _SOURCE_BLOCK)
            for i in range(t0, t1):
                xi = tx[i]
                yi = ty[i]
                zi = tz[i]
                p = 0.0
                fx = 0.0
                fy = 0.0
                fz = 0.0
                for j in range(s0, s1):
                    dx = xi - sx[j]
                    dy = yi - sy[j]
                    dz = zi - sz[j]
                    r2 = dx * dx + dy * dy + dz * dz
                    inv = 1.0 / np.sqrt(r2) if r2 > 0.0 else 0.0
                    qi = q[j] * inv
                    p += qi
                    qi3 = qi * inv * inv
                    fx += qi3 * dx
                    fy += qi3 * dy
                    fz += qi3 * dz
                a = acc[i - t0]
                a[0] += p
                a[1] += fx
                a[2] += fy
                a[3] += fz
        for i in range(t0, t1):
            pot[i] = acc[i - t0, 0]
            ex[i] = acc[i - t0, 1]
            ey[i] = acc[i - t0, 2]
            ez[i] = acc[i - t0, 3]


_direct_kernel: Any = None


def _compiled_direct() -> Any:
    """Return the numba-compiled direct kernel (compiled on first use, cached on disk)."""
    global _direct_kernel, numba
    if _direct_kernel is None:
        numba = require("numba")
        # no 'nnan'/'ninf': the r = 0 branch must stay exact; 'reassoc' lets the source
        # loop vectorise, 'contract' allows FMA, 'afn'/'arcp' fast sqrt and division
        flags = {"reassoc", "contract", "arcp", "afn", "nsz"}
        _direct_kernel = numba.njit(parallel=True, fastmath=flags, cache=True)(_direct_kernel_py)
    return _direct_kernel


numba: Any = None  # bound by _compiled_direct (numba is imported lazily)


def _direct_raw(
    sources: FloatArray, charges: FloatArray, targets: FloatArray, threads: int | None
) -> tuple[FloatArray, FloatArray]:
    """Raw direct sums (1/r kernel, no constant): (M,) sum q/r and (M, 3) sum q (x-y)/r^3."""
    kernel = _compiled_direct()
    s = np.ascontiguousarray(sources.T)
    t = np.ascontiguousarray(targets.T)
    m = targets.shape[0]
    pot = np.empty(m)
    e = np.empty((3, m))
    old = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        kernel(
            s[0], s[1], s[2], np.ascontiguousarray(charges), t[0], t[1], t[2], pot, e[0], e[1], e[2]
        )
    finally:
        if threads is not None:
            numba.set_num_threads(old)
    return pot, np.ascontiguousarray(e.T)


# ----------------------------------------------------------------------------- FMM3D adapter
def _fmm_raw(
    sources: FloatArray, charges: FloatArray, targets: FloatArray | None, eps: float
) -> tuple[FloatArray, FloatArray]:
    """FMM3D's Laplace FMM, returned in the convention of `_direct_raw`.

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
        out = fmm3dpy.lfmm3d(
            eps=eps, sources=src, charges=q, targets=np.ascontiguousarray(targets.T), pgt=2
        )
        pot, grad = out.pottarg, out.gradtarg
    ier = int(getattr(out, "ier", 0) or 0)
    if ier != 0:
        raise RuntimeError(
            f"fmm3dpy.lfmm3d failed with ier = {ier} (eps = {eps:g}, {len(q)} sources)"
        )
    four_pi = 4.0 * math.pi
    return np.asarray(pot) * four_pi, np.ascontiguousarray(np.asarray(grad).T) * (-four_pi)


# ----------------------------------------------------------------------------- close pairs
def regularised_kernel(r: FloatArray, a: float) -> tuple[FloatArray, FloatArray]:
    """Evaluate the pair kernel G(r) and the field factor g(r), E = k q g(r) r_vec.

    Parameters
    ----------
    r : (n,) float64
        Distances, m (> 0 unless a > 0).
    a : float
        Regularisation radius, m; 0 gives the bare 1/r.

    Returns
    -------
    G : (n,) float64
        1/r for r >= a, (3 a^2 - r^2) / (2 a^3) inside, 1/m.
    g : (n,) float64
        1/r^3 for r >= a, 1/a^3 inside, 1/m^3.
    """
    r = np.asarray(r, dtype=np.float64)
    with np.errstate(divide="ignore"):
        g_out = 1.0 / r
    if a <= 0:
        return g_out, g_out**3
    inside = r < a
    big_g = np.where(inside, (3.0 * a * a - r * r) / (2.0 * a**3), g_out)
    small_g = np.where(inside, 1.0 / a**3, g_out**3)
    return big_g, small_g


def _close_pair_correction(
    sources: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None,
    a: float,
    pot: FloatArray,
    field: FloatArray,
) -> int:
    """Replace the 1/r kernel by the ball kernel for pairs closer than `a`, in place.

    `pot` and `field` hold raw sums (no constant) as returned by the engines, which
    skipped pairs at r = 0. Returns the number of (ordered) pairs corrected.
    """
    if a <= 0:
        return 0
    from scipy.spatial import cKDTree

    tree_s = cKDTree(sources)
    if targets is None:
        pairs = tree_s.query_pairs(a, output_type="ndarray")
        if len(pairs) == 0:
            return 0
        i = np.concatenate([pairs[:, 0], pairs[:, 1]])
        j = np.concatenate([pairs[:, 1], pairs[:, 0]])
        x = sources
    else:
        sdm = cKDTree(targets).sparse_distance_matrix(tree_s, a, output_type="ndarray")
        if len(sdm) == 0:
            return 0
        i = sdm["i"].astype(np.int64)
        j = sdm["j"].astype(np.int64)
        x = targets
    d = x[i] - sources[j]
    r = np.sqrt(np.einsum("ij,ij->i", d, d))
    keep = r < a
    i, j, d, r = i[keep], j[keep], d[keep], r[keep]
    big_g, small_g = regularised_kernel(r, a)
    # the engines added 1/r and d/r^3 for r > 0 and nothing at r = 0
    pos = r > 0
    inv = np.zeros_like(r)
    inv[pos] = 1.0 / r[pos]
    qj = charges[j]
    np.add.at(pot, i, qj * (big_g - inv))
    np.add.at(field, i, (qj * (small_g - inv**3))[:, None] * d)
    return int(len(i))


# ----------------------------------------------------------------------------- interface
def _check_points(name: str, x: Any) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} has shape {arr.shape}; expected (n, 3) in metres")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty; expected at least one point")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{name} has a non-finite (NaN or inf) entry, first at row {bad}")
    return np.ascontiguousarray(arr)


def choose_method(n_sources: int, n_targets: int, tolerance: float) -> str:
    """Return the engine ``method="auto"`` picks for a problem size and tolerance.

    Parameters
    ----------
    n_sources, n_targets : int
        Numbers of charges and evaluation points.
    tolerance : float
        Requested relative field error.

    Returns
    -------
    str
        ``"direct"`` or ``"fmm"``.
    """
    if (
        tolerance < AUTO_FMM_MIN_TOLERANCE
        or float(n_sources) * float(n_targets) <= AUTO_DIRECT_MAX_PAIRS
    ):
        return "direct"
    return "fmm"


#: measured direct-sum throughput on 2 cores, source-target pairs per second (loaded machine)
DIRECT_PAIRS_PER_SECOND = 5e8
#: measured fmm3dpy wheel cost per point (sources + targets), s, at eps 1e-3 and 1e-6
FMM_SECONDS_PER_POINT = {3: 3.3e-5, 6: 1.2e-4}


def estimate_seconds(
    n_sources: int, n_targets: int, method: str = "auto", tolerance: float = 1e-6
) -> float:
    """Rough wall time of `evaluate` (for `hairfield.pipeline.plan`), s.

    Parameters
    ----------
    n_sources, n_targets : int
        Problem size.
    method : str
        ``"auto"``, ``"direct"`` or ``"fmm"``.
    tolerance : float
        Requested relative field error.
    """
    if method == "auto":
        method = choose_method(n_sources, n_targets, tolerance)
    if method == "direct":
        return float(n_sources) * float(n_targets) / DIRECT_PAIRS_PER_SECOND
    digits = -math.log10(max(min(tolerance, 1.0), 1e-15))
    c3, c6 = FMM_SECONDS_PER_POINT[3], FMM_SECONDS_PER_POINT[6]
    per_point = c3 * (c6 / c3) ** ((digits - 3.0) / 3.0)
    return (n_sources + n_targets) * per_point


def evaluate(
    positions: FloatArray,
    charges: FloatArray,
    targets: FloatArray | None = None,
    *,
    method: str = "auto",
    tolerance: float = 1e-6,
    regularisation: float = DEFAULT_REGULARISATION,
    threads: int | None = None,
    info: dict[str, Any] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Coulomb potential and electric field of point charges (SI).

    Parameters
    ----------
    positions : (N, 3) float64
        Charge positions, m.
    charges : (N,) float64
        Charges, C.
    targets : (M, 3) float64, optional
        Evaluation points, m. When None the field is evaluated at the charges with
        the self term excluded.
    method : {"auto", "direct", "fmm"}
        Engine (see the module docstring); ``"auto"`` picks by size and tolerance.
    tolerance : float
        Requested relative error of the field (> 0); the direct sum is exact to
        rounding whatever the tolerance, the FMM uses eps = tolerance.
    regularisation : float
        Radius a (m, >= 0) of the uniformly charged ball every source stands for:
        exactly Coulomb beyond a, finite inside (default 50 um, about one fiber
        diameter). 0 gives the bare Coulomb sum.
    threads : int, optional
        Thread count of the direct engine (default: numba's, all cores).
    info : dict, optional
        If given, filled with ``method``, ``seconds`` and ``close_pairs``.

    Returns
    -------
    potential : (M,) float64
        V (M = N when targets is None).
    field : (M, 3) float64
        V/m.

    Raises
    ------
    ValueError
        Non-finite or empty positions or targets, mismatched shapes, an unknown
        method, tolerance <= 0 or a negative regularisation; the message names the
        argument.
    """
    x = _check_points("positions", positions)
    q = np.asarray(charges, dtype=np.float64)
    if q.ndim != 1 or q.shape[0] != x.shape[0]:
        raise ValueError(
            f"charges has shape {q.shape}; expected ({x.shape[0]},) to match positions"
        )
    if not np.all(np.isfinite(q)):
        raise ValueError("charges has a non-finite (NaN or inf) entry")
    y = None if targets is None else _check_points("targets", targets)
    if method not in METHODS:
        raise ValueError(
            f"method = {method!r}: must be one of {', '.join(repr(m) for m in METHODS)}"
        )
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(
            f"tolerance = {tolerance!r}: must be a finite number > 0 (relative field error)"
        )
    if not (math.isfinite(regularisation) and regularisation >= 0):
        raise ValueError(f"regularisation = {regularisation!r}: must be a radius >= 0 in metres")
    m = x.shape[0] if y is None else y.shape[0]
    chosen = choose_method(x.shape[0], m, tolerance) if method == "auto" else method
    t0 = time.perf_counter()
    if chosen == "direct":
        pot, e = _direct_raw(x, q, x if y is None else y, threads)
    else:
        pot, e = _fmm_raw(x, q, y, FMM_EPS_FACTOR * tolerance)
    t1 = time.perf_counter()
    ncorr = _close_pair_correction(x, q, y, regularisation, pot, e)
    t2 = time.perf_counter()
    log.debug(
        "coulomb %s: %d sources, %d targets, %.3f s + %d close pairs in %.3f s",
        chosen,
        len(q),
        m,
        t1 - t0,
        ncorr,
        t2 - t1,
    )
    if info is not None:
        info.update(method=chosen, seconds=t2 - t0, engine_seconds=t1 - t0, close_pairs=ncorr)
    return pot * K_COULOMB, e * K_COULOMB


__all__ = [
    "DEFAULT_REGULARISATION",
    "EPSILON_0",
    "K_COULOMB",
    "METHODS",
    "choose_method",
    "estimate_seconds",
    "evaluate",
    "regularised_kernel",
]
