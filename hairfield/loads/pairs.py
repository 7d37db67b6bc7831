"""Compiled close-pair kernels the per-fiber solver calls (exact near-field Coulomb between listed tracer pairs)."""

from __future__ import annotations

import logging
from typing import Any

import numba
import numpy as np

log = logging.getLogger(__name__)



@numba.njit(cache=True, inline="always")
def pair_factor(dx, dy, dz, a):  # type: ignore[no-untyped-def]
    """(G_a(r), g_a(r)) of `hairfield.coulomb.kernels.regularised_kernel` at separation (dx, dy, dz)."""
    r2 = dx * dx + dy * dy + dz * dz
    r = np.sqrt(r2)
    if r < a:
        return (3.0 * a * a - r2) / (2.0 * a * a * a), 1.0 / (a * a * a)
    return 1.0 / r, 1.0 / (r2 * r)


@numba.njit(cache=True)
def pair_forces(pos_i, pos_j, i, j, qq, a, m, both):  # type: ignore[no-untyped-def]
    """Sum of qq G_a over listed pairs, and the forces on their tracers (m, 3), in one pass.

    Pair p joins tracer i[p] at pos_i[i[p]] to j[p] at pos_j[j[p]] (charge product qq[p])
    under `pair_factor`. Returns (sum_p qq_p G(r_p), F) with F[i[p]] += qq_p g(r_p) d_p
    and, when `both`, F[j[p]] -= the same (pairs within one set; else j indexes tracers
    held elsewhere), d_p = pos_i[i[p]] - pos_j[j[p]], in units of k (multiply by
    K_COULOMB). `hairfield.charged.nearfield` calls it for the coupled inner solve; one
    pass instead of numpy's gather, kernel and two bincounts per component (the close
    pairs of the curly tress: 60 % of a default run's time before).
    """
    f = np.zeros((m, 3))
    e = 0.0
    for p in range(len(i)):
        ii = i[p]
        jj = j[p]
        dx = pos_i[ii, 0] - pos_j[jj, 0]
        dy = pos_i[ii, 1] - pos_j[jj, 1]
        dz = pos_i[ii, 2] - pos_j[jj, 2]
        big, small = pair_factor(dx, dy, dz, a)
        e += qq[p] * big
        c = qq[p] * small
        f[ii, 0] += c * dx
        f[ii, 1] += c * dy
        f[ii, 2] += c * dz
        if both:
            f[jj, 0] -= c * dx
            f[jj, 1] -= c * dy
            f[jj, 2] -= c * dz
    return e, f


@numba.njit(cache=True, inline="always")
def near_pairs_fiber(f, n0, nodes, forces, near, tp):  # type: ignore[no-untyped-def]
    """Close-pair and self Coulomb energy of fiber f: add its forces to forces (n, 3); return (energy, work).

    near = (True, tr_off (F+1,), tr_node (M,), tr_t (M,), tr_q (M,), p_off (M+1,),
    p_idx (P,), tr_fiber (M,), pos (M, 3), a, k, self): tracer i of fiber f lies at
    (1 - t_i) x_k + t_i x_(k+1), k = tr_node[i] (global node index, n0 = the fiber's
    first); its partners on other fibers are p_idx[p_off[i]:p_off[i+1]] (global tracer
    indices, both directions stored), held at their positions pos. With self, every
    pair of the fiber's own tracers counts too (all of them, not only close ones).
    work = -sum_m F_m . (x_m - x_0) of these forces, as
    `hairfield.loads.barrier.barrier_fiber` returns it. tp (n_tracers_f, 6) receives the
    fiber's tracer positions (columns 0-2) and the forces on them (3-5).
    """
    tr_off, tr_node, tr_t, tr_q, p_off, p_idx, pos, a, kc, with_self = (near[1], near[2], near[3], near[4], near[5],
                                                                        near[6], near[8], near[9], near[10], near[11])
    t0 = tr_off[f]
    t1 = tr_off[f + 1]
    nt = t1 - t0
    for i in range(t0, t1):
        k = tr_node[i] - n0
        t = tr_t[i]
        for c in range(3):
            tp[i - t0, c] = (1.0 - t) * nodes[k, c] + t * nodes[k + 1, c]
            tp[i - t0, 3 + c] = 0.0
    energy = 0.0
    for li in range(nt):
        i = t0 + li
        qi = tr_q[i]
        fx = 0.0
        fy = 0.0
        fz = 0.0
        e_i = 0.0
        for p in range(p_off[i], p_off[i + 1]):
            j = p_idx[p]
            dx = tp[li, 0] - pos[j, 0]
            dy = tp[li, 1] - pos[j, 1]
            dz = tp[li, 2] - pos[j, 2]
            big_g, small_g = pair_factor(dx, dy, dz, a)
            qq = kc * tr_q[j]
            e_i += qq * big_g
            fx += qq * small_g * dx
            fy += qq * small_g * dy
            fz += qq * small_g * dz
        if with_self:
            for lj in range(li + 1, nt):
                dx = tp[li, 0] - tp[lj, 0]
                dy = tp[li, 1] - tp[lj, 1]
                dz = tp[li, 2] - tp[lj, 2]
                big_g, small_g = pair_factor(dx, dy, dz, a)
                qq = kc * tr_q[t0 + lj]
                e_i += qq * big_g
                fx += qq * small_g * dx
                fy += qq * small_g * dy
                fz += qq * small_g * dz
                w = qi * qq * small_g
                tp[lj, 3] -= w * dx
                tp[lj, 4] -= w * dy
                tp[lj, 5] -= w * dz
        energy += qi * e_i
        tp[li, 3] += qi * fx
        tp[li, 4] += qi * fy
        tp[li, 5] += qi * fz
    work = 0.0
    for li in range(nt):
        i = t0 + li
        k = tr_node[i] - n0
        t = tr_t[i]
        w0 = 1.0 - t
        fx = tp[li, 3]
        fy = tp[li, 4]
        fz = tp[li, 5]
        forces[k, 0] += w0 * fx
        forces[k, 1] += w0 * fy
        forces[k, 2] += w0 * fz
        forces[k + 1, 0] += t * fx
        forces[k + 1, 1] += t * fy
        forces[k + 1, 2] += t * fz
        work -= fx * (tp[li, 0] - nodes[0, 0]) + fy * (tp[li, 1] - nodes[0, 1]) + fz * (tp[li, 2] - nodes[0, 2])
    return energy, work


def no_near_pairs() -> tuple[Any, ...]:
    """The `near` argument of `hairfield.rod.statics.lbfgs_fibers` for "no close pairs".

    A tuple, not a dataclass: it is an argument pack for a compiled (numba nopython) kernel.
    """
    i1 = np.zeros(1, dtype=np.int64)
    f1 = np.zeros(1)
    return (False, i1, i1, f1, f1, i1, i1, i1, np.zeros((1, 3)), 0.0, 0.0, False)
