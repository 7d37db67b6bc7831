"""Coulomb potential and field of point charges: one interface, several engines.

`evaluate` is the contract the rest of hairfield relies on (paper Sec. 2.2, eq. 1-2):

    phi(x) = k sum_j q_j G(|x - x_j|),   E(x) = -grad phi(x),   k = 1 / (4 pi eps0),

SI units (m, C, V, V/m), at given targets or, when no targets are given, at the charges
themselves with the self term excluded. Engines (``method=``):

- ``"direct"``: the exact O(N M) sum, compiled with numba, parallel over target blocks,
  blocked over sources so that memory stays O(N + M) and the source block stays in
  cache. Float64 throughout: it is the reference every other engine is tested against
  (the pairing of FMM3D's ``lfmm3d`` with ``l3ddir``).
- ``"mixed"``: the same O(N M) sum with float32 pair arithmetic (hardware reciprocal
  square root) where it is accurate enough and float64 where it is not (`mixed_raw`
  says why). At the charges themselves every pair is computed once and added to both
  ends (Newton's third law) over spatially sorted blocks of 64: block pairs closer
  than 1 mm in float64 with the ball kernel in place, the rest in float32
  (`_mixed_sym_raw`); at separate targets it is one-sided with a float64 KD-tree near
  list. On the tress 3.0-3.4 times faster than ``direct`` (1.9 times at targets);
  measured field error there about 1e-7 of the RMS field (validation/fig3_fmm_accuracy.py).
- ``"tree"``: our Cartesian fast multipole method (`hairfield.coulomb.treecode` says why we
  wrote one), parallel, expansion order and opening angle set from the tolerance.
- ``"fmm"``: the fast multipole method of FMM3D (`fmm3dpy.lfmm3d`), wrapped in one
  adapter, `fmm_raw`, that handles its (3, n) layout, its 1/(4 pi r) kernel, the sign
  of its gradient and its error code.
- ``"auto"`` (default): the fastest engine by a cost model measured on this machine
  (`estimate_seconds`, validation/bench_coulomb.py) among those whose measured error
  meets the tolerance (`choose_method`; ``mixed`` only for sources-only evaluations).

The tolerance is a relative error of the field; tests and the validation scripts
measure it as the largest pointwise error over the RMS field of the reference
(``max_i |E_i - E_i^ref| / rms_j |E_j^ref|``) and report the relative L2 error too.

Close pairs (`regularisation`). A tracer stands for a piece of fiber (3 mm at the
paper's 330 tracers per metre) whose charge sits on a cylinder about 70 um across, but
tracers of neighbouring fibers can come within a few micrometres of each other, where
the point-charge field is unphysical (in the 300-fiber tress hanging under gravity the
closest pair is 0.6 um apart and the largest unsoftened field is 10,000 times the
mean; 1.3 % of the tracers have a neighbour within 50 um). We treat every *source*
tracer as a uniformly charged ball of radius a (default `DEFAULT_REGULARISATION` =
50 um, about the fiber diameter: two fibers cannot come closer than one diameter
axis to axis, so charge closer than that is a modelling artefact). Its potential and
field at distance r are

    G(r) = 1/r,                      E ~ r_vec / r^3        for r >= a,
    G(r) = (3 a^2 - r^2) / (2 a^3),  E ~ r_vec / a^3        for r <  a,

continuous with its first derivative at r = a, finite at r = 0, and exactly Coulomb
beyond a: the field away from the fibers (farther than a from every tracer) is not
changed at all, unlike Plummer softening 1/sqrt(r^2 + a^2), whose long tail changes
every field a little (validation/fig3_fmm_accuracy.py, on the tress with a = 50 um:
the ball changes 1.3 % of the fields by more than 1 %, Plummer 39 %). The kernel is symmetric in the two
points, so forces obey Newton's third law and derive from the energy
1/2 sum_i q_i phi_i (what the coupled equilibrium needs).

The engines compute the plain 1/r sum (pairs at zero distance skipped, which is how
the self term is excluded); `close_pair_correction` then replaces 1/r by G for the
few pairs closer than a, found with scipy's cKDTree (the same formula for every
engine; ``mixed`` applies it in its float64 near blocks, or near list at targets).
``regularisation=0`` gives the bare Coulomb sum. Near-coincident pairs cost the FMM
digits: its own rounding of their huge bare terms (0.6 um apart: 1.8e9 V/m) does not
cancel with the correction, which floors its error near 7e-7 of the RMS field on the
tress.

Threads: ``direct``, ``mixed`` and ``tree`` run on numba's thread pool; its size is
numba's default (all cores: ``NUMBA_NUM_THREADS``), and ``threads=`` sets it for one
call (``numba.set_num_threads``, restored afterwards). On a loaded machine one thread
can be as fast as two (validation/fig3_fmm_accuracy.py reports both). The fmm3dpy
wheel is single-threaded (it links no OpenMP runtime), so ``threads`` and
OMP_NUM_THREADS do not change it.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hairfield.constants import K_COULOMB
from hairfield.coulomb.direct import direct_raw
from hairfield.coulomb.fmm3d import FMM_EPS_FACTOR, fmm_raw
from hairfield.coulomb.kernels import regularised_kernel, with_threads
from hairfield.coulomb.mixed import mixed_raw

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: default radius a of the charged ball each source tracer stands for, m (about the fiber diameter)
DEFAULT_REGULARISATION = 5.0e-5

METHODS = ("auto", "direct", "mixed", "tree", "fmm")


def close_pair_correction(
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


# The cost model below was measured in one run of validation/bench_coulomb.py on the
# 2-core development machine while other jobs kept its load average near 4: absolute
# figures are pessimistic, the ratios between engines (what "auto" uses) hold.
#: direct-sum throughput on 2 threads, source-target pairs per second. ``mixed`` at the
#: charges themselves (the symmetric engine, each pair computed once) measured 3.0-3.5
#: times ``direct`` for N = 1e4 to 3e4 (hair-like charges and the tress, same runs, load
#: average near 5); at separate targets (one-sided, ``mixed_targets``) 1.9 times
PAIRS_PER_SECOND = {"direct": 7.1e8, "mixed": 2.5e9, "mixed_targets": 1.3e9}
#: fixed and per-point overheads (thread launch, KD-tree ordering or near pairs, FMM tree set-up), s
OVERHEAD_SECONDS = {"direct": 1e-4, "mixed": 2e-3, "tree": 2e-3, "fmm": 5e-3}
OVERHEAD_SECONDS_PER_POINT = {"direct": 0.0, "mixed": 5e-7, "tree": 0.0, "fmm": 0.0}
#: treecode (our FMM, `hairfield.coulomb.treecode`) cost per point (sources + targets) at
#: tolerance 1e-3 (theta 0.5), 2 threads, s, from its 1e5 and 1e6 hair-like runs in
#: validation/bench_coulomb.py (load average 4-5); the model's theta^-3 and
#: (1 + log10(N / 6e4)) terms are kept
TREE_SECONDS_PER_POINT = 2.0e-6
#: "auto" offers the treecode from this tolerance up: its expansion order and theta
#: are calibrated, and tested on hair-like sets, from 1e-4 up (tests/test_treecode.py)
TREE_AUTO_MIN_TOLERANCE = 1e-4
#: ... and at separate targets (field maps, probes) from this tolerance up: measured at
#: 1e-6 on the curly tress's 48^3 field map (29,700 tracers, 110,592 points; largest
#: error 1.5e-8 of the RMS field against the direct sum, 2.0 s against FMM3D's 9.9 s and
#: the direct sum's 4.7 s, the same load) and tested on clustered sources and a half
#: scalp's hair layer (tests/test_coulomb_contract.py)
TREE_TARGETS_MIN_TOLERANCE = 1e-6
#: measured fmm3dpy wheel (single-threaded) cost per point (sources + targets), s,
#: at eps 1e-3 and 1e-6, same benchmark; interpolated log-linearly in the digits
FMM_SECONDS_PER_POINT = {3: 1.0e-5, 6: 3.0e-5}
#: the mixed engine is offered by "auto" from this tolerance up (its measured error on
#: the tress: relative L2 1.1e-8, largest pointwise 1.1e-7 of the RMS field,
#: validation/fig3_fmm_accuracy.py)
MIXED_MIN_TOLERANCE = 1e-6
#: the FMM is offered by "auto" from this tolerance up: below it the near-coincident
#: tracer pairs of a tress cost FMM3D digits (measured floor about 3e-7 pointwise)
AUTO_FMM_MIN_TOLERANCE = 1e-6


def estimate_seconds(
    n_sources: int,
    n_targets: int,
    method: str = "auto",
    tolerance: float = 1e-6,
    *,
    targets: bool = False,
) -> float:
    """Estimate the wall time of `evaluate` from the measured cost model, s (rough).

    Parameters
    ----------
    n_sources, n_targets : int
        Problem size.
    method : str
        ``"auto"``, ``"direct"``, ``"mixed"`` or ``"fmm"``.
    tolerance : float
        Requested relative field error.
    targets : bool
        Whether the evaluation points are separate targets (see `choose_method`; the
        mixed engine is one-sided and slower there).
    """
    if method == "auto":
        method = choose_method(n_sources, n_targets, tolerance, targets=targets)
    fixed = OVERHEAD_SECONDS[method] + OVERHEAD_SECONDS_PER_POINT[method] * (n_sources + n_targets)
    if method in PAIRS_PER_SECOND:
        rate = PAIRS_PER_SECOND["mixed_targets" if method == "mixed" and targets else method]
        return fixed + float(n_sources) * float(n_targets) / rate
    if method == "tree":
        from hairfield.coulomb.treecode import theta_for_tolerance

        n = n_sources + n_targets
        per = TREE_SECONDS_PER_POINT * (0.5 / theta_for_tolerance(tolerance)) ** 3
        per *= 1.0 + max(0.0, math.log10(n / 6e4))
        return fixed + (n_sources + n_targets) * per
    digits = -math.log10(max(min(tolerance, 1.0), 1e-15))
    c3, c6 = FMM_SECONDS_PER_POINT[3], FMM_SECONDS_PER_POINT[6]
    per_point = c3 * (c6 / c3) ** ((digits - 3.0) / 3.0)
    return float(fixed + (n_sources + n_targets) * per_point)


def choose_method(n_sources: int, n_targets: int, tolerance: float, *, targets: bool = False) -> str:
    """Return the engine ``method="auto"`` picks for a problem size and tolerance.

    The fastest engine by the measured cost model (`estimate_seconds`) among those
    whose measured error meets the tolerance: ``mixed`` from `MIXED_MIN_TOLERANCE`,
    ``fmm`` from `AUTO_FMM_MIN_TOLERANCE`, ``tree`` from `TREE_AUTO_MIN_TOLERANCE`
    (at separate targets from `TREE_TARGETS_MIN_TOLERANCE`), ``direct`` always. Measured
    crossovers for a sources-only evaluation on hair-like charges (M = N,
    validation/bench_coulomb.py): the fmm3dpy wheel at 1e-3 beats the float64 direct
    sum from N = 2.1e4 and the mixed sum from N = 4.4e4; at 1e-6 from 7.9e4 and
    1.5e5; our treecode beats the wheel at 1e-3 up to N = 2.0e5. (The mixed figures
    are of the earlier one-sided mixed engine; for the symmetric one the cost model
    puts them at N = 4.7e4 and 1.5e5, and its crossover with ``direct`` at 1.9e3.)

    Parameters
    ----------
    n_sources, n_targets : int
        Numbers of charges and evaluation points.
    tolerance : float
        Requested relative field error.
    targets : bool
        Whether the evaluation points are separate targets. The mixed engine is
        offered for sources-only evaluations alone: its accuracy rests on compact
        target blocks, which scattered targets (probes, coarse grids) do not give
        (measured up to 1e-5 there).

    Returns
    -------
    str
        ``"direct"``, ``"mixed"`` or ``"fmm"``.
    """
    options = ["direct"]
    if tolerance >= MIXED_MIN_TOLERANCE and not targets:
        options.append("mixed")
    if tolerance >= AUTO_FMM_MIN_TOLERANCE:
        options.append("fmm")
    if tolerance >= (TREE_TARGETS_MIN_TOLERANCE if targets else TREE_AUTO_MIN_TOLERANCE):
        options.append("tree")
    return min(options, key=lambda m: estimate_seconds(n_sources, n_targets, m, tolerance))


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
        rounding whatever the tolerance, the FMM uses eps = `FMM_EPS_FACTOR` x tolerance
        (FMM3D's eps is an L2 bound; the contract here is pointwise).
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
        raise ValueError(f"charges has shape {q.shape}; expected ({x.shape[0]},) to match positions")
    if not np.all(np.isfinite(q)):
        raise ValueError("charges has a non-finite (NaN or inf) entry")
    y = None if targets is None else _check_points("targets", targets)
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {', '.join(repr(m) for m in METHODS)}")
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance = {tolerance!r}: must be a finite number > 0 (relative field error)")
    if not (math.isfinite(regularisation) and regularisation >= 0):
        raise ValueError(f"regularisation = {regularisation!r}: must be a radius >= 0 in metres")
    m = x.shape[0] if y is None else y.shape[0]
    chosen = choose_method(x.shape[0], m, tolerance, targets=y is not None) if method == "auto" else method
    t0 = time.perf_counter()
    if chosen == "direct":
        pot, e = direct_raw(x, q, x if y is None else y, threads)
    elif chosen == "mixed":
        pot, e, ncorr = mixed_raw(x, q, y, threads, regularisation)
    elif chosen == "tree":
        from hairfield.coulomb.treecode import tree_raw

        pot, e, tree_reg = with_threads(threads, tree_raw, x, q, y, tolerance, regularisation)
        ncorr = 0 if tree_reg else -1
    elif np.ptp(x if y is None else np.concatenate([x, y]), axis=0).max() == 0.0:
        # FMM3D divides by its box size: all points coincident gives NaN (measured)
        log.debug("coulomb fmm: all points coincide, using the direct sum")
        chosen = "direct"
        pot, e = direct_raw(x, q, x if y is None else y, threads)
    else:
        pot, e = fmm_raw(x, q, y, FMM_EPS_FACTOR * tolerance)
    t1 = time.perf_counter()
    if chosen not in ("mixed", "tree") or ncorr < 0:
        ncorr = close_pair_correction(x, q, y, regularisation, pot, e)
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
    "K_COULOMB",
    "METHODS",
    "choose_method",
    "close_pair_correction",
    "estimate_seconds",
    "evaluate",
    "regularised_kernel",
]
